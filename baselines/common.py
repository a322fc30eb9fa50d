"""What every baseline shares: seeded generators, action bounds, and the online learning step
(eq. 1-3) with the method's td-AmsProp, adaptive eligibility traces and t-soft target of V.

The learning step of a baseline is the actor-critic of section 2.1:

    delta     = r~ + gamma V_target(s') - V(s)           eq. 1 (V_target(s') = 0 when terminated)
    L_value   = 0.5 delta^2                              eq. 2 (gradient -delta grad V)
    grad L_pi = -delta grad ln pi(a|s)                   eq. 3

so the step's gradient is -delta grad(V + ln pi). With traces (the method's default) it is
TD(lambda)'s backward view with the method's adaptive multi-time-scale traces
(``fffb.traces.AdaptiveTraces``): g_t = grad(V + ln pi), grad = -delta_t e2_t; without, the
per-step gradient above. r~ is the reward times the method's reward scale (1 - gamma).

Every part is fffb's own public class: ``FlatParams`` / ``FlatSlice`` / ``make_optimizer``
(td-AmsProp), ``AdaptiveTraces``, ``TSoftTarget``, ``squash_action``.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import torch
from torch import nn

from baselines.config import ActorCriticConfig
from fffb import distributions as dist
from fffb.agent import Agent, action_bounds, squash_action
from fffb.optim import FlatParams, FlatSlice, make_optimizer
from fffb.traces import AdaptiveTraces, TSoftTarget

__all__ = ["OnlineActorCriticBase", "seed_of"]


class OnlineActorCriticBase(Agent):
    """Seeds, bounds and :meth:`learn` (one eq. 1-3 update); subclasses build the networks.

    A subclass calls :meth:`_setup` with a module whose ``value`` child (V) is registered first,
    so V's parameters lead the flat buffer (the t-soft target's source is that slice), and
    implements ``act`` / ``observe``.
    """

    modes = ("composed",)

    def __init__(
        self,
        observation_size: int,
        action_low: np.ndarray,
        action_high: np.ndarray,
        seed: int,
        cfg: ActorCriticConfig,
    ) -> None:
        self.cfg = cfg
        self.action_low, self.action_high, self.action_dtype = action_bounds(
            action_low, action_high
        )
        self.obs_size, self.act_size, self.seed = int(observation_size), self.action_low.size, seed
        # as FFFBAgent: one stream for the initial weights, one for the action draws
        init_seq, sample_seq = np.random.SeedSequence(seed).spawn(2)
        self._sample_seq = sample_seq
        self.init_gen = torch.Generator().manual_seed(seed_of(init_seq))
        self.gen = torch.Generator().manual_seed(seed_of(sample_seq))

    def _setup(self, nets: nn.Module) -> None:
        """Flat buffer, td-AmsProp, traces and the t-soft target of ``nets.value``."""
        cfg = self.cfg
        self.nets = nets
        with torch.random.fork_rng(devices=[]):
            self.target_value = copy.deepcopy(nets.value)
        self.target_value.requires_grad_(False)
        self.flat = FlatParams(list(nets.parameters()))
        self.flat_target = FlatParams(list(self.target_value.parameters()))
        n_value_tensors = len(list(nets.value.parameters()))
        if self.flat.params[0] is not next(nets.value.parameters()):
            raise RuntimeError("the value net must be the first child of the networks")
        self.optimizer = make_optimizer(
            cfg.optimizer, self.flat, lr=cfg.lr, k_dof=cfg.k_dof, betas=cfg.betas, eps=cfg.eps,
            amsgrad=cfg.amsgrad,
        )  # fmt: skip
        self.target = TSoftTarget(
            FlatSlice(self.flat, n_value_tensors), self.flat_target, cfg.target_tau, cfg.target_nu
        )
        self.traces = AdaptiveTraces(
            self.flat.numel, cfg.gamma, cfg.lambda_max1, cfg.lambda_max2, cfg.kappa
        )
        self._scaled: list[tuple[torch.Tensor, float]] = []  # (flat view, step factor)

    def scale_step(self, params: list[nn.Parameter], factor: float) -> None:
        """Multiply td-AmsProp's step of ``params`` (contiguous in the flat buffer, e.g. one
        module's) by ``factor``: their learning rate is lr * factor (the step is linear in lr)."""
        ids = [i for i, p in enumerate(self.flat.params) if any(p is q for q in params)]
        if not ids or len(ids) != len(params) or ids != list(range(ids[0], ids[0] + len(ids))):
            raise ValueError("scale_step needs parameters that are contiguous in the flat buffer")
        start = sum(self.flat.numels[: ids[0]])
        stop = start + sum(self.flat.numels[i] for i in ids)
        if factor != 1.0:
            self._scaled.append((self.flat.flat[start:stop], float(factor)))

    # ------------------------------------------------------------------ episodes and actions
    def reset(self, seed: int | None = None) -> None:
        if seed is not None:  # an episode seed makes this episode's draws reproducible alone
            seq = np.random.SeedSequence(self._sample_seq.entropy, spawn_key=(1, int(seed)))
            self.gen.manual_seed(seed_of(seq))
        self.traces.reset()
        self._last: dict[str, Any] | None = None  # what act drew, for observe
        self._base: dict[str, Any] | None = None  # outputs at s' before the update (traces)

    def _draw(self, pi, deterministic: bool) -> torch.Tensor:
        """The unbounded action: loc (deterministic) or loc + scale * y, y ~ t(dof)."""
        if deterministic:
            return pi.loc.clone()
        return pi.loc + pi.scale * dist.standard_t(pi.df, pi.loc.shape, self.gen)

    def _to_env(self, a: torch.Tensor) -> np.ndarray:
        x = a.reshape(-1).double().numpy()
        return squash_action(x, self.action_low, self.action_high, self.cfg.action_squash,
                             self.action_dtype)  # fmt: skip

    def _row(self, obs: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.asarray(obs, dtype=np.float32).reshape(1, self.obs_size))

    # ------------------------------------------------------------------ learning
    def learn(
        self,
        key: torch.Tensor,
        v: torch.Tensor,
        v_next: torch.Tensor,
        reward: float,
        terminated: bool,
        pi,
        a: torch.Tensor,
        base: dict[str, Any],
    ) -> dict[str, float]:
        """One update from V(s) ``v`` and pi(.|s) ``pi`` (both with graph), the target's
        V(s') ``v_next`` and the executed unbounded action ``a``. ``key`` identifies the input
        at s; ``base`` holds (detached) V and pi at s' before this update, for the next step's
        trace decay: ``{"key", "v", "pi": (df, loc, scale)}``."""
        cfg, flat = self.cfg, self.flat
        # eq. 1: delta = r~ + gamma V_target(s') - V(s), no gradient
        v_next = torch.zeros_like(v_next) if terminated else v_next
        delta = cfg.reward_multiplier * float(reward) + cfg.gamma * v_next - v.detach()
        log_pi = dist.log_prob(pi, a)
        loss_value = 0.5 * delta.square()  # eq. 2 (value only, for the metrics)
        loss_policy = -delta * log_pi.detach()  # eq. 3's surrogate (for the metrics)

        # trace decay: how far the last update moved V and pi at this input
        div = torch.zeros(1)
        prev = self._base
        if cfg.traces and prev is not None and torch.equal(prev["key"], key):
            div = (
                dist.kl_approx(pi, dist.student_t(*prev["pi"]))
                + 0.5 * (v.detach() - prev["v"]).square()
            )
        delta_f, div_f = torch.cat([delta.reshape(1), div.detach().reshape(1)]).tolist()

        flat.zero_grad()
        if cfg.traces:
            (v + log_pi).sum().backward()  # g_t = grad(V + ln pi)
            decay = self.traces.decay(div_f)
            e2 = self.traces.update(flat.grad, decay)
            torch.mul(e2, -delta_f, out=flat.grad)  # -delta e2: eq. 2-3 through the traces
        else:
            decay = 1.0
            (0.5 * (delta + v.detach() - v).square() - delta * log_pi).sum().backward()
        before = [view.clone() for view, _ in self._scaled]
        self.optimizer.step()  # td-AmsProp
        for (view, factor), old in zip(self._scaled, before, strict=True):
            view.sub_(old).mul_(factor).add_(old)  # old + factor * step (lr * factor)
        self.target.update()  # t-soft update of V_target
        self._base = base
        self._last = None
        out = torch.cat([x.detach().reshape(-1)[:1] for x in (
            delta, v, loss_value, loss_policy, log_pi, dist.entropy(pi), pi.scale, pi.df,
        )]).tolist()  # fmt: skip
        names = ("delta", "value", "loss_value", "loss_policy", "log_pi", "H_pi", "scale", "dof")
        return {**dict(zip(names, out, strict=True)), "trace_decay": decay, "divergence": div_f}

    # ------------------------------------------------------------------ checkpoints
    def _common_state(self) -> dict[str, Any]:
        return {
            "config": self.cfg.to_dict(), "nets": self.nets.state_dict(),
            "target_value": self.target_value.state_dict(),
            "optimizer": self.optimizer.state_dict(), "target": self.target.state_dict(),
            "traces": self.traces.state_dict(), "last": self._last, "base": self._base,
            "generator": self.gen.get_state(),
        }  # fmt: skip

    def policy_state(self) -> dict[str, Any]:
        """The networks' weights (acting uses the policy head, and the LSTM where there is one;
        the value net is kept too, a few kB)."""
        return {k: v.detach().clone() for k, v in self.nets.state_dict().items()}

    def load_policy_state(self, state: dict[str, Any]) -> None:
        self.nets.load_state_dict(state)  # copies in place: the flat views survive
        self.flat.check_views()

    def _load_common_state(self, state: dict[str, Any]) -> None:
        self.nets.load_state_dict(state["nets"])  # copies in place: the flat views survive
        self.target_value.load_state_dict(state["target_value"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.target.load_state_dict(state["target"])
        self.traces.load_state_dict(state["traces"])
        self._last, self._base = state["last"], state["base"]
        self.gen.set_state(state["generator"])
        self.flat.check_views()


def seed_of(seq: np.random.SeedSequence) -> int:
    """A torch seed from a numpy SeedSequence (each baseline's weight and action streams)."""
    return int(seq.generate_state(1, np.uint64)[0])


def detached_row(pi, i: int) -> tuple[torch.Tensor, ...]:
    """(df, loc, scale) of row ``i`` of a batched Student-t, detached."""
    return tuple(x[i : i + 1].detach() for x in (pi.df, pi.loc, pi.scale))


def row(pi, i: int):
    """Row ``i`` of a batched Student-t (with graph)."""
    return dist.student_t(pi.df[i : i + 1], pi.loc[i : i + 1], pi.scale[i : i + 1])
