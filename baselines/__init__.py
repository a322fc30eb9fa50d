"""Baselines the FB/FF method is compared against; each implements :class:`fffb.Agent` and
registers itself in ``protocols.methods`` when this package is imported.

| name | agent | config |
| --- | --- | --- |
| ``actor-critic`` | :class:`ActorCriticAgent`: section 2.1's "traditional RL", pi(a|s), V(s) | :class:`ActorCriticConfig` |
| ``time-augmented`` | :class:`TimeAugmentedAgent`: the same with [s, t / T_max] | :class:`TimeAugmentedConfig` |
| ``lstm`` | :class:`LSTMAgent`: LSTM over (s, previous a), K-step truncated BPTT | :class:`LSTMConfig` |

All act in ``mode="composed"`` only (another mode is a ValueError naming the valid one). They
reuse the method's parts (networks, td-AmsProp, adaptive traces, t-soft target, reward scale
1 - gamma, sigmoid squashing); see ``baselines/README.md``.
"""  # noqa: E501

from __future__ import annotations

import numpy as np

from baselines.actor_critic import ActorCriticAgent, TimeAugmentedAgent
from baselines.config import ActorCriticConfig, LSTMConfig, TimeAugmentedConfig
from baselines.lstm import LSTMAgent
from protocols import methods

__all__ = [
    "ActorCriticAgent",
    "ActorCriticConfig",
    "LSTMAgent",
    "LSTMConfig",
    "TimeAugmentedAgent",
    "TimeAugmentedConfig",
]

_BASELINES = (
    ("actor-critic", ActorCriticAgent, ActorCriticConfig,
     "baseline: online actor-critic, Student-t pi(a|s) and V(s) (section 2.1, eq. 1-3)"),
    ("time-augmented", TimeAugmentedAgent, TimeAugmentedConfig,
     "baseline: actor-critic with the elapsed time t / T_max in the state (Musial et al.)"),
    ("lstm", LSTMAgent, LSTMConfig,
     "baseline: recurrent actor-critic, LSTM over (s, previous a), truncated BPTT"),
)  # fmt: skip


def _factory(agent_class, config_class):
    def factory(
        observation_size: int, action_low: np.ndarray, action_high: np.ndarray, seed: int,
        **overrides,
    ):  # fmt: skip
        config = config_class(**overrides)
        return agent_class(observation_size, action_low, action_high, seed, config)

    factory.__name__ = f"make_{agent_class.__name__}"
    return factory


for _name, _agent, _config, _description in _BASELINES:
    methods.register(
        _name, _factory(_agent, _config), modes=_agent.modes, description=_description,
        config_class=_config,
    )  # fmt: skip
