"""The baselines (``actor-critic``, ``time-augmented``, ``lstm``): registry, short training on
two tasks (directly and through the trainer), their distinguishing inputs, the update math,
determinism, modes and checkpoints."""

import io
import math

import numpy as np
import pandas as pd
import pytest
import torch
from gymnasium.spaces import Box

import tasks
from baselines import ActorCriticAgent, LSTMAgent, TimeAugmentedAgent
from protocols import methods
from protocols.run import RunSpec, method_overrides
from protocols.train import run_episode, train_run

OBS, ACT = Box(-np.inf, np.inf, (5,), np.float32), Box(-1.0, 1.0, (1,), np.float32)
BASELINES = ["actor-critic", "time-augmented", "lstm"]
#: time-augmented needs T_max; the registry user (the trainer) gives it
NEEDS = {"time-augmented": {"max_episode_steps": 50}}
CLASSES = {"actor-critic": ActorCriticAgent, "time-augmented": TimeAugmentedAgent,
           "lstm": LSTMAgent}  # fmt: skip


def make(name, seed=0, **overrides):
    return methods.make(name, OBS, ACT, seed=seed, **{**NEEDS.get(name, {}), **overrides})


def stream(n, seed=0):
    """n (obs, reward, next_obs) transitions of a fixed random stream."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n + 1, 5)).astype(np.float32)
    return [(obs[i], float(rng.normal()), obs[i + 1]) for i in range(n)]


def drive(agent, transitions, terminal_every=0):
    """act + observe over ``transitions``; returns the actions and the metrics, element-wise."""
    actions, metrics = [], []
    for i, (obs, r, next_obs) in enumerate(transitions):
        a = agent.act(obs)
        term = terminal_every > 0 and (i + 1) % terminal_every == 0
        metrics.append(agent.observe(obs, a, r, next_obs, term, False))
        actions.append(a)
        if term:
            agent.reset()
    return np.array(actions), pd.DataFrame(metrics).to_numpy()


# ------------------------------------------------------------------ registry and modes
@pytest.mark.parametrize("name", BASELINES)
def test_registered_composed_only(name):
    assert name in methods.names()
    assert methods.modes(name) == ("composed",)
    agent = make(name)
    assert isinstance(agent, CLASSES[name])
    for mode in ("fb", "ff"):
        with pytest.raises(ValueError, match=r"valid modes: \('composed',\)"):
            agent.act(np.zeros(5, np.float32), mode=mode)


def test_time_augmented_needs_the_episode_limit():
    with pytest.raises(ValueError, match="needs max_episode_steps"):
        methods.make("time-augmented", OBS, ACT, seed=0)
    with pytest.raises(ValueError, match=r"unknown config field\(s\) \['window'\]"):
        methods.make("actor-critic", OBS, ACT, seed=0, window=4)
    with pytest.raises(ValueError, match="window must be a positive integer, got 0"):
        methods.make("lstm", OBS, ACT, seed=0, window=0)


@pytest.mark.parametrize("name", BASELINES)
def test_global_rng_untouched(name):
    torch_state = torch.get_rng_state()
    drive(make(name), stream(5))
    assert torch.equal(torch.get_rng_state(), torch_state)


# ------------------------------------------------------------------ short training on tasks
@pytest.mark.parametrize("task", ["cartpole-bullet", "dmc/cartpole-balance"])
@pytest.mark.parametrize("name", BASELINES)
def test_trains_a_few_episodes(name, task):
    env = tasks.make(task, max_episode_steps=50)
    agent = methods.make(
        name, env.observation_space, env.action_space, seed=1, **NEEDS.get(name, {})
    )
    before = [p.detach().clone() for p in agent.nets.parameters()]
    for episode in range(3):
        ep = run_episode(env, agent, seed=episode, learn=True)
        assert not ep.diverged and 1 <= ep.steps <= 50 and math.isfinite(ep.score)
        assert ep.metrics and all(math.isfinite(v) for v in ep.metrics.values())
    env.close()
    moved = [not torch.equal(b, p) for b, p in zip(before, agent.nets.parameters(), strict=True)]
    assert all(moved)  # every parameter tensor (LSTM included) learns


@pytest.mark.parametrize("name", BASELINES)
def test_trains_through_the_trainer(name, tmp_path):
    spec = RunSpec(task="cartpole-bullet", method=name, seed=0, episodes=3, max_episode_steps=50,
                   eval={"every": 2, "episodes": 1, "policies": ["composed", "fb", "ff"],
                         "failures": [{"name": "none", "spec": []}]})  # fmt: skip
    result = train_run(spec, tmp_path / name)
    eps = result.episodes
    assert not result.diverged and len(eps) == 3 and (eps["steps"] <= 50).all()
    numeric = eps.drop(columns=["diverged"]).to_numpy(float)
    assert np.isfinite(numeric).all() and {"delta", "loss_value", "H_pi"} <= set(eps.columns)
    evals = pd.read_parquet(tmp_path / name / "evals.parquet")
    assert set(evals["policy"]) == {"composed"}  # fb / ff are skipped for a baseline
    assert (tmp_path / name / "done").exists()


def test_trainer_passes_the_episode_limit_to_time_augmented():
    spec = RunSpec(task="cartpole-bullet", method="time-augmented", seed=0, episodes=1)
    assert method_overrides(spec) == {"max_episode_steps": 1000}  # the task's limit
    spec.max_episode_steps = 50
    assert method_overrides(spec) == {"max_episode_steps": 50}
    spec.overrides = {"max_episode_steps": 7}  # an explicit value wins
    assert method_overrides(spec) == {"max_episode_steps": 7}
    ac = RunSpec(task="cartpole-bullet", method="actor-critic", seed=0, episodes=1)
    assert method_overrides(ac) == {}  # a method without the field does not get it


# ------------------------------------------------------------------ distinguishing inputs
def test_time_augmented_action_depends_on_time_only_through_t():
    obs = np.full(5, 0.3, np.float32)
    agent = make("time-augmented")
    agent.reset()
    assert agent.state_input(obs, 25)[0, -1].item() == pytest.approx(0.5)  # t / T_max
    actions = [agent.act(obs, deterministic=True) for _ in range(3)]  # t = 0, 1, 2
    assert not np.array_equal(actions[0], actions[1])
    assert not np.array_equal(actions[1], actions[2])
    agent.reset()  # the clock restarts with the episode
    assert np.array_equal(agent.act(obs, deterministic=True), actions[0])
    plain = make("actor-critic")  # the same without the time input: constant
    plain_actions = [plain.act(obs, deterministic=True) for _ in range(3)]
    assert np.array_equal(plain_actions[0], plain_actions[2])


def test_lstm_action_depends_on_the_history():
    agent = make("lstm")
    now = np.full(5, 0.3, np.float32)
    outs = []
    for past in (np.zeros(5, np.float32), np.ones(5, np.float32)):
        agent.reset()
        for _ in range(3):
            agent.act(past, deterministic=True)
        outs.append(agent.act(now, deterministic=True))
    assert not np.array_equal(outs[0], outs[1])
    agent.reset()
    for _ in range(3):
        agent.act(np.zeros(5, np.float32), deterministic=True)
    assert np.array_equal(agent.act(now, deterministic=True), outs[0])  # same past, same action


def test_lstm_window_bounds_the_backpropagation():
    agent = make("lstm", window=4)
    drive(agent, stream(10))
    assert int(agent.core.rows["count"][0]) == 4  # the last K inputs, K = window
    # the gradient reaches the LSTM through the window: its input weights received one
    assert agent.nets.lstm.weight_ih_l0.grad.abs().sum() > 0


@pytest.mark.parametrize("shared", [True, False])
def test_lstm_trunk_learns_at_the_scaled_rate(shared):
    """lstm_lr_scale multiplies the step of the LSTM(s) only: the first update (same seed, same
    gradient) moves the LSTM by factor x the unscaled step and the heads by the same step."""
    ((obs, r, next_obs),) = stream(1)
    steps = []
    for factor in (1.0, 0.25):
        agent = make("lstm", lstm_lr_scale=factor, shared_lstm=shared)
        before = agent.flat.flat.clone()
        agent.observe(obs, agent.act(obs), r, next_obs, False, False)
        steps.append(agent.flat.flat - before)
    lstm = {id(p) for m in agent.nets.lstms() for p in m.parameters()}
    mask = torch.cat([torch.full((p.numel(),), id(p) in lstm) for p in agent.flat.params])
    assert mask.sum() == sum(p.numel() for p in agent.nets.lstms()[-1].parameters()) * (
        1 if shared else 2
    )
    torch.testing.assert_close(steps[1][mask], 0.25 * steps[0][mask], rtol=1e-4, atol=1e-8)
    assert torch.equal(steps[1][~mask], steps[0][~mask])
    assert steps[0][mask].abs().sum() > 0 and steps[0][~mask].abs().sum() > 0
    with pytest.raises(ValueError, match="lstm_lr_scale must be > 0"):
        make("lstm", lstm_lr_scale=0.0)
    heads = [k for k in agent.core.param_names if k.startswith(("value.", "policy."))]
    with pytest.raises(ValueError, match="contiguous"):  # value head + policy head: a gap
        agent.core.scale_step(heads, 0.5)


# ------------------------------------------------------------------ the update (eq. 1-3)
@pytest.mark.parametrize("terminated", [False, True])
def test_td_error_eq1_with_the_method_reward_scale(terminated):
    agent = make("actor-critic")
    obs, r, next_obs = stream(1)[0]
    with torch.no_grad():
        v = agent.nets.value(torch.as_tensor(obs[None])).item()
        v_next = 0.0 if terminated else agent.target_value(torch.as_tensor(next_obs[None])).item()
    a = agent.act(obs)
    m = agent.observe(obs, a, r, next_obs, terminated, False)
    gamma = agent.cfg.gamma
    assert m["delta"] == pytest.approx((1 - gamma) * r + gamma * v_next - v, abs=1e-6)
    assert m["loss_value"] == pytest.approx(0.5 * m["delta"] ** 2, rel=1e-5)


def test_first_traced_step_is_the_plain_eq2_eq3_step():
    """Right after a reset e2 = g, so the traced update -delta e2 is eq. 2 + 3's gradient."""
    ((obs, r, next_obs),) = stream(1)
    grads = []
    for traces in (True, False):
        agent = make("actor-critic", traces=traces)
        agent.observe(obs, agent.act(obs), r, next_obs, False, False)
        grads.append(agent.flat.grad.clone())
    torch.testing.assert_close(grads[0], grads[1], rtol=1e-5, atol=1e-7)
    assert grads[0].abs().sum() > 0


# ------------------------------------------------------------------ determinism, checkpoints
@pytest.mark.parametrize("name", BASELINES)
def test_same_seed_identical_results(name):
    runs = [drive(make(name, seed=s), stream(30), terminal_every=12) for s in (4, 4, 5)]
    for i in range(2):  # actions and every metric, element by element
        assert np.array_equal(runs[0][i], runs[1][i])
    assert not np.array_equal(runs[0][0], runs[2][0])


@pytest.mark.parametrize("name", BASELINES)
def test_state_dict_round_trip_continues_identically(name):
    data = stream(40)
    agent = make(name, seed=2)
    drive(agent, data[:15])
    obs, r, next_obs = data[15]
    a = agent.act(obs)  # checkpoint mid-step: what act drew must survive
    buffer = io.BytesIO()
    torch.save(agent.state_dict(), buffer)
    buffer.seek(0)
    state = torch.load(buffer, weights_only=True)  # as the runner loads it
    clone = make(name, seed=99)
    clone.load_state_dict(state)
    results = []
    for ag in (agent, clone):
        m = ag.observe(obs, a, r, next_obs, False, False)
        actions, metrics = drive(ag, data[16:], terminal_every=10)
        results.append((np.array(list(m.values())), actions, metrics))
    for x, y in zip(*results, strict=True):
        assert np.array_equal(x, y)
