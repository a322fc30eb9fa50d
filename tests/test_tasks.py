"""The task registry: conformance and determinism for every listed task, parametrized over the
registry so a new task gets these tests without writing them."""

from __future__ import annotations

import json
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import tasks

REQUIRED = [
    "cartpole-bullet",
    "cartpole-mujoco",
    "dmc/cartpole-balance",
    "dmc/cartpole-swingup",
    "dmc/swimmer-swimmer6",
]
# every non-dm-control task, plus the required dm-control ones (all 51 are checked by the
# table test below, which loads each env once)
CHECKED = sorted(set(REQUIRED) | {n for n in tasks.names() if not n.startswith("dmc/")})


def test_required_tasks_are_listed():
    assert set(REQUIRED) <= set(tasks.names())
    assert len(tasks.names("dmc")) == 51


@pytest.mark.parametrize("name", CHECKED)
def test_check_env(name):
    env = tasks.make(name)
    check_env(env, skip_render_check=True)
    env.close()


@pytest.mark.parametrize("name", CHECKED)
def test_labels_match_observation(name):
    spec = tasks.get(name)
    env = tasks.make(name)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (len(spec.obs_labels),) == env.observation_space.shape
    assert env.action_space.shape == (spec.action_size,)
    assert env.get_wrapper_attr("obs_labels") == spec.obs_labels
    env.close()


@pytest.mark.parametrize("name", CHECKED)
def test_same_seed_same_trajectory(name):
    spec = tasks.get(name)
    rng = np.random.default_rng(0)
    low, high = -np.ones(spec.action_size), np.ones(spec.action_size)
    actions = rng.uniform(low, high, size=(100, spec.action_size)).astype(np.float32)
    trajectories = []
    for _ in range(2):
        env = tasks.make(name)
        obs, _ = env.reset(seed=123)
        traj = [obs]
        for a in actions:
            obs, reward, terminated, truncated, _ = env.step(a)
            traj.append(np.append(obs, reward))
            if terminated or truncated:
                obs, _ = env.reset()
                traj.append(obs)
        trajectories.append(traj)
        env.close()
    assert len(trajectories[0]) == len(trajectories[1])
    for a, b in zip(*trajectories, strict=True):
        np.testing.assert_array_equal(a, b)


#: tasks whose reset needs an OpenGL context (MUJOCO_GL=egl or osmesa): quadruped-escape uploads
#: its terrain's height field to the renderer; the tests run with MUJOCO_GL=disable
NEEDS_GL = {"dmc/quadruped-escape"}


@pytest.mark.parametrize("name", tasks.names())
def test_every_task_replays_under_one_seed(name):
    """Every registered task, two envs made by ``tasks.make``: the same reset seed and actions give
    the same first steps (a task that draws its system when built, e.g. dm-control's LQR, must
    draw it the same way each time)."""
    if name in NEEDS_GL:
        pytest.skip("its reset needs an OpenGL context (MUJOCO_GL=egl or osmesa)")
    spec = tasks.get(name)
    actions = np.random.default_rng(1).uniform(-1, 1, size=(10, spec.action_size))
    runs = []
    for _ in range(2):
        env = tasks.make(name)
        obs, _ = env.reset(seed=7)
        steps = [obs]
        for a in actions.astype(np.float32):
            obs, reward, terminated, truncated, _ = env.step(a)
            steps.append(np.append(obs, reward))
            if terminated or truncated:
                break
        runs.append(steps)
        env.close()
    assert len(runs[0]) == len(runs[1])
    for a, b in zip(*runs, strict=True):
        np.testing.assert_array_equal(a, b)


def test_different_seed_different_start():
    env = tasks.make("dmc/cartpole-swingup")
    a, _ = env.reset(seed=1)
    b, _ = env.reset(seed=2)
    assert not np.array_equal(a, b)


def test_gymnasium_registration():
    for name in ["cartpole-bullet", "dmc/cartpole-balance"]:
        spec = tasks.get(name)
        env = gym.make(spec.gym_id)
        assert env.get_wrapper_attr("obs_labels") == spec.obs_labels
        env.close()


def test_episode_limit_and_override():
    env = tasks.make("cartpole-bullet", max_episode_steps=7)
    env.reset(seed=0)
    steps, done = 0, False
    while not done:
        # a small action keeps the pole up for more than 7 steps
        _, _, terminated, truncated, _ = env.step(np.zeros(1, dtype=np.float32))
        steps += 1
        done = terminated or truncated
    assert steps == 7 and truncated


def test_unknown_task_lists_valid_names():
    with pytest.raises(tasks.UnknownTaskError, match=r"valid tasks: .*cartpole-bullet"):
        tasks.get("cartpole-bulet")
    with pytest.raises(KeyError):
        tasks.make("nope")


def test_success_rule():
    rule = tasks.get("cartpole-bullet").success
    assert rule.threshold == 950 and rule.window == 30
    assert rule([0] * 10 + [1000] * 30)
    assert not rule([1000] * 10 + [900] * 30)
    assert rule.replace(window=31).final_score([0] + [1000] * 30) == pytest.approx(1000 * 30 / 31)
    with pytest.raises(ValueError, match="window must be a positive integer"):
        rule.replace(window=0)


def test_duplicate_registration_refused():
    with pytest.raises(ValueError, match="already registered"):
        tasks.register(tasks.get("cartpole-bullet"))


def test_dmc_table_matches_live_envs():
    """The label table read at import time equals what the live dm-control envs say."""
    from tasks import dmc

    table = json.loads(dmc._TABLE.read_text())
    assert table == dmc.build_table()


def run_cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "fffb.cli", *args], capture_output=True, text=True, timeout=120
    )


def test_cli_tasks_table_and_labels():
    out = run_cli("tasks")
    assert out.returncode == 0, out.stderr
    for name in REQUIRED:
        assert name in out.stdout
    out = run_cli("tasks", "cartpole-bullet")
    assert out.returncode == 0
    assert "sin_theta" in out.stdout and "theta_dot" in out.stdout


def test_cli_unknown_task_exit_2():
    out = run_cli("tasks", "cartpole")
    assert out.returncode == 2
    assert "unknown task 'cartpole'" in out.stderr and "cartpole-bullet" in out.stderr


def test_the_registry_loads_without_pybullet():
    """Every task but pybullet's is usable where pybullet is not installed (e.g. a GPU machine
    that runs the MuJoCo cart-pole): the snake imports it when it first builds a body."""
    code = (
        "import sys\n"
        "sys.modules['pybullet'] = sys.modules['pybullet_envs_gymnasium'] = None\n"
        "import tasks, protocols.run\n"
        "env = tasks.make('cartpole-mujoco')\n"
        "env.reset(seed=0)\n"
        "env.step(env.action_space.sample())\n"
        "print(len(tasks.names()))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert out.returncode == 0, out.stderr
    assert int(out.stdout.split()[-1]) > 10
