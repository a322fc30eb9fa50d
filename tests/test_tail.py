"""fffb.tail: the compiled update's element-wise tail as one C function, against the same
arithmetic written as torch expressions (the traces, the step's gradient, td-AmsProp and the
t-soft target), from random states and gradients. Needs a C compiler (as the compiled path does);
no torch.compile, so it runs in every test run."""

import math

import numpy as np
import pytest
import torch

from fffb import FFFBConfig, tail
from fffb.compiled import linear_weights
from fffb.method import BatchedFFFB

pytestmark = pytest.mark.skipif(
    tail.compiler() is None, reason="no C compiler (the compiled path needs one)"
)

LOW, HIGH = np.full(1, -1.0), np.full(1, 1.0)
CONFIGS = {
    "default": {},
    "mse-no-traces": {"value_loss": "mse", "traces": False},
    "mse-untraced-model": {"value_loss": "mse", "trace_model": False, "amsgrad": 0.0},
    "soft-target": {"target_tau": 0.1, "target_nu": math.inf},
}
KEYS = ("flat", "e1", "e2", "exp_avg_sq", "max_exp_avg_sq", "exp_avg", "w_t", "flat_target",
        "sigma2", "weight_sum")  # fmt: skip
#: element-wise only (no per-tensor sum before them): the same IEEE operations in the same order
EXACT = ("e1", "e2", "exp_avg_sq", "max_exp_avg_sq")


def _problem(cfg: FFFBConfig, n: int, seed: int = 0):
    core = BatchedFFFB(5, LOW, HIGH, list(range(n)), cfg, fused=True)
    g = torch.Generator().manual_seed(seed)

    def normal(*shape, scale=1.0):
        return torch.randn(*shape, generator=g) * scale

    p, nv, k = core.layout.numel, core.n_value, len(core.layout.numels)
    st = {"flat": normal(n, p, scale=0.1), "e1": normal(n, p, scale=1e-2),
          "e2": normal(n, p, scale=1e-2), "exp_avg_sq": normal(n, p, scale=1e-3).square(),
          "exp_avg": normal(n, p, scale=1e-3), "w_t": normal(n, k).abs() + 1.0,
          "flat_target": normal(n, nv, scale=0.1),
          "sigma2": normal(n, nv, scale=1e-3).square() + 1e-8,
          "weight_sum": normal(n, core.n_value_tensors).abs() + 0.5}  # fmt: skip
    st["max_exp_avg_sq"] = st["exp_avg_sq"] * (1.0 + normal(n, p).abs())
    st["e1"][:, :50] = 0.0  # sign(0) = 0
    g_pg = tuple(normal(n, m, scale=1e-2) for m in core.layout.numels)
    g_model = tuple(normal(n, m, scale=1e-2) for m in core.layout.numels)
    coefficients = {"c1": normal(n).abs() * 0.9, "c2": normal(n).abs() * 0.9,
                    "a_src": normal(n), "a_model": normal(n), "a_fix": normal(n)}  # fmt: skip
    bc2, size = normal(n, 1).abs() + 0.1, -normal(n, 1).abs() * 1e-3
    return core, st, g_pg, g_model, coefficients, bc2, size


def _as_layer_outputs(core, g_pg, g_model, batch: int, seed: int = 1):
    """The problem's gradients with each linear layer's weight given as the gradients of its
    output [N, batch, out] and its input [N, batch, in] (random), as the compiled program
    passes them; returns (g_pg, g_model, inputs)."""
    gen = torch.Generator().manual_seed(seed)
    weights = set(linear_weights(core))
    g_pg, g_model, inputs = list(g_pg), list(g_model), []
    for k, (name, shape) in enumerate(zip(core.param_names, core.param_shapes, strict=True)):
        if name not in weights:
            inputs.append(None)
            continue
        n = g_pg[k].shape[0]
        g_pg[k], g_model[k] = (torch.randn(n, batch, shape[0], generator=gen) * 1e-2
                               for _ in range(2))  # fmt: skip
        inputs.append(torch.randn(n, batch, shape[1], generator=gen))
    return tuple(g_pg), tuple(g_model), inputs


def _run(core, st, g_pg, g_model, coefficients, bc2, size, inputs=None) -> None:
    """fffb.tail.run from per-tensor pieces (packed as the compiled program packs them)."""
    if inputs is None:
        return tail.run(core, st, tail.pack(g_pg), tail.pack(g_model), coefficients, bc2, size)
    rows = tuple(0 if x is None else x.shape[1] for x in inputs)
    packed = tail.pack([x for x in inputs if x is not None])
    tail.run(core, st, tail.pack(g_pg), tail.pack(g_model), coefficients, bc2, size, rows,
             packed)  # fmt: skip


def _formed(rows: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """A weight's gradient [N, out * in] from its layer's output gradients and input, summed over
    the rows in order (the order fffb/tail.c takes)."""
    g = rows[:, 0, :, None] * x[:, 0, None, :]
    for b in range(1, rows.shape[1]):
        g = g + rows[:, b, :, None] * x[:, b, None, :]
    return g.flatten(1)


def _reference(core, st, g_pg, g_model, coefficients, bc2, size, inputs=None) -> None:
    """The tail as torch expressions (what fffb/tail.c computes), in place on ``st``."""
    cfg, numels = core.cfg, core.layout.numels
    col = {key: v[:, None] for key, v in coefficients.items()}
    if inputs is not None:
        g_pg, g_model = ([g if x is None else _formed(g, x) for g, x in zip(grads, inputs,
                                                                             strict=True)]
                         for grads in (g_pg, g_model))  # fmt: skip
    gp, gm = torch.cat(g_pg, dim=1), torch.cat(g_model, dim=1)

    def sums(x, parts):
        return torch.stack([t.sum(dim=1) for t in torch.split(x, parts, dim=1)], dim=1)

    def expand(v, parts):
        return torch.cat([v[:, k : k + 1].expand(-1, m) for k, m in enumerate(parts)], dim=1)

    nv = core.n_value
    if cfg.traces:
        g = gp - gm if cfg.trace_model else gp
        e1 = st["e1"] * col["c1"] + g
        sign = torch.sign(e1)
        e2 = torch.maximum(st["e2"] * col["c2"] * sign, e1.abs()) * sign
        st["e1"].copy_(e1)
        st["e2"].copy_(e2)
        src = e2
    else:
        src = gp
    grad = gm * col["a_model"] + src * col["a_src"]
    if cfg.value_loss == "mse":
        grad = torch.cat([grad[:, :nv] + src[:, :nv] * col["a_fix"], grad[:, nv:]], dim=1)
    beta1, beta2 = cfg.betas
    sq = st["exp_avg_sq"] * beta2 + grad * grad * (1.0 - beta2)
    st["exp_avg_sq"].copy_(sq)
    second = sq
    if cfg.amsgrad:
        second = torch.maximum(st["max_exp_avg_sq"] * cfg.amsgrad, sq)
        st["max_exp_avg_sq"].copy_(second)
    gv = grad / (second.sqrt() / bc2 + cfg.eps)
    opt = core.optimizer
    wt = (opt.dim + opt.dof) / (sums((gv - st["exp_avg"]).square(), numels) + opt.dof)
    w_t = st["w_t"]
    b = expand(w_t / (w_t + wt), numels)
    st["w_t"].copy_((w_t + wt) * beta1)
    st["exp_avg"].copy_(st["exp_avg"] * b + gv * (1.0 - b))
    st["flat"].copy_(st["flat"] + st["exp_avg"] * size)
    ts, vnumels = core.target, core.layout.numels[: core.n_value_tensors]
    diff = st["flat"][:, :nv] - st["flat_target"]
    if math.isinf(ts.nu):
        st["flat_target"].copy_(st["flat_target"] + diff * ts.tau)
        return
    dsq = diff * diff
    mean_ratio = sums(dsq / (st["sigma2"] + ts.eps), vnumels) / ts.counts
    wk = (ts.nu + 1.0) / (ts.nu + mean_ratio)
    rate = wk / (st["weight_sum"] + wk)
    st["flat_target"].copy_(st["flat_target"] + diff * expand(rate, vnumels))
    st["sigma2"].copy_(st["sigma2"] * (1.0 - ts.tau) + dsq * expand(wk, vnumels) * ts.tau)
    st["weight_sum"].copy_((st["weight_sum"] + wk) * (1.0 - ts.tau))


def _clone(st):
    return {key: v.clone() for key, v in st.items()}


@pytest.mark.parametrize("name", list(CONFIGS))
def test_the_tail_computes_what_its_torch_expressions_compute(name):
    """Element-wise results bit for bit; those after a per-tensor sum (taken in another order)
    to float32 rounding, relative to the tensor's largest entry (random states: t-momentum's
    first moment, the largest difference, measured at 2.9e-6 of it)."""
    core, st, g_pg, g_model, coefficients, bc2, size = _problem(FFFBConfig(**CONFIGS[name]), 3)
    ours, ref = _clone(st), _clone(st)
    _run(core, ours, g_pg, g_model, coefficients, bc2, size)
    assert not torch.equal(ours["flat"], st["flat"])
    _reference(core, ref, g_pg, g_model, coefficients, bc2, size)
    for key in KEYS:
        if not core.cfg.traces and key in ("e1", "e2"):
            assert torch.equal(ours[key], st[key]), key  # untouched
        if key in EXACT:
            assert torch.equal(ours[key], ref[key]), key
        else:
            # a sum's last bit moves each element by up to ~1e-6 of the tensor's largest
            scale = float(ref[key].abs().max())
            assert float((ours[key] - ref[key]).abs().max()) <= 1e-5 * scale, key


@pytest.mark.parametrize("batch", [1, 2, 3])
def test_a_weights_gradient_formed_from_its_layers_rows_is_what_torch_forms(batch):
    """A linear layer's weight given as its output's gradients [N, B, out] and its input
    [N, B, in] (the compiled program's form): the tail forms the outer products itself and
    computes what the torch expressions compute from the formed gradients (the element-wise
    results bit for bit)."""
    core, st, g_pg, g_model, coefficients, bc2, size = _problem(FFFBConfig(), 3)
    g_pg, g_model, inputs = _as_layer_outputs(core, g_pg, g_model, batch)
    ours, ref = _clone(st), _clone(st)
    _run(core, ours, g_pg, g_model, coefficients, bc2, size, inputs)
    _reference(core, ref, g_pg, g_model, coefficients, bc2, size, inputs)
    for key in KEYS:
        if key in EXACT:
            assert torch.equal(ours[key], ref[key]), key
        else:
            scale = float(ref[key].abs().max())
            assert float((ours[key] - ref[key]).abs().max()) <= 1e-5 * scale, key
    # and the same as the formed gradients given whole
    whole = _clone(st)
    formed = [tuple(g if x is None else _formed(g, x) for g, x in zip(grads, inputs,
                                                                       strict=True))
              for grads in (g_pg, g_model)]  # fmt: skip
    _run(core, whole, *formed, coefficients, bc2, size)
    for key in KEYS:
        assert torch.equal(whole[key], ours[key]), key


def test_a_seed_gets_the_same_numbers_alone_and_in_a_batch():
    core, st, g_pg, g_model, coefficients, bc2, size = _problem(FFFBConfig(), 4)
    batch = _clone(st)
    _run(core, batch, g_pg, g_model, coefficients, bc2, size)
    row = slice(2, 3)
    alone = {key: v[row].clone() for key, v in st.items()}
    _run(core, alone, tuple(g[row] for g in g_pg), tuple(g[row] for g in g_model),
         {key: v[row] for key, v in coefficients.items()}, bc2[row], size[row])  # fmt: skip
    for key in KEYS:
        assert torch.equal(alone[key], batch[key][row]), key


def test_the_numbers_do_not_depend_on_the_vector_width(monkeypatch, tmp_path):
    """The library built for the CPU's vectors (AVX2 here) and without them (-mavx2 left out)
    compute the same bits."""
    if "-mavx2" not in tail._flags():
        pytest.skip("no wider vectors than the baseline on this CPU")
    problem = _problem(FFFBConfig(), 3)
    core, st = problem[0], problem[1]
    wide = _clone(st)
    _run(core, wide, *problem[2:])
    monkeypatch.setenv("FFFB_CACHE", str(tmp_path))
    baseline = [f for f in tail._flags() if f != "-mavx2"]
    monkeypatch.setattr(tail, "_flags", lambda: baseline)
    tail.library.cache_clear()
    try:
        narrow = _clone(st)
        _run(core, narrow, *problem[2:])
    finally:
        tail.library.cache_clear()
    assert list(tmp_path.glob("tail-*.so"))
    for key in KEYS:
        assert torch.equal(wide[key], narrow[key]), key


def test_bad_gradients_are_refused_with_what_is_needed():
    core, st, g_pg, g_model, coefficients, bc2, size = _problem(FFFBConfig(), 2)
    gp, gm = tail.pack(g_pg), tail.pack(g_model)
    with pytest.raises(ValueError, match=r"g_pg: \[2, \d+\] needed"):
        tail.run(core, st, gp[:, 1:], gm, coefficients, bc2, size)
    with pytest.raises(ValueError, match=r"w_t: \[2, \d+\] needed"):
        tail.run(core, {**st, "w_t": st["w_t"][:, :-1].contiguous()}, gp, gm, coefficients, bc2,
                 size)  # fmt: skip
    with pytest.raises(ValueError, match="contiguous float32"):
        tail.run(core, st, gp.double(), gm, coefficients, bc2, size)
    rows_pg, rows_model, inputs = _as_layer_outputs(core, g_pg, g_model, 2)
    rows = tuple(0 if x is None else 2 for x in inputs)
    x = tail.pack([x for x in inputs if x is not None])
    gp, gm = tail.pack(rows_pg), tail.pack(rows_model)
    with pytest.raises(ValueError, match=r"g_model: \[2, \d+\] needed"):  # whole gradients
        tail.run(core, st, gp, tail.pack(g_model), coefficients, bc2, size, rows, x)
    with pytest.raises(ValueError, match=r"inputs: \[2, \d+\] \(the layers' inputs\) needed"):
        tail.run(core, st, gp, gm, coefficients, bc2, size, rows, x[:, 1:])
    with pytest.raises(ValueError, match=r"inputs: .* got None"):
        tail.run(core, st, gp, gm, coefficients, bc2, size, rows)
    with pytest.raises(ValueError, match="one entry per tensor"):
        tail.run(core, st, gp, gm, coefficients, bc2, size, rows[:-1], x)
    k = rows.index(0)  # not a weight: no layer's rows
    with pytest.raises(ValueError, match=rf"rows\[{k}\]: 0, or a linear layer's batch"):
        tail.run(core, st, gp, gm, coefficients, bc2, size,
                 (*rows[:k], 2, *rows[k + 1 :]), x)  # fmt: skip
