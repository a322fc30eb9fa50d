"""The seed-batched method (fffb.method.BatchedFFFB) against the single-seed reference.

Batch invariance (fffb.invariant; tests/test_invariant.py): a seed's numbers do not depend on how
many seeds share its tensors, so every equivalence here (alone vs beside others, waiting vs not,
batch vs single agent, group vs single runs, batched vs unbatched sweep) holds bit for bit with
the machine's own SIMD kernels.

The reference trajectories (tests/data) were recorded with the single-seed implementation of
bb2ec43, an independent code of the same equations. The batch-invariant functions round a few
ulp differently from ATen's (log1p, softplus, sigmoid), and the online method is chaotic in float
rounding (LaProp normalises near-zero gradients to O(1) steps), so the batched code agrees with
that reference to float rounding over the first steps, not over the whole trajectory.
"""

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from tmomentum.optimizers import TLaProp

from fffb import FFFBAgent, FFFBConfig
from fffb.method import DIAGNOSTICS, METRICS, SAMPLED, BatchedFFFB
from fffb.optim import BatchedTDAmsProp, SegmentLayout

DATA = Path(__file__).parent / "data"
ABLATIONS = {"fffb": {}, "fffb-no-reg": {"beta_a": 0.0}, "fffb-sum": {"composition": "sum"},
             "fffb-full-graph": {"eta": 1.0}, "fffb-mse-value": {"value_loss": "mse"}}  # fmt: skip
LOW, HIGH = np.array([-1.0], dtype=np.float32), np.array([1.0], dtype=np.float32)
CAPABILITY = torch.backends.cpu.get_cpu_capability().lower()
#: steps over which the batched code agrees with the bb2ec43 reference to float rounding
FIRST_STEPS = 5


def reference(method: str, capability: str):
    path = DATA / f"reference_{capability}_{method}.npz"
    if not path.exists():
        pytest.skip(f"no reference recorded for CPU capability {capability!r}")
    return np.load(path)


def replay(ref, seeds, method, steps=None, agent=None):
    """Teacher-force the recorded transitions of ``seeds`` through one BatchedFFFB; return the
    actions [T, N, 1] and metrics {name: [T, N]}."""
    core = agent or BatchedFFFB(5, LOW, HIGH, list(seeds), FFFBConfig(**ABLATIONS[method]))
    total = ref[f"s{seeds[0]}_obs"].shape[0] if steps is None else steps
    actions, metrics = [], {}
    for t in range(total):

        def col(key, t=t):
            return np.stack([ref[f"s{s}_{key}"][t] for s in seeds])

        resets = [i for i, s in enumerate(seeds) if ref[f"s{s}_reset"][t]]
        if resets:
            core.reset(resets)
        a = core.act(col("obs"))
        m = core.observe(col("obs"), a, col("reward"), col("next_obs"), col("terminated"),
                         col("truncated"))  # fmt: skip
        actions.append(a)
        for k, v in m.items():
            metrics.setdefault(k, []).append(v)
    return np.stack(actions), {k: np.stack(v) for k, v in metrics.items()}


def max_rel_error(ref, seeds, actions, metrics):
    worst = 0.0
    for i, s in enumerate(seeds):
        steps = actions.shape[0]
        pairs = [(actions[:, i], ref[f"s{s}_action"][:steps])]
        pairs += [
            (v[:, i], ref[f"s{s}_metric_{k}"][:steps]) for k, v in metrics.items() if k in METRICS
        ]  # the diagnostics postdate the reference
        for got, want in pairs:
            err = np.abs(got - want) / np.maximum(np.abs(want), 1e-6)
            worst = max(worst, float(err.max()))
    return worst


# ---------------------------------------------------------------- the reference trajectories
@pytest.mark.parametrize("method", list(ABLATIONS))
def test_batched_n3_agrees_with_each_seeds_reference(method):
    """N = 3 seeds in one batch, from step 0: each seed's actions and every metric agree with the
    bb2ec43 single-seed reference (scalar-kernel recording) over the first steps."""
    ref = reference(method, "default")
    seeds = [int(s) for s in ref["seeds"]]
    actions, metrics = replay(ref, seeds, method, steps=FIRST_STEPS)
    assert {k[len("s0_metric_") :] for k in ref.files if k.startswith("s0_metric_")} == set(METRICS)
    assert set(metrics) == {*METRICS, *DIAGNOSTICS, *SAMPLED}
    assert max_rel_error(ref, seeds, actions, metrics) <= 5e-4  # delta, coef near 0: relative


def test_single_seed_agent_agrees_with_the_native_reference():
    """FFFBAgent (the N = 1 case) with the machine's own kernels, over the first steps."""
    ref = reference("fffb", CAPABILITY)
    for seed in [int(s) for s in ref["seeds"]]:
        agent = FFFBAgent(5, LOW, HIGH, seed)
        for t in range(FIRST_STEPS):
            if ref[f"s{seed}_reset"][t]:
                agent.reset()
            a = agent.act(ref[f"s{seed}_obs"][t])
            m = agent.observe(ref[f"s{seed}_obs"][t], a, float(ref[f"s{seed}_reward"][t]),
                              ref[f"s{seed}_next_obs"][t], bool(ref[f"s{seed}_terminated"][t]),
                              bool(ref[f"s{seed}_truncated"][t]))  # fmt: skip
            assert a == pytest.approx(ref[f"s{seed}_action"][t], rel=1e-4, abs=1e-6), (seed, t)
            for k, v in m.items():
                if k not in METRICS:
                    continue  # a diagnostic: not in the reference
                assert v == pytest.approx(ref[f"s{seed}_metric_{k}"][t], rel=1e-4, abs=1e-6), (
                    seed,
                    t,
                    k,
                )


# ---------------------------------------------------------------- seed independence
def test_seed_alone_equals_seed_beside_others():
    ref = reference("fffb", "default")
    a3, m3 = replay(ref, [0, 1, 2], "fffb", steps=120)
    a1, m1 = replay(ref, [1], "fffb", steps=120)
    assert np.array_equal(a3[:, 1], a1[:, 0])
    for k in m1:
        assert np.array_equal(m3[k][:, 1], m1[k][:, 0], equal_nan=True), k


def test_seeds_draw_from_their_own_generators():
    """Seed s in a batch starts from the same parameters and draws as FFFBAgent(seed=s)."""
    core = BatchedFFFB(5, LOW, HIGH, [3, 7])
    for i, seed in enumerate([3, 7]):
        agent = FFFBAgent(5, LOW, HIGH, seed)
        assert torch.equal(core.flat[i], agent.flat.flat)
        assert torch.equal(core.gens[i].get_state(), agent.gen.get_state())
    assert not torch.equal(core.flat[0], core.flat[1])


# ---------------------------------------------------------------- the optimizer, per slice
SHAPES = [(7, 3), (3,), (1,), (20, 5), (5,)]


@pytest.mark.parametrize("amsgrad", [0.99999, 0.0])
@pytest.mark.parametrize("k_dof", [1.0, math.inf])
def test_batched_optimizer_equals_tlaprop_on_each_slice(amsgrad, k_dof):
    n = 3
    kwargs = dict(lr=3e-3, k_dof=k_dof, betas=(0.9, 0.999), eps=1e-8, amsgrad=amsgrad)
    gen = torch.Generator().manual_seed(0)
    refs = [[torch.nn.Parameter(torch.randn(s, generator=gen)) for s in SHAPES] for _ in range(n)]
    layout = SegmentLayout([math.prod(s) for s in SHAPES])
    param = torch.stack([torch.cat([p.detach().reshape(-1) for p in ps]) for ps in refs])
    grad = torch.zeros_like(param)
    opt = BatchedTDAmsProp(param, grad, layout, **kwargs)
    ref_opts = [TLaProp(ps, **kwargs) for ps in refs]
    for step in range(50):
        live = [True, step % 3 != 0, True]  # seed 1 skips every third step (it waits)
        for i in range(n):
            scale = 100.0 if (step == 20 and i == 2) else 1.0  # an outlier for one seed only
            grads = [torch.randn(s, generator=gen) * scale for s in SHAPES]
            grad[i] = torch.cat([g.reshape(-1) for g in grads])
            if live[i]:
                for p, g in zip(refs[i], grads, strict=True):
                    p.grad = g
                ref_opts[i].step()
        saved = {k: getattr(opt, k)[1].clone() for k in opt.STATE}
        saved_param = param[1].clone()
        opt.step()
        if not live[1]:  # the caller (BatchedFFFB.observe) restores waiting rows
            for k, v in saved.items():
                getattr(opt, k)[1] = v
            param[1] = saved_param
    for i in range(n):
        want = torch.cat([p.detach().reshape(-1) for p in refs[i]])
        assert torch.allclose(param[i], want, atol=1e-6, rtol=0), (i, (param[i] - want).abs().max())
    assert int(opt.step_count[1]) == sum(step % 3 != 0 for step in range(50))


# ---------------------------------------------------------------- waiting seeds
def _step(core, t, live=None):
    obs = np.sin(0.1 * t + np.arange(core.n * 5)).reshape(core.n, 5).astype(np.float32)
    nxt = np.sin(0.1 * (t + 1) + np.arange(core.n * 5)).reshape(core.n, 5).astype(np.float32)
    a = core.act(obs, live=live)
    return core.observe(obs, a, np.ones(core.n), nxt, np.zeros(core.n, bool),
                        np.zeros(core.n, bool), live=live)  # fmt: skip


def test_no_state_tensor_keeps_a_graph_between_steps():
    """Every tensor the agent carries from one step to the next is plain data: a graph kept in
    one (the traces' divergence accumulator once was) chains every step's graph to the next and
    leaks memory for the whole run (~20 kB per seed-step: 10 GB per worker of 5 seeds in 85
    minutes)."""
    core = BatchedFFFB(5, LOW, HIGH, [0, 1])
    for t in range(6):
        _step(core, t)
    assert core.traces.divergence.abs().sum() > 0  # the divergence was computed
    kept = {k: v.grad_fn for k, v in core._state_tensors().items() if v.grad_fn is not None}
    assert not kept


def test_a_state_saved_with_a_graph_loads_as_plain_data():
    """Checkpoints written before the divergence fix hold the traces' divergence with
    requires_grad: loading one must not carry it into the agent (resumed paper-cartpole runs
    leaked ~5 kB per batched step so, one tensor per step, measured with gc here)."""
    core = BatchedFFFB(5, LOW, HIGH, [0, 1])
    for t in range(3):
        _step(core, t)
    state = core.state_dict()
    state["tensors"]["traces.divergence"].requires_grad_(True)  # as the old code saved it
    one = core.seed_state(1)
    one["tensors"]["traces.divergence"].requires_grad_(True)
    for load in ("group", "seed"):
        fresh = BatchedFFFB(5, LOW, HIGH, [0, 1])
        if load == "group":
            fresh.load_state_dict(state)
        else:
            fresh.load_seed_state(1, one)
        for t in range(3, 6):
            _step(fresh, t)
        grads = {k for k, v in fresh._state_tensors().items() if v.requires_grad or v.grad_fn}
        assert not grads, (load, grads)
        saved = fresh.state_dict()["tensors"]
        assert not any(v.requires_grad for v in saved.values())


def test_dead_seeds_do_not_change():
    core = BatchedFFFB(5, LOW, HIGH, [0, 1, 2])
    for t in range(4):
        _step(core, t)
    before = core.seed_state(1)
    others = [core.seed_state(i) for i in (0, 2)]
    live = np.array([True, False, True])
    for t in range(4, 9):
        _step(core, t, live=live)
    after = core.seed_state(1)
    for k, v in before["tensors"].items():
        assert torch.equal(v, after["tensors"][k]), k
    for i, old in zip((0, 2), others, strict=True):
        assert not torch.equal(core.seed_state(i)["tensors"]["flat"], old["tensors"]["flat"])
    with pytest.raises(RuntimeError, match="act"):  # a live seed must act before it observes
        core.observe(np.zeros((3, 5)), None, np.zeros(3), np.zeros((3, 5)), [False] * 3,
                     [False] * 3)  # fmt: skip


def test_waiting_then_resuming_equals_never_waiting():
    """A seed that waits k steps and then goes on gives the same steps as one that never
    waited (the waiting changed nothing, the others' steps do not leak into it)."""
    alone = BatchedFFFB(5, LOW, HIGH, [1])
    want = [_step(alone, t) for t in range(6)]
    core = BatchedFFFB(5, LOW, HIGH, [0, 1])
    got = []
    for t in range(3):
        got.append({k: v[1:] for k, v in _step_pair(core, t, [True, True]).items()})
    for t in range(3):
        _step_pair(core, 100 + t, [True, False])
    for t in range(3, 6):
        got.append({k: v[1:] for k, v in _step_pair(core, t, [True, True]).items()})
    for w, g in zip(want, got, strict=True):
        for k in w:
            assert np.array_equal(w[k], g[k], equal_nan=True), k


def _step_pair(core, t, live):
    """Like _step, but seed row 1 sees the one-seed stream of step t (row 0 something else)."""
    one = np.sin(0.1 * t + np.arange(5)).astype(np.float32)
    one1 = np.sin(0.1 * (t + 1) + np.arange(5)).astype(np.float32)
    obs, nxt = np.stack([one[::-1], one]), np.stack([one1[::-1], one1])
    a = core.act(obs, live=live)
    return core.observe(obs, a, np.ones(2), nxt, np.zeros(2, bool), np.zeros(2, bool), live=live)


def test_seed_state_moves_between_batch_and_single_agent():
    """seed_state(i) is an FFFBAgent state; load_seed_state and select keep the trajectory."""
    core = BatchedFFFB(5, LOW, HIGH, [4, 5, 6])
    for t in range(5):
        _step(core, t)
    agent = FFFBAgent(5, LOW, HIGH, 99)
    agent.load_state_dict(core.seed_state(2))
    core.select([2, 0])
    assert core.seeds == [6, 4]
    for t in range(5, 10):
        obs = np.sin(0.1 * t + np.arange(10)).reshape(2, 5).astype(np.float32)
        nxt = np.sin(0.1 * (t + 1) + np.arange(10)).reshape(2, 5).astype(np.float32)
        a = core.act(obs)
        m = core.observe(obs, a, np.ones(2), nxt, np.zeros(2, bool), np.zeros(2, bool))
        a1 = agent.act(obs[0])
        m1 = agent.observe(obs[0], a1, 1.0, nxt[0], False, False)
        assert np.array_equal(a[0], a1)
        assert all(np.array_equal(m[k][0], m1[k], equal_nan=True) for k in m1)


# ---------------------------------------------------------------- the batched trainer and runner
def _spec(seed, **kw):
    from protocols.run import RunSpec

    base = dict(task="cartpole-bullet", method="fffb", seed=seed, episodes=5, max_episode_steps=40,
                checkpoint_every=2,
                eval={"every": 3, "episodes": 1, "policies": ["composed", "ff"],
                      "failures": [{"name": "none", "spec": []},
                                   {"name": "delay-3", "spec": "delay-3"}]})  # fmt: skip
    return RunSpec(**{**base, **kw})


def _frames(run_dir):
    import pandas as pd

    from protocols import store

    episodes = pd.read_parquet(run_dir / store.EPISODES).drop(columns="wall_s")
    evals_path = run_dir / store.EVALS
    return episodes, (pd.read_parquet(evals_path) if evals_path.exists() else None)


def test_group_writes_what_single_runs_write(tmp_path):
    """train_group of 3 seeds == train_run of each seed: same files, same episodes and evals."""
    import pandas as pd

    from protocols import store
    from protocols.batched import train_group
    from protocols.train import train_run

    specs = [_spec(s) for s in (0, 1, 2)]
    group_dirs = [tmp_path / "group" / s.run_id for s in specs]
    train_group(specs, group_dirs)
    for spec, run_dir in zip(specs, group_dirs, strict=True):
        single = tmp_path / "single" / spec.run_id
        train_run(spec, single)
        assert sorted(p.name for p in run_dir.iterdir()) == sorted(p.name for p in single.iterdir())
        assert store.is_done(run_dir)
        (e1, v1), (e2, v2) = _frames(run_dir), _frames(single)
        pd.testing.assert_frame_equal(e1, e2)
        pd.testing.assert_frame_equal(v1, v2)


def test_group_resume_gives_the_identical_result(tmp_path):
    import pandas as pd

    from protocols import store
    from protocols.batched import train_group

    specs = [_spec(s, episodes=6) for s in (3, 4)]
    whole = [tmp_path / "whole" / s.run_id for s in specs]
    train_group(specs, whole)
    cut = [tmp_path / "cut" / s.run_id for s in specs]
    train_group(specs, cut, stop_after=3)  # checkpoints after episode 2
    for d in cut:
        assert (d / "checkpoint.pt").exists() and not store.is_done(d)
    train_group(specs, cut)
    for a, b in zip(whole, cut, strict=True):
        (e1, v1), (e2, v2) = _frames(a), _frames(b)
        pd.testing.assert_frame_equal(e1, e2)
        pd.testing.assert_frame_equal(v1, v2)
        assert not (b / "checkpoint.pt").exists()


def test_single_run_checkpoint_resumes_in_a_group_and_back(tmp_path):
    """The checkpoint format is the same: a run cut by train_run resumes in a group."""
    import pandas as pd

    from protocols.batched import train_group
    from protocols.train import train_run

    specs = [_spec(s) for s in (5, 6)]
    ref = [tmp_path / "ref" / s.run_id for s in specs]
    for spec, d in zip(specs, ref, strict=True):
        train_run(spec, d)
    cut = [tmp_path / "cut" / s.run_id for s in specs]
    train_run(specs[0], cut[0], stop_after=3)
    train_group(specs, cut)
    for a, b in zip(ref, cut, strict=True):
        pd.testing.assert_frame_equal(_frames(a)[0], _frames(b)[0])


def test_group_checkpoint_written_while_others_train_resumes_alone(tmp_path):
    """A checkpoint a run writes from its row of the batch, the others training on, is the
    single-seed agent's: the run resumed alone by train_run ends as the uncut run does."""
    import pandas as pd

    from protocols.batched import train_group
    from protocols.train import train_run

    specs = [_spec(s, episodes=6, eval=None) for s in (7, 8, 9)]
    cut = [tmp_path / "cut" / s.run_id for s in specs]
    train_group(specs, cut, stop_after=3)  # each run checkpoints after its episode 2
    for spec, d in zip(specs, cut, strict=True):
        train_run(spec, d)
        ref = tmp_path / "ref" / spec.run_id
        train_run(spec, ref)
        pd.testing.assert_frame_equal(_frames(ref)[0], _frames(d)[0])


def test_runs_do_not_wait_for_each_other_at_checkpoints(tmp_path, monkeypatch):
    """Without evaluations, a group takes as many batched steps as its longest run has steps:
    a run at a checkpoint writes it and trains on (waiting there for the slowest run would add,
    per checkpoint interval, the gap to the longest run of that interval)."""
    import pandas as pd

    from fffb.method import BatchedFFFB
    from protocols import store
    from protocols.batched import train_group

    calls = []
    act = BatchedFFFB.act

    def counted(self, *args, **kwargs):
        calls.append(self.n)
        return act(self, *args, **kwargs)

    monkeypatch.setattr(BatchedFFFB, "act", counted)
    specs = [_spec(s, episodes=6, eval=None, checkpoint_every=1) for s in (0, 1, 2, 3)]
    dirs = [tmp_path / s.run_id for s in specs]
    train_group(specs, dirs)
    steps = [pd.read_parquet(d / store.EPISODES)["steps"].to_numpy() for d in dirs]
    per_episode = np.stack(steps)
    assert (per_episode.max(axis=0) != per_episode.min(axis=0)).any()  # the runs differ
    assert len(calls) == max(s.sum() for s in steps)
    assert sum(calls) == sum(s.sum() for s in steps)


def test_a_run_that_ends_is_written_while_its_group_trains_on(tmp_path):
    """A run at its last episode is done (results written) when it leaves the batch, not when
    the slowest run of its group ends: were the process lost then, its result would be kept."""
    from protocols import store
    from protocols.batched import train_group

    specs = [_spec(s, episodes=6, eval=None, checkpoint_every=0) for s in (0, 1, 2, 3)]
    dirs = [tmp_path / s.run_id for s in specs]
    seen = []

    def progress(i, row):
        seen.append((i, [store.is_done(d) for d in dirs]))

    train_group(specs, dirs, progress=progress)
    last_run, done_then = seen[-1]
    assert not done_then[last_run]
    assert any(done for j, done in enumerate(done_then) if j != last_run)
    assert all(store.is_done(d) for d in dirs)


def test_plan_groups_splits_for_the_workers(monkeypatch, tmp_path):
    from protocols import methods, runner
    from protocols.runner import PlannedRun

    def planned(method, seeds):
        return [PlannedRun(_spec(s, method=method), tmp_path / f"{method}{s}") for s in seeds]

    thirty = planned("fffb", range(30))
    items = runner.plan_groups(thirty, workers=2)
    assert [len(i) for i in items] == [15, 15] and all(i.batched for i in items)
    items = runner.plan_groups(planned("fffb", range(70)), workers=1)
    assert sorted(len(i) for i in items) == [23, 23, 24]  # at most 32 per batch
    assert [len(i) for i in runner.plan_groups(thirty, workers=2, batch=False)] == [1] * 30
    monkeypatch.setattr(methods, "batchable", lambda name: name != "fffb-sum")  # a "baseline"
    mixed = planned("fffb", range(4)) + planned("fffb-sum", range(3))
    items = runner.plan_groups(mixed, workers=2)
    singles = [i for i in items if not i.batched]
    assert [len(i) for i in singles] == [1, 1, 1]
    assert all(p.spec.method == "fffb-sum" for i in singles for p in i)
    assert sum(len(i) for i in items if i.batched) == 4
    # items keep the order of their first run (the protocol's): here a baseline goes first
    items = runner.plan_groups(planned("fffb-sum", range(10, 12)) + mixed, workers=1)
    assert [(i.batched, i[0].spec.method) for i in items] == [
        (False, "fffb-sum"), (False, "fffb-sum"), (True, "fffb"), *[(False, "fffb-sum")] * 3,
    ]  # fmt: skip


def test_runner_batched_and_unbatched_write_the_same_store(tmp_path):
    """The smoke protocol through the runner, batched and --no-batch: the same run ids, files
    and results."""
    import pandas as pd

    from protocols import runner, spec, store

    protocol = spec.load(Path(__file__).resolve().parents[1] / "protocols" / "smoke.toml")
    results = {}
    for batch in (True, False):
        out = tmp_path / ("batched" if batch else "single")
        summary = runner.run(runner.expand(protocol, out), workers=2, progress=False, batch=batch)
        assert summary.ok and summary.done == 4
        results[batch] = store.load(out / protocol.name)
        layout = {d.name: sorted(p.name for p in d.iterdir())
                  for d in store.iter_runs(out / protocol.name)}  # fmt: skip
        results[(batch, "layout")] = layout
    assert results[(True, "layout")] == results[(False, "layout")]
    a, b = results[True], results[False]
    key = ["run_id", "episode"]
    pd.testing.assert_frame_equal(
        a.episodes.drop(columns="wall_s").sort_values(key).reset_index(drop=True),
        b.episodes.drop(columns="wall_s").sort_values(key).reset_index(drop=True),
    )
    key = ["run_id", "episode_trained", "policy", "failure", "eval_seed"]
    pd.testing.assert_frame_equal(
        a.evals.sort_values(key).reset_index(drop=True),
        b.evals.sort_values(key).reset_index(drop=True),
    )


def test_fused_kernels_match_the_eager_path_to_rounding():
    """fffb.fused (compiled element-wise kernels) is the same math: the first steps agree to
    float32 rounding (then the usual chaotic growth of rounding differences)."""
    pytest.importorskip("torch._inductor")
    if CAPABILITY == "default":
        pytest.skip("scalar-kernel mode")
    ref = reference("fffb", CAPABILITY)
    seeds = [0, 1]
    out = []
    for fused in (False, True):
        core = BatchedFFFB(5, LOW, HIGH, seeds, fused=fused)
        out.append(replay(ref, seeds, "fffb", steps=4, agent=core))
    (a0, m0), (a1, m1) = out
    assert np.allclose(a0, a1, rtol=1e-5, atol=1e-6)
    for k in m0:
        assert np.allclose(m0[k], m1[k], rtol=1e-4, atol=1e-6, equal_nan=True), k


def test_a_batched_step_warns_nothing_and_leaves_the_warning_filters_alone():
    """Each seed's gradient is a strided view of the flat buffer, which autograd warns about;
    the method silences that warning for its own backward calls only."""
    import warnings

    before = list(warnings.filters)
    rng = np.random.default_rng(0)
    core = BatchedFFFB(5, np.full(1, -1.0), np.full(1, 1.0), [0, 1, 2], FFFBConfig())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        obs = rng.normal(size=(3, 5)).astype(np.float32)
        for _ in range(3):
            action = core.act(obs)
            nxt = rng.normal(size=(3, 5)).astype(np.float32)
            core.observe(obs, action, np.ones(3), nxt, np.zeros(3, bool), np.zeros(3, bool))
            obs = nxt
    assert warnings.filters == before


def test_evaluations_do_not_change_what_a_run_trains(tmp_path):
    """A run evaluated along the way (policies under failures, every few episodes) trains exactly
    as the same seed unevaluated, alone and in a group: evaluation draws from its own generators
    and environments and leaves the learner's state as it found it. So the training curves of
    two protocols that differ only in their evaluations are one computation (e.g. the
    sensitivity study's `fffb` seeds and the ablation table's)."""
    from protocols.batched import train_group
    from protocols.train import train_run

    evaluated = [_spec(s, episodes=7) for s in (0, 1)]
    plain = [_spec(s, episodes=7, eval=None) for s in (0, 1)]
    assert evaluated[0].run_id != plain[0].run_id
    train_group(evaluated, [tmp_path / "ge" / s.run_id for s in evaluated])
    train_group(plain, [tmp_path / "gp" / s.run_id for s in plain])
    train_run(evaluated[1], tmp_path / "se")
    train_run(plain[1], tmp_path / "sp")
    import pandas as pd

    pairs = [(tmp_path / "ge" / e.run_id, tmp_path / "gp" / p.run_id)
             for e, p in zip(evaluated, plain, strict=True)]  # fmt: skip
    for a, b in [*pairs, (tmp_path / "se", tmp_path / "sp")]:
        (ea, va), (eb, vb) = _frames(a), _frames(b)
        assert va is not None and len(va) and vb is None
        pd.testing.assert_frame_equal(ea, eb)
