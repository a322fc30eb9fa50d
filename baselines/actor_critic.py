"""``actor-critic`` (section 2.1's "traditional RL") and ``time-augmented`` (the same with the
normalised elapsed time t / T_max appended to the state, after Musial et al. 2007).

Networks: pi(a|s) is ``fffb.networks.StudentTHead`` and V(s) is ``fffb.networks.ValueNet``, the
method's pi_FB and V (3 x 100, LayerNorm + SiLU, learned Student-t dof). One online update per
step, eq. 1-3 (``baselines.common``).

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

from baselines.common import OnlineActorCriticBase, detached_row, row
from baselines.config import ActorCriticConfig, TimeAugmentedConfig
from fffb.networks import StudentTHead, ValueNet, init_linear_

__all__ = ["ActorCriticAgent", "ActorCriticNetworks", "TimeAugmentedAgent"]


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


class ActorCriticAgent(OnlineActorCriticBase):
    """Online actor-critic: Student-t pi(a|s), V(s), TD error (eq. 1), 0.5 delta^2 (eq. 2),
    -delta ln pi (eq. 3); td-AmsProp, adaptive traces, t-soft target (the method's parts).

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


class TimeAugmentedAgent(ActorCriticAgent):
    """:class:`ActorCriticAgent` whose state is [s, t / T_max] (t = steps since the episode
    start, T_max = ``config.max_episode_steps``): a time-dependent policy pi(a|s, t)."""

    config_class = TimeAugmentedConfig

    def input_size(self) -> int:
        return self.obs_size + 1

    def state_input(self, obs: np.ndarray, t: int) -> torch.Tensor:
        tau = torch.tensor([[t / self.cfg.max_episode_steps]], dtype=torch.float32)
        return torch.cat([self._row(obs), tau], dim=1)
