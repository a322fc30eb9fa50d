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
from fffb.method import BatchedFFFB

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
def test_the_programs_linear_layer_has_the_gradients_of_a_linear_layer(rows):
    """fffb.compiled's linear layer (its own backward: a batched product for the weight's
    gradient, a product over one row padded to two) against autograd through baddbmm, under
    torch.func.vjp as the program calls it; eager, so it runs without --compiled."""
    from fffb.compiled import _linear

    gen = torch.Generator().manual_seed(0)
    x, weight, bias, grad = (torch.randn(*shape, generator=gen) for shape in (
        (3, rows, 7), (3, 5, 7), (3, 5), (3, rows, 5)))  # fmt: skip

    def reference(x, weight, bias):
        return torch.baddbmm(bias.unsqueeze(1), x, weight.transpose(1, 2))

    out, vjp = torch.func.vjp(_linear, x, weight, bias)
    out_ref, vjp_ref = torch.func.vjp(reference, x, weight, bias)
    torch.testing.assert_close(out, out_ref)
    for got, want in zip(vjp(grad), vjp_ref(grad), strict=True):
        assert got.shape == want.shape
        torch.testing.assert_close(got, want)


def _steps(core, steps, rng_seed=0):
    """Synthetic observations (the same for every seed of the batch), yielding after each."""
    rng = np.random.default_rng(rng_seed)
    n = core.n
    obs = np.repeat(rng.normal(size=(1, 5)).astype(np.float32), n, 0)
    for _ in range(steps):
        action = core.act(obs)
        nxt = np.repeat(rng.normal(size=(1, 5)).astype(np.float32), n, 0)
        metrics = core.observe(obs, action, np.ones(n), nxt, np.zeros(n, bool),
                               np.zeros(n, bool))  # fmt: skip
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
    assert kept is core.acted[3]  # act's own
    for key in ("df", "loc", "scale"):
        assert torch.equal(getattr(kept, key), getattr(fresh, key))
    assert core.fb_at(s + 1.0) is not kept  # another observation: a fresh forward
    core.observe(obs, np.zeros((2, 1)), np.ones(2), obs, np.zeros(2, bool), np.zeros(2, bool))
    assert core.fb_at(s) is not kept  # the update moved the parameters: not reused


@pytest.mark.compiled
@pytest.mark.parametrize("overrides", [{}, OTHER], ids=["default", "sum-mse-no-traces"])
def test_one_compiled_update_equals_the_eager_update(overrides):
    """From the same state, one update through the program and one through the eager code
    (fused kernels) agree to rounding in every state tensor and every metric."""
    cfg = FFFBConfig(**overrides)
    compiled = BatchedFFFB(5, LOW, HIGH, [0, 1], cfg, compiled=True)
    eager = BatchedFFFB(5, LOW, HIGH, [0, 1], cfg, fused=True)
    a, b = _steps(compiled, 3), _steps(eager, 3)
    for step in range(3):  # step 0 measures the diagnostics: both take the eager code
        next(a)
        next(b)
        sa, sb = compiled._state_tensors(), eager._state_tensors()
        for key, value in sb.items():
            if value.is_floating_point():
                scale = max(float(value.abs().max()), 1.0)
                assert float((sa[key] - value).abs().max()) <= 2e-3 * scale, (step, key)
            else:
                assert torch.equal(sa[key], value), (step, key)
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
    is dynamic in the program, and a seed alone runs as two identical rows."""

    def run(seeds):
        core = BatchedFFFB(5, LOW, HIGH, seeds, compiled=True)
        row = seeds.index(0)
        out = [m["loss_all"][row] for _, m in _steps(core, 45)]
        return np.array(out), core.flat[row].clone()

    alone, flat_alone = run([0])
    for seeds in ([2, 0, 1], [0, 3, 4, 5, 6, 7, 8, 9]):
        beside, flat_beside = run(seeds)
        assert np.array_equal(alone, beside)
        assert torch.equal(flat_alone, flat_beside)
