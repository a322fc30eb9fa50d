"""fffb.compiled: the update as one compiled program.

The kernel choice (FFFB_KERNELS, recorded per run) is checked always; the program itself only
with ``pytest --compiled`` (``nox -s tests -- --compiled``): each configuration compiles for
~7 minutes of one core on a fresh machine (inductor caches the result; a second process then
takes ~2 minutes to trace it again), too long for every test run.

Tolerances, measured on this 2-core Xeon (AVX-512; synthetic observations, 2 seeds, the
default configuration): after one update from the same state every state tensor agrees with the
fused eager path to 1.4e-4 of its largest entry (t-momentum's first moment; the others to 1e-6);
over 300 steps rounding differences grow as they do between any two summation orders, to a
largest parameter difference of 9.8e-4 and an action difference of 5e-5. The bounds below are
an order of magnitude above that.
"""

import os

import numpy as np
import pytest
import torch

from fffb import FFFBConfig
from fffb.method import DIAGNOSE_EVERY, SAMPLED, BatchedFFFB

LOW, HIGH = np.full(1, -1.0), np.full(1, 1.0)
#: a second configuration through every other branch of the program
OTHER = {"composition": "sum", "value_loss": "mse", "traces": False, "regularizer": False}


def test_kernels_follow_fffb_kernels(monkeypatch):
    from protocols import methods

    for value in ("eager", "fused", "compiled"):
        monkeypatch.setenv("FFFB_KERNELS", value)
        expected = "eager" if torch.backends.cpu.get_cpu_capability() == "DEFAULT" else value
        assert methods.kernels("fffb") == expected
        # the batched baselines have no compiled program: the fused kernels stand in for it
        baseline = "fused" if expected == "compiled" else expected
        for name in ("actor-critic", "time-augmented", "lstm"):
            assert methods.kernels(name) == baseline
    monkeypatch.setenv("FFFB_KERNELS", "fast")
    with pytest.raises(ValueError, match="valid values are eager, fused, compiled"):
        methods.kernels("fffb")


def test_cli_kernels_option_sets_fffb_kernels_for_the_workers(monkeypatch, tmp_path):
    from fffb import cli

    monkeypatch.setenv("FFFB_KERNELS", "eager")
    # a protocol that does not exist: the command fails, after the option took effect
    assert cli.main(["run", str(tmp_path / "missing.toml"), "--kernels", "compiled"]) == 2
    assert os.environ["FFFB_KERNELS"] == "compiled"
    with pytest.raises(SystemExit):
        cli.build_parser().parse_args(["run", "p.toml", "--kernels", "fast"])


def test_compiled_needs_the_fast_optimizer_with_t_momentum():
    for cfg in (FFFBConfig(k_dof=float("inf")),):
        with pytest.raises(ValueError, match="finite k_dof"):
            BatchedFFFB(5, LOW, HIGH, [0, 1], cfg, compiled=True)


@pytest.mark.parametrize("rows", [1, 2])
def test_a_weights_gradient_from_its_layers_probe_is_the_weights_gradient(rows, monkeypatch):
    """fffb.compiled's probes: the gradient of each linear layer's output (a zero probe's),
    multiplied out with the layer's recorded input and summed over the rows, is the gradient
    of V with respect to that layer's weight, under torch.func.vjp as the program calls it;
    eager (the program's sigmoid as when compiling), so it runs without --compiled."""
    from fffb import invariant
    from fffb.compiled import _Heads, _split, linear_weights

    # the program's sigmoid (the eager one has no torch.func rule); torch.compiler itself is
    # left alone (dynamo keeps the identity of its is_compiling)
    monkeypatch.setattr(invariant, "_Sigmoid", invariant._SigmoidC)
    core = BatchedFFFB(5, LOW, HIGH, [0, 1, 2], fused=True)
    views = _split(core.flat, core)
    keys = [key for key in linear_weights(core) if key.startswith("value.")]
    x = torch.randn(3, rows, 5, generator=torch.Generator().manual_seed(0))

    def through_weights(*weights):
        return _Heads(core, {**views, **dict(zip(keys, weights, strict=True))}).value(x).sum()

    _, vjp = torch.func.vjp(through_weights, *(views[key] for key in keys))
    want = vjp(torch.ones(()))
    shapes = dict(zip(core.param_names, core.param_shapes, strict=True))
    probes = {key: torch.zeros(3, rows, shapes[key][0]) for key in keys}
    recorded = {}

    def through_probes(*given):
        heads = _Heads(core, views, probes=dict(zip(keys, given, strict=True)))
        out = heads.value(x).sum()
        recorded.update(heads.inputs)
        return out

    _, vjp = torch.func.vjp(through_probes, *probes.values())
    for key, g, w in zip(keys, vjp(torch.ones(())), want, strict=True):
        formed = (g.unsqueeze(-1) * recorded[key].unsqueeze(-2)).sum(1)
        torch.testing.assert_close(formed, w, msg=key)
    with pytest.raises(ValueError, match="probe"):  # a probe that would broadcast
        _Heads(core, views, probes={**probes, keys[0]: probes[keys[0]][:, :1]}).value(
            torch.randn(3, 2, 5)
        )


def _steps(core, steps, rng_seed=0, ends=(), start=0):
    """Synthetic observations (the same for every seed of the batch), yielding after each;
    ``ends``: (row, step) pairs at which that row's episode ends (then it starts another);
    ``start``: go on from that step of the stream (a resumed run)."""
    rng = np.random.default_rng(rng_seed)
    n = core.n
    stream = rng.normal(size=(start + steps + 1, 1, 5)).astype(np.float32)
    obs = np.repeat(stream[start], n, 0)
    for t in range(start, start + steps):
        action = core.act(obs)
        nxt = np.repeat(stream[t + 1], n, 0)
        ended = np.array([(row, t) in ends for row in range(n)])
        metrics = core.observe(obs, action, np.ones(n), nxt, ended, np.zeros(n, bool))
        if ended.any():
            core.reset(np.flatnonzero(ended))
        obs = nxt
        yield action, metrics


def test_act_keeps_pi_fb_for_the_next_update_while_it_is_valid():
    """The compiled update takes pi_FB at s from act (its draws need it before the program
    runs) while the parameters are those act used; eager, so it runs without --compiled."""
    core = BatchedFFFB(5, LOW, HIGH, [0, 1], fused=True)
    steps = _steps(core, 2)
    next(steps)
    obs = np.zeros((2, 5), np.float32)
    core.act(obs)
    s = torch.zeros(2, 1, 5)
    kept, fresh = core.fb_at(s), core.parts.student_t("fb", s)
    assert kept is core.acted[4]  # act's own
    for key in ("df", "loc", "scale"):
        assert torch.equal(getattr(kept, key), getattr(fresh, key))
    assert core.fb_at(s + 1.0) is not kept  # another observation: a fresh forward
    core.observe(obs, np.zeros((2, 1)), np.ones(2), obs, np.zeros(2, bool), np.zeros(2, bool))
    assert core.fb_at(s) is not kept  # the update moved the parameters: not reused


@pytest.mark.compiled
@pytest.mark.parametrize("overrides", [{}, OTHER], ids=["default", "sum-mse-no-traces"])
def test_one_compiled_update_equals_the_eager_update(overrides):
    """From the same state, one update through the program and one through the eager code
    (fused kernels) agree to rounding in every state tensor (steps 1 and 2), and on a
    diagnostics step (20) in every diagnostic. The first update (step 0) is the eager code's on
    both: td-AmsProp's first steps divide each gradient by little more than its own magnitude,
    so there the rounding of gradients near 0 becomes a difference of the first moment as large
    as the step itself (and up to 2.9e-3 at step 8 here, above the bound below: the state
    tensors are compared after the first two compiled updates only)."""
    cfg = FFFBConfig(**overrides)
    compiled = BatchedFFFB(5, LOW, HIGH, [0, 1], cfg, compiled=True)
    eager = BatchedFFFB(5, LOW, HIGH, [0, 1], cfg, fused=True)
    a, b = _steps(compiled, 21), _steps(eager, 21)
    for step in range(21):
        compiled.compiled = step > 0
        _, ma = next(a)
        _, mb = next(b)
        sa, sb = compiled._state_tensors(), eager._state_tensors()
        for key, value in sb.items() if step < 3 else ():
            if value.is_floating_point():
                scale = max(float(value.abs().max()), 1.0)
                assert float((sa[key] - value).abs().max()) <= 2e-3 * scale, (step, key)
            else:
                assert torch.equal(sa[key], value), (step, key)
        for key in SAMPLED[1:]:
            measured = np.isfinite(mb[key])
            assert np.array_equal(np.isfinite(ma[key]), measured), (step, key)
            assert measured.all() == (step % DIAGNOSE_EVERY == 0), (step, key)
            np.testing.assert_allclose(ma[key], mb[key], rtol=1e-3, atol=1e-6, err_msg=key)
        # the next update from the same state again
        for key, value in sa.items():
            sb[key].copy_(value)
        for ga, gb in zip(compiled.gens, eager.gens, strict=True):
            gb.set_state(ga.get_state())


@pytest.mark.compiled
def test_compiled_run_stays_close_to_the_eager_run_over_300_steps():
    compiled = BatchedFFFB(5, LOW, HIGH, [0, 1], compiled=True)
    eager = BatchedFFFB(5, LOW, HIGH, [0, 1], fused=True)
    worst_action = 0.0
    for (a1, m1), (a2, _) in zip(_steps(compiled, 300), _steps(eager, 300), strict=True):
        worst_action = max(worst_action, float(np.abs(a1 - a2).max()))
        assert np.isfinite(m1["loss_all"]).all()
    assert worst_action < 1e-3
    assert float((compiled.flat - eager.flat).abs().max()) < 1e-2


@pytest.mark.compiled
def test_a_seed_computes_the_same_alone_and_in_any_group():
    """Bit for bit over 45 steps (the diagnostics steps 0, 20 and 40 included): the seed count
    is dynamic in the program, and a seed alone runs as two rows."""

    def run(seeds):
        core = BatchedFFFB(5, LOW, HIGH, seeds, compiled=True)
        row = seeds.index(0)
        out = [m["loss_all"][row] for _, m in _steps(core, 45)]
        return np.array(out), core.flat[row].clone()

    alone, flat_alone = run([0])
    for seeds in ([2, 0, 1], [0, 3, 4, 5, 6, 7, 8, 9], [5, 6, 7, 8, 9, 10, 11, 12, 0, 1, 2]):
        beside, flat_beside = run(seeds)
        assert np.array_equal(alone, beside)
        assert torch.equal(flat_alone, flat_beside)


@pytest.mark.compiled
def test_a_seed_computes_the_same_beside_a_seed_at_another_step():
    """A group's seeds need not be at the same step (a sweep resumes each run from its own
    checkpoint, and episodes end when they end), so one seed's diagnostics step (every
    DIAGNOSE_EVERY-th of its own) and its episodes' ends fall on the others' ordinary steps:
    bit for bit over 45 steps beside a seed 7 steps ahead, with episode ends of each at other
    steps."""
    ends = {(0, 9), (0, 30)}
    alone = BatchedFFFB(5, LOW, HIGH, [0], compiled=True)
    run_alone = list(_steps(alone, 45, ends=ends))
    ahead = BatchedFFFB(5, LOW, HIGH, [3], compiled=True)
    for _ in _steps(ahead, 7, rng_seed=1):
        pass
    group = BatchedFFFB(5, LOW, HIGH, [0, 3], compiled=True)
    group.assign([1], ahead)
    run_group = list(_steps(group, 45, ends=ends | {(1, 16)}))
    assert group.steps_done.tolist() == [45, 52]
    assert group.episodes_done.tolist() == [2, 1]
    for (a1, m1), (a2, m2) in zip(run_alone, run_group, strict=True):
        assert np.array_equal(a1[0], a2[0])
        assert m1["loss_all"][0] == m2["loss_all"][0]
    assert torch.equal(alone.flat[0], group.flat[0])


@pytest.mark.compiled
def test_the_compiled_heads_are_the_same_kept_from_act_or_computed_again():
    """act's heads (fffb.compiled.heads) serve the update's draws while they hold; computed
    again, whatever the other heads' inputs, they are the same numbers, alone and in a group."""
    from fffb.compiled import heads

    for seeds in ([0], [0, 1]):
        core = BatchedFFFB(5, LOW, HIGH, seeds, compiled=True)
        for _ in _steps(core, 3):
            pass
        obs = np.ones((core.n, 5), np.float32)
        core.act(obs)
        s, hs = torch.ones(core.n, 1, 5), core.last["hs"]
        fb, q = core.fb_at(s), core.q_at(s, hs)
        assert fb is core.acted[4] and q is core.acted[5]
        parts = core.parts
        again = heads(core, s, torch.zeros_like(parts.features(core.ha)), parts.features(hs))
        for kept, fresh in ((fb, again[0]), (q, again[2])):
            for key in ("df", "loc", "scale"):
                assert torch.equal(getattr(kept, key), getattr(fresh, key))


@pytest.mark.compiled
def test_a_compiled_run_resumed_mid_episode_computes_the_same():
    """A compiled run saved in the middle of an episode and loaded into a new learner goes on
    (through a diagnostics step) to the same numbers as the run left alone."""
    whole = BatchedFFFB(5, LOW, HIGH, [0, 1], compiled=True)
    first = list(_steps(whole, 30))
    part = BatchedFFFB(5, LOW, HIGH, [0, 1], compiled=True)
    for _ in _steps(part, 13):
        pass
    resumed = BatchedFFFB(5, LOW, HIGH, [0, 1], compiled=True)
    resumed.load_state_dict(part.state_dict())
    for (a1, m1), (a2, m2) in zip(first[13:], _steps(resumed, 17, start=13), strict=True):
        assert np.array_equal(a1, a2)
        assert np.array_equal(m1["loss_all"], m2["loss_all"])
    assert torch.equal(whole.flat, resumed.flat)


def test_a_lone_seeds_two_row_storage_changes_no_number():
    """fffb.compiled._two_row_storage (eager steps: no program runs): a lone seed's learning
    state moved into row 0 of two-row tensors, with every view of it rebuilt, learns as before,
    bit for bit, and stays there."""
    from fffb.compiled import _second_row, _two_row_storage

    plain = BatchedFFFB(5, LOW, HIGH, [4], fused=True)
    moved = BatchedFFFB(5, LOW, HIGH, [4], fused=True)
    _two_row_storage(moved)
    for (a1, m1), (a2, m2) in zip(_steps(plain, 25), _steps(moved, 25), strict=True):
        assert np.array_equal(a1, a2)
        assert m1["loss_all"] == m2["loss_all"]
    one, two = plain.state_dict()["tensors"], moved.state_dict()["tensors"]
    assert all(torch.equal(one[k], two[k]) for k in one)
    assert _second_row(moved.flat) is not None and _second_row(moved.optimizer.exp_avg) is not None
    assert moved.params[moved.param_names[0]].data_ptr() == moved.flat.data_ptr()


def test_a_process_compiles_more_configurations_than_dynamos_recompile_limit():
    """Every configuration's program has a code object of its own (``fffb.compiled._compiled``):
    dynamo keeps the entries of one code object together, at most ``recompile_limit`` of them,
    and with ``fullgraph`` the next one fails. A small function for the program, so it runs
    without --compiled."""
    from types import SimpleNamespace

    from fffb.compiled import _compiled

    def scaled(core, st, inp):  # a constant of the configuration (a str: dynamo specialises it)
        return {"y": inp["x"] * float(core.cfg.scale) + st["b"]}

    cache = {}
    x, b = torch.arange(3.0), torch.ones(3)
    for i in range(torch._dynamo.config.recompile_limit + 2):
        cfg = SimpleNamespace(scale=str(i), to_dict=lambda i=i: {"scale": str(i)})
        core = SimpleNamespace(cfg=cfg, obs_size=5, act_size=1)
        program = _compiled(cache, core, scaled)
        assert _compiled(cache, core, scaled) is program  # one program per configuration
        torch.testing.assert_close(program({"b": b}, {"x": x})["y"], x * i + b)
    assert len(cache) == torch._dynamo.config.recompile_limit + 2
