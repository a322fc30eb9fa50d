"""The seed-batched baselines (``baselines.batched``): ``actor-critic`` / ``time-augmented``
(``BatchedActorCritic``), one seed of which is its readable reference (``ActorCriticReference``)
bit for bit, and ``lstm`` (``BatchedLSTM``), which follows ``LSTMReference`` to float32 rounding;
for each a seed computes the same alone and in any group (waiting, resetting), its state moves
between groups, and the registry runs every seed of these methods through it."""

import io

import numpy as np
import pytest
import torch
from gymnasium.spaces import Box

from baselines.actor_critic import (
    ActorCriticAgent,
    ActorCriticReference,
    BatchedActorCritic,
    TimeAugmentedAgent,
    TimeAugmentedReference,
)
from baselines.config import ActorCriticConfig, LSTMConfig, TimeAugmentedConfig
from baselines.lstm import BatchedLSTM, LSTMAgent, LSTMReference
from protocols import methods

OBS, ACT = Box(-np.inf, np.inf, (5,), np.float32), Box(-1.0, 1.0, (1,), np.float32)
LOW, HIGH = ACT.low, ACT.high
T_MAX = 50
CONFIGS = {
    "actor-critic": (ActorCriticConfig, ActorCriticReference, ActorCriticAgent, {}),
    "time-augmented": (TimeAugmentedConfig, TimeAugmentedReference, TimeAugmentedAgent,
                       {"max_episode_steps": T_MAX}),
    "lstm": (LSTMConfig, LSTMReference, LSTMAgent, {"window": 4}),
}  # fmt: skip
ACTOR_CRITIC = ["actor-critic", "time-augmented"]


def _config(name, **fields):
    config_class, _, _, needs = CONFIGS[name]
    return config_class(**needs, **fields)


def _stream(steps, n, seed=0):
    """Observations [steps + 1, n, 5], rewards [steps, n], which rows act [steps, n] (about one
    in five waits) and which transitions end an episode (each row on its own clock)."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(steps + 1, n, 5)).astype(np.float32)
    reward = rng.normal(size=(steps, n))
    live = rng.random((steps, n)) > 0.2
    ends = np.array([[(t + 1 + 3 * r) % 23 == 0 for r in range(n)] for t in range(steps)])
    return obs, reward, live, ends


@pytest.mark.parametrize("traces", [True, False])
@pytest.mark.parametrize("name", ACTOR_CRITIC)
def test_one_seed_computes_what_the_reference_computes_bit_for_bit(name, traces):
    """N = 1 of the batched code (the registry's agent) against the one-operation-at-a-time
    reference, over 150 steps with episode ends: every action, metric and parameter equal."""
    cfg = _config(name, traces=traces)
    reference = CONFIGS[name][1](5, LOW, HIGH, 3, cfg)
    agent = methods.make(name, *_spaces(), seed=3, **CONFIGS[name][3], traces=traces)
    assert type(agent) is CONFIGS[name][2]
    obs, reward, _, ends = _stream(150, 1)
    for t in range(150):
        o, o1, r, end = obs[t, 0], obs[t + 1, 0], float(reward[t, 0]), bool(ends[t, 0])
        a_ref, a = reference.act(o), agent.act(o)
        assert np.array_equal(a_ref, a)
        m_ref = reference.observe(o, a_ref, r, o1, end, False)
        m = agent.observe(o, a, r, o1, end, False)
        assert m_ref == m
        if end:
            reference.reset()
            agent.reset()
    assert torch.equal(reference.flat.flat, agent.flat.flat)
    assert torch.equal(reference.flat_target.flat, agent.core.flat_target[0])


@pytest.mark.parametrize("fields", [{}, {"shared_lstm": False}, {"traces": False}])
def test_the_lstm_follows_its_reference_to_rounding(fields):
    """BatchedLSTM writes the LSTM cell out where nn.LSTM calls a fused kernel: over 40 steps
    with an episode end (windows shorter than K after it), actions and metrics agree with the
    reference to float32 rounding (then rounding differences grow, as in any online learner)."""
    cfg = LSTMConfig(window=4, **fields)
    reference, agent = LSTMReference(5, LOW, HIGH, 3, cfg), LSTMAgent(5, LOW, HIGH, 3, cfg)
    assert torch.equal(reference.flat.flat, agent.flat.flat)  # the same initial values
    obs, reward, _, _ = _stream(40, 1)
    for t in range(40):
        o, o1, r, end = obs[t, 0], obs[t + 1, 0], float(reward[t, 0]), t == 17
        a_ref, a = reference.act(o), agent.act(o)
        np.testing.assert_allclose(a, a_ref, rtol=1e-4, atol=1e-5)
        m_ref = reference.observe(o, a_ref, r, o1, end, False)
        m = agent.observe(o, a, r, o1, end, False)
        for k in ("delta", "value", "log_pi", "H_pi", "divergence"):
            assert m[k] == pytest.approx(m_ref[k], rel=1e-3, abs=1e-5), (t, k)
        if end:
            reference.reset()
            agent.reset()
    torch.testing.assert_close(agent.flat.flat, reference.flat.flat, rtol=1e-3, atol=1e-4)


def _spaces():
    return OBS, ACT


def _run(name, seeds, rows, steps=90, fused=False):
    """Rows ``rows`` of a fixed stream for seeds[rows], as one group; -> (core, actions)."""
    obs, reward, live, ends = _stream(steps, len(seeds))
    core = methods.make_batched(name, OBS, ACT, [seeds[r] for r in rows], fused=fused,
                                **CONFIGS[name][3])  # fmt: skip
    actions = []
    for t in range(steps):
        lv = live[t, rows]
        a = core.act(obs[t, rows], live=lv)
        core.observe(obs[t, rows], a, reward[t, rows], obs[t + 1, rows], ends[t, rows],
                     np.zeros(len(rows), bool), live=lv)  # fmt: skip
        actions.append(np.where(lv[:, None], a, np.nan))
        for j in np.flatnonzero(ends[t, rows] & lv):
            core.reset(j)
    return core, np.stack(actions, axis=1)


@pytest.mark.parametrize(("name", "fused"), [(n, False) for n in CONFIGS] + [
    ("actor-critic", True), ("lstm", True)])  # fmt: skip
def test_a_seed_computes_the_same_alone_and_in_any_group(name, fused):
    """Four seeds as one group and each alone (the same waits and episode ends): each seed's
    actions and final state are equal bit for bit, with the eager and the fused kernels."""
    seeds, steps = [0, 1, 2, 3], 40 if name == "lstm" else 90
    group, actions = _run(name, seeds, [0, 1, 2, 3], steps, fused)
    pair, pair_actions = _run(name, seeds, [2, 0], steps, fused)
    for k in range(4):
        alone, alone_actions = _run(name, seeds, [k], steps, fused)
        np.testing.assert_array_equal(alone_actions[0], actions[k])
        for key, v in alone.seed_state(0)["tensors"].items():
            assert torch.equal(v, group.seed_state(k)["tensors"][key]), key
    np.testing.assert_array_equal(pair_actions, actions[[2, 0]])
    assert torch.equal(pair.flat, group.flat[[2, 0]])


def test_the_fused_kernels_compute_the_eager_update_to_rounding():
    """fffb.fused is the same math: the first steps agree to float32 rounding (then rounding
    differences grow, as in any online learner)."""
    if torch.backends.cpu.get_cpu_capability().lower() == "default":
        pytest.skip("scalar-kernel mode")
    out = [_run("actor-critic", [0, 1], [0, 1], steps=4, fused=f) for f in (False, True)]
    (eager, a0), (fused, a1) = out
    np.testing.assert_allclose(a1, a0, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(fused.flat, eager.flat, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(fused.traces.e2, eager.traces.e2, rtol=1e-4, atol=1e-6)
    untrained = BatchedActorCritic(5, LOW, HIGH, [0, 1], _config("actor-critic"))
    assert not torch.equal(eager.flat, untrained.flat)  # the four steps learnt something


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_a_seeds_state_moves_between_groups_and_agents(name):
    """A group's row, saved by seed_state and loaded as the runner loads a checkpoint, continues
    as the one-seed agent exactly as the row does in a subset of the group; assigning the subset
    back writes that row and no other."""
    group, _ = _run(name, [5, 6, 7], [0, 1, 2], steps=40)
    buffer = io.BytesIO()
    torch.save(group.seed_state(1), buffer)
    buffer.seek(0)
    agent = methods.make(name, *_spaces(), seed=99, **CONFIGS[name][3])
    agent.load_state_dict(torch.load(buffer, weights_only=True))
    part = group.subset([1])  # shares row 1's generator with the group, which waits meanwhile
    before = group.flat.clone()
    obs, reward, _, ends = _stream(30, 1, seed=1)
    for t in range(30):
        a_part, a_agent = part.act(obs[t]), agent.act(obs[t, 0])
        np.testing.assert_array_equal(a_part[0], a_agent)
        m = part.observe(obs[t], a_part, reward[t], obs[t + 1], ends[t], np.zeros(1, bool))
        m_agent = agent.observe(obs[t, 0], a_agent, float(reward[t, 0]), obs[t + 1, 0],
                                bool(ends[t, 0]), False)  # fmt: skip
        assert {k: float(v[0]) for k, v in m.items()} == m_agent
        if ends[t, 0]:
            part.reset(0)
            agent.reset()
    assert torch.equal(group.flat, before)  # the subset's steps are its own
    group.assign([1], part)
    assert torch.equal(group.flat[1], agent.flat.flat)
    assert torch.equal(group.flat[[0, 2]], before[[0, 2]])


def test_the_registry_batches_every_baseline():
    assert all(methods.batchable(name) for name in CONFIGS)
    assert isinstance(methods.make_batched("lstm", *_spaces(), [0, 1]), BatchedLSTM)
    core = methods.make_batched("time-augmented", *_spaces(), [0, 1], max_episode_steps=T_MAX)
    assert isinstance(core, BatchedActorCritic) and core.agent_class is TimeAugmentedAgent
    assert core.state_input(np.zeros((2, 5)), torch.tensor([0, 25]))[:, 0, -1].tolist() == [0, 0.5]
    with pytest.raises(ValueError, match="no compiled program"):
        methods.make_batched("actor-critic", *_spaces(), [0], compiled=True)


def test_a_state_of_another_layout_is_refused_with_what_it_is():
    reference = ActorCriticReference(5, LOW, HIGH, 0, ActorCriticConfig())
    agent = ActorCriticAgent(5, LOW, HIGH, 0)
    with pytest.raises(ValueError, match="not a BatchedActorCritic state"):
        agent.load_state_dict(reference.state_dict())
    with pytest.raises(TypeError, match="class ActorCriticConfig; got TimeAugmentedConfig"):
        ActorCriticAgent(5, LOW, HIGH, 0, TimeAugmentedConfig(max_episode_steps=T_MAX))
    with pytest.raises(TypeError, match="class ActorCriticConfig, TimeAugmentedConfig; got LSTM"):
        from baselines.config import LSTMConfig

        BatchedActorCritic(5, LOW, HIGH, [0], LSTMConfig())


def _every_number(core, rng, steps=12):
    """Training steps (a seed waiting on some), deterministic acting, the group operations the
    trainers use and the state dict: every number they give."""
    n, out = core.n, []
    core.reset(seed=3)
    for t in range(steps):
        obs, nxt = rng.normal(size=(n, 5)), rng.normal(size=(n, 5))
        live = None if t % 5 else np.arange(n) != 1
        action = core.act(obs, live=live)
        metrics = core.observe(obs, action, rng.normal(size=n), nxt, np.full(n, t == 7),
                               np.zeros(n, bool), live=live)  # fmt: skip
        out += [action, *metrics.values()]
    out.append(core.act(rng.normal(size=(n, 5)), deterministic=True))
    part = core.subset([n - 1, 0])
    out.append(part.act(rng.normal(size=(2, 5))))
    core.assign([n - 1, 0], part)
    core.load_seed_state(0, core.seed_state(n - 1))
    core.load_policy_state(1, core.policy_state(0))
    out.append(core.is_finite())
    core.select([2, 0])
    out.append(core.act(rng.normal(size=(2, 5))))
    state = core.state_dict()
    assert all(v.device.type == "cpu" for v in state["tensors"].values())
    return out + [v.numpy().ravel() for v in state["tensors"].values()]


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_the_learner_names_the_device_of_every_tensor_it_makes(name):
    """With torch's default device moved to ``meta``, a tensor made without its device would
    fail the first operation that meets a CPU tensor: the numbers equal those of a plain run,
    so the learner can live on another device (``--device``)."""
    small = {"hidden_sizes": (16, 16, 16)}
    if name == "lstm":
        small["lstm_units"] = 8
    cls = BatchedLSTM if name == "lstm" else BatchedActorCritic
    reference = _every_number(cls(5, LOW, HIGH, [0, 1, 2], _config(name, **small)),
                              np.random.default_rng(0))  # fmt: skip
    learner = cls(5, LOW, HIGH, [0, 1, 2], _config(name, **small), device="cpu")
    torch.set_default_device("meta")
    try:
        moved = _every_number(learner, np.random.default_rng(0))
    finally:
        torch.set_default_device(None)
    assert len(moved) == len(reference)
    for a, b in zip(reference, moved, strict=True):
        np.testing.assert_array_equal(a, b)
