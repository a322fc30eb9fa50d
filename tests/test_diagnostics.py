"""The diagnostics of every fffb update (``fffb.method.DIAGNOSTICS`` and ``SAMPLED``) and how the
trainers average them: what each one measures, checked against a direct computation."""

import math

import numpy as np
import pytest

from fffb import FFFBAgent, FFFBConfig
from fffb.method import DIAGNOSE_EVERY, DIAGNOSTICS, SAMPLED
from protocols.run import StepMeans

LOW, HIGH = np.array([-2.0], dtype=np.float32), np.array([3.0], dtype=np.float32)
SMALL = dict(hidden_sizes=(16, 16), esn_units=12, esn_layers=2)


def make(**cfg):
    return FFFBAgent(5, LOW, HIGH, 3, FFFBConfig(**{**SMALL, **cfg}))


def episode(agent, steps, *, truncated=False):
    """One episode on a toy stream, ended by termination (or truncation) at ``steps``; the
    metrics of each step and the rewards."""
    agent.reset()
    metrics, rewards = [], []
    for t in range(steps):
        obs = np.sin(0.1 * t + np.arange(5)).astype(np.float32)
        nxt = np.sin(0.1 * (t + 1) + np.arange(5)).astype(np.float32)
        a = agent.act(obs)
        rewards.append(float(1.0 - abs(a[0])))
        last = t == steps - 1
        end = dict(terminated=last and not truncated, truncated=last and truncated)
        metrics.append(agent.observe(obs, a, rewards[-1], nxt, **end))
    return metrics, rewards


def test_every_update_reports_each_diagnostic():
    metrics, _ = episode(make(), 3)
    assert set(DIAGNOSTICS) | set(SAMPLED) <= set(metrics[0])
    for m in metrics:
        assert m["coef_pos"] == float(m["coef"] > 0)
        assert m["scale_fb"] > 0 and m["scale_ff"] > 0 and m["dof_fb"] > 0 and m["dof_ff"] > 0


def test_value_bias_is_the_mean_of_v_minus_the_discounted_return_at_the_episode_end():
    agent = make()
    metrics, rewards = episode(agent, 30)
    cfg = agent.cfg
    g, returns = 0.0, []
    for r in reversed(rewards):  # terminated: G_T = 0
        g = cfg.reward_multiplier * r + cfg.gamma * g
        returns.append(g)
    want = np.mean([m["value"] for m in metrics] - np.array(returns[::-1]))
    assert all(math.isnan(m["value_bias"]) for m in metrics[:-1])
    assert metrics[-1]["value_bias"] == pytest.approx(want, rel=1e-5, abs=1e-7)
    # a truncated episode adds the bootstrap gamma^(T-t) V_target(s_T): finite, and different
    metrics2, _ = episode(agent, 30, truncated=True)
    assert math.isfinite(metrics2[-1]["value_bias"])


def test_gradient_norms_are_sampled_every_k_updates_of_a_seed():
    metrics, _ = episode(make(), 2 * DIAGNOSE_EVERY + 1)
    measured = [t for t, m in enumerate(metrics) if math.isfinite(m["g_pg_fb"])]
    assert measured == [0, DIAGNOSE_EVERY, 2 * DIAGNOSE_EVERY]
    for t in measured:
        m = metrics[t]
        assert all(math.isfinite(m[k]) and m[k] >= 0 for k in SAMPLED[1:])
        assert m["g_pg_fb"] > 0 and m["g_pg_ff"] > 0 and m["g_model"] > 0
        assert m["g_reg_fb"] > 0 and m["g_reg_ff"] > 0  # a ~ pi_FB reparameterised, pi_FF scored


def test_without_traces_the_applied_step_is_the_policy_gradient_and_without_regularizer_zero():
    m = episode(make(traces=False, regularizer=False), 1)[0][0]
    assert m["g_step_fb"] == m["g_pg_fb"] and m["g_step_ff"] == m["g_pg_ff"]
    assert m["g_reg_fb"] == 0.0 and m["g_reg_ff"] == 0.0
    # traced: right after a reset e2 = g_t, so the applied step equals the instantaneous one
    m = episode(make(), 1)[0][0]
    assert m["g_step_fb"] == pytest.approx(m["g_pg_fb"], rel=1e-4)


def test_the_policy_gradient_norm_scales_with_the_coefficient():
    """|c(delta)| |grad ln pi|: the same update seen with two temperatures that give different
    c(delta) for the same delta differs by the ratio of |c|."""
    a = episode(make(tau=1.0), 1)[0][0]
    b = episode(make(tau=0.1), 1)[0][0]
    assert a["delta"] == b["delta"]
    assert b["g_pg_fb"] / a["g_pg_fb"] == pytest.approx(abs(b["coef"] / a["coef"]), rel=1e-4)


def test_step_means_average_a_sampled_metric_over_its_measured_steps_only():
    means = StepMeans(frozenset({"g"}))
    assert means.add({"x": 1.0, "g": 4.0})
    assert means.add({"x": 3.0, "g": math.nan})  # not measured: no divergence
    assert means.means() == {"x": 2.0, "g": 4.0}
    assert not means.add({"x": math.nan, "g": 1.0})  # an ordinary metric's NaN is a divergence
    assert not StepMeans(frozenset({"g"})).add({"g": math.inf})
    never = StepMeans(frozenset({"g"}))
    assert never.add({"x": 1.0, "g": math.nan})
    assert math.isnan(never.means()["g"]) and never.means()["x"] == 1.0
