"""What the seed-batched baselines share: :class:`BatchedOnline`, N independent seeds of one
online actor-critic stepped together, with the update of eq. 1-3 (``baselines.common``) on
seed-batched buffers.

Parameters, optimizer state, traces and V's target carry a leading seed dimension N in the
method's layout (:class:`fffb.method.BatchedFFFB`: rows of flat [N, P] buffers viewed per tensor),
each layer is one batched product for all seeds, and one ``autograd.grad`` of the sum over seeds
puts each seed's gradient in its own row (seeds share no parameter). Each seed draws from its own
generator in a single-seed run's order, and every part is batch-invariant (:mod:`fffb.invariant`,
:mod:`fffb.blas`), so a seed gives the same numbers alone (N = 1, the registry's one-seed agent)
and in any group. A subclass builds the networks and computes, per step, V and pi at the current
input and the next (:class:`baselines.actor_critic.BatchedActorCritic`,
:class:`baselines.lstm.BatchedLSTM`); this class does the rest.

The update, per seed (:meth:`BatchedOnline._learn`): delta = r~ + gamma V_target(s') - V(s)
(eq. 1; 0 for V_target at a terminal state); with traces g = grad(V + ln pi), the trace decay
from the divergence of V and pi at this input since the last update (KL + 0.5 (V - V_old)^2),
grad = -delta e2 (fffb.traces); without, grad(0.5 delta^2 - delta ln pi) (eq. 2-3); then
td-AmsProp (with a subclass's per-tensor step factors) and the t-soft update of V's target.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from fffb import distributions as dist
from fffb.agent import Agent, squash_action
from fffb.method import OneSeedAgent, SeedGroup, column

__all__ = ["METRICS", "BatchedOnline", "OneSeed"]

#: the metrics of a step (those of ``baselines.common.OnlineActorCriticBase.learn``)
METRICS = ("delta", "value", "loss_value", "loss_policy", "log_pi", "H_pi", "scale", "dof",
           "trace_decay", "divergence")  # fmt: skip


class BatchedOnline(SeedGroup):
    """N seeds of one online actor-critic (see the module docstring), a
    :class:`fffb.method.SeedGroup`. ``act(obs[N, obs_size])`` -> env actions [N, act_size];
    ``observe(obs, action, reward[N], next_obs, terminated[N], truncated[N], live)`` -> metrics,
    name -> float64 array [N]. A seed whose ``live`` entry is False neither draws nor changes.
    ``seed_state(i)`` is seed i's state alone, the one-seed agent's (N = 1), and
    ``load_seed_state(i, state)`` puts one back.

    A subclass sets :attr:`config_types`, :attr:`parts` names and ``key_size`` (the size of the
    input that identifies a step's state, for the trace decay), builds its networks in
    :meth:`_networks` (``value`` first: its parameters lead the flat buffer), adds its per-seed
    tensors in :meth:`_rows` and clears them in :meth:`_reset_rows`, and implements ``act`` and
    ``_observe``.
    """

    modes = ("composed",)
    sampled_metrics: frozenset[str] = frozenset()
    #: the config classes this learner takes (exactly; a subclass's config is another method)
    config_types: tuple[type, ...] = ()
    #: the networks' MLP parts, for fffb.method.BatchedParts (a body and a linear head each)
    part_names = ("value", "policy")
    key_size: int

    def __init__(
        self,
        observation_size: int,
        action_low: np.ndarray,
        action_high: np.ndarray,
        seeds: list[int],
        config,
        *,
        keep_modules: bool = False,
        fused: bool = False,
        device: torch.device | str = "cpu",
    ) -> None:
        name = type(self).__name__
        if type(config) not in self.config_types:
            valid = ", ".join(c.__name__ for c in self.config_types)
            raise TypeError(f"{name} takes a config of class {valid}; got {type(config).__name__}")
        # as the one-seed baselines: one stream for the initial weights, one for the draws
        self._init_group(observation_size, action_low, action_high, seeds, config, self._networks,
                         keep_modules=keep_modules, fused=fused, device=device)  # fmt: skip
        n, dev = self.n, self.device
        #: columns [lo, hi) of the flat buffer whose td-AmsProp step is multiplied by a factor
        self.scaled: list[tuple[int, int, float]] = []
        a = self.act_size
        # every other per-seed tensor, by name (state dicts, select, waiting seeds use them all)
        self.rows: dict[str, torch.Tensor] = {
            "last_a": torch.zeros(n, 1, a, device=dev),  # what act drew (unbounded), for observe
            "has_last": torch.zeros(n, dtype=torch.bool, device=dev),
            # V and pi at the last update's next input, before it, for the trace decay
            "base.key": torch.zeros(n, 1, self.key_size, device=dev),
            "base.v": torch.zeros(n, 1, device=dev),
            **{f"base.{k}": torch.ones(n, 1, a, device=dev) for k in ("df", "loc", "scale")},
            "has_base": torch.zeros(n, dtype=torch.bool, device=dev),
            **self._rows(),
        }

    # ------------------------------------------------------------------ subclass parts
    def _networks(self, gen: torch.Generator) -> nn.Module:
        raise NotImplementedError

    def _rows(self) -> dict[str, torch.Tensor]:
        """The subclass's per-seed tensors (leading dimension N) and their initial values."""
        return {}

    def _reset_rows(self, idx) -> None:
        """Episode start of rows ``idx`` for the subclass's tensors."""

    @property
    def agent_class(self) -> type[Agent]:
        """The single-seed agent a row behaves as (``fffb.agent.BatchedAgent``)."""
        raise NotImplementedError

    def scale_step(self, names: list[str], factor: float) -> None:
        """Multiply td-AmsProp's step of the parameters ``names`` (contiguous in the flat buffer,
        e.g. one module's) by ``factor``: their learning rate is lr * factor."""
        ids = sorted(self.param_names.index(k) for k in names)
        if not ids or ids != list(range(ids[0], ids[0] + len(ids))):
            raise ValueError("scale_step needs parameters that are contiguous in the flat buffer")
        lo = self.layout.offsets[ids[0]]
        hi = self.layout.offsets[ids[-1]] + self.layout.numels[ids[-1]]
        if factor != 1.0:
            self.scaled.append((lo, hi, float(factor)))

    # ------------------------------------------------------------------ buffers and views
    def _row_tensors(self) -> dict[str, torch.Tensor]:
        return self.rows

    def _select_rows(self, idx: torch.Tensor) -> None:
        self.rows = {k: v[idx] for k, v in self.rows.items()}

    #: whether act() has drawn the action observe() learns from, per seed
    has_last = property(lambda self: self.rows["has_last"])

    # ------------------------------------------------------------------ episodes and acting
    def reset(self, index=None, seed: int | None = None) -> None:
        """Episode start for seeds ``index`` (all by default): the traces and the subclass's
        episode state restart. An episode ``seed`` reseeds their generators, so this episode's
        draws are reproducible alone."""
        idx = self._episode_rows(index, seed)
        self.traces.reset(idx)
        self.rows["has_last"][idx] = False
        self.rows["has_base"][idx] = False
        self._reset_rows(idx)

    def _draw(self, pi, deterministic: bool, mask) -> torch.Tensor:
        """The unbounded actions [N, 1, act]: pi's location (deterministic) or loc + scale y,
        y ~ t(df) from each live seed's generator, as a single-seed run draws it."""
        if deterministic:
            return pi.loc.clone()
        rows = range(self.n) if mask is None else mask.nonzero().flatten().tolist()
        shape, cpu = (self.n, 1, self.act_size), torch.device("cpu")
        x, gamma = torch.zeros(shape, device=cpu), torch.ones(shape, device=cpu)
        df = pi.df.cpu()  # (no copy on the CPU)
        for i in rows:
            x[i], gamma[i] = dist.standard_t_draws(df[i], shape[1:], self.gens[i])
        y = dist.standard_t_from(pi.df, x.to(self.device), gamma.to(self.device))
        return pi.loc + pi.scale * y

    def _set(self, name: str, value: torch.Tensor, mask) -> None:
        """rows[name] = value, on the live rows only when ``mask`` is given."""
        if mask is None:
            self.rows[name] = value
        else:
            m = mask.view(-1, *([1] * (value.dim() - 1)))
            self.rows[name] = torch.where(m, value, self.rows[name])

    def _to_env(self, a: torch.Tensor) -> np.ndarray:
        return squash_action(a[:, 0].double().cpu().numpy(), self.action_low, self.action_high,
                             self.cfg.action_squash, self.action_dtype)  # fmt: skip

    # ------------------------------------------------------------------ learning
    def _observe(self, obs, reward, next_obs, terminated, truncated, mask):
        """The update of every seed (``SeedGroup.observe`` puts the waiting ones back after):
        a subclass's V and pi at the current input and the next, then :meth:`_learn`."""
        raise NotImplementedError

    def _learn(self, key, values, v_next, pis, reward, terminated, next_key):
        """One update from V at (s, s') ``values`` [N, 2] and pi at both ``pis`` [N, 2, act]
        (column 0 with graph; column 1, before the update, kept for the next trace decay), the
        target's V(s') ``v_next`` [N, 1], the step's ``reward`` and ``terminated`` (as the envs
        give them) and the inputs that identify s and s' (``key``, ``next_key``: [N, 1, k])."""
        cfg, n = self.cfg, self.n
        terminated = self._tensor(terminated, bool, n)
        reward = self._tensor(reward, np.float64, (n, 1))
        v_next = v_next.masked_fill(terminated[:, None], 0.0)  # V(s') = 0 at a terminal state
        v, pi = values[:, :1], column(pis, 0)
        delta = (cfg.reward_multiplier * reward).float() + cfg.gamma * v_next - v.detach()  # eq. 1
        log_pi = dist.log_prob(pi, self.rows["last_a"])  # [N, 1]

        # trace decay: how far the last update moved V and pi at this input
        div = torch.zeros(n, 1, device=self.device)
        if cfg.traces:
            same = self.rows["has_base"] & (self.rows["base.key"] == key).flatten(1).all(1)
            if bool(same.any()):
                old = dist.student_t(*(self.rows[f"base.{k}"] for k in ("df", "loc", "scale")))
                with torch.no_grad():  # a statistic, no gradient
                    full = (dist.kl_approx(pi, old)
                            + 0.5 * (v.detach() - self.rows["base.v"]).square())  # fmt: skip
                div = torch.where(same[:, None], full, 0.0)

        leaves = list(self.params.values())
        if cfg.traces:  # g_t = grad(V + ln pi); grad = -delta e2 (eq. 2-3 through the traces)
            decay = self.traces.decay(div[:, 0])
            parts = torch.autograd.grad((v + log_pi).sum(), leaves, allow_unused=True)
            tr, neg_delta = self.traces, (-delta[:, 0].double()).float()[:, None]
            if self.fused:  # one pass for the traces and grad = 0 grad - delta e2 (fffb.fused)
                from fffb import fused

                g = self._write(parts, scratch=True)
                self.grad.zero_()
                fused.gradient(g, self.grad, tr.e1, tr.e2,
                               (tr.gamma * tr.lambda1 * decay).float()[:, None],
                               (tr.gamma * tr.lambda2 * decay).float()[:, None],
                               torch.zeros(n, 1, device=self.device), neg_delta, False)  # fmt: skip
            else:
                e2 = tr.update(self._write(parts), decay)
                torch.mul(e2, neg_delta, out=self.grad)
        else:
            decay = torch.ones(n, dtype=torch.float64, device=self.device)
            loss = 0.5 * (delta + v.detach() - v).square() - delta * log_pi
            self._write(torch.autograd.grad(loss.sum(), leaves, allow_unused=True))
        before = [self.flat[:, lo:hi].clone() for lo, hi, _ in self.scaled]
        self.optimizer.step()  # td-AmsProp
        for (lo, hi, factor), old in zip(self.scaled, before, strict=True):
            self.flat[:, lo:hi].sub_(old).mul_(factor).add_(old)  # old + factor * step
        self.target.update()  # t-soft update of V_target
        # own copies: a waiting seed's row is written back into them (observe)
        self.rows.update({"base.key": next_key.contiguous(),
                          "base.v": values[:, 1:].detach().contiguous(),
                          **{f"base.{k}": getattr(pis, k)[:, 1:].detach().contiguous()
                             for k in ("df", "loc", "scale")}})  # fmt: skip
        self.rows["has_base"] = torch.ones_like(self.rows["has_base"])
        self.rows["has_last"] = torch.zeros_like(self.rows["has_last"])
        first = lambda x: x.detach().reshape(n, -1)[:, :1].double()  # noqa: E731
        out = torch.cat([first(x) for x in (
            delta, v, 0.5 * delta.square(), -delta * log_pi.detach(), log_pi, dist.entropy(pi),
            pi.scale, pi.df, decay, div,
        )], dim=1).cpu().numpy()  # fmt: skip
        return {name: out[:, j] for j, name in enumerate(METRICS)}

    def _write(self, parts, scratch: bool = False) -> torch.Tensor:
        """Write the per-tensor gradients of one autograd.grad call into the flat gradient
        buffer (or, ``scratch``, into a scratch [N, P] buffer kept while the batch's shape is),
        and return that buffer."""
        return self._gather(parts, self._scratch_grad() if scratch else self.grad)


class OneSeed(OneSeedAgent):
    """The one-seed :class:`fffb.Agent` of a :class:`BatchedOnline` (``batched_class``): its
    N = 1 case (:class:`fffb.method.OneSeedAgent`), whose config must be of ``config_class``
    (its default when none is given)."""

    modes = ("composed",)
    batched_class: type[BatchedOnline]
    config_class: type

    def __init__(
        self,
        observation_size: int,
        action_low: np.ndarray,
        action_high: np.ndarray,
        seed: int = 0,
        config=None,
        device: torch.device | str = "cpu",
    ) -> None:
        cfg = config if config is not None else self.config_class()
        if type(cfg) is not self.config_class:
            raise TypeError(f"{type(self).__name__} takes a config of class "
                            f"{self.config_class.__name__}; got {type(cfg).__name__}")  # fmt: skip
        super().__init__(observation_size, action_low, action_high, seed, cfg, device)
