"""The snake task: conformance, determinism, reward and termination rules, and the
properties that make it meaningful (constant max stiffness drifts; the occlusion region is hit);
the options for the feedback study and the yardstick controllers."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import tasks
from protocols.snake_search import (
    SteerPolicy,
    compare,
    constant_policy,
    evaluate,
    main,
    table,
    verdict,
)
from tasks.snake import SNAKE_LABELS, SnakeEnv, make_snake


def test_check_env():
    env = SnakeEnv()
    check_env(env, skip_render_check=True)
    env.close()


def test_registered_with_labels_and_gym_id():
    spec = tasks.get("snake")
    expected = (
        [f"theta_{i}" for i in range(8)]
        + [f"theta_dot_{i}" for i in range(8)]
        + [f"tau_{i}" for i in range(8)]
        + [f"k_{i}" for i in range(8)]
        + ["x", "y"]
    )
    assert list(spec.obs_labels) == expected == list(SNAKE_LABELS)
    assert spec.obs_size == 34 and spec.action_size == 8
    assert spec.gym_id == "fffb/Snake-v0"
    assert spec.success.window == 10
    env = tasks.make("snake")
    assert env.get_wrapper_attr("obs_labels") == spec.obs_labels
    obs, _ = env.reset(seed=0)
    assert obs.shape == (34,)
    env.close()


def _trajectory(seed: int, steps: int = 100):
    env = tasks.make("snake")
    rng = np.random.default_rng(123)  # same actions for both runs
    obs, info = env.reset(seed=seed)
    out = [(obs, 0.0, info["cpg_phase"])]
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(
            rng.uniform(-10, 10, 8).astype(np.float32)
        )
        out.append((obs, reward, info["cpg_phase"]))
        assert not (terminated or truncated)
    env.close()
    return out


def test_same_seed_identical_trajectories():
    a, b = _trajectory(7), _trajectory(7)
    for (oa, ra, pa), (ob, rb, pb) in zip(a, b, strict=True):
        np.testing.assert_array_equal(oa, ob)
        assert ra == rb
        np.testing.assert_array_equal(pa, pb)
    c = _trajectory(8)
    assert not np.array_equal(a[-1][0], c[-1][0])  # the seed matters (CPG phase, k noise)


def test_reset_state_and_locked_cpg():
    env = SnakeEnv()
    obs, info = env.reset(seed=3)
    np.testing.assert_allclose(obs[0:8], env.zero_offset, atol=1e-6)  # theta = 0 (+ offset)
    np.testing.assert_allclose(obs[24:32], 0.5, atol=0.05)  # k = 0.5, measured with noise
    np.testing.assert_allclose(obs[32:34], 0.0, atol=1e-6)  # head at the origin
    gaps = np.mod(np.diff(info["cpg_phase"]), 2 * np.pi)
    np.testing.assert_allclose(gaps, env.u_eta)  # phase-locked
    before = info["cpg_phase"].copy()
    _, _, _, _, info = env.step(np.zeros(8, np.float32))
    np.testing.assert_allclose(
        np.mod(info["cpg_phase"] - before, 2 * np.pi), env.u_r * env.dt, atol=1e-9
    )  # a locked chain advances at u_r
    env.close()


def test_reward_is_minus_abs_true_y():
    env = SnakeEnv()
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    ys = []
    for _ in range(200):
        obs, reward, terminated, _, info = env.step(rng.uniform(-10, 10, 8).astype(np.float32))
        assert reward == -abs(info["head_xy"][1])
        assert obs[33] == np.float32(info["head_xy"][1])
        ys.append(info["head_xy"][1])
        assert not terminated
    assert max(abs(y) for y in ys) > 0.01  # not trivially zero
    env.close()


def test_leaving_sideways_charges_remaining_steps():
    env = make_snake(max_episode_steps=500, field_half_width=0.05)
    env.reset(seed=0)
    steps = 0
    while True:
        _, reward, terminated, truncated, info = env.step(np.zeros(8, np.float32))
        steps += 1
        if terminated or truncated:
            break
    assert terminated and info["left_field"] and not info["reached_goal"]
    y = info["head_xy"][1]
    assert abs(y) > 0.05
    assert reward == pytest.approx(-abs(y) - (500 - steps))
    env.close()


def test_reaching_goal_charges_nothing_more():
    env = make_snake(max_episode_steps=500, goal_x=0.3)
    env.reset(seed=0)
    while True:
        _, reward, terminated, truncated, info = env.step(np.zeros(8, np.float32))
        if terminated or truncated:
            break
    assert terminated and info["reached_goal"] and not info["left_field"]
    assert info["head_xy"][0] >= 0.3
    assert reward == -abs(info["head_xy"][1])
    env.close()


def test_time_limit_truncates():
    env = make_snake(max_episode_steps=20)
    env.reset(seed=0)
    for _ in range(20):
        _, _, terminated, truncated, _ = env.step(np.zeros(8, np.float32))
        assert not terminated
    assert truncated
    env.close()


def test_max_stiffness_drifts_more_than_best_constant():
    env = tasks.make("snake")
    seeds = list(range(8))
    stiff = evaluate(env, constant_policy(1.0), seeds)
    best = evaluate(env, constant_policy(0.25), seeds)  # best constant by score (module table)
    assert all(r.reached_goal for r in stiff + best)
    drift_stiff = np.mean([abs(r.final_y) for r in stiff])
    drift_best = np.mean([abs(r.final_y) for r in best])
    assert drift_stiff > drift_best + 0.05, (drift_stiff, drift_best)
    assert drift_best > 0.2  # the asymmetry makes every constant drift
    env.close()


def test_marker_occlusion_region_is_hit():
    spec = tasks.get("snake")
    preset = spec.failure_presets["marker-occlusion"]
    assert preset["dims"] == ["x", "y"] and set(preset["dims"]) <= set(spec.obs_labels)
    label, low, high = preset["region"]
    assert label == "x"
    env = tasks.make("snake")
    index = spec.obs_labels.index(label)
    for policy in (constant_policy(0.5), None):
        rng = np.random.default_rng(1)
        obs, info = env.reset(seed=1)
        inside = 0
        while True:
            action = policy(obs, info) if policy else rng.uniform(-10, 10, 8).astype(np.float32)
            obs, _, terminated, truncated, info = env.step(action)
            assert obs[index] == np.float32(info["head_xy"][0])
            inside += low <= info["head_xy"][0] <= high
            if terminated or truncated:
                break
        assert inside >= 10, inside
    env.close()


def test_failure_presets_are_plain_data():
    presets = tasks.get("snake").failure_presets
    assert {"marker-occlusion", "marker-loss"} <= set(presets)
    for preset in presets.values():
        assert preset["mode"] in {"occlusion", "delay"}
        assert set(preset.get("dims", [])) <= set(SNAKE_LABELS)


# ---- options for the feedback study and the yardstick controllers ------------------


def _head_after(env, steps: int, seed: int, policy=None):
    obs, info = env.reset(seed=seed)
    for _ in range(steps):
        action = policy(obs, info) if policy else np.zeros(8, np.float32)
        obs, _, terminated, truncated, info = env.step(action)
        assert not (terminated or truncated)
    return info


def test_default_draws_no_episode_variation():
    env = SnakeEnv()
    _, info = env.reset(seed=4)
    np.testing.assert_array_equal(info["zero_offset"], np.full(8, 0.01))
    assert info["initial_yaw"] == 0.0
    # the spreads draw after the CPG phase: the same seed gives the same phase with them on
    varied = SnakeEnv(zero_offset_spread=0.02, heading_spread=0.1)
    _, varied_info = varied.reset(seed=4)
    np.testing.assert_array_equal(varied_info["cpg_phase"], info["cpg_phase"])
    assert varied_info["initial_yaw"] != 0.0
    env.close()
    varied.close()


def test_zero_offset_spread_is_per_episode_and_common():
    env = SnakeEnv(zero_offset_spread=0.02)
    offsets = []
    for seed in range(6):
        obs, info = env.reset(seed=seed)
        offset = info["zero_offset"]
        assert np.all(offset == offset[0])  # common to every joint
        assert -0.01 <= offset[0] <= 0.03
        np.testing.assert_allclose(obs[0:8], offset, atol=1e-6)  # the encoder reads it at rest
        offsets.append(offset[0])
    assert np.ptp(offsets) > 0.01  # it varies between episodes
    _, again = env.reset(seed=2)
    assert again["zero_offset"][0] == offsets[2]  # and is seeded
    env.close()


def test_heading_spread_turns_the_start_body_about_the_head():
    env = SnakeEnv(heading_spread=0.3, zero_offset=0.0)
    yaws = []
    for seed in range(8):
        obs, info = env.reset(seed=seed)
        yaw = info["initial_yaw"]
        assert abs(yaw) <= 0.3
        np.testing.assert_allclose(obs[32:34], 0.0, atol=1e-9)  # head at the origin
        tail = env._client.getBasePositionAndOrientation(env._body)[0]
        np.testing.assert_allclose(tail[:2], [-0.8 * np.cos(yaw), -0.8 * np.sin(yaw)], atol=1e-9)
        yaws.append((yaw, seed))
    # without an offset the snake walks straight along its start heading
    for yaw, seed in (min(yaws), max(yaws)):
        assert abs(yaw) > 0.1
        info = _head_after(env, 150, seed)
        x, y = info["head_xy"]
        assert np.sign(y) == np.sign(yaw) and abs(y) > 0.5 * x * abs(np.tan(yaw)), (yaw, x, y)
    env.close()


def test_lateral_friction_asymmetry_steers():
    ys = {}
    for a in (-0.3, 0.0, 0.3):
        env = SnakeEnv(mu_lateral_asymmetry=a, zero_offset=0.0)
        ys[a] = _head_after(env, 150, 0)["head_xy"][1]
        env.close()
    assert abs(ys[0.0]) < 0.05  # symmetric: straight
    assert np.sign(ys[0.3]) == -np.sign(ys[-0.3])
    assert min(abs(ys[0.3]), abs(ys[-0.3])) > abs(ys[0.0]) + 0.1, ys


@pytest.mark.parametrize(
    "kwargs",
    [{"zero_offset_spread": -0.01}, {"heading_spread": -0.1}, {"mu_lateral_asymmetry": 1.5}],
)
def test_option_validation(kwargs):
    with pytest.raises(ValueError):
        SnakeEnv(**kwargs)


def test_steer_policy_terms():
    info = {"cpg_phase": np.full(8, np.pi / 2)}  # sin = 1: the action is base + u
    obs = np.zeros(34, np.float32)
    p = SteerPolicy(constant_policy(0.5), (0.5, 2.0, 0.0, 0.0), window=3, u_max=10.0)
    p.reset()
    us = []
    for y in (0.1, 0.2, 0.6, 0.0):
        obs[33] = y
        us.append(float(p(obs, info)[0]))
    # y averaged over the last 3 readings
    np.testing.assert_allclose(us, [0.7, 0.8, 1.1, 0.5 + 2 * 0.8 / 3], atol=1e-6)
    clipped = SteerPolicy(constant_policy(0.5), (0.0, 100.0, 0.0, 0.0), u_max=3.0)
    obs[33] = 1.0
    assert clipped(obs, info)[0] == pytest.approx(3.0)
    heading = SteerPolicy(constant_policy(0.5), (0.0, 0.0, 1.0, 0.0), window=2, u_max=10.0)
    heading.reset()
    for x, y in ((0.0, 0.0), (0.1, 0.01), (0.2, 0.02)):
        obs[32], obs[33] = x, y
        u = heading(obs, info)[0]
    assert u == pytest.approx(0.1, rel=1e-5)  # dy/dx over the window
    assert heading.feedback and not SteerPolicy(constant_policy(0.5), (1, 0, 0, 0)).feedback
    with pytest.raises(ValueError):
        SteerPolicy(constant_policy(0.5), (0, 0, 1, 0), window=1)


def test_y_feedback_reduces_the_drift_and_suffers_the_occlusion():
    from protocols import failures

    seeds = [0, 1]
    env = tasks.make("snake")
    base = constant_policy(0.25)
    open_loop = evaluate(env, base, seeds)
    feedback = SteerPolicy(base, (0.0, 10.0, 0.0, 0.0))  # memoryless, on the observed y
    closed = evaluate(env, feedback, seeds)
    drift = np.mean([abs(r.final_y) for r in open_loop])
    assert np.mean([abs(r.final_y) for r in closed]) < drift - 0.2, drift
    occluded_env = failures.make(tasks.make("snake"), "marker-occlusion")
    occluded = evaluate(occluded_env, feedback, seeds)
    # the wrong marker reading (y = 0.5) steers the feedback controller off; open loop ignores it
    assert np.mean([r.score for r in occluded]) < np.mean([r.score for r in closed]) - 5
    assert [r.score for r in evaluate(occluded_env, base, seeds)] == [r.score for r in open_loop]
    env.close()
    occluded_env.close()


def test_compare_wiring_and_cli_conditions():
    rows = compare(
        "default", eval_episodes=1, gain_rollouts=0, verbose=False, bias_seeds=1, bias_grid=[-0.5]
    )
    names = [r.name for r in rows]
    assert names[0].startswith("constant") and len(rows) == 4
    assert [r.feedback for r in rows] == [False, False, True, True]
    for r in rows[2:]:
        assert r.occluded is not None and r.open_part is not None
    assert "best feedback - best open loop" in verdict(rows)
    assert "controller" in table("default", rows)
    with pytest.raises(SystemExit):
        main(["--compare", "no-such-condition"])


class _BiasEnv:
    """One-step stand-in for the snake: the phase makes sin(zeta) = 1, so the action is the
    base + u0, and the score peaks at u0 = ``target``."""

    def __init__(self, target: float):
        self.target = target

    def reset(self, seed=None):
        return np.zeros(34, np.float32), {"cpg_phase": np.full(8, np.pi / 2)}

    def step(self, action):
        reward = -abs(float(action[0]) - self.target)
        return np.zeros(34, np.float32), reward, True, False, {"head_xy": (0.0, 0.0)}


@pytest.mark.parametrize("target, expected", [(0.3, 0.3), (-2.6, -2.6), (5.0, 3.0)])
def test_search_bias_finds_the_best_bias_within_the_clip(target, expected):
    from protocols.snake_search import U_MAX, search_bias

    base = lambda obs, info: np.zeros(8, np.float32)  # noqa: E731
    policy, used = search_bias(_BiasEnv(target), base, np.random.default_rng(0), seeds=1)
    assert policy.u0 == pytest.approx(expected, abs=1e-6)
    assert abs(policy.u0) <= U_MAX and not policy.feedback
    assert used >= 17  # the coarse grid at least


def test_snake_drift_variant_is_the_snake_with_heading_spread_and_far_goal():
    spec, base = tasks.get("snake-drift"), tasks.get("snake")
    assert spec.obs_labels == base.obs_labels and spec.action_size == base.action_size
    assert spec.failure_presets == base.failure_presets
    assert spec.success.threshold == -30.0 and "paper" not in spec.tags
    env = tasks.make("snake-drift")
    inner = env.unwrapped
    assert inner.heading_spread == 0.1 and inner.goal_x == 6.0
    _, info = env.reset(seed=3)
    assert 0.0 < abs(info["initial_yaw"]) <= 0.1
    env.close()
    straight = tasks.make("snake-drift", heading_spread=0.0).unwrapped  # options still override
    assert straight.heading_spread == 0.0 and straight.goal_x == 6.0
    straight.close()
