"""Baselines the FB/FF method is compared against; each implements :class:`fffb.Agent` and is
registered as a method in ``protocols.methods``.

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

from baselines.actor_critic import ActorCriticAgent, BatchedActorCritic, TimeAugmentedAgent
from baselines.config import ActorCriticConfig, LSTMConfig, TimeAugmentedConfig
from baselines.lstm import BatchedLSTM, LSTMAgent

__all__ = [
    "ActorCriticAgent",
    "ActorCriticConfig",
    "BatchedActorCritic",
    "BatchedLSTM",
    "LSTMAgent",
    "LSTMConfig",
    "TimeAugmentedAgent",
    "TimeAugmentedConfig",
]
