"""``actor-critic`` (section 2.1's "traditional RL") and ``time-augmented`` (the same with the
normalised elapsed time t / T_max appended to the state, after Musial et al. 2007).

Networks: pi(a|s) is ``fffb.networks.StudentTHead`` and V(s) is ``fffb.networks.ValueNet``, the
method's pi_FB and V (3 x 100, LayerNorm + SiLU, learned Student-t dof). One online update per
step, eq. 1-3. :class:`BatchedActorCritic` steps N seeds at once (the registry's runs use it, a
seed alone as N = 1: :class:`ActorCriticAgent`, :class:`TimeAugmentedAgent`);
:class:`ActorCriticReference` is the same update written one operation after the other on
``nn.Module`` networks (``baselines.common``), which the tests compare it with.

>>> import numpy as np
>>> from baselines.actor_critic import TimeAugmentedAgent
>>> from baselines.config import TimeAugmentedConfig
>>> agent = TimeAugmentedAgent(5, np.array([-1.0]), np.array([1.0]), seed=0,
...                            config=TimeAugmentedConfig(max_episode_steps=1000))
>>> agent.reset(); agent.state_input(np.zeros(5), 500).tolist()[0][-1]
0.5
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import torch
from torch import nn

from baselines.batched import BatchedOnline, OneSeed
from baselines.common import OnlineActorCriticBase, detached_row, row
from baselines.config import ActorCriticConfig, TimeAugmentedConfig
from fffb.networks import StudentTHead, ValueNet, init_linear_

__all__ = [
    "ActorCriticAgent",
    "ActorCriticNetworks",
    "ActorCriticReference",
    "BatchedActorCritic",
    "TimeAugmentedAgent",
    "TimeAugmentedReference",
]


class ActorCriticNetworks(nn.Module):
    """V(x) and pi(a|x); ``value`` first, so its parameters lead the flat buffer."""

    def __init__(self, in_size: int, act_size: int, cfg: ActorCriticConfig, gen: torch.Generator):
        super().__init__()
        self.value = ValueNet(in_size, cfg)  # V(s): the method's value net
        self.policy = StudentTHead(
            in_size, act_size, cfg.hidden_sizes, affine=cfg.layer_norm_affine, dof=cfg.dof,
            dof_min=cfg.dof_min, scale_min=cfg.scale_min,
        )  # fmt: skip  # pi(a|s): the method's pi_FB head
        init_linear_(self, gen)


class ActorCriticReference(OnlineActorCriticBase):
    """The readable one-seed reference of :class:`BatchedActorCritic` (the tests compare the two):
    online actor-critic, Student-t pi(a|s), V(s), TD error (eq. 1), 0.5 delta^2 (eq. 2),
    -delta ln pi (eq. 3); td-AmsProp, adaptive traces, t-soft target (the method's parts), one
    operation after the other on ``nn.Module`` networks (``baselines.common``).

    The network input is :meth:`state_input` (the observation; subclasses append to it). ``act``
    counts the steps of the episode (``t``), so a subclass can read the elapsed time.
    """

    config_class = ActorCriticConfig

    def __init__(
        self,
        observation_size: int,
        action_low: np.ndarray,
        action_high: np.ndarray,
        seed: int = 0,
        config: ActorCriticConfig | None = None,
    ) -> None:
        cfg = config if config is not None else self.config_class()
        if not isinstance(cfg, self.config_class):
            raise TypeError(f"{type(self).__name__} needs a {self.config_class.__name__}")
        super().__init__(observation_size, action_low, action_high, seed, cfg)
        in_size = self.input_size()
        with torch.random.fork_rng(devices=[]):  # default inits must not touch the global RNG
            nets = ActorCriticNetworks(in_size, self.act_size, cfg, self.init_gen)
        self._setup(nets)
        self.reset()

    def input_size(self) -> int:
        return self.obs_size

    def state_input(self, obs: np.ndarray, t: int) -> torch.Tensor:
        """The network input for ``obs`` seen at step ``t`` of the episode: here the obs."""
        return self._row(obs)

    def reset(self, seed: int | None = None) -> None:
        super().reset(seed)
        self.t = 0  # steps acted in this episode

    @torch.no_grad()
    def act(
        self, obs: np.ndarray, mode: str = "composed", deterministic: bool = False
    ) -> np.ndarray:
        self.check_mode(mode)
        pi = self.nets.policy(self.state_input(obs, self.t))
        a = self._draw(pi, deterministic)
        self._last = {"a": a, "t": self.t}
        self.t += 1
        return self._to_env(a)

    def observe(self, obs, action, reward, next_obs, terminated, truncated) -> dict[str, float]:
        if self._last is None:
            raise RuntimeError("observe() needs the act() of the same step first")
        last = self._last
        s = self.state_input(obs, last["t"])
        s1 = self.state_input(next_obs, last["t"] + 1)
        both = torch.cat([s, s1])
        with torch.no_grad():
            v_next = self.target_value(s1)
        values = self.nets.value(both)  # row 1: V(s') before the update (trace decay)
        pis = self.nets.policy(both)
        base = {"key": s1, "v": values[1:].detach(), "pi": detached_row(pis, 1)}
        return self.learn(s, values[:1], v_next, reward, terminated, row(pis, 0), last["a"], base)

    def state_dict(self) -> dict[str, Any]:
        return copy.deepcopy({**self._common_state(), "t": self.t})

    def load_state_dict(self, state: dict[str, Any]) -> None:
        state = copy.deepcopy(state)
        self._load_common_state(state)
        self.t = int(state["t"])


class TimeAugmentedReference(ActorCriticReference):
    """:class:`ActorCriticReference` whose state is [s, t / T_max] (t = steps since the episode
    start, T_max = ``config.max_episode_steps``): a time-dependent policy pi(a|s, t)."""

    config_class = TimeAugmentedConfig

    def input_size(self) -> int:
        return self.obs_size + 1

    def state_input(self, obs: np.ndarray, t: int) -> torch.Tensor:
        tau = torch.tensor([[t / self.cfg.max_episode_steps]], dtype=torch.float32)
        return torch.cat([self._row(obs), tau], dim=1)


class BatchedActorCritic(BatchedOnline):
    """N independent seeds of ``actor-critic`` (or ``time-augmented``, by the config's class)
    stepped together (``baselines.batched``: the method's seed-batched layout and
    batch-invariant parts), so a seed gives the same numbers alone (N = 1,
    :class:`ActorCriticAgent`) and in any group; its update is :class:`ActorCriticReference`'s,
    computed bit for bit the same with the eager kernels. ``fused``: :mod:`fffb.fused`'s kernels
    for the traces and the optimizer (a speed option; the same arithmetic, rounded otherwise).
    """

    config_types = (ActorCriticConfig, TimeAugmentedConfig)

    def __init__(self, observation_size, action_low, action_high, seeds, config=None,
                 **kwargs) -> None:  # fmt: skip
        config = config if config is not None else ActorCriticConfig()
        self.time_input = isinstance(config, TimeAugmentedConfig)
        self.key_size = int(observation_size) + (1 if self.time_input else 0)
        super().__init__(observation_size, action_low, action_high, seeds, config, **kwargs)

    def _networks(self, gen: torch.Generator) -> nn.Module:
        return ActorCriticNetworks(self.key_size, self.act_size, self.cfg, gen)

    def _rows(self) -> dict[str, torch.Tensor]:
        zero = torch.zeros(self.n, dtype=torch.int64, device=self.device)
        return {"t": zero, "last_t": zero.clone()}  # steps acted this episode; act's step

    def _reset_rows(self, idx) -> None:
        self.rows["t"][idx] = 0

    @property
    def agent_class(self) -> type[ActorCriticAgent]:
        return TimeAugmentedAgent if self.time_input else ActorCriticAgent

    def state_input(self, obs, t: torch.Tensor) -> torch.Tensor:
        """The networks' input [N, 1, in] for observations ``obs`` [N, obs] seen at the
        episode's steps ``t`` [N]: the observation, and for ``time-augmented`` t / T_max (the
        division in float64, as Python's, then rounded to float32)."""
        s = self._obs(obs)
        if not self.time_input:
            return s
        clock = (t.double() / self.cfg.max_episode_steps).float()
        return torch.cat([s, clock.view(self.n, 1, 1)], dim=-1)

    @torch.no_grad()
    def act(self, obs, mode: str = "composed", deterministic: bool = False, live=None):
        """Env-space actions [N, act_size] from pi(a|x); advances the live seeds' clocks."""
        self.check_mode(mode)
        mask = self._live(live)
        t = self.rows["t"]
        pi = self.parts.student_t("policy", self.state_input(obs, t))
        a = self._draw(pi, deterministic, mask)
        self._set("last_a", a, mask)
        self._set("last_t", t.clone(), mask)
        self._set("has_last", torch.ones_like(self.rows["has_last"]), mask)
        self.rows["t"] = t + (1 if mask is None else mask.to(torch.int64))
        return self._to_env(a)

    def _observe(self, obs, reward, next_obs, terminated, truncated, mask):
        last_t = self.rows["last_t"]
        s, s1 = self.state_input(obs, last_t), self.state_input(next_obs, last_t + 1)
        both = torch.cat([s, s1], dim=1)  # column 1: the next input, before the update
        with torch.no_grad():
            v_next = self.target_parts.value(s1)
        values = self.parts.value(both)  # [N, 2]
        pis = self.parts.student_t("policy", both)
        return self._learn(s, values, v_next, pis, reward, terminated, s1)


class ActorCriticAgent(OneSeed):
    """Online actor-critic (section 2.1's "traditional RL"): Student-t pi(a|s), V(s), eq. 1-3,
    with the method's td-AmsProp, adaptive traces and t-soft target; the N = 1 case of
    :class:`BatchedActorCritic` (same code; ``nets`` is the seed's nn.Module copy, whose
    parameters view the batched buffers, for inspection)."""

    config_class = ActorCriticConfig
    batched_class = BatchedActorCritic

    t = property(lambda self: int(self.core.rows["t"][0]))

    def state_input(self, obs: np.ndarray, t: int) -> torch.Tensor:
        """The network input [1, in] for ``obs`` seen at step ``t`` of the episode."""
        clock = torch.tensor([t], dtype=torch.int64, device=self.core.device)
        return self.core.state_input(np.asarray(obs)[None], clock)[0]


class TimeAugmentedAgent(ActorCriticAgent):
    """:class:`ActorCriticAgent` whose state is [s, t / T_max] (t = steps since the episode
    start, T_max = ``config.max_episode_steps``): a time-dependent policy pi(a|s, t)."""

    config_class = TimeAugmentedConfig
