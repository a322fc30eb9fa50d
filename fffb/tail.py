"""The compiled update's element-wise tail as one C function (``fffb/tail.c``): the traces, the
step's gradient, td-AmsProp and the t-soft target, in one pass per seed and tensor.

Inductor compiles that arithmetic into ~30 passes over the seed batch's [N, P] buffers (the
per-tensor sums of t-momentum and t-soft split it, and the gradients are gathered into flat rows
first); it is memory-bound, and the least it can cost is one read of each of the 8 arrays it needs
and one write of each of the 6 it changes. ``fffb/tail.c`` does that: it walks each seed's tensors
one after another, takes a tensor's gradients from the tensors the backward pass wrote (no flat
copy; a linear layer's weight's, an outer product of 1-2 rows, formed from its factors into a row
that stays in cache, never written to memory), and keeps what t-momentum's second pass needs in a
scratch row that stays in cache. Its arithmetic is float32 IEEE operations in the order of the
Python expressions of the eager code it stands for, with no contraction of multiply-adds, and the
per-tensor sums are taken in a fixed order of its own, so a seed's numbers do not depend on its
batch or on the CPU's vector width; they differ from the eager path's at float32 rounding (ATen's
fused operations, ``addcmul`` for one, and its sums round in their own order), as the compiled
program's do.

The C file is compiled once per machine with the system's C compiler (``cc``, as inductor uses one
for the rest of the program), into ``$FFFB_CACHE`` (default ``~/.cache/fffb-bench``), named by the
hash of its source and flags, and loaded with :mod:`ctypes`.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import math
import os
import platform
import shutil
import subprocess
import tempfile
from pathlib import Path

import torch

__all__ = ["cache_dir", "compiler", "library", "pack", "run"]

_SOURCE = Path(__file__).with_name("tail.c")


def cache_dir() -> Path:
    """Where the compiled library is kept: ``$FFFB_CACHE``, else ``~/.cache/fffb-bench``."""
    return Path(os.environ.get("FFFB_CACHE") or Path.home() / ".cache" / "fffb-bench")


def _flags() -> list[str]:
    # no -ffast-math: every operation stays the IEEE one; -fno-math-errno only lets sqrtf be the
    # vector instruction (errno is not read); AVX2 where ATen itself uses it (the values do not
    # depend on the vector width: element-wise IEEE operations, sums in the source's order)
    flags = ["-O3", "-ffp-contract=off", "-fno-math-errno", "-fPIC", "-shared"]
    capability = torch.backends.cpu.get_cpu_capability().lower()
    if platform.machine() in ("x86_64", "AMD64") and capability in ("avx2", "avx512"):
        flags.append("-mavx2")
    return flags


def compiler() -> str | None:
    """The C compiler the library is built with: ``$CC``, else ``cc`` or ``gcc`` on PATH."""
    return os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")


@functools.cache
def library() -> ctypes.CDLL:
    """``fffb/tail.c`` compiled (once per machine, source and flags) and loaded."""
    cc = compiler()
    if cc is None:
        raise RuntimeError(
            "the compiled update needs a C compiler (cc or gcc on PATH, or $CC), as "
            "torch.compile's C++ backend does; or run with --kernels fused"
        )
    flags = _flags()
    source = _SOURCE.read_bytes()
    digest = hashlib.sha256(source + " ".join(flags).encode()).hexdigest()[:16]
    path = cache_dir() / f"tail-{digest}.so"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=path.parent) as tmp:  # then one atomic rename:
            built = Path(tmp) / path.name  # processes that build it at once each get a whole file
            result = subprocess.run([cc, *flags, "-o", str(built), str(_SOURCE), "-lm"],
                                    capture_output=True, text=True)  # fmt: skip
            if result.returncode != 0:
                raise RuntimeError(f"compiling {_SOURCE} failed:\n{result.stderr}")
            os.replace(built, path)
    lib = ctypes.CDLL(str(path))
    p, i64, f32, i32 = ctypes.c_void_p, ctypes.c_int64, ctypes.c_float, ctypes.c_int
    lib.fffb_tail.restype = None
    lib.fffb_tail.argtypes = (
        [i64, i64, i64, p, p, p, i64, p, p, p, p, i64, p, p] + [p] * 9 + [p] * 7 + [i32] * 4
        + [f32] * 5 + [i64, i64, p, p, p, p] + [f32] * 5 + [p]
    )  # fmt: skip
    return lib


def _ptr(t: torch.Tensor, what: str) -> int:
    if t.dtype != torch.float32 or not t.is_contiguous() or t.device.type != "cpu":
        raise ValueError(f"{what}: a contiguous float32 CPU tensor is needed, got {t.dtype}, "
                         f"{tuple(t.shape)}, strides {t.stride()}, on {t.device}")  # fmt: skip
    return t.data_ptr()


def _rows(v: torch.Tensor, n: int, what: str) -> torch.Tensor:
    """A per-seed coefficient as a contiguous float32 [n]."""
    v = v.reshape(-1).float().contiguous()
    if v.numel() != n:
        raise ValueError(f"{what}: one value per seed ({n}) needed, got {v.numel()}")
    return v


#: size -> a scratch row of that many floats (t-momentum's second pass reads it)
_SCRATCH: dict[int, torch.Tensor] = {}


def pack(tensors) -> torch.Tensor:
    """Per-tensor pieces [N, ...] as one [N, G] row per seed, in order (what :func:`run`
    takes)."""
    return torch.cat([t.reshape(t.shape[0], -1) for t in tensors], dim=1)


class _Plan:
    """Where each tensor's gradient (and a weight's layer input) lies in :func:`run`'s packed
    rows, as the C function's arrays; made once per core and ``rows``."""

    def __init__(self, core, rows: tuple) -> None:
        numels = list(core.layout.numels)
        if sum(numels[: core.n_value_tensors]) != core.n_value:
            raise ValueError("the value tensors and the layout disagree")
        if len(rows) != len(numels):
            raise ValueError(f"rows: one entry per tensor ({len(numels)}) needed, got {len(rows)}")
        goff, xoff, outs, g, x = [], [], [], 0, 0
        for k, (b, shape) in enumerate(zip(rows, core.param_shapes, strict=True)):
            if not isinstance(b, int) or b < 0 or (b and len(shape) != 2):
                raise ValueError(f"rows[{k}]: 0, or a linear layer's batch of rows for a weight "
                                 f"[out, in], needed; got {b!r} for {list(shape)}")  # fmt: skip
            goff.append(g)
            xoff.append(x)
            outs.append(shape[0] if b else 0)
            g += b * shape[0] if b else numels[k]
            x += b * shape[1] if b else 0
        i64 = ctypes.c_int64 * len(numels)
        self.k, self.gsize, self.xsize, self.largest = len(numels), g, x, max(numels)
        self.numels, self.goff, self.xoff = i64(*numels), i64(*goff), i64(*xoff)
        self.rows, self.outs = i64(*rows), i64(*outs)


def _plan(core, rows: tuple) -> _Plan:
    plans = core.__dict__.setdefault("_tail_plans", {})
    plan = plans.get(rows)
    if plan is None:
        plan = plans[rows] = _Plan(core, rows)
    return plan


def run(core, st: dict, g_pg: torch.Tensor, g_model: torch.Tensor, coefficients: dict,
        bc2_sqrt, step_size, rows: tuple | None = None,
        inputs: torch.Tensor | None = None) -> None:  # fmt: skip
    """The tail for every seed of ``core``: reads the gradients ``g_pg`` (of V + ln pi) and
    ``g_model`` (of L_model), each [N, G], every parameter tensor's in the layout's order
    (:func:`pack`): its gradient, or, where ``rows[k]`` = B > 0 (tensor k a linear layer's
    weight [out, in]), the gradients of the layer's output [B, out], with the layer's input
    [B, in] in ``inputs`` [N, X] (those of every such tensor, in order): the weight's gradient,
    the outer products summed over B, is formed in the C code and never stored. It writes
    ``st``'s traces, optimizer state, parameters and target (the names of
    :meth:`fffb.compiled.CompiledStep._state`). ``coefficients``: per-seed ``c1``, ``c2`` (the
    traces' decays), ``a_src`` (of e2, or of g_pg without traces), ``a_model`` (of g_model) and
    ``a_fix`` (the MSE value loss's correction on the value tensors)."""
    cfg, numels = core.cfg, core.layout.numels
    plan = _plan(core, (0,) * len(numels) if rows is None else tuple(rows))
    n, p = st["flat"].shape
    kv = core.n_value_tensors
    nv = core.n_value
    for g, name in ((g_pg, "g_pg"), (g_model, "g_model")):
        if tuple(g.shape) != (n, plan.gsize):
            raise ValueError(f"{name}: [{n}, {plan.gsize}] needed, got {list(g.shape)}")
    if plan.xsize and (inputs is None or tuple(inputs.shape) != (n, plan.xsize)):
        got = None if inputs is None else list(inputs.shape)
        raise ValueError(f"inputs: [{n}, {plan.xsize}] (the layers' inputs) needed, got {got}")
    shapes = {"flat": (n, p), "e1": (n, p), "e2": (n, p), "exp_avg_sq": (n, p),
              "max_exp_avg_sq": (n, p), "exp_avg": (n, p), "w_t": (n, plan.k),
              "flat_target": (n, nv), "sigma2": (n, nv), "weight_sum": (n, kv)}  # fmt: skip
    for key, shape in shapes.items():  # the C code indexes them by these sizes
        if tuple(st[key].shape) != shape:
            raise ValueError(f"{key}: {list(shape)} needed, got {list(st[key].shape)}")
    opt, target = core.optimizer, core.target
    coef = {key: _rows(coefficients[key], n, key) for key in ("c1", "c2", "a_src", "a_model",
                                                                "a_fix")}  # fmt: skip
    bc2, size = _rows(bc2_sqrt, n, "bc2_sqrt"), _rows(step_size, n, "step_size")
    scratch = _SCRATCH.get(plan.largest)
    if scratch is None:  # t-momentum's row, then the formed gradients' two
        scratch = _SCRATCH[plan.largest] = torch.empty(3 * plan.largest)
    beta1, beta2 = cfg.betas
    nu = target.nu
    library().fffb_tail(
        n, p, plan.k, plan.numels, _ptr(g_pg, "g_pg"), _ptr(g_model, "g_model"), plan.gsize,
        plan.goff, plan.rows, plan.outs, _ptr(inputs, "inputs") if plan.xsize else None,
        plan.xsize, plan.xoff, scratch.data_ptr() + 4 * plan.largest,
        *(_ptr(st[key], key) for key in ("flat", "e1", "e2", "exp_avg_sq", "max_exp_avg_sq",
                                         "exp_avg", "w_t")),
        _ptr(opt.dim, "dim"), _ptr(opt.dof, "dof"),
        *(coef[key].data_ptr() for key in ("c1", "c2", "a_src", "a_model", "a_fix")),
        bc2.data_ptr(), size.data_ptr(),
        int(cfg.traces), int(cfg.trace_model), int(bool(cfg.amsgrad)),
        int(cfg.value_loss == "mse"), beta1, beta2, 1.0 - beta2, cfg.amsgrad, cfg.eps,
        kv, nv, _ptr(st["flat_target"], "flat_target"), _ptr(st["sigma2"], "sigma2"),
        _ptr(st["weight_sum"], "weight_sum"), _ptr(target.counts, "counts"),
        target.tau, 1.0 - target.tau, -1.0 if math.isinf(nu) else nu, nu + 1.0, target.eps,
        scratch.data_ptr(),
    )  # fmt: skip
