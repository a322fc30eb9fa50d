"""The online update as one compiled program (``BatchedFFFB(compiled=True)``; ``--kernels
compiled`` or ``FFFB_KERNELS=compiled`` for runs).

:meth:`fffb.method.BatchedFFFB.observe` (eager, or with :mod:`fffb.fused`'s two kernels) runs the
update as a few thousand separate ATen operations per step: the forward of every part, two
``autograd.grad`` calls, a copy of each gradient tensor into a flat buffer, the traces, td-AmsProp
and the t-soft target. Here the same computation is two pieces: from the TD error to the two
gradients and each seed's coefficients, one function compiled by ``torch.compile`` (inductor's
C++ backend), where the gradients come from ``torch.func.vjp`` of the losses with respect to each
parameter tensor (views of the flat buffer [N, P]) but the linear layers' weights, and the small
products of batch-1 inputs are broadcast multiplies and reductions the compiler fuses with their
neighbours (BLAS is slow at 1-2 rows). A weight's gradient is an outer product of 1-2 rows: the
program returns its factors, the gradient of the layer's output (that of a zero probe added to
it, :class:`_Heads`) and the layer's input, and never forms it; then the element-wise tail (the
weights' gradients formed in cache, the traces, the step's gradient, td-AmsProp and the t-soft
target), one C function (:mod:`fffb.tail`) that reads each gradient where the program wrote it
and makes one pass per seed and tensor. Measured: README, "How long it takes here".

What stays outside, in eager code: acting (each seed's draws come from its own generator, in a
single-seed run's order; its heads pi_FB and pi_FF, and q for the update's draws, come from a
second, small compiled program, :func:`heads`), and the draws of the update itself (z ~ q and
a ~ pi_FB), made from each seed's generator before the program runs with the degrees of freedom
the eager code would use;
the program re-expresses them through its own heads (the Gamma draw's
implicit-reparameterisation gradient, :func:`fffb.distributions.standard_t_from`). On a seed's
diagnostics step (every :data:`fffb.method.DIAGNOSE_EVERY`-th of its own) the eager code also
measures its loss terms' gradients, at the same parameters and draws, beside the program (which
updates every seed: a seed's numbers do not depend on the step counts of the others in its
group). Seeds that wait (``live``) take the eager path, which shares every state tensor.

It is the same math as the eager code, in another order of rounding: the compiler contracts
multiply-adds and sums in its own order, so a run computed here differs from the eager one at
float32 rounding per step (tests/test_compiled.py states the tolerance over a few hundred steps),
and a run records ``kernels = "compiled"``. Within the compiled path a seed's numbers do not depend
on its batch: the seed count is a dynamic dimension (one kernel for every N >= 2, and a seed alone
is computed as a batch of two rows, as :mod:`fffb.fused` does; its state lives in row 0 of
two-row tensors, :func:`_two_row_storage`, so nothing is copied in or out per step).

The program allocates its temporaries at every call; :mod:`fffb.heap` keeps glibc from handing
their memory back to the kernel between steps (a process that compiles it sets that once).
"""

from __future__ import annotations

import json

import torch

from fffb import distributions as dist
from fffb import heap, invariant, tail
from fffb.losses import coefficient, graph_cut, model_loss, traj_loss
from fffb.losses import value_loss as value_loss_fn
from fffb.method import DIAGNOSE_EVERY, PARTS, BatchedParts, column, draw_t

__all__ = ["CompiledStep"]


def _linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """x [N, B, in] @ weight [N, out, in]^T + bias [N, out], as a broadcast multiply and a sum
    (B is 1-2 here: fusable reductions, not BLAS calls); its gradient with respect to x is one
    too. No weight's gradient is taken through it (:class:`_Heads`' probes)."""
    return (x.unsqueeze(-2) * weight.unsqueeze(1)).sum(-1) + bias.unsqueeze(1)


def linear_weights(core) -> list[str]:
    """The names of the linear layers' weights (each part's body layers, then its head), which
    the program does not differentiate: :class:`_Heads`' probes."""
    depth = len(core.cfg.hidden_sizes)
    body = [f"body.body.{3 * k}.weight" for k in range(depth)]
    return [f"{name}.{key}" for name in PARTS for key in [*body, "head.weight"]]


class _Heads(BatchedParts):
    """:class:`fffb.method.BatchedParts` over parameter views of the flat buffers, with the
    batch-1 linear layers as a broadcast multiply and a sum (no reservoirs: the program receives
    the ESN features). ``target``: the t-soft target's flat row, which replaces the value head's
    views.

    ``probes`` (weight name -> zeros [N, B, out]): added to that linear layer's output, so the
    gradient with respect to a probe is the gradient of the layer's output, from which the
    weight's (its outer products with the layer's input, recorded in ``inputs``) is formed by
    :mod:`fffb.tail` inside its pass, never stored; the weights themselves are then constants
    of the backward pass (not differentiated)."""

    def __init__(self, core, views: dict, target: torch.Tensor | None = None,
                 probes: dict | None = None) -> None:  # fmt: skip
        views = dict(views)
        if target is not None:
            n, offset = target.shape[0], 0
            value = core.n_value_tensors
            for name, shape, numel in zip(core.param_names[:value], core.param_shapes[:value],
                                          core.layout.numels[:value], strict=True):  # fmt: skip
                views[name] = target[:, offset : offset + numel].view(n, *shape)
                offset += numel
        super().__init__(core._template, views, {}, core.cfg)
        self.probes, self.inputs = probes, {}

    def _linear(self, key: str, x, weight, bias) -> torch.Tensor:
        y = _linear(x, weight, bias)
        if self.probes is None:
            return y
        probe = self.probes[key]
        if probe.shape != y.shape:  # a broadcast would sum the rows' gradients
            raise ValueError(f"{key}'s probe: {list(y.shape)} needed, got {list(probe.shape)}")
        self.inputs[key] = x.detach()
        return y + probe

    def _head(self, name: str, x: torch.Tensor) -> torch.Tensor:
        for k, (weight, bias, gain, shift) in enumerate(self.mlps[name]):
            y = self._linear(f"{name}.body.body.{3 * k}.weight", x, weight, bias)
            x = torch.nn.functional.layer_norm(y, (weight.shape[1],))
            if gain is not None:
                x = x * gain.unsqueeze(1) + shift.unsqueeze(1)
            x = invariant.silu(x)
        return self._linear(f"{name}.head.weight", x, *self.heads[name])


def _split(flat: torch.Tensor, core) -> dict[str, torch.Tensor]:
    """name -> [N, *shape] view of the flat parameter buffer [N, P]."""
    views, offset, n = {}, 0, flat.shape[0]
    for name, shape, numel in zip(core.param_names, core.param_shapes, core.layout.numels,
                                  strict=True):  # fmt: skip
        views[name] = flat[:, offset : offset + numel].view(n, *shape)
        offset += numel
    return views


def _rows(grads, views) -> dict[str, torch.Tensor]:
    """name -> its tensor's gradient (None: unused, zero) as [N, numel], one row per seed."""
    return {name: (torch.zeros_like(v) if g is None else g).reshape(v.shape[0], -1)
            for g, (name, v) in zip(grads, views.items(), strict=True)}  # fmt: skip


def _probe_rows(core, s, s1, inp) -> dict[str, int]:
    """Each linear layer's batch of rows B in the losses (what its probe's shape needs)."""
    k = core.cfg.mc_samples
    per_part = {"value": s.shape[1] + s1.shape[1], "fb": s.shape[1] + s1.shape[1],
                "ff": inp["ha_feat"].shape[1], "encoder": s.shape[1],
                "prior": inp["hs_feat"].shape[1], "dynamics": k, "decoder": k}  # fmt: skip
    return {key: per_part[key.split(".")[0]] for key in linear_weights(core)}


def _update(core, st: dict, inp: dict) -> dict:
    """One online update of every seed (``BatchedFFFB._observe`` from eq. 1 to the t-soft
    target, the same order of equations); writes the state tensors of ``st`` in place and returns
    the step's outputs. ``core`` supplies only constants (configuration, layout)."""
    cfg = core.cfg
    flat = st["flat"]
    n = flat.shape[0]
    s, s1, tau = inp["s"], inp["s1"], inp["tau"]
    a, branch = inp["a"], inp["branch"]
    k, act_size = cfg.mc_samples, core.act_size
    beta_a = cfg.beta_a if cfg.regularizer else 0.0
    views = _split(flat, core)
    target = _Heads(core, views, st["flat_target"])

    # eq. 1: delta = r + gamma V_target(s') - V(s); V(s') = 0 at a terminal state
    v_next = target.value(s1).detach().masked_fill(inp["terminated"][:, None], 0.0)

    # the weights of the linear layers are constants here; the gradients of their outputs come
    # from a probe on each (_Heads), the other tensors' gradients from vjp
    names, weights = core.param_names, linear_weights(core)
    constant = set(weights)
    others = {name: v for name, v in views.items() if name not in constant}
    shapes = dict(zip(names, core.param_shapes, strict=True))
    rows = _probe_rows(core, s, s1, inp)
    probes = {key: flat.new_zeros(n, rows[key], shapes[key][0]) for key in weights}

    def losses(*params):
        given = dict(zip([*others, *probes], params, strict=True))
        parts = _Heads(core, {**views, **{name: given[name] for name in others}},
                       probes={key: given[key] for key in probes})  # fmt: skip
        values = parts.value(torch.cat([s, s1], dim=1))
        v = values[:, :1]
        delta = (cfg.reward_multiplier * inp["reward"]).float() + cfg.gamma * v_next - v.detach()
        coef = coefficient(delta, tau, cfg.cap)
        fb_all = parts.student_t("fb", torch.cat([s, s1], dim=1))
        ff_all = parts.student_t("ff", inp["ha_feat"])
        fb, ff = column(fb_all, 0), column(ff_all, 0)
        h_fb, h_ff = dist.entropy(fb), dist.entropy(ff)
        d = torch.linalg.vector_norm(fb.loc - ff.loc, dim=-1)
        w = dist.mixture_ratio(h_fb, h_ff, d, cfg.beta_T)
        if cfg.w_clip:
            w = w.clamp(cfg.w_clip, 1.0 - cfg.w_clip)
        if cfg.fb_first_episodes:
            w = torch.where(inp["hold"][:, None], torch.ones_like(w), w)
        w_used = w if cfg.grad_through_w else w.detach()
        log_pi = dist.mixture_log_prob(w_used, dist.log_prob(fb, a), dist.log_prob(ff, a))
        if cfg.composition == "sum":
            log_sum = dist.log_prob(fb, inp["a_fb"]) + dist.log_prob(ff, inp["a_ff"])
            log_pi = torch.where(branch[:, None] == 2, log_sum, log_pi)
        a_fb = fb.loc + fb.scale * inp["y_fb"]
        a_ff = ff.loc + ff.scale * inp["y_ff"]
        b3 = branch[:, None, None]
        a_graph = torch.where(b3 == 2, a_fb + a_ff, torch.where(b3 == 0, a_fb, a_ff))
        a_cut = graph_cut(a_graph, cfg.eta)
        hs_feat = inp["hs_feat"]
        q = parts.student_t("encoder", torch.cat([s, hs_feat], dim=-1))
        p = parts.student_t("prior", hs_feat)
        z = q.loc + q.scale * dist.standard_t_from(q.df, *inp["z_draws"])
        kl_z = (dist.log_prob(q, z) - dist.log_prob(p, z)).mean(1, keepdim=True)
        z_next = parts.dynamics(z, a_cut.expand(n, k, act_size))
        nll_obs = -dist.log_prob(parts.student_t("decoder", z_next), s1).mean(1, keepdim=True)
        if beta_a:
            a_s = fb.loc + fb.scale * dist.standard_t_from(fb.df, *inp["a_draws"])
            reg_a = -dist.log_prob(ff, a_s).mean(1, keepdim=True)
        else:
            reg_a = torch.zeros(n, 1)
        loss_model = model_loss(nll_obs, kl_z, reg_a, w_used, cfg.beta_z, beta_a)
        loss_traj = traj_loss(coef, loss_model, log_pi)
        loss_value = value_loss_fn(coef, v, delta, cfg.value_loss)
        loss_all = loss_traj + loss_value + tau * loss_model
        aux = {"w": w, "d": d, "h_fb": h_fb, "h_ff": h_ff, "delta": delta, "coef": coef,
               "value": v, "loss_value": loss_value, "loss_model": loss_model,
               "loss_traj": loss_traj, "loss_all": loss_all, "nll_obs": nll_obs, "kl_z": kl_z,
               "reg_a": reg_a, "log_pi": log_pi, "values": values,
               **{f"{name}_all_{key}": getattr(d_all, key) for name, d_all in
                  (("fb", fb_all), ("ff", ff_all)) for key in ("df", "loc", "scale")}}  # fmt: skip
        aux = {key: val.detach() for key, val in aux.items()}
        # the layers' inputs in the layout's order (fffb.tail.run's)
        aux["inputs"] = tail.pack([parts.inputs[key] for key in names if key in probes])
        return ((v + log_pi).sum(), loss_model.sum()), aux

    primals = {**others, **probes}
    (_, _), vjp, out = torch.func.vjp(losses, *primals.values(), has_aux=True)
    one, zero = torch.ones(()), torch.zeros(())
    # grad (V + ln pi) and grad L_model, each row its seed's (a weight's: its layer output's)
    grads = [_rows(vjp(cotangent), primals) for cotangent in ((one, zero), (zero, one))]
    out["g_pg"], out["g_model"] = (tail.pack([g[name] for name in names]) for g in grads)
    fb_all, ff_all = (
        dist.student_t(*(out.pop(f"{name}_all_{key}") for key in ("df", "loc", "scale")))
        for name in ("fb", "ff")
    )
    fb, ff = column(fb_all, 0), column(ff_all, 0)
    v, coef, delta = out["value"], out["coef"], out["delta"]

    # the traces' divergence (fffb.traces): how far the last update moved the outputs at s;
    # then each seed's coefficients of the tail (fffb.tail: the traces, the step's gradient,
    # td-AmsProp and the t-soft target, run after the program)
    div = torch.zeros(n, 1)
    decay = torch.ones(n, dtype=torch.float64)
    coef64 = coef[:, 0].double()
    tau64 = inp["tau64"]
    if cfg.traces:
        base = inp["base"]
        w_d = out["w"]
        full = (w_d * dist.kl_approx(fb, dist.student_t(base["fb_df"], base["fb_loc"],
                                                         base["fb_scale"]))
                + (1.0 - w_d) * dist.kl_approx(ff, dist.student_t(base["ff_df"], base["ff_loc"],
                                                                   base["ff_scale"]))
                + 0.5 * (v - base["v"]).square())  # fmt: skip
        div = torch.where(inp["same"][:, None], full, 0.0)
        divergence = st["divergence"] + div[:, 0].double().clamp_min(0.0)
        decay = torch.exp(-cfg.kappa * divergence)
        st["divergence"].copy_(divergence * decay)
        coef_value = delta[:, 0].double() if cfg.value_loss == "mse" else coef64
        # e1 <- e1 c1 + g, e2 <- max(e2 c2 sign(e1), |e1|) sign(e1) (g = grad (V + ln pi), minus
        # grad L_model where the model term is traced); grad = model_weight grad L_model - c e2
        # (+ (c - c_value) e2 on the value tensors)
        out["c1"] = (cfg.gamma * cfg.lambda_max1 * decay).float()
        out["c2"] = (cfg.gamma * cfg.lambda_max2 * decay).float()
        out["a_model"] = (tau64 if cfg.trace_model else coef64 + tau64).float()
        out["a_src"] = (-coef64).float()
        out["a_fix"] = (coef64 - coef_value).float()
    else:
        # grad L_all = -c grad(V + ln pi) + (c + tau) grad L_model (eq. 32; "mse": -delta grad V,
        # the value tensors' (c - delta) grad V added)
        c = coef[:, 0]
        out["c1"] = out["c2"] = torch.zeros(n)
        out["a_src"], out["a_model"], out["a_fix"] = -c, c + inp["tau"][:, 0], c - delta[:, 0]

    out["decay"], out["div"] = decay, div
    out["v_next"] = v_next
    for key in ("df", "loc", "scale"):
        out[f"fb_{key}"] = getattr(fb_all, key)[:, 1:]
        out[f"ff_{key}"] = getattr(ff_all, key)[:, 1:]
        out[f"fb0_{key}"] = getattr(fb, key)
        out[f"ff0_{key}"] = getattr(ff, key)
    out["values"] = out["values"][:, 1:]
    return out


_PROGRAMS: dict[tuple, object] = {}


def _key(core) -> tuple:
    """The configuration and sizes a program of ``core`` is compiled for, worked out once per
    core and configuration (the configuration's JSON took ~0.5 ms, twice a step)."""
    known = core.__dict__.get("_program_key")
    if known is None or known[0] is not core.cfg:
        key = (json.dumps(core.cfg.to_dict(), sort_keys=True), core.obs_size, core.act_size)
        known = core._program_key = (core.cfg, key)
    return known[1]


def _compiled(cache: dict, core, fn, options: dict | None = None):
    """``fn(core, st, inp)`` compiled for ``core``'s configuration and sizes, kept in ``cache``,
    with inductor's ``options`` and its C++ wrapper. ``fn`` reads only constants of the core
    (configuration, layout, the t-soft and optimizer constants), all fixed by these, so every
    core of the same key shares one program (and its compiled code: a group that splits or
    shrinks does not compile again).

    The C++ wrapper: the kernels are the same, but the code that allocates the program's
    temporaries, makes its views of the flat buffers and calls its kernels is C++ instead of
    Python (at one seed it was ~1.9 ms of a step's host work under cProfile; README, "How long
    it takes here")."""
    key = _key(core)
    if key not in cache:
        heap.keep_freed_memory()  # its temporaries are allocated at every call (fffb.heap)

        def program(st: dict, inp: dict) -> dict:
            return fn(core, st, inp)

        # a code object of its own: dynamo keeps the compiled entries of every function of one
        # code object together, at most torch._dynamo.config.recompile_limit (8) of them, and
        # with fullgraph the next fails; here each program's entry is alone on its code object,
        # so a process can compile any number of configurations (and its profile names it)
        program.__code__ = program.__code__.replace(co_name=f"{fn.__name__}_{len(cache)}")
        cache[key] = torch.compile(
            program, fullgraph=True, options={"cpp_wrapper": True, **(options or {})}
        )
    return cache[key]


def _program(core):
    """The compiled :func:`_update` for ``core`` (:func:`_compiled`)."""
    return _compiled(_PROGRAMS, core, _update)


def _heads(core, st: dict, inp: dict) -> dict:
    """pi_FB at s, pi_FF at the action reservoir's features and q at s and the observation
    reservoir's, at the parameters ``st["flat"]`` (what ``act`` and the update's draws need)."""
    h = _Heads(core, _split(st["flat"], core))
    s = inp["s"]
    dists = {"fb": h.student_t("fb", s), "ff": h.student_t("ff", inp["ha_feat"]),
             "q": h.student_t("encoder", torch.cat([s, inp["hs_feat"]], dim=-1))}  # fmt: skip
    return {f"{name}_{key}": getattr(d, key) for name, d in dists.items()
            for key in ("df", "loc", "scale")}  # fmt: skip


_HEADS: dict[tuple, object] = {}


def heads(core, s: torch.Tensor, ha_feat: torch.Tensor, hs_feat: torch.Tensor) -> tuple:
    """(pi_FB at s, pi_FF at ``ha_feat``, q at s and ``hs_feat``) of every seed, computed by a
    small compiled program of the heads (:func:`_heads`, :func:`_compiled`; run as
    :func:`_run` runs the update, a lone seed as two rows, so a seed's numbers do not depend
    on its batch)."""
    # scalar code: vectorised, inductor ran the heads' elementwise functions (softplus) over the
    # seed dimension in vector lanes at 8 seeds and in scalar code at 1-3, whose exp and log
    # round differently, so a seed's numbers depended on its group's size
    program = _compiled(_HEADS, core, _heads, {"cpp.simdlen": 1})
    with torch.no_grad():
        if core.n == 1 and _second_row(core.flat) is None:
            _two_row_storage(core)
        out = _run(program, {"flat": core.flat}, {"s": s, "ha_feat": ha_feat, "hs_feat": hs_feat})
    return tuple(dist.student_t(*(out[f"{name}_{key}"] for key in ("df", "loc", "scale")))
                 for name in ("fb", "ff", "q"))  # fmt: skip


class CompiledStep:
    """``BatchedFFFB._observe`` through the compiled program (see the module docstring): builds
    the program's inputs from the core's state, runs it, and finishes the step as the eager
    code does (target, temperature, the state for the next step's traces, metrics)."""

    def __init__(self, core) -> None:
        self.core = core
        self._tail_rows_of: dict[tuple, tuple] = {}  # the inputs' row counts -> _tail_rows

    def _tail_rows(self, s, s1, inp) -> tuple:
        """Each parameter tensor's batch of rows in :func:`fffb.tail.run`'s packed gradients
        (a linear layer's weight: its layer's; 0: the tensor's own gradient)."""
        key = (s.shape[1], s1.shape[1], inp["ha_feat"].shape[1], inp["hs_feat"].shape[1])
        if key not in self._tail_rows_of:
            rows = _probe_rows(self.core, s, s1, inp)
            self._tail_rows_of[key] = tuple(rows.get(name, 0) for name in self.core.param_names)
        return self._tail_rows_of[key]

    def _state(self) -> dict[str, torch.Tensor]:
        c = self.core
        return {"flat": c.flat, "flat_target": c.flat_target, "exp_avg": c.optimizer.exp_avg,
                "exp_avg_sq": c.optimizer.exp_avg_sq,
                "max_exp_avg_sq": c.optimizer.max_exp_avg_sq, "w_t": c.optimizer.w_t,
                "e1": c.traces.e1, "e2": c.traces.e2, "divergence": c.traces.divergence,
                "sigma2": c.target.sigma2, "weight_sum": c.target.weight_sum}  # fmt: skip

    def __call__(self, s, s1, reward, terminated, truncated):
        from fffb.method import METRICS

        core, cfg, last, n = self.core, self.core.cfg, self.core.last, self.core.n
        rows = range(n)
        tau64 = core.temperature.value
        opt = core.optimizer
        opt.step_count += 1
        bc1 = 1.0 - invariant.scalar_pow(cfg.betas[0], opt.step_count)
        bc2 = 1.0 - invariant.scalar_pow(cfg.betas[1], opt.step_count)
        parts = core.parts
        with torch.no_grad():
            hs_feat = parts.features(last["hs"])
            z_draws = draw_t(core.q_at(s, last["hs"]), cfg.mc_samples, core.gens, rows)
            inp = {"s": s, "s1": s1, "reward": reward, "terminated": terminated,
                   "tau": tau64.float()[:, None], "tau64": tau64, "a": last["a"],
                   "branch": last["branch"], "y_fb": last["y_fb"], "y_ff": last["y_ff"],
                   "a_fb": last["a_fb"], "a_ff": last["a_ff"], "hs_feat": hs_feat,
                   "ha_feat": parts.features(torch.cat([last["ha"], core.ha], dim=1)),
                   "z_draws": z_draws,
                   "bc2_sqrt": bc2.sqrt().float()[:, None],
                   "step_size": (-cfg.lr / bc1).float()[:, None],
                   "hold": core.episodes_done < cfg.fb_first_episodes,
                   "same": core.has_base & (core.base["s"] == s).flatten(1).all(1),
                   "base": dict(core.base)}  # fmt: skip
            if cfg.regularizer and cfg.beta_a:
                inp["a_draws"] = draw_t(core.fb_at(s), cfg.mc_samples, core.gens, rows)
        # the seeds whose diagnostics step this is: their terms' gradients, measured by the eager
        # code at the parameters and draws the program is about to use (a measurement only: the
        # update of every seed is the program's, so a seed's numbers do not depend on where the
        # other seeds of its group are in their own count of steps)
        due = core.steps_done % DIAGNOSE_EVERY == 0
        term_grads = None
        if bool(due.any()):
            draws = {"z": z_draws, "a": inp.get("a_draws")}
            term_grads = core._term_gradients(core._losses(s, s1, reward, terminated, rows, draws))
        with torch.no_grad():
            if n == 1:
                _two_row_storage(core)
            st = self._state()
            out = _run(_program(core), st, inp)
            coefficients = {key: out.pop(key) for key in ("c1", "c2", "a_src", "a_model", "a_fix")}
            tail.run(core, st, out.pop("g_pg"), out.pop("g_model"), coefficients,
                     inp["bc2_sqrt"], inp["step_size"], self._tail_rows(s, s1, inp),
                     out.pop("inputs"))  # fmt: skip
        core.temperature.update(out["delta"][:, 0])
        core.base = {"s": s1, "v": out["values"],
                     **{f"fb_{k}": out[f"fb_{k}"] for k in ("df", "loc", "scale")},
                     **{f"ff_{k}": out[f"ff_{k}"] for k in ("df", "loc", "scale")}}  # fmt: skip
        core.has_base.fill_(True)
        core.has_last.fill_(False)
        fb = dist.student_t(out["fb0_df"], out["fb0_loc"], out["fb0_scale"])
        ff = dist.student_t(out["ff0_df"], out["ff0_loc"], out["ff0_scale"])
        diagnostics = core._diagnostics(
            fb, ff, out["coef"], tau64, reward, out["value"], out["v_next"], terminated,
            truncated, due, term_grads,
        )  # fmt: skip
        ended = terminated | torch.as_tensor(truncated)
        core.episodes_done += ended.to(torch.int64)
        out["tau"] = tau64.float()[:, None]
        out["decay"] = out["decay"].float()
        table = torch.cat([out[k].reshape(n, 1).float() for k in (
            "w", "d", "h_fb", "h_ff", "delta", "coef", "tau", "value", "loss_value",
            "loss_model", "loss_traj", "loss_all", "nll_obs", "kl_z", "reg_a", "log_pi",
            "decay", "div")], dim=1).double().numpy()  # fmt: skip
        return {**{name: table[:, j] for j, name in enumerate(METRICS)}, **diagnostics}


def _tensors(tree):
    """The tensors of a program's argument ``tree`` (dicts, tuples and lists of tensors and
    other values: a direct walk, a fraction of pytree's cost)."""
    for v in tree.values() if isinstance(tree, dict) else tree:
        if isinstance(v, dict | tuple | list):
            yield from _tensors(v)
        elif isinstance(v, torch.Tensor):
            yield v


def _mark_dynamic(*trees) -> None:
    for t in _tensors(trees):
        if t.dim() >= 1:
            torch._dynamo.maybe_mark_dynamic(t, 0)


def _padded(v):
    """``v`` (a tensor, or dicts, tuples and lists of them) with each one-row tensor repeated
    as two rows (copies)."""
    if isinstance(v, dict):
        return {k: _padded(x) for k, x in v.items()}
    if isinstance(v, tuple | list):
        return type(v)(_padded(x) for x in v)
    if isinstance(v, torch.Tensor) and v.dim() >= 1 and v.shape[0] == 1:
        return v.expand(2, *v.shape[1:]).clone()
    return v


def _second_row(t: torch.Tensor) -> torch.Tensor | None:
    """The two-row tensor whose row 0 ``t`` [1, ...] is (:func:`_two_row_storage`), else None."""
    base = t._base
    if (base is None or base.shape[0] != 2 or base.shape[1:] != t.shape[1:]
            or base.data_ptr() != t.data_ptr() or not base.is_contiguous()):  # fmt: skip
        return None
    return base


def _two_row_storage(core) -> None:
    """A lone seed's learning state (what the program reads and writes) as row 0 of two-row
    tensors, so the program runs on the two rows without copying them in and out at each step
    (:func:`_run`); their second row is a scratch seed (a copy of the first when made, then
    computed by the program from the first seed's inputs; :mod:`fffb.tail` updates the first
    row alone), which nothing reads. Done again whenever the state
    was replaced (a group that shrank to one seed)."""
    if all(_second_row(t) is not None for t in CompiledStep(core)._state().values()):
        return

    def two_rows(t: torch.Tensor) -> torch.Tensor:
        both = torch.empty((2, *t.shape[1:]), dtype=t.dtype, device=t.device)
        both.copy_(t.expand_as(both))
        return both[:1]

    core.replace_learning_state(two_rows)


def _run(program, st: dict, inp: dict) -> dict:
    """``program(st, inp)``; a one-seed batch runs as two rows (the kernel every larger batch
    takes: :func:`fffb.fused._two_rows`), its state those of :func:`_two_row_storage`, its
    inputs the seed's repeated."""
    if next(iter(st.values())).shape[0] != 1:
        _mark_dynamic(st, inp)
        return program(st, inp)
    st2 = {k: _second_row(v) for k, v in st.items()}
    if any(v is None for v in st2.values()):
        raise RuntimeError("a lone seed's state must be in two-row storage (_two_row_storage)")
    inp2 = _padded(inp)
    _mark_dynamic(st2, inp2)
    out = program(st2, inp2)
    return {k: tuple(x[:1] for x in v) if isinstance(v, tuple) else v[:1] for k, v in out.items()}
