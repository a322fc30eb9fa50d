"""The FB/FF method (Kobayashi & Yoshizawa): :class:`BatchedFFFB` and :class:`FFFBAgent`.

:class:`BatchedFFFB` runs N independent seeds of the method at once: parameters, optimizer state,
traces, target network and recurrent (ESN) states carry a leading seed dimension N, each part is
one bmm per layer for all seeds, and one backward of the sum over seeds of each seed's loss puts
each seed's gradient in its own row (seeds share no parameter). Each seed draws its noise from
its own generator, derived from its seed, with the shapes and in the order of a single-seed run,
so a seed gives the same trajectory alone (N = 1) or beside others. :class:`FFFBAgent` (the
:class:`fffb.Agent` used by the registry and the trainer) is the N = 1 case.

Read ``BatchedFFFB.observe`` top to bottom: it follows one online step through the paper's
equations in order (eq. 1 TD error -> eq. 28 mixture ratio -> eq. 13 ln pi -> eq. 29 graph cut ->
eq. 23 model loss -> eq. 24/31/32 losses -> traces, td-AmsProp, t-soft target).
"""

from __future__ import annotations

import copy
import math
import warnings
from types import SimpleNamespace
from typing import Any

import numpy as np
import torch
from torch import nn

from fffb import distributions as dist
from fffb import invariant
from fffb.agent import Agent, action_bounds, squash_action
from fffb.config import FFFBConfig
from fffb.losses import BatchedTemperature, coefficient, graph_cut, model_loss, traj_loss
from fffb.losses import value_loss as value_loss_fn
from fffb.networks import (
    FFFBNetworks,
    StudentTHead,
    batched_esn_step,
    batched_linear,
    batched_mlp,
)
from fffb.optim import BatchedTDAmsProp, SegmentLayout, TLaPropAdapter
from fffb.traces import BatchedTraces, BatchedTSoft

__all__ = [
    "BatchedFFFB",
    "BatchedParts",
    "FFFBAgent",
    "FlatRow",
    "OneSeedAgent",
    "ParamList",
    "SeedGroup",
    "column",
    "draw_t",
    "flat_views",
]


def _backward(loss: torch.Tensor, retain_graph: bool = False) -> None:
    """``loss.backward()`` into the flat gradient buffer. Each seed's gradient view is a strided
    slice of the flat [N, P] buffer by design, so autograd's warning that grad and param do not
    obey the gradient layout is silenced here, for this call only."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="grad and param do not obey the gradient layout")
        loss.backward(retain_graph=retain_graph)


METRICS = (
    "w", "d", "H_fb", "H_ff", "delta", "coef", "tau", "value", "loss_value", "loss_model",
    "loss_traj", "loss_all", "nll_obs", "kl_z", "reg_a", "log_pi", "trace_decay", "divergence",
)  # fmt: skip

#: Diagnostics of every step (cheap): ``coef_pos`` 1 where c(delta) > 0 (its episode mean is the
#: fraction of steps that pull ln pi up); the mean scale and degrees of freedom of each head.
DIAGNOSTICS = ("coef_pos", "scale_fb", "scale_ff", "dof_fb", "dof_ff")

#: Diagnostics measured on some steps only, NaN on the others (the trainers average the measured
#: ones): ``value_bias`` on each episode's last step, the mean over the episode of V(s_t) - G_t
#: (G_t the discounted return-to-go of the scaled rewards, bootstrapped with V_target at a
#: truncation); the gradient norms every ``DIAGNOSE_EVERY``-th step of a seed, each term of eq. 32
#: with its weight, before any trace: ``g_pg_*`` |c(delta)| |grad ln pi|, ``g_reg_*`` (c + tau)
#: |grad beta_a w^2 H(FB||FF)|, ``g_eta_*`` (c + tau) |grad L_model - the regularizer's part| (the
#: eta path, eq. 29), on the FB (``_fb``) and FF (``_ff``) head's parameters; ``g_model`` (c + tau)
#: |grad L_model| on the model's (encoder, prior, dynamics, decoder); ``g_step_*`` the
#: policy-gradient part of the update actually applied, |c(delta)| |e2| with traces (the trace's
#: share on that head), = ``g_pg_*`` without.
SAMPLED = (
    "value_bias", "g_pg_fb", "g_pg_ff", "g_reg_fb", "g_reg_ff", "g_eta_fb", "g_eta_ff", "g_model",
    "g_step_fb", "g_step_ff",
)  # fmt: skip

#: a seed's gradient norms are measured on its updates 0, k, 2k, ... (three extra partial backward
#: passes each time; at k = 10 they cost ~10% of a 10-seed fused step on a 2-core Xeon, so 20)
DIAGNOSE_EVERY = 20


FB, FF, SUM = 0, 1, 2  # the branch that produced an action (per seed)
_BRANCH = {"fb": FB, "ff": FF}

#: The act modes. The composed policy samples the mixture (eq. 13) when stochastic; the paper
#: makes it deterministic for evaluation without saying what that means for a mixture (OPEN), so
#: three readings are modes of their own: ``composed`` the location of the component w favours
#: at each step (w >= 0.5: pi_FB), so it may switch component step by step; ``composed-held``
#: the component w favours at the episode's first step, held for the episode; ``composed-mode``
#: the mixture's mode between the two locations: the one where w pi_FB + (1 - w) pi_FF is
#: higher (the exact mode of a bimodal mixture lies near one of them when they are apart). All
#: three sample alike when stochastic; training always samples.
COMPOSED = ("composed", "composed-held", "composed-mode")
MODES = ("composed", "fb", "ff", "composed-held", "composed-mode")


def _seed_generators(seed: int) -> tuple[torch.Generator, torch.Generator, np.random.SeedSequence]:
    """(init generator, sampling generator, sampling seed sequence) of one seed."""
    init_seq, sample_seq = np.random.SeedSequence(seed).spawn(2)
    init_gen = torch.Generator().manual_seed(int(init_seq.generate_state(1, np.uint64)[0]))
    gen = torch.Generator().manual_seed(int(sample_seq.generate_state(1, np.uint64)[0]))
    return init_gen, gen, sample_seq


#: the MLP parts of :class:`FFFBNetworks`, each an MLP body and a linear head
PARTS = ("value", "fb", "ff", "encoder", "prior", "dynamics", "decoder")


class BatchedParts:
    """Batched forward passes of the parts of Fig. 4 over parameter views [N, ...], named as in
    :class:`FFFBNetworks` (``views``: parameters, ``buffers``: reservoirs; empty for parts
    that only compute the heads). ``names``: the template's MLP parts (children with an MLP
    ``body`` and a linear ``head``, as ``ValueNet`` and ``StudentTHead``), for another bundle of
    them (the baselines')."""

    def __init__(self, template: nn.Module, views, buffers, cfg, names=PARTS) -> None:
        self.views, self.buffers, self.cfg = views, buffers, cfg
        self.template = template
        depth = len(cfg.hidden_sizes)

        def mlp(prefix: str):
            out = []
            for k in range(depth):
                lin, ln = f"{prefix}.{3 * k}", f"{prefix}.{3 * k + 1}"
                out.append((views[f"{lin}.weight"], views[f"{lin}.bias"],
                            views.get(f"{ln}.weight"), views.get(f"{ln}.bias")))  # fmt: skip
            return out

        self.mlps = {name: mlp(f"{name}.body.body") for name in names}
        self.heads = {name: (views[f"{name}.head.weight"], views[f"{name}.head.bias"])
                      for name in self.mlps}  # fmt: skip
        self.esn = {
            name: [(buffers[f"{name}.w_in{i}"], buffers[f"{name}.w{i}"], buffers[f"{name}.b{i}"])
                   for i in range(cfg.esn_layers)]
            for name in ("esn_s", "esn_a")
        } if buffers else {}  # fmt: skip

    def _head(self, name: str, x: torch.Tensor) -> torch.Tensor:
        return batched_linear(batched_mlp(x, self.mlps[name]), *self.heads[name])

    def value(self, s: torch.Tensor) -> torch.Tensor:
        return self._head("value", s).squeeze(-1)

    def student_t(self, name: str, x: torch.Tensor):
        module: StudentTHead = getattr(self.template, name)
        out = self._head(name, x)
        n = module.out_size
        loc = out[..., :n]
        scale = invariant.softplus(out[..., n : 2 * n]) + module.scale_min
        if module.learn_dof:
            df = invariant.softplus(out[..., 2 * n :]) + module.dof_min
        else:
            df = module.fixed_dof.expand((*loc.shape[:-1], 1))
        return dist.student_t(df, loc, scale)

    def dynamics(self, z: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return self._head("dynamics", torch.cat([z, a], dim=-1))

    def esn_step(self, name: str, state: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        cfg = self.cfg
        return batched_esn_step(state, u, self.esn[name], cfg.esn_units, cfg.esn_leak_rate)

    def features(self, state: torch.Tensor) -> torch.Tensor:
        return state if self.cfg.esn_readout == "concat" else state[..., -self.cfg.esn_units :]


def flat_views(buffer: torch.Tensor, names, shapes) -> dict[str, torch.Tensor]:
    """name -> [N, *shape] view of consecutive columns of ``buffer`` [N, P]."""
    out, offset = {}, 0
    for name, shape in zip(names, shapes, strict=True):
        n = math.prod(shape)
        out[name] = buffer[:, offset : offset + n].view(buffer.shape[0], *shape)
        offset += n
    return out


class SeedGroup:
    """What every seed-batched learner shares (:class:`BatchedFFFB`; the baselines'
    ``baselines.batched.BatchedOnline``): N independent seeds of one online learner whose
    parameters are the rows of a flat [N, P] buffer (each seed's networks built from its own
    generator, V's parameters first, as the t-soft target's source), with td-AmsProp, the
    adaptive traces and V's t-soft target on those rows, and every other per-seed tensor with a
    leading dimension N. Here: construction (:meth:`_init_group`), episode starts' reseeding,
    waiting seeds in ``observe``, and the group's state: state dicts whole and per seed,
    ``subset`` / ``assign`` / ``select``, policy states, finiteness.

    A subclass sets ``modes`` and ``part_names`` (the networks' parts, :class:`BatchedParts`)
    and implements ``_row_tensors`` (its own per-seed state tensors, by name; live references),
    ``_select_rows`` (keep rows ``idx`` of them), ``_observe`` and ``act``; ``_init_buffers`` /
    ``_part_buffers`` / ``_policy_tensors`` / ``learners`` where it has more
    (:class:`BatchedFFFB`'s reservoirs and temperature).
    """

    modes: tuple[str, ...] = ("composed",)
    #: (state-dict prefix, attribute) of the objects whose ``STATE`` tensors are per-seed state
    learners: tuple[tuple[str, str], ...] = (("opt", "optimizer"), ("target", "target"),
                                             ("traces", "traces"))  # fmt: skip

    def _init_group(self, observation_size: int, action_low: np.ndarray, action_high: np.ndarray,
                    seeds: list[int], cfg, networks, *, keep_modules: bool, fused: bool,
                    device: torch.device | str) -> None:  # fmt: skip
        """Build the group: ``networks(init_gen)`` is one seed's networks (an nn.Module whose
        first child is ``value``), built on the CPU from that seed's initialisation generator
        (the global RNG untouched), so a seed starts alike in any group and on any device."""
        self.cfg = cfg
        # where the learner's tensors live (``device``); the initial values, every seed's
        # generator and its draws stay on the CPU, so a seed starts and samples alike anywhere
        self.device = dev = torch.device(device)
        if dev.type != "cpu" and cfg.optimizer == "tlaprop":
            raise ValueError("optimizer='tlaprop' (the reference) runs on the CPU only")
        self.fused = fused  # fffb.fused kernels for the big element-wise passes (a speed option)
        self.action_low, self.action_high, self.action_dtype = action_bounds(
            action_low, action_high
        )
        self.obs_size, self.act_size = int(observation_size), self.action_low.size
        self.seeds = [int(s) for s in seeds]
        self.n = n = len(self.seeds)
        if n < 1:
            raise ValueError(f"{type(self).__name__} needs at least one seed")
        modules, self.gens, self._sample_seqs = [], [], []
        for seed in self.seeds:
            init_gen, gen, sample_seq = _seed_generators(seed)
            with torch.random.fork_rng(devices=[]), torch.device("cpu"):
                modules.append(networks(init_gen))
            self.gens.append(gen)
            self._sample_seqs.append(sample_seq)
        self._template = template = modules[0]
        named = list(template.named_parameters())
        self.param_names = [k for k, _ in named]
        self.param_shapes = [tuple(p.shape) for _, p in named]
        self.n_value_tensors = len(list(template.value.parameters()))
        if not self.param_names[0].startswith("value."):
            raise RuntimeError("the value net must be the first child of the networks")
        self.layout = SegmentLayout([p.numel() for _, p in named])
        self.value_layout = SegmentLayout(self.layout.numels[: self.n_value_tensors])
        self.n_value = self.value_layout.numel
        self.flat = torch.stack([torch.cat([p.detach().reshape(-1) for p in m.parameters()])
                                 for m in modules]).to(dev)  # fmt: skip  # [N, P]
        self.grad = torch.zeros_like(self.flat)
        self.flat_target = self.flat[:, : self.n_value].clone()  # t-soft target of V
        self._init_buffers(modules)
        self.modules = modules if keep_modules else None
        self._bind()
        if cfg.optimizer == "tlaprop":
            if n != 1 or not keep_modules:
                raise ValueError("optimizer='tlaprop' (the reference) runs one seed at a time")
            self._bind_modules(0)
            self.optimizer = TLaPropAdapter(
                ParamList(list(modules[0].parameters())), lr=cfg.lr, k_dof=cfg.k_dof,
                betas=cfg.betas, eps=cfg.eps, amsgrad=cfg.amsgrad,
            )  # fmt: skip
        else:
            self.optimizer = BatchedTDAmsProp(
                self.flat, self.grad, self.layout, lr=cfg.lr, k_dof=cfg.k_dof, betas=cfg.betas,
                eps=cfg.eps, amsgrad=cfg.amsgrad, fused=fused,
            )  # fmt: skip
        self.target = BatchedTSoft(self.flat[:, : self.n_value], self.flat_target,
                                   self.value_layout, cfg.target_tau, cfg.target_nu)  # fmt: skip
        self.traces = BatchedTraces(n, self.layout.numel, cfg.gamma, cfg.lambda_max1,
                                    cfg.lambda_max2, cfg.kappa, dev)  # fmt: skip

    # ------------------------------------------------------------------ subclass parts
    def _init_buffers(self, modules: list[nn.Module]) -> None:
        """The networks' per-seed buffers (before the first :meth:`_bind`); none here."""

    def _part_buffers(self) -> dict[str, torch.Tensor]:
        """The per-seed buffers the batched parts read (by module buffer name); none here."""
        return {}

    def _row_tensors(self) -> dict[str, torch.Tensor]:
        raise NotImplementedError

    def _select_rows(self, idx: torch.Tensor) -> None:
        raise NotImplementedError

    def _policy_tensors(self, i: int) -> dict[str, torch.Tensor]:
        """Seed i's acting state, by name (live references): its parameters (V's are kept too,
        a few kB)."""
        return {"flat": self.flat[i]}

    def _optional_state(self, name: str) -> bool:
        """Whether a state may lack tensor ``name`` (then loaded as 0); none here."""
        return False

    # ------------------------------------------------------------------ buffers and views
    def _bind(self) -> None:
        """(Re)build the parameter views of the flat buffers and the batched parts (of
        ``part_names``; ``target_parts``: with V's target parameters)."""
        params = flat_views(self.flat, self.param_names, self.param_shapes)
        grads = flat_views(self.grad, self.param_names, self.param_shapes)
        self.params = {}
        for name, view in params.items():
            leaf = nn.Parameter(view)  # shares the flat storage
            leaf.grad = grads[name]
            self.params[name] = leaf
        k = self.n_value_tensors
        target = flat_views(self.flat_target, self.param_names[:k], self.param_shapes[:k])
        buffers = self._part_buffers()
        self.parts = BatchedParts(self._template, self.params, buffers, self.cfg, self.part_names)
        self.target_parts = BatchedParts(self._template, {**self.params, **target}, buffers,
                                         self.cfg, self.part_names)  # fmt: skip

    def _scratch_grad(self) -> torch.Tensor:
        """A scratch [N, P] buffer beside ``grad`` (rebuilt when the batch's buffers change)."""
        key = (self.grad.data_ptr(), self.grad.shape)
        if getattr(self, "_scratch_key", None) != key:
            self._scratch = torch.empty_like(self.grad)
            self._scratch_key = key
        return self._scratch

    def _bind_modules(self, i: int) -> None:
        """Make seed i's nn.Module copy (kept for N = 1) view row i of the flat buffers."""
        offset = 0
        for p, shape in zip(self.modules[i].parameters(), self.param_shapes, strict=True):
            size = math.prod(shape)
            p.data = self.flat[i, offset : offset + size].view(shape)
            p.grad = self.grad[i, offset : offset + size].view(shape)
            offset += size

    def _state_tensors(self) -> dict[str, torch.Tensor]:
        """Every per-seed state tensor (leading dimension N), by name; live references."""
        out = {"flat": self.flat, "flat_target": self.flat_target, **self._row_tensors()}
        for prefix, name in self.learners:
            obj = getattr(self, name)
            for k in getattr(obj, "STATE", ()):
                out[f"{prefix}.{k}"] = getattr(obj, k)
        return out

    # ------------------------------------------------------------------ inputs
    def check_mode(self, mode: str) -> None:
        if mode not in self.modes:
            raise ValueError(
                f"{type(self).__name__} does not support mode {mode!r}; valid modes: {self.modes}"
            )

    def _index(self, rows) -> torch.Tensor:
        """Row indices as an int64 tensor on the learner's device."""
        return torch.as_tensor(np.asarray(rows, dtype=np.int64).reshape(-1), device=self.device)

    def _tensor(self, x, dtype, shape) -> torch.Tensor:
        """An array from the envs (obs, rewards, flags) as a tensor on the learner's device."""
        return torch.as_tensor(np.asarray(x, dtype=dtype).reshape(shape), device=self.device)

    def _obs(self, obs) -> torch.Tensor:
        return self._tensor(obs, np.float32, (self.n, 1, self.obs_size))

    def _live(self, live) -> torch.Tensor | None:
        """None when every seed is live, else the boolean mask [N]."""
        if live is None:
            return None
        live = self._tensor(live, bool, self.n)
        return None if bool(live.all()) else live

    def _episode_rows(self, index, seed: int | None):
        """The rows an episode starts for (``index``, all by default), as an index of the
        per-seed tensors; an episode ``seed`` reseeds their generators, so this episode's draws
        are reproducible alone."""
        rows = range(self.n) if index is None else np.atleast_1d(index).tolist()
        if seed is not None:
            for i in rows:
                seq = np.random.SeedSequence(self._sample_seqs[i].entropy, spawn_key=(1, int(seed)))
                self.gens[i].manual_seed(int(seq.generate_state(1, np.uint64)[0]))
        return slice(None) if index is None else self._index(rows)

    # ------------------------------------------------------------------ learning
    def observe(self, obs, action, reward, next_obs, terminated, truncated, live=None):
        """One online update of every live seed; metrics name -> float64 array [N] (rows of
        seeds that wait are computed but their state is left unchanged)."""
        mask = self._live(live)
        need = self.has_last if mask is None else self.has_last[mask]
        if not bool(need.all()):
            raise RuntimeError("observe() needs the act() of the same step first")
        saved = None
        if mask is not None:  # keep the waiting seeds' rows, put them back after the update
            dead = (~mask).nonzero().flatten()
            saved = {k: v[dead].clone() for k, v in self._state_tensors().items()}
        try:
            return self._observe(obs, reward, next_obs, terminated, truncated, mask)
        finally:
            if saved is not None:
                tensors = self._state_tensors()
                for k, v in saved.items():
                    tensors[k][dead] = v

    def _observe(self, obs, reward, next_obs, terminated, truncated, mask):
        raise NotImplementedError

    def _gather(self, parts, out: torch.Tensor) -> torch.Tensor:
        """Copy the per-tensor gradients ``parts`` of one ``autograd.grad`` call over the
        parameters (``None``: unused, zero) into ``out`` [N, P] (``grad``, or
        :meth:`_scratch_grad`) in the flat layout, and return ``out``."""
        key = (out.data_ptr(), out.shape)
        cache = self.__dict__.setdefault("_gather_views", {})
        if key not in cache:
            if len(cache) >= 2:  # grad and the scratch buffer of the current batch
                cache.clear()
            cache[key] = list(flat_views(out, self.param_names, self.param_shapes).values())
        for view, part in zip(cache[key], parts, strict=True):
            view.zero_() if part is None else view.copy_(part)
        return out

    # ------------------------------------------------------------------ state
    def is_finite(self, rows=None) -> np.ndarray:
        """Per seed (of ``rows``, default all): False when any floating state tensor of that seed
        holds NaN or Inf."""
        idx = self._index(range(self.n) if rows is None else rows)
        ok = torch.ones(len(idx), dtype=torch.bool, device=self.device)
        for v in self._state_tensors().values():
            if v.is_floating_point():
                ok &= torch.isfinite(v[idx]).reshape(len(idx), -1).all(1)
        return ok.cpu().numpy()

    def subset(self, index):
        """A new group of seeds ``index`` (copies of their state; the generators are shared, so
        :meth:`assign` of the subset back is all it takes to merge)."""
        other = copy.copy(self)
        for _, name in self.learners:
            setattr(other, name, copy.copy(getattr(self, name)))
        other.select(index)
        return other

    def assign(self, index, other, rows=None) -> None:
        """Write ``other``'s seeds (all, or its ``rows``) into this group's rows ``index``."""
        index = [int(i) for i in np.atleast_1d(index)]
        rows = list(range(other.n)) if rows is None else [int(r) for r in np.atleast_1d(rows)]
        idx, src_idx = self._index(index), other._index(rows)
        src = other._state_tensors()
        for k, v in self._state_tensors().items():
            v[idx] = src[k][src_idx]
        for i, r in zip(index, rows, strict=True):
            if self.gens[i] is not other.gens[r]:
                self.gens[i].set_state(other.gens[r].get_state())

    def select(self, index) -> None:
        """Keep only seeds ``index`` (in that order): the others leave the group."""
        index = [int(i) for i in np.atleast_1d(index)]
        idx = self._index(index)
        self.seeds = [self.seeds[i] for i in index]
        self.gens = [self.gens[i] for i in index]
        self._sample_seqs = [self._sample_seqs[i] for i in index]
        if self.modules is not None:
            self.modules = [self.modules[i] for i in index]
        self.n = len(index)
        self._select_rows(idx)
        self.replace_learning_state(lambda t: t[idx].contiguous())

    def replace_learning_state(self, fn) -> None:
        """Replace the parameters, V's target and the learners' state tensors (each [N, ...])
        by ``fn`` of each (same shape), with every view and reference of them rebuilt; the
        gradient buffer starts again at zero."""
        self.flat = fn(self.flat)
        self.grad = torch.zeros_like(self.flat)
        self.flat_target = fn(self.flat_target)
        for _, name in self.learners:
            obj = getattr(self, name)
            for k in obj.STATE:
                setattr(obj, k, fn(getattr(obj, k)))
        self.optimizer.param, self.optimizer.grad = self.flat, self.grad
        self.target.source, self.target.target = self.flat[:, : self.n_value], self.flat_target
        self._bind()
        if self.modules is not None:
            for i in range(self.n):
                self._bind_modules(i)

    def state_dict(self) -> dict[str, Any]:
        """Every state tensor, on the CPU whatever the learner's device (so a checkpoint loads
        anywhere)."""
        tensors = {k: v.detach().cpu().clone() for k, v in self._state_tensors().items()}
        tensors["generator"] = torch.stack([g.get_state() for g in self.gens])
        state = {"config": self.cfg.to_dict(), "n": self.n, "tensors": tensors}
        if isinstance(self.optimizer, TLaPropAdapter):
            state["optimizer"] = copy.deepcopy(self.optimizer.state_dict())
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self._check_format(state)
        if int(state["n"]) != self.n:
            raise ValueError(f"state of {state['n']} seeds for a group of {self.n}")
        for i in range(self.n):
            self._load_row(i, state, i)
        if "optimizer" in state:
            self.optimizer.load_state_dict(copy.deepcopy(state["optimizer"]))

    def seed_state(self, i: int) -> dict[str, Any]:
        """Seed i's state alone (the one-seed agent's, N = 1), on the CPU."""
        tensors = {k: v[i : i + 1].detach().cpu().clone() for k, v in self._state_tensors().items()}
        tensors["generator"] = self.gens[i].get_state()[None]
        return {"config": self.cfg.to_dict(), "n": 1, "tensors": tensors}

    def load_seed_state(self, i: int, state: dict[str, Any]) -> None:
        """Put a one-seed state (:meth:`seed_state`, or the one-seed agent's) into row i."""
        self._check_format(state)
        if int(state["n"]) != 1:
            raise ValueError("load_seed_state takes a one-seed state")
        self._load_row(i, state, 0)

    def _check_format(self, state: dict[str, Any]) -> None:
        name = type(self).__name__
        if not isinstance(state, dict) or "tensors" not in state or "n" not in state:
            keys = sorted(state) if isinstance(state, dict) else type(state).__name__
            raise ValueError(
                f"not a {name} state (keys {keys}): a one-seed reference's state_dict, or a "
                "checkpoint of the one-seed agent from before it was the seed-batched one's "
                "N = 1 case, has another layout"
            )
        missing = sorted(k for k in set(self._state_tensors()) - set(state["tensors"])
                         if not self._optional_state(k))  # fmt: skip
        if missing:
            raise ValueError(f"not a {name} state of this configuration: it lacks {missing}")

    def _load_row(self, i: int, state: dict[str, Any], j: int) -> None:
        tensors = state["tensors"]
        for k, v in self._state_tensors().items():
            if k not in tensors and self._optional_state(k):
                v[i] = 0
                continue
            # detached: a state saved with requires_grad (older checkpoints may hold the traces'
            # divergence so) would make the row assignment a graph node and every later step's
            # update of that tensor a link of an endless chain
            v[i] = tensors[k][j].detach()
        self.gens[i].set_state(tensors["generator"][j].clone())

    def policy_state(self, i: int) -> dict[str, Any]:
        """Seed i's acting state (the one-seed agent's ``policy_state``), on the CPU: no
        optimizer, trace or target state."""
        return {k: v.detach().cpu().clone() for k, v in self._policy_tensors(i).items()}

    def load_policy_state(self, i: int, state: dict[str, Any]) -> None:
        """Put a :meth:`policy_state` into row i (values copied: every view stays valid)."""
        want = self._policy_tensors(i)
        if set(state) != set(want):
            raise ValueError(f"policy state has {sorted(state)}, this agent needs {sorted(want)}")
        for k, v in want.items():
            if tuple(state[k].shape) != tuple(v.shape):
                raise ValueError(
                    f"policy state {k!r} has shape {tuple(state[k].shape)}, this agent's is "
                    f"{tuple(v.shape)}: another configuration or task"
                )
            v.copy_(state[k])


class BatchedFFFB(SeedGroup):
    """N independent seeds of the FB/FF method, stepped together (see the module docstring).

    ``act(obs[N, obs_size])`` -> env actions [N, act_size]; ``observe(obs, action, reward[N],
    next_obs, terminated[N], truncated[N], live)`` -> metrics, name -> float64 array [N]. A seed
    whose ``live`` entry is False neither draws nor changes: its parameters, optimizer state,
    traces, target, temperature, generator and ESN states stay as they were (it waits while the
    others step). ``reset(index)`` starts an episode for some seeds. ``state_dict`` holds every
    tensor with a leading seed dimension; ``seed_state(i)`` is seed i's state alone, which is
    exactly :class:`FFFBAgent`'s state (N = 1), and ``load_seed_state(i, state)`` puts one back:
    a group can be split, merged or resumed seed by seed.
    """

    modes = MODES
    sampled_metrics = frozenset(SAMPLED)
    learners = (*SeedGroup.learners, ("temperature", "temperature"))
    part_names = PARTS

    @property
    def agent_class(self) -> type[FFFBAgent]:
        """The single-seed agent a row behaves as (``fffb.agent.BatchedAgent``)."""
        return FFFBAgent

    def __init__(
        self,
        observation_size: int,
        action_low: np.ndarray,
        action_high: np.ndarray,
        seeds: list[int],
        config: FFFBConfig | None = None,
        *,
        keep_modules: bool = False,
        fused: bool = False,
        compiled: bool = False,
        device: torch.device | str = "cpu",
    ) -> None:
        cfg = config if config is not None else FFFBConfig()
        dev = torch.device(device)
        if compiled and dev.type != "cpu":
            raise ValueError(
                f"compiled=True (fffb.compiled, inductor's C++ backend) runs on the CPU; for "
                f"device {str(dev)!r} use the eager or fused kernels"
            )
        if compiled and (cfg.optimizer != "fast" or math.isinf(cfg.k_dof)):
            raise ValueError(
                "compiled=True (fffb.compiled) computes td-AmsProp with t-momentum: it needs "
                f"optimizer='fast' and a finite k_dof (got {cfg.optimizer!r}, {cfg.k_dof})"
            )
        # fffb.compiled: the update as one compiled program (a speed option; implies the fused
        # kernels on the steps it leaves to the code below)
        self.compiled = compiled
        self._init_group(
            observation_size, action_low, action_high, seeds, cfg,
            lambda gen: FFFBNetworks(self.obs_size, self.act_size, cfg, gen),
            keep_modules=keep_modules, fused=fused or compiled, device=dev,
        )  # fmt: skip
        n = self.n
        self.temperature = BatchedTemperature(
            n, cfg.tau_mode, cfg.tau, cfg.tau_scale, cfg.tau_rms_decay, cfg.tau_min, dev
        )
        h, a, o = self.parts.template.esn_s.units * cfg.esn_layers, self.act_size, self.obs_size
        self.hs = torch.zeros(n, 1, h, device=dev)  # h^s_t: ESN state over s_0..s_{t-1}
        # h^a_t over a_0..a_{t-1}
        self.ha = torch.zeros(n, 1, cfg.esn_units * cfg.esn_layers, device=dev)
        # what act drew, for observe (valid where has_last)
        self.last = {"hs": torch.zeros(n, 1, h, device=dev), "ha": torch.zeros_like(self.ha),
                     **{k: torch.zeros(n, 1, a, device=dev)
                        for k in ("a", "a_fb", "a_ff", "y_fb", "y_ff")},
                     "branch": torch.zeros(n, dtype=torch.int64, device=dev)}  # fmt: skip
        self.has_last = torch.zeros(n, dtype=torch.bool, device=dev)
        # training episodes ended
        self.episodes_done = torch.zeros(n, dtype=torch.int64, device=dev)
        # diagnostics only (nothing learnt reads them): each seed's updates so far, and its
        # episode's step count and running sums for ``value_bias``
        self.steps_done = torch.zeros(n, dtype=torch.int64, device=dev)
        # composed-held's choice this episode (-1: not made yet; evaluation only)
        self.held = torch.full((n,), -1, dtype=torch.int8, device=dev)
        self.diag = {"t": torch.zeros(n, dtype=torch.int64, device=dev),
                     "sum_v": torch.zeros(n, dtype=torch.float64, device=dev),
                     "sum_g": torch.zeros(n, dtype=torch.float64, device=dev)}  # fmt: skip
        self._groups = {g: [k for k in self.param_names if k.split(".")[0] in parts]
                        for g, parts in _GROUPS.items()}  # fmt: skip
        self._ranges = {g: _span(self.layout, self.param_names, names)
                        for g, names in self._groups.items()}  # fmt: skip
        # outputs at the next state before the last update, for the trace divergence
        self.base = {"s": torch.zeros(n, 1, o, device=dev), "v": torch.zeros(n, 1, device=dev),
                     **{f"{p}_{k}": torch.ones(n, 1, a, device=dev) for p in ("fb", "ff")
                        for k in ("df", "loc", "scale")}}  # fmt: skip
        self.has_base = torch.zeros(n, dtype=torch.bool, device=dev)

    # ------------------------------------------------------------------ buffers and views
    def _part_buffers(self) -> dict[str, torch.Tensor]:
        return self.esn_buffers

    def _restride(self, name: str, stacked: torch.Tensor) -> torch.Tensor:
        """Give each seed's slice of a stacked reservoir the single-seed buffer's strides (they
        differ only on size-1 dims, e.g. W_in of a 1-d action, and BLAS rounds differently for
        them), so the batched ESN step rounds exactly as the single-seed one."""
        stacked = stacked.contiguous()
        return stacked.as_strided(stacked.shape, (stacked.stride(0), *self._buffer_strides[name]))

    def _init_buffers(self, modules: list[nn.Module]) -> None:
        """Every seed's ESN reservoirs, stacked [N, ...] (with single-seed strides,
        :meth:`_restride`)."""
        self._buffer_strides = {k: b.stride() for k, b in modules[0].named_buffers()}
        self.esn_buffers = {
            k: self._restride(k, torch.stack([dict(m.named_buffers())[k] for m in modules])
                              .to(self.device))
            for k in self._buffer_strides if k.startswith("esn_")
        }  # fmt: skip

    def _bind_modules(self, i: int) -> None:
        """Make seed i's nn.Module copy (kept for N = 1) view row i of the flat buffers and of
        the reservoirs."""
        super()._bind_modules(i)
        for name, buf in self.esn_buffers.items():
            owner, attr = name.split(".")
            getattr(self.modules[i], owner)._buffers[attr] = buf[i]

    def _row_tensors(self) -> dict[str, torch.Tensor]:
        """The per-seed state tensors besides the parameters, V's target and the learners'."""
        out = {"hs": self.hs, "ha": self.ha, "has_last": self.has_last, "has_base": self.has_base,
               "episodes_done": self.episodes_done, "steps_done": self.steps_done}  # fmt: skip
        out.update({f"diag.{k}": v for k, v in self.diag.items()})
        out.update({f"esn.{k}": v for k, v in self.esn_buffers.items()})
        out.update({f"last.{k}": v for k, v in self.last.items()})
        out.update({f"base.{k}": v for k, v in self.base.items()})
        return out

    def _optional_state(self, name: str) -> bool:
        """The diagnostics' counters: a state saved before they existed loads them as 0."""
        return name == "steps_done" or name.startswith("diag.")

    def _policy_tensors(self, i: int) -> dict[str, torch.Tensor]:
        """Seed i's acting state (``FFFBAgent.policy_state``): all its parameters (the heads
        act, and w needs both) and its ESN reservoirs."""
        return {"flat": self.flat[i], **{f"esn.{k}": v[i] for k, v in self.esn_buffers.items()}}

    def _select_rows(self, idx: torch.Tensor) -> None:
        self.esn_buffers = {k: self._restride(k, v[idx]) for k, v in self.esn_buffers.items()}
        self.hs, self.ha = self.hs[idx], self.ha[idx]
        self.last = {k: v[idx] for k, v in self.last.items()}
        self.base = {k: v[idx] for k, v in self.base.items()}
        self.has_last, self.has_base = self.has_last[idx], self.has_base[idx]
        self.episodes_done = self.episodes_done[idx]
        self.steps_done = self.steps_done[idx]
        self.held = self.held[idx]
        self.diag = {k: v[idx] for k, v in self.diag.items()}

    # ------------------------------------------------------------------ episode and acting
    def reset(self, index=None, seed: int | None = None) -> None:
        """Episode start for seeds ``index`` (all by default): clear h^s, h^a and the traces.
        An episode ``seed`` reseeds their generators, so this episode's draws are reproducible
        alone."""
        idx = self._episode_rows(index, seed)
        self.hs[idx] = 0.0
        self.ha[idx] = 0.0
        self.traces.reset(idx)
        for v in self.diag.values():
            v[idx] = 0
        self.held[idx] = -1
        self.has_last[idx] = False
        self.has_base[idx] = False

    @torch.no_grad()
    def act(self, obs, mode: str = "composed", deterministic: bool = False, live=None):
        """Env-space actions [N, act_size]; advances h^s (with obs) and h^a (with the action)
        of the live seeds."""
        self.check_mode(mode)
        mask = self._live(live)
        rows = range(self.n) if mask is None else mask.nonzero().flatten().tolist()
        parts, n, shape = self.parts, self.n, (self.n, 1, self.act_size)
        s = self._obs(obs)
        fb, ff = self._act_heads(s)
        w = self._ratio(fb, ff)[0]  # [N, 1]
        self.last_w = w[:, 0].detach()  # for a viewer (fffb render); nothing learnt reads it
        mixture = mode in COMPOSED and self.cfg.composition != "sum"
        cpu = torch.device("cpu")  # each seed's generator, and so its draws, live there
        # the draws (x, gamma) of y ~ t(df); y = 0 where nothing is drawn
        draws = [[torch.zeros(shape, device=cpu), torch.ones(shape, device=cpu)] for _ in "ab"]
        u = torch.full((n,), 0.5, dtype=torch.float64, device=cpu)
        if not deterministic:  # each seed from its own generator, in a single-seed run's order
            dfs = fb.df.cpu(), ff.df.cpu()  # (no copy on the CPU)
            for i in rows:
                gen = self.gens[i]
                for (x, gamma), df in zip(draws, dfs, strict=True):
                    x[i], gamma[i] = dist.standard_t_draws(df[i], shape[1:], gen)
                if mixture:
                    u[i] = torch.rand((), generator=gen, device=cpu).item()
        y_fb, y_ff = (dist.standard_t_from(d.df, x.to(self.device), gamma.to(self.device))
                      for d, (x, gamma) in zip((fb, ff), draws, strict=True))  # fmt: skip
        u = u.to(self.device)
        a_fb, a_ff = fb.loc + fb.scale * y_fb, ff.loc + ff.scale * y_ff
        if mode in COMPOSED and not mixture:
            branch = torch.full((n,), SUM, device=self.device)
            a = a_fb + a_ff
        elif mixture:
            w1 = w[:, 0]
            take_fb = self._deterministic_choice(mode, w, fb, ff) if deterministic else (
                u.float() < w1)  # fmt: skip
            branch = torch.where(take_fb, FB, FF)
            a = torch.where(take_fb[:, None, None], a_fb, a_ff)
        else:
            branch = torch.full((n,), _BRANCH[mode], device=self.device)
            a = a_fb if mode == "fb" else a_ff
        new = {"hs": self.hs, "ha": self.ha, "a": a, "a_fb": a_fb, "a_ff": a_ff, "y_fb": y_fb,
               "y_ff": y_ff, "branch": branch}  # fmt: skip
        # advance the recurrent features: h^s with the obs given, h^a with the action returned
        hs = parts.esn_step("esn_s", self.hs, s)
        u_a = torch.tanh(0.5 * a) if self.cfg.action_history_input == "squashed" else a
        ha = parts.esn_step("esn_a", self.ha, u_a)
        if mask is None:
            self.last, self.hs, self.ha = new, hs, ha
            self.has_last.fill_(True)
        else:
            for k, v in new.items():
                m = mask.view(-1, *([1] * (v.dim() - 1)))
                self.last[k] = torch.where(m, v, self.last[k])
            m3 = mask[:, None, None]
            self.hs, self.ha = torch.where(m3, hs, self.hs), torch.where(m3, ha, self.ha)
            self.has_last |= mask
        return self._to_env(a[:, 0])

    def _deterministic_choice(self, mode: str, w, fb, ff) -> torch.Tensor:
        """[N] bool: whether the deterministic composed policy ``mode`` acts with pi_FB (see
        :data:`COMPOSED`)."""
        w1 = w[:, 0]
        if mode == "composed-mode":
            at_fb = dist.mixture_log_prob(w, dist.log_prob(fb, fb.loc), dist.log_prob(ff, fb.loc))
            at_ff = dist.mixture_log_prob(w, dist.log_prob(fb, ff.loc), dist.log_prob(ff, ff.loc))
            return (at_fb >= at_ff)[:, 0]
        take = w1 >= 0.5
        if mode == "composed-held":
            first = self.held < 0  # the episode's first step: decide, then hold
            self.held = torch.where(first, take.to(torch.int8), self.held)
            take = self.held == 1
        return take

    def _act_heads(self, s: torch.Tensor):
        """pi_FB at ``s`` and pi_FF at h^a for act; with ``compiled``, through the compiled heads
        (:meth:`_compiled_heads`), which also give q at s and h^s for the next update's draws.
        Kept with the parameters and inputs they were computed at, for :meth:`fb_at` and
        :meth:`q_at`."""
        if self.compiled:
            fb, ff, q = self._compiled_heads(s, self.hs)
        else:
            parts, q = self.parts, None
            fb, ff = parts.student_t("fb", s), parts.student_t("ff", parts.features(self.ha))
        self.acted = (self.flat, self.flat._version, s, self.hs, fb, q)
        return fb, ff

    def _compiled_heads(self, s: torch.Tensor, hs: torch.Tensor) -> tuple:
        """(pi_FB at ``s``, pi_FF at h^a, q at ``s`` and ``hs``) from the compiled heads
        (:func:`fffb.compiled.heads`)."""
        from fffb.compiled import heads

        parts = self.parts
        return heads(self, s, parts.features(self.ha), parts.features(hs))

    def _acted_holds(self, s: torch.Tensor, hs: torch.Tensor | None = None) -> bool:
        """Whether the last act's heads hold for observations ``s`` (and h^s ``hs``): the same
        parameters (the same flat buffer at the same version) and the same inputs."""
        flat, version, s_acted, hs_acted = getattr(self, "acted", (None,) * 6)[:4]
        return (flat is self.flat and version == flat._version and torch.equal(s_acted, s)
                and (hs is None or torch.equal(hs_acted, hs)))  # fmt: skip

    def fb_at(self, s: torch.Tensor):
        """pi_FB at the observations ``s`` [N, 1, obs]: the last act's while it holds
        (:meth:`_acted_holds`), else a forward of the head (the same numbers either way: with
        ``compiled``, through the same compiled heads). The compiled update needs it before its
        program runs, for the regulariser's draws."""
        if self._acted_holds(s):
            return self.acted[4]
        if self.compiled:
            return self._compiled_heads(s, self.hs)[0]
        return self.parts.student_t("fb", s)

    def q_at(self, s: torch.Tensor, hs: torch.Tensor):
        """q(z | s, h^s) through the compiled heads (``compiled`` only): the last act's while it
        holds, else computed (the same numbers either way)."""
        if self._acted_holds(s, hs):
            return self.acted[5]
        return self._compiled_heads(s, hs)[2]

    def _ratio(self, fb, ff):
        """w (eq. 28; clamped by ``w_clip``, held at 1 during ``fb_first_episodes``), d, H_FB,
        H_FF for batched distributions."""
        cfg = self.cfg
        h_fb, h_ff = dist.entropy(fb), dist.entropy(ff)
        d = torch.linalg.vector_norm(fb.loc - ff.loc, dim=-1)
        w = dist.mixture_ratio(h_fb, h_ff, d, cfg.beta_T)
        if cfg.w_clip:
            w = w.clamp(cfg.w_clip, 1.0 - cfg.w_clip)
        if cfg.fb_first_episodes:
            hold = (self.episodes_done < cfg.fb_first_episodes).view(-1, *([1] * (w.dim() - 1)))
            w = torch.where(hold, torch.ones_like(w), w)
        return w, d, h_fb, h_ff

    def _to_env(self, a: torch.Tensor) -> np.ndarray:
        """Squash unbounded actions [..., act_size] into the bounds (infinite bounds: identity)."""
        return squash_action(a.double().cpu().numpy(), self.action_low, self.action_high,
                             self.cfg.action_squash, self.action_dtype)  # fmt: skip

    # ------------------------------------------------------------------ learning
    def _observe(self, obs, reward, next_obs, terminated, truncated, mask):
        cfg, n = self.cfg, self.n
        rows = range(n) if mask is None else mask.nonzero().flatten().tolist()
        s, s1 = self._obs(obs), self._obs(next_obs)
        terminated = self._tensor(terminated, bool, n)
        reward = self._tensor(reward, np.float64, (n, 1))
        if self.compiled and mask is None:
            # fffb.compiled: this update as one program (waiting seeds: the code below, with the
            # fused kernels)
            from fffb.compiled import CompiledStep

            truncated_t = self._tensor(truncated, bool, n)
            return CompiledStep(self)(s, s1, reward, terminated, truncated_t)
        f = self._losses(s, s1, reward, terminated, rows)
        v, fb, ff, w, coef, delta, tau64 = f.v, f.fb, f.ff, f.w, f.coef, f.delta, f.tau64

        due = self.steps_done % DIAGNOSE_EVERY == 0
        if mask is not None:
            due &= mask
        term_grads = self._term_gradients(f) if bool(due.any()) else None

        # adaptive eligibility traces: how far did the last update move the outputs at s?
        div = torch.zeros(n, 1, device=self.device)
        if cfg.traces:
            same = self.has_base & (self.base["s"] == s).flatten(1).all(1)
            if bool(same.any()):
                base = self.base
                w_d = w.detach()
                # a statistic, no gradient: with a graph, the traces' divergence accumulator
                # (D += div) chained every step's graph to the next, a leak of ~20 kB per
                # seed-step that no backward ever freed
                with torch.no_grad():
                    full = (w_d * dist.kl_approx(fb, dist.student_t(base["fb_df"], base["fb_loc"],
                                                                     base["fb_scale"]))
                            + (1.0 - w_d) * dist.kl_approx(ff, dist.student_t(
                                base["ff_df"], base["ff_loc"], base["ff_scale"]))
                            + 0.5 * (v.detach() - base["v"]).square())  # fmt: skip
                div = torch.where(same[:, None], full, 0.0)
        decay = self._apply_gradient(v, f.log_pi, f.loss_model, f.loss_all, delta, coef, tau64, div)
        diagnostics = self._diagnostics(fb, ff, coef, tau64, reward, v, f.v_next, terminated,
                                        truncated, due, term_grads)  # fmt: skip

        self.optimizer.step()  # td-AmsProp
        self.target.update()  # t-soft update of V_target
        self.temperature.update(delta[:, 0])
        self.base = {"s": s1, "v": f.values[:, 1:].detach(),
                     **{f"fb_{k}": getattr(f.fb_all, k)[:, 1:].detach() for k in
                        ("df", "loc", "scale")},
                     **{f"ff_{k}": getattr(f.ff_all, k)[:, 1:].detach() for k in
                        ("df", "loc", "scale")}}  # fmt: skip
        self.has_base.fill_(True)
        self.has_last.fill_(False)
        ended = terminated | self._tensor(truncated, bool, n)
        self.episodes_done += ended.to(torch.int64)  # (waiting seeds are restored by observe)
        out = torch.cat([t.detach().reshape(n, 1) for t in (
            w, f.d, f.h_fb, f.h_ff, delta, coef, f.tau, v, f.loss_value, f.loss_model,
            f.loss_traj, f.loss_all, f.nll_obs, f.kl_z, f.reg_a, f.log_pi, decay.float(), div,
        )], dim=1).double().cpu().numpy()  # fmt: skip
        return {**{name: out[:, j] for j, name in enumerate(METRICS)}, **diagnostics}

    def _losses(self, s, s1, reward, terminated, rows, draws=None) -> SimpleNamespace:
        """The step's quantities from eq. 1 to eq. 32 at the current parameters, with their graph
        (as attributes: ``v``, ``delta``, ``coef``, ``fb``, ``ff``, ``w``, ``log_pi``,
        ``loss_model``, ``loss_all``, ...). The Monte Carlo samples of z ~ q and a ~ pi_FB come
        from the generators of the seeds ``rows``, or, given ``draws`` (``{"z": ..., "a": ...}``,
        each :func:`draw_t`'s), from those draws (then no generator moves)."""
        cfg, parts, last, n = self.cfg, self.parts, self.last, self.n
        draws = draws or {}
        # eq. 1: delta = r + gamma V_target(s') - V(s); V(s') = 0 at a terminal state
        with torch.no_grad():
            v_next = self.target_parts.value(s1).masked_fill(terminated[:, None], 0.0)
        values = parts.value(torch.cat([s, s1], dim=1))  # [N, 2]; col 1: V(s') before the update
        v = values[:, :1]
        delta = (cfg.reward_multiplier * reward).float() + cfg.gamma * v_next - v.detach()
        tau64 = self.temperature.value  # [N], float64
        tau = tau64.float()[:, None]
        coef = coefficient(delta, tau, cfg.cap)  # c(delta), eq. 24/31

        # policies at t (column 0, learnt) and t+1 (column 1, kept as "before the update")
        ha_feat = parts.features(torch.cat([last["ha"], self.ha], dim=1))
        fb_all = parts.student_t("fb", torch.cat([s, s1], dim=1))
        ff_all = parts.student_t("ff", ha_feat)
        fb, ff = column(fb_all, 0), column(ff_all, 0)
        w, d, h_fb, h_ff = self._ratio(fb, ff)  # eq. 28, each [N, 1]
        w_used = w if cfg.grad_through_w else w.detach()

        # eq. 13: ln pi(a|s,h^a) at the executed (unbounded) action
        branch = last["branch"]
        a = last["a"]
        log_pi = dist.mixture_log_prob(w_used, dist.log_prob(fb, a), dist.log_prob(ff, a))
        if bool((branch == SUM).any()):
            log_sum = dist.log_prob(fb, last["a_fb"]) + dist.log_prob(ff, last["a_ff"])
            log_pi = torch.where(branch[:, None] == SUM, log_sum, log_pi)

        # eq. 29: the executed action, re-expressed through the current heads, graph cut by eta
        a_fb = fb.loc + fb.scale * last["y_fb"]
        a_ff = ff.loc + ff.scale * last["y_ff"]
        b3 = branch[:, None, None]
        a_graph = torch.where(b3 == SUM, a_fb + a_ff, torch.where(b3 == FB, a_fb, a_ff))
        a_cut = graph_cut(a_graph, cfg.eta)

        # eq. 23: L_model = -ln p(s'|z') + beta_z KL(q||p) + beta_a w^2 H(pi_FB||pi_FF)
        k = cfg.mc_samples
        hs_feat = parts.features(last["hs"])
        q = parts.student_t("encoder", torch.cat([s, hs_feat], dim=-1))
        p = parts.student_t("prior", hs_feat)
        z = _rsample(q, k, self.gens, rows, draws.get("z"))  # [N, k, |Z|], z ~ q(z|s,h^s)
        kl_z = (dist.log_prob(q, z) - dist.log_prob(p, z)).mean(1, keepdim=True)  # MC KL(q||p)
        z_next = parts.dynamics(z, a_cut.expand(n, k, self.act_size))  # z' = f(z, a)
        nll_obs = -dist.log_prob(parts.student_t("decoder", z_next), s1).mean(1, keepdim=True)
        beta_a = cfg.beta_a if cfg.regularizer else 0.0
        if beta_a:
            a_s = _rsample(fb, k, self.gens, rows, draws.get("a"))  # a ~ pi_FB, reparameterised
            reg_a = -dist.log_prob(ff, a_s).mean(1, keepdim=True)  # H(pi_FB||pi_FF), MC
        else:
            reg_a = torch.zeros(n, 1, device=self.device)
        loss_model = model_loss(nll_obs, kl_z, reg_a, w_used, cfg.beta_z, beta_a)

        # eq. 24, 31, 32 (the value net is the loss's only user of V(s))
        loss_traj = traj_loss(coef, loss_model, log_pi)
        loss_value = value_loss_fn(coef, v, delta, cfg.value_loss)
        loss_all = loss_traj + loss_value + tau * loss_model

        return SimpleNamespace(
            v_next=v_next, values=values, v=v, delta=delta, tau64=tau64, tau=tau, coef=coef,
            fb_all=fb_all, ff_all=ff_all, fb=fb, ff=ff, w=w, d=d, h_fb=h_fb, h_ff=h_ff,
            w_used=w_used, log_pi=log_pi, nll_obs=nll_obs, kl_z=kl_z, reg_a=reg_a, beta_a=beta_a,
            loss_model=loss_model, loss_traj=loss_traj, loss_value=loss_value, loss_all=loss_all,
        )  # fmt: skip

    def _term_gradients(self, f) -> dict[str, list]:
        """Per-parameter gradients (each row its seed's) of ln pi and of the regularizer term on
        the heads, and of L_model on the heads and the model, from :meth:`_losses`'s ``f``; the
        graph is kept for the update."""
        log_pi, loss_model = f.log_pi, f.loss_model
        heads = [self.params[k] for k in self._groups["fb"] + self._groups["ff"]]
        model = [self.params[k] for k in self._groups["model"]]

        def grad(y, xs):
            return list(torch.autograd.grad(y.sum(), xs, retain_graph=True, allow_unused=True))

        out = {"pg": grad(log_pi, heads), "model": grad(loss_model, heads + model)}
        if f.beta_a:  # the regularizer's share of L_model
            out["reg"] = grad(f.beta_a * f.w_used.square() * f.reg_a, heads)
        else:
            out["reg"] = [None] * len(heads)
        return out

    def _diagnostics(self, fb, ff, coef, tau, reward, v, v_next, terminated, truncated, due,
                     term_grads) -> dict[str, np.ndarray]:  # fmt: skip
        """:data:`DIAGNOSTICS` and :data:`SAMPLED` of this step, float64 [N] each (NaN where a
        sampled one is not measured); advances the diagnostics' counters."""
        cfg, n = self.cfg, self.n
        mean = lambda x: invariant.row_reduce(lambda t: t.double().flatten(1).mean(1), x)  # noqa: E731
        c = coef[:, 0].double()
        out = {"coef_pos": (c > 0).double(), "scale_fb": mean(fb.scale), "scale_ff": mean(ff.scale),
               "dof_fb": mean(fb.df), "dof_ff": mean(ff.df)}  # fmt: skip

        # value_bias: sum_t G_t = sum_k r_k (1 - gamma^(k+1)) / (1 - gamma) (+ the bootstrap)
        gamma, dg = cfg.gamma, self.diag
        r = cfg.reward_multiplier * reward[:, 0]
        share = (1.0 - invariant.scalar_pow(gamma, dg["t"] + 1)) / (1.0 - gamma)  # t steps in
        dg["sum_v"] += v.detach()[:, 0].double()
        dg["sum_g"] += r * share
        dg["t"] += 1
        steps = dg["t"].double()
        boot = v_next.detach()[:, 0].double() * gamma * share  # gamma (1 - gamma^T) / (1 - gamma)
        boot = torch.where(terminated, 0.0, boot)
        ended = terminated | self._tensor(truncated, bool, n)
        nan = torch.full((n,), math.nan, dtype=torch.float64, device=self.device)
        out["value_bias"] = torch.where(ended, (dg["sum_v"] - dg["sum_g"] - boot) / steps, nan)

        for k in SAMPLED[1:]:
            out[k] = nan
        if term_grads is not None:
            nf = len(self._groups["fb"])
            nh = nf + len(self._groups["ff"])
            pg, reg, lm = term_grads["pg"], term_grads["reg"], term_grads["model"]
            eta = [m if r_ is None else (r_ if m is None else m - r_)
                   for m, r_ in zip(lm[:nh], reg, strict=True)]  # fmt: skip
            c_abs, w_model = c.abs(), c + tau
            norms = {"g_model": w_model * _norm(lm[nh:], n, self.device)}
            for term, grads, weight in (("pg", pg, c_abs), ("reg", reg, w_model),
                                        ("eta", eta, w_model)):  # fmt: skip
                norms[f"g_{term}_fb"] = weight * _norm(grads[:nf], n, self.device)
                norms[f"g_{term}_ff"] = weight * _norm(grads[nf:], n, self.device)
            if cfg.traces:
                e2 = self.traces.e2
                for g in ("fb", "ff"):
                    lo, hi = self._ranges[g]
                    norms[f"g_step_{g}"] = c_abs * _norm([e2[:, lo:hi]], n, self.device)
            else:
                norms["g_step_fb"], norms["g_step_ff"] = norms["g_pg_fb"], norms["g_pg_ff"]
            for k, val in norms.items():
                out[k] = torch.where(due, val, nan)
        self.steps_done += 1
        return {k: val.detach().cpu().numpy() for k, val in out.items()}

    def _apply_gradient(self, v, log_pi, loss_model, loss_all, delta, coef, tau, div):
        """Write the step's gradient into the flat gradient buffer [N, P]; return the trace
        decay [N]. Each seed's losses touch only its own parameters, so one backward of the sum
        over seeds puts each seed's gradient in its own row."""
        cfg, grad = self.cfg, self.grad
        if not cfg.traces:
            grad.zero_()
            _backward(loss_all.sum())  # eq. 32 directly
            return torch.ones(self.n, dtype=torch.float64, device=self.device)
        # traced: g = grad(V + ln pi - L_model) (see fffb.traces); untraced: tau L_model
        decay = self.traces.decay(div[:, 0])
        coef64 = coef[:, 0].double()  # the scalar version's Python floats
        coef_value = delta[:, 0].double() if cfg.value_loss == "mse" else coef64
        model_weight = tau if cfg.trace_model else coef64 + tau
        tr = self.traces
        e2 = tr.e2
        if self.fused:  # per-tensor gradients copied (not accumulated) into flat buffers
            from fffb import fused

            leaves = list(self.params.values())
            g_buf = self._scratch_grad()
            self._gather(torch.autograd.grad((v + log_pi).sum(), leaves, retain_graph=True,
                                             allow_unused=True), g_buf)  # fmt: skip
            self._gather(torch.autograd.grad(loss_model.sum(), leaves, allow_unused=True), grad)
            fused.gradient(g_buf, grad, tr.e1, e2,
                           (tr.gamma * tr.lambda1 * decay).float()[:, None],
                           (tr.gamma * tr.lambda2 * decay).float()[:, None],
                           model_weight.float()[:, None], (-coef64).float()[:, None],
                           cfg.trace_model)  # fmt: skip
        else:
            grad.zero_()
            _backward((v + log_pi).sum(), retain_graph=True)
            g = grad.clone()
            grad.zero_()
            _backward(loss_model.sum())
            if cfg.trace_model:
                g.sub_(grad)
            e2 = tr.update(g, decay)
            grad.mul_(model_weight.float()[:, None]).addcmul_(e2, (-coef64).float()[:, None])
        grad_model = grad
        if cfg.value_loss == "mse":
            nv = self.n_value
            grad_model[:, :nv].addcmul_(e2[:, :nv], (coef64 - coef_value).float()[:, None])
        return decay


#: the parameter groups of the diagnostics, by the networks they hold
_GROUPS = {"fb": ("fb",), "ff": ("ff",), "model": ("encoder", "prior", "dynamics", "decoder")}


def _span(layout, names, group) -> tuple[int, int]:
    """The columns [lo, hi) of the flat buffer that hold the (contiguous) tensors ``group``."""
    idx = [names.index(k) for k in group]
    if idx != list(range(idx[0], idx[-1] + 1)):
        raise ValueError(f"parameters {group} are not contiguous in the flat buffer")
    return layout.offsets[idx[0]], layout.offsets[idx[-1]] + layout.numels[idx[-1]]


def _norm(tensors, n: int, device: torch.device) -> torch.Tensor:
    """The L2 norm per row (seed) over a list of [N, ...] tensors (None: zero), float64 [N];
    batch-invariant (:func:`fffb.invariant.row_reduce`)."""
    total = torch.zeros(n, dtype=torch.float64, device=device)
    for t in tensors:
        if t is None:
            continue
        sq = invariant.row_reduce(lambda x: x.double().flatten(1).square().sum(1), t)
        total = total + sq
    return total.sqrt()


def column(d, i: int):
    """Column i of a [N, B, ...] Student-t, as [N, 1, ...]."""
    return dist.student_t(d.df[:, i : i + 1], d.loc[:, i : i + 1], d.scale[:, i : i + 1])


def draw_t(d, k: int, gens: list[torch.Generator], rows):
    """The draws of k samples per seed of a [N, 1, D] Student-t: x ~ N(0, 1) and gamma ~
    Gamma(df / 2) ([N, k, D] each, on the CPU), seed i's from gens[i] in a single-seed run's
    order and shape (k, 1, D) (waiting seeds draw nothing: x = 0, gamma = 1), and d gamma /
    d alpha for :func:`fffb.distributions.standard_t_from`."""
    n, _, size = d.loc.shape
    cpu = torch.device("cpu")  # each seed's generator, and so its draws, live there
    x, gamma = torch.zeros(n, k, size, device=cpu), torch.ones(n, k, size, device=cpu)
    df = d.df.detach().cpu()  # (no copy on the CPU)
    for i in rows:
        x[i], gamma[i] = (t.reshape(k, size) for t in
                          dist.standard_t_draws(df[i], (k, 1, size), gens[i]))  # fmt: skip
    return x, gamma, torch._standard_gamma_grad(0.5 * df.expand(n, k, size), gamma)


def _rsample(d, k: int, gens: list[torch.Generator], rows, draws=None) -> torch.Tensor:
    """k reparameterised samples per seed of a [N, 1, D] Student-t -> [N, k, D], from each
    seed's own draws (:func:`draw_t`; or ``draws``, drawn before), transformed for all seeds at
    once and differentiable in df, each seed's numbers as drawn alone
    (:func:`fffb.distributions.standard_t_from`)."""
    device = d.loc.device
    draws = (t.to(device) for t in (draws or draw_t(d, k, gens, rows)))
    return d.loc + d.scale * dist.standard_t_from(d.df, *draws)


class ParamList:
    """A list of parameters, as the TLaProp reference adapter expects (``.params``)."""

    def __init__(self, params) -> None:
        self.params = params


class FlatRow:
    """Row 0 of a seed-batched learner's flat buffers (``core``: ``flat``, ``grad``, ``layout``,
    ``modules``) as a FlatParams-like view (``flat``, ``grad``, ``numel``): a one-seed agent's."""

    def __init__(self, core) -> None:
        self.core = core

    flat = property(lambda self: self.core.flat[0])
    grad = property(lambda self: self.core.grad[0])
    numel = property(lambda self: self.core.layout.numel)
    numels = property(lambda self: self.core.layout.numels)
    params = property(lambda self: list(self.core.modules[0].parameters()))

    def zero_grad(self) -> None:
        self.core.grad.zero_()

    def check_views(self) -> None:
        data = self.core.flat.untyped_storage().data_ptr()
        grad = self.core.grad.untyped_storage().data_ptr()
        for p in self.params:
            if (p.grad is None or p.grad.untyped_storage().data_ptr() != grad
                    or p.untyped_storage().data_ptr() != data):  # fmt: skip
                raise RuntimeError("a parameter's data or grad no longer views the flat buffers")


class OneSeedAgent(Agent):
    """The one-seed :class:`~fffb.agent.Agent` of a seed-batched learner (``batched_class``):
    its N = 1 case, the same code. ``core`` is that learner; ``nets`` the seed's nn.Module
    copy, whose parameters view the batched buffers (for inspection), ``target_value`` V's
    target likewise. Subclasses name ``batched_class`` (:class:`FFFBAgent`; the baselines'
    agents, ``baselines.batched.OneSeed``)."""

    batched_class: type

    def __init__(
        self,
        observation_size: int,
        action_low: np.ndarray,
        action_high: np.ndarray,
        seed: int = 0,
        config: Any = None,
        device: torch.device | str = "cpu",
    ) -> None:
        self.core = core = self.batched_class(observation_size, action_low, action_high, [seed],
                                              config, keep_modules=True, device=device)  # fmt: skip
        self.cfg, self.seed = core.cfg, seed
        self.action_low, self.action_high = core.action_low, core.action_high
        self.action_dtype, self.obs_size, self.act_size = (core.action_dtype, core.obs_size,
                                                           core.act_size)  # fmt: skip
        core._bind_modules(0)
        self.nets = core.modules[0]
        self.target_value = copy.deepcopy(self.nets.value).requires_grad_(False)
        offset = 0
        for p in self.target_value.parameters():
            p.data = core.flat_target[0, offset : offset + p.numel()].view(p.shape)
            offset += p.numel()
        self.flat = FlatRow(core)
        self.optimizer, self.traces, self.target = core.optimizer, core.traces, core.target

    gen = property(lambda self: self.core.gens[0])

    def reset(self, seed: int | None = None) -> None:
        self.core.reset(seed=seed)

    def act(
        self, obs: np.ndarray, mode: str = "composed", deterministic: bool = False
    ) -> np.ndarray:
        return self.core.act(np.asarray(obs)[None], mode, deterministic)[0]

    def observe(self, obs, action, reward, next_obs, terminated, truncated) -> dict[str, float]:
        m = self.core.observe(np.asarray(obs)[None], None, [reward], np.asarray(next_obs)[None],
                              [terminated], [truncated])  # fmt: skip
        return {k: float(v[0]) for k, v in m.items()}

    def state_dict(self) -> dict[str, Any]:
        return self.core.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.core.load_state_dict(state)
        self.flat.check_views()

    def policy_state(self) -> dict[str, Any]:
        return self.core.policy_state(0)

    def load_policy_state(self, state: dict[str, Any]) -> None:
        self.core.load_policy_state(0, state)
        self.flat.check_views()


class FFFBAgent(OneSeedAgent):
    """The FB/FF agent: composed policy pi = w pi_FB(a|s) + (1 - w) pi_FF(a|h^a) (eq. 13, 28);
    the N = 1 case of :class:`BatchedFFFB` (:class:`OneSeedAgent`).

    Modes: "composed" (training policy), "fb", "ff", and the two other readings of a
    deterministic composed policy, "composed-held" and "composed-mode" (:data:`COMPOSED`).
    Deterministic acting uses the location of pi_FB / pi_FF, and for "composed" the location of
    the component with the larger weight (w >= 0.5 -> FB). Actions are unbounded Student-t
    draws squashed into the bounds (``config.action_squash``); ln pi is evaluated at the
    unbounded draw.

    Ablation ``composition="sum"`` (FEL-style): a = a_FB + a_FF with a_FB ~ pi_FB, a_FF ~ pi_FF
    drawn independently; deterministic: loc_FB + loc_FF. The density of the sum (a convolution of
    two Student-t) has no closed form, so ln pi is the joint log-density of the two draws actually
    made, ln pi_FB(a_FB) + ln pi_FF(a_FF): the score-function gradient of the augmented action
    (a_FB, a_FF), which the environment sees through their sum, so it stays an unbiased policy
    gradient. w (eq. 28) is still computed, reported and used as the regularizer's weight w^2.
    """

    modes = MODES
    sampled_metrics = frozenset(SAMPLED)
    batched_class = BatchedFFFB

    def __init__(
        self,
        observation_size: int,
        action_low: np.ndarray,
        action_high: np.ndarray,
        seed: int = 0,
        config: FFFBConfig | None = None,
        device: torch.device | str = "cpu",
    ) -> None:
        super().__init__(observation_size, action_low, action_high, seed, config, device)
        self.nets: FFFBNetworks
        self.n_value = self.core.n_value
        self.temperature = self.core.temperature

    #: the mixture ratio w of the last act() (the composed policy's share of pi_FB)
    last_w = property(lambda self: float(self.core.last_w[0]))
    hs = property(lambda self: self.core.hs[0])
    ha = property(lambda self: self.core.ha[0])
