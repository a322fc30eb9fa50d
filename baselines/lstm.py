"""``lstm``: a recurrent actor-critic, trained online with truncated backpropagation through time.

Architecture: x_t = [s_t, u(a_{t-1})] (u = tanh(a/2) of the unbounded previous draw, as the
method's h^a input; zeros at the episode start) -> one-layer ``torch.nn.LSTM`` (100 units) ->
h_t; the heads see [s_t, h_t] (``skip_obs``) and are the method's: V = ``fffb.networks.ValueNet``,
pi = ``fffb.networks.StudentTHead`` (3 x 100, LayerNorm + SiLU). By default one LSTM trunk is
shared by pi and V; ``shared_lstm=False`` gives V its own LSTM over the same inputs (as
sb3-contrib's RecurrentPPO), so value updates do not move the policy's features. The t-soft
target copies the value head, fed with the online (value) LSTM's detached h_{t+1}.

Truncated BPTT ("stored-state" window, as R2D2's stored state without burn-in): ``act`` runs
the LSTM one step without gradient and keeps the last K inputs together with the LSTM states
that preceded the oldest of them. Each ``observe`` re-runs the LSTM, with gradient, from that
stored (detached) state over those K inputs and x_{t+1}; ln pi(a_t | h_t) and V(s_t, h_t) are
backpropagated through the K steps. The re-run also gives the outputs at t+1 before the update,
for the trace decay (their window starts one step earlier than the next step's re-run: the
decay also sees that small context shift). The update itself is eq. 1-3 with the method's
td-AmsProp, adaptive traces and t-soft target (``baselines.common``).
"""

from __future__ import annotations

import copy
import math
from typing import Any

import numpy as np
import torch
from torch import nn

from baselines.common import OnlineActorCriticBase, detached_row, row
from baselines.config import LSTMConfig
from fffb.networks import StudentTHead, ValueNet, init_linear_

__all__ = ["LSTMAgent", "LSTMNetworks"]


class LSTMNetworks(nn.Module):
    """V([s, h]), the LSTM and pi(a|[s, h]); ``value`` first (it leads the flat buffer)."""

    def __init__(self, obs_size: int, act_size: int, cfg: LSTMConfig, gen: torch.Generator):
        super().__init__()
        in_size = obs_size + (0 if cfg.action_input == "none" else act_size)
        head_in = cfg.lstm_units + (obs_size if cfg.skip_obs else 0)
        self.value = ValueNet(head_in, cfg)
        self.lstm = nn.LSTM(in_size, cfg.lstm_units, num_layers=1, batch_first=True)
        self.value_lstm = (
            None if cfg.shared_lstm else nn.LSTM(in_size, cfg.lstm_units, batch_first=True)
        )
        self.policy = StudentTHead(
            head_in, act_size, cfg.hidden_sizes, affine=cfg.layer_norm_affine, dof=cfg.dof,
            dof_min=cfg.dof_min, scale_min=cfg.scale_min,
        )  # fmt: skip
        init_linear_(self, gen)
        # PyTorch's default LSTM init, U(-1/sqrt(H), 1/sqrt(H)), from the generator
        bound = 1.0 / math.sqrt(cfg.lstm_units)
        h = cfg.lstm_units  # gate order i, f, g, o
        with torch.no_grad():
            for lstm in self.lstms():
                for p in lstm.parameters():
                    nn.init.uniform_(p, -bound, bound, generator=gen)
                lstm.bias_ih_l0[h : 2 * h].add_(cfg.forget_bias)

    def lstms(self) -> list[nn.LSTM]:
        """The policy's LSTM, then V's own (absent when shared)."""
        return [self.lstm] + ([] if self.value_lstm is None else [self.value_lstm])

    def run(self, x: torch.Tensor, states: tuple) -> tuple[torch.Tensor, torch.Tensor, tuple]:
        """Features of pi and of V over ``x`` (1, L, in) from ``states`` ((h, c) per LSTM):
        (h_pi (L, H), h_V (L, H), new states)."""
        outs, new = [], []
        for lstm, hc in zip(self.lstms(), states, strict=True):
            out, hc = lstm(x, hc)
            outs.append(out[0])
            new.append(hc)
        return outs[0], outs[-1], tuple(new)


class LSTMAgent(OnlineActorCriticBase):
    """Recurrent actor-critic pi(a | s_<=t, a_<t) with a K-step truncated-BPTT window (module
    docstring). ``act`` advances the LSTM state; ``observe`` learns and does not advance it."""

    def __init__(
        self,
        observation_size: int,
        action_low: np.ndarray,
        action_high: np.ndarray,
        seed: int = 0,
        config: LSTMConfig | None = None,
    ) -> None:
        cfg = config if config is not None else LSTMConfig()
        if not isinstance(cfg, LSTMConfig):
            raise TypeError("LSTMAgent needs an LSTMConfig")
        super().__init__(observation_size, action_low, action_high, seed, cfg)
        with torch.random.fork_rng(devices=[]):
            nets = LSTMNetworks(self.obs_size, self.act_size, cfg, self.init_gen)
        self._setup(nets)
        for lstm in nets.lstms():  # the recurrent trunk(s) learn at lr * lstm_lr_scale
            self.scale_step(list(lstm.parameters()), cfg.lstm_lr_scale)
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        super().reset(seed)
        zero = torch.zeros(1, 1, self.cfg.lstm_units)
        self.hc = tuple((zero, zero) for _ in self.nets.lstms())  # (h, c) per LSTM, before x_t
        self.prev_a = torch.zeros(1, self.act_size)  # a_{t-1} (unbounded)
        self.inputs: list[torch.Tensor] = []  # the last K inputs x_{t-K+1..t}
        self.starts: list[tuple] = []  # the states before each

    def _input(self, s: torch.Tensor, prev_a: torch.Tensor) -> torch.Tensor:
        kind = self.cfg.action_input
        if kind == "none":
            return s
        return torch.cat([s, torch.tanh(0.5 * prev_a) if kind == "squashed" else prev_a], dim=1)

    def _heads_input(self, s: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        return torch.cat([s, h], dim=1) if self.cfg.skip_obs else h

    @torch.no_grad()
    def act(
        self, obs: np.ndarray, mode: str = "composed", deterministic: bool = False
    ) -> np.ndarray:
        self.check_mode(mode)
        s = self._row(obs)
        x = self._input(s, self.prev_a)
        h_pi, _, hc = self.nets.run(x.unsqueeze(0), self.hc)
        a = self._draw(self.nets.policy(self._heads_input(s, h_pi)), deterministic)
        self.inputs.append(x)
        self.starts.append(self.hc)
        if len(self.inputs) > self.cfg.window:
            del self.inputs[0], self.starts[0]
        self.hc, self.prev_a = hc, a
        self._last = {"a": a}
        return self._to_env(a)

    def observe(self, obs, action, reward, next_obs, terminated, truncated) -> dict[str, float]:
        if self._last is None:
            raise RuntimeError("observe() needs the act() of the same step first")
        a = self._last["a"]
        s, s1 = self._row(obs), self._row(next_obs)
        x1 = self._input(s1, a)  # what act will feed at t+1
        seq = torch.cat([*self.inputs, x1]).unsqueeze(0)  # (1, L + 1, in)
        start = tuple((h.detach(), c.detach()) for h, c in self.starts[0])
        h_pi, h_v, _ = self.nets.run(seq, start)  # TBPTT over the window
        s_both = torch.cat([s, s1])  # rows: t (learnt through the window) and t+1
        pi_in, v_in = self._heads_input(s_both, h_pi[-2:]), self._heads_input(s_both, h_v[-2:])
        with torch.no_grad():
            v_next = self.target_value(v_in[1:].detach())
        values = self.nets.value(v_in)
        pis = self.nets.policy(pi_in)
        base = {"key": x1, "v": values[1:].detach(), "pi": detached_row(pis, 1)}
        key = self.inputs[-1]
        return self.learn(key, values[:1], v_next, reward, terminated, row(pis, 0), a, base)

    def state_dict(self) -> dict[str, Any]:
        return copy.deepcopy({
            **self._common_state(), "hc": self.hc, "prev_a": self.prev_a,
            "inputs": list(self.inputs), "starts": list(self.starts),
        })  # fmt: skip

    def load_state_dict(self, state: dict[str, Any]) -> None:
        state = copy.deepcopy(state)
        self._load_common_state(state)
        self.hc = tuple(tuple(hc) for hc in state["hc"])
        self.prev_a = state["prev_a"]
        self.inputs = list(state["inputs"])
        self.starts = [tuple(tuple(hc) for hc in x) for x in state["starts"]]
