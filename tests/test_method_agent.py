"""FFFBAgent semantics: interface, FF ignores s, regularizer, traces, determinism, checkpoints."""

import numpy as np
import pytest
import torch

from fffb import Agent, FFFBAgent, FFFBConfig
from fffb import distributions as dist
from fffb.agent import squash_action

LOW, HIGH = np.array([-2.0], dtype=np.float32), np.array([3.0], dtype=np.float32)
SMALL = dict(hidden_sizes=(16, 16), esn_units=12, esn_layers=2)


def make(seed=0, obs=5, low=LOW, high=HIGH, **cfg):
    return FFFBAgent(obs, low, high, seed, FFFBConfig(**{**SMALL, **cfg}))


def toy_obs(t, size=5):
    """A deterministic toy observation stream."""
    return np.sin(0.1 * t + np.arange(size)).astype(np.float32)


def as_input(obs):
    """An observation as the networks take it: a float32 row."""
    return torch.as_tensor(np.asarray(obs, dtype=np.float32).reshape(1, -1))


def to_env(agent, a):
    """Unbounded actions squashed into the agent's bounds, as its act does."""
    return squash_action(a.double().numpy().reshape(-1), agent.action_low, agent.action_high,
                         agent.cfg.action_squash, agent.action_dtype)  # fmt: skip


def run(agent, steps, start=0, reset_every=50, episode_seed=None):
    """Drive the agent on the toy stream; return (actions, metrics) lists."""
    actions, metrics = [], []
    for t in range(start, start + steps):
        if t % reset_every == 0:
            agent.reset(episode_seed)
        obs, nxt = toy_obs(t), toy_obs(t + 1)
        a = agent.act(obs)
        reward = float(1.0 - abs(a[0]))
        actions.append(a)
        metrics.append(agent.observe(obs, a, reward, nxt, (t + 1) % reset_every == 0, False))
    return actions, metrics


def test_is_an_agent_and_modes():
    agent = make()
    assert isinstance(agent, Agent)
    assert agent.modes == ("composed", "fb", "ff", "composed-held", "composed-mode")
    with pytest.raises(ValueError, match="valid modes: \\('composed', 'fb', 'ff', "):
        agent.act(toy_obs(0), mode="both")


@pytest.mark.parametrize("squash", ["sigmoid", "tanh", "clip"])
@pytest.mark.parametrize("mode", ["composed", "fb", "ff"])
def test_actions_within_bounds(squash, mode):
    agent = make(action_squash=squash)
    for t in range(30):
        a = agent.act(toy_obs(t) * 50.0, mode=mode)
        assert a.shape == (1,) and a.dtype == np.float32
        assert LOW[0] <= a[0] <= HIGH[0]


def test_observe_metrics_are_floats_and_complete():
    agent = make()
    a = agent.act(toy_obs(0))
    m = agent.observe(toy_obs(0), a, 1.0, toy_obs(1), False, False)
    needed = {"w", "d", "H_fb", "H_ff", "delta", "coef", "tau", "loss_value", "loss_model",
              "loss_traj", "nll_obs", "kl_z", "reg_a", "log_pi"}  # fmt: skip
    assert needed <= set(m)
    assert all(isinstance(v, float) for v in m.values())
    # a sampled diagnostic is NaN on the steps it is not measured, every other metric is finite
    assert all(np.isfinite(v) for k, v in m.items() if k not in agent.sampled_metrics)
    assert np.isnan(m["value_bias"]) and np.isfinite(m["g_pg_fb"])  # no episode end; update 0
    with pytest.raises(RuntimeError, match="act"):
        agent.observe(toy_obs(1), a, 1.0, toy_obs(2), False, False)


def test_act_advances_features_and_observe_does_not():
    agent = make()
    hs0, ha0 = agent.hs.clone(), agent.ha.clone()
    a = agent.act(toy_obs(0))
    hs1, ha1 = agent.hs.clone(), agent.ha.clone()
    assert not torch.equal(hs0, hs1) and not torch.equal(ha0, ha1)
    agent.observe(toy_obs(0), a, 1.0, toy_obs(1), False, False)
    assert torch.equal(agent.hs, hs1) and torch.equal(agent.ha, ha1)


def test_ff_policy_ignores_observations_but_follows_action_history():
    a_agent, b_agent = make(seed=3), make(seed=3)
    rng = np.random.default_rng(0)
    seen = []
    for _ in range(10):
        a = a_agent.act(rng.normal(size=5) * 3.0, mode="ff", deterministic=True)
        b = b_agent.act(rng.normal(size=5) * 3.0, mode="ff", deterministic=True)
        np.testing.assert_array_equal(a, b)  # different observations, same FF action
        seen.append(a[0])
    assert len(set(seen)) > 1  # h^a advances, so the FF output moves
    # the FB policy does see the observation
    fb1 = a_agent.act(np.zeros(5), mode="fb", deterministic=True)
    fb2 = b_agent.act(np.ones(5) * 3.0, mode="fb", deterministic=True)
    assert not np.array_equal(fb1, fb2)


def test_deterministic_composed_uses_the_larger_weight_component():
    obs = toy_obs(0)
    winners = set()
    for seed in range(8):
        agent = make(seed=seed)
        composed = agent.act(obs, deterministic=True)
        winners.add("fb" if agent.last_w >= 0.5 else "ff")
        fb = make(seed=seed).act(obs, mode="fb", deterministic=True)
        ff = make(seed=seed).act(obs, mode="ff", deterministic=True)
        assert not np.array_equal(fb, ff)
        np.testing.assert_array_equal(composed, fb if agent.last_w >= 0.5 else ff)
    assert winners == {"fb", "ff"}  # both cases are checked


def test_sum_composition_adds_the_two_actions():
    agent = make(seed=1, composition="sum", action_squash="clip", dof=3.0)
    obs = toy_obs(0)
    with torch.no_grad():
        fb = agent.nets.fb(as_input(obs))
        ff = agent.nets.ff(agent.nets.esn_a.features(agent.ha))
        expected = to_env(agent, fb.loc + ff.loc)
    np.testing.assert_array_equal(agent.act(obs, deterministic=True), expected)
    a = agent.act(toy_obs(1))
    m = agent.observe(toy_obs(1), a, 1.0, toy_obs(2), False, False)
    assert np.isfinite(m["log_pi"])


def test_regularizer_alone_moves_ff_toward_fb():
    agent = make(seed=2)
    s = as_input(toy_obs(0))
    ha = agent.nets.esn_a.features(agent.ha)
    opt = torch.optim.SGD(agent.nets.ff.parameters(), lr=0.05)
    gen = torch.Generator().manual_seed(0)

    def kl():
        with torch.no_grad():
            return dist.kl_approx(agent.nets.fb(s), agent.nets.ff(ha)).item()

    before = kl()
    for _ in range(30):
        fb, ff = agent.nets.fb(s), agent.nets.ff(ha)
        cross_entropy = -dist.log_prob(ff, dist.rsample(fb, 16, gen)).mean()  # H(pi_FB||pi_FF)
        opt.zero_grad()
        cross_entropy.backward()
        opt.step()
    assert kl() < 0.5 * before


def test_gradient_reaching_f_is_scaled_by_eta():
    """eq. 29 inside the agent: the FB head's gradient from the model loss scales with eta."""

    def fb_grad_from_nll(eta):
        agent = make(seed=4, eta=eta, beta_a=0.0, traces=False)
        obs, nxt = toy_obs(0), toy_obs(1)
        agent.act(obs, mode="fb")
        captured = {}

        def capture():
            fb_params = agent.nets.fb.parameters()
            captured["g"] = torch.cat([p.grad.reshape(-1).clone() for p in fb_params])

        agent.optimizer.step = capture
        m = agent.observe(obs, np.zeros(1), 0.0, nxt, False, False)
        return captured["g"], m

    # reward 0 and a fresh agent: identical delta for both runs; subtract the ln pi part
    g_small, m_small = fb_grad_from_nll(1e-4)
    g_one, m_one = fb_grad_from_nll(1.0)
    g_zero, _ = fb_grad_from_nll(0.0)
    assert m_small["delta"] == m_one["delta"]
    model_small, model_one = g_small - g_zero, g_one - g_zero
    assert model_one.abs().max() > 0
    ratio = (model_small @ model_one) / (model_one @ model_one)
    assert ratio.item() == pytest.approx(1e-4, rel=1e-2)


def test_first_step_with_traces_equals_trace_free_gradient():
    grads = {}
    for traces in (True, False):
        agent = make(seed=5, traces=traces)
        a = agent.act(toy_obs(0))
        agent.optimizer.step = lambda agent=agent, traces=traces: grads.__setitem__(
            traces, agent.flat.grad.clone()
        )
        agent.observe(toy_obs(0), a, 1.0, toy_obs(1), False, False)
    assert torch.allclose(grads[True], grads[False], rtol=1e-4, atol=1e-7)


def test_mse_value_ablation_scales_the_value_gradient_by_delta_over_c():
    grads, metrics = {}, {}
    for kind in ("coefficient", "mse"):
        agent = make(seed=6, value_loss=kind, tau=0.1, reward_scale=1.0)
        a = agent.act(toy_obs(0))
        agent.optimizer.step = lambda agent=agent, kind=kind: grads.__setitem__(
            kind, agent.flat.grad[: agent.n_value].clone()
        )
        metrics[kind] = agent.observe(toy_obs(0), a, 1.0, toy_obs(1), False, False)
    m = metrics["coefficient"]
    assert m["delta"] == metrics["mse"]["delta"]
    assert abs(m["coef"] - m["delta"]) > 0.01  # tau = 0.1 makes c(delta) differ from delta
    ratio = (grads["mse"] @ grads["coefficient"]) / (grads["coefficient"] @ grads["coefficient"])
    assert ratio.item() == pytest.approx(m["delta"] / m["coef"], rel=1e-4)


def test_traces_are_zero_after_reset():
    agent = make()
    run(agent, 10, reset_every=1000)
    assert agent.traces.e1.abs().sum() > 0 and agent.traces.e2.abs().sum() > 0
    agent.reset()
    assert agent.traces.e1.abs().sum() == 0 and agent.traces.e2.abs().sum() == 0
    assert agent.traces.divergence == 0.0


def same_metrics(m1: list[dict], m2: list[dict]) -> bool:
    """Step by step, the same metrics with the same values (NaN, a diagnostic not measured on
    that step, equal to NaN)."""
    return len(m1) == len(m2) and all(
        a.keys() == b.keys() and np.array_equal(list(a.values()), list(b.values()), equal_nan=True)
        for a, b in zip(m1, m2, strict=True)
    )


def test_same_seed_gives_identical_metrics_and_different_seed_does_not():
    a1, m1 = run(make(seed=11), 200)
    a2, m2 = run(make(seed=11), 200)
    assert same_metrics(m1, m2)  # element by element, every metric of every step
    assert all(np.array_equal(x, y) for x, y in zip(a1, a2, strict=True))
    _, m3 = run(make(seed=12), 20)
    assert not same_metrics(m3, m1[:20])


def test_global_rng_untouched():
    torch_state = torch.random.get_rng_state()
    np_state = np.random.get_state()[1].copy()  # noqa: NPY002
    run(make(seed=0), 5)
    assert torch.equal(torch_state, torch.random.get_rng_state())
    assert np.array_equal(np_state, np.random.get_state()[1])  # noqa: NPY002


@pytest.mark.parametrize("optimizer", ["fast", "tlaprop"])
def test_state_dict_round_trip_continues_identically(optimizer):
    agent = make(seed=21, optimizer=optimizer)
    run(agent, 30, reset_every=1000)
    state = agent.state_dict()
    clone = make(seed=99, optimizer=optimizer)
    clone.load_state_dict(state)
    a1, m1 = run(agent, 25, start=30, reset_every=1000)
    a2, m2 = run(clone, 25, start=30, reset_every=1000)
    assert same_metrics(m1, m2)
    assert all(np.array_equal(x, y) for x, y in zip(a1, a2, strict=True))


def test_state_dict_loads_with_weights_only(tmp_path):
    agent = make(seed=1)
    run(agent, 5)
    torch.save(agent.state_dict(), tmp_path / "ckpt.pt")
    make(seed=2).load_state_dict(torch.load(tmp_path / "ckpt.pt", weights_only=True))


def test_fast_optimizer_agent_matches_tlaprop_agent():
    _, m_fast = run(make(seed=7, optimizer="fast"), 40)
    _, m_ref = run(make(seed=7, optimizer="tlaprop"), 40)
    for a, b in zip(m_fast, m_ref, strict=True):
        for k in a:
            assert a[k] == pytest.approx(b[k], rel=1e-3, abs=1e-5, nan_ok=True), k


def test_episode_seed_reproduces_episode_draws():
    agent = make(seed=0)
    run(agent, 10, reset_every=1000)
    agent.reset(seed=123)
    first = [agent.act(toy_obs(t)) for t in range(5)]
    agent.reset(seed=123)
    second = [agent.act(toy_obs(t)) for t in range(5)]
    assert all(np.array_equal(x, y) for x, y in zip(first, second, strict=True))


def test_unbounded_actions_pass_through():
    agent = make(low=np.array([-np.inf]), high=np.array([np.inf]))
    a = agent.act(toy_obs(0), mode="fb", deterministic=True)
    with torch.no_grad():
        loc = agent.nets.fb(as_input(toy_obs(0))).loc
    assert a[0] == pytest.approx(loc.item(), rel=1e-6)


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="composition must be one of"):
        FFFBConfig(composition="product")
    with pytest.raises(ValueError, match="eta must be in"):
        FFFBConfig(eta=2.0)
    with pytest.raises(ValueError, match="unknown FFFBConfig field"):
        FFFBConfig().replace(nope=1)


def test_the_three_readings_of_a_deterministic_composed_policy():
    """composed: per step, the component w favours; composed-held: the first step's choice for
    the episode; composed-mode: the location with the higher mixture density."""
    agent = make(seed=4)
    core = agent.core
    agent.reset()
    picks = {m: [] for m in ("composed", "composed-held", "composed-mode")}
    for t in range(40):
        obs = toy_obs(t)
        for mode in picks:  # act advances h^a: compare the choices on the same state
            state = (core.hs.clone(), core.ha.clone())
            a = agent.act(obs, mode=mode, deterministic=True)
            core.hs, core.ha = state
            fb = agent.act(obs, mode="fb", deterministic=True)
            core.hs, core.ha = state
            ff = agent.act(obs, mode="ff", deterministic=True)
            core.hs, core.ha = state
            assert np.array_equal(a, fb) or np.array_equal(a, ff)
            picks[mode].append("fb" if np.array_equal(a, fb) else "ff")
            w = agent.last_w
        assert picks["composed"][-1] == ("fb" if w >= 0.5 else "ff")
        agent.act(obs)  # advance h^a once per step
    assert len(set(picks["composed-held"])) == 1  # held for the episode
    assert picks["composed-held"][0] == picks["composed"][0]
    agent.reset()  # a new episode decides again
    assert core.held[0] == -1
