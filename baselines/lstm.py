"""``lstm``: a recurrent actor-critic, trained online with truncated backpropagation through time.

Architecture: x_t = [s_t, u(a_{t-1})] (u = tanh(a/2) of the unbounded previous draw, as the
method's h^a input; zeros at the episode start) -> one-layer LSTM (100 units, ``nn.LSTM``'s) ->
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

:class:`BatchedLSTM` runs N seeds at once (``baselines.batched``) with the LSTM cell written
out, the same parameters (an ``nn.LSTM``'s, so the initial values are the reference's); the
registry's :class:`LSTMAgent` is its N = 1 case. :class:`LSTMReference` is the same algorithm
on ``torch.nn.LSTM``, one seed at a time, which the tests compare it with (to rounding).
"""

from __future__ import annotations

import copy
import math
from typing import Any

import numpy as np
import torch
from torch import nn

from baselines.batched import BatchedOnline, OneSeed
from baselines.common import OnlineActorCriticBase, detached_row, row
from baselines.config import LSTMConfig
from fffb import invariant
from fffb.networks import StudentTHead, ValueNet, batched_linear, init_linear_

__all__ = ["BatchedLSTM", "LSTMAgent", "LSTMNetworks", "LSTMReference"]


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


class LSTMReference(OnlineActorCriticBase):
    """The readable one-seed reference of :class:`BatchedLSTM` (the tests compare the two):
    recurrent actor-critic pi(a | s_<=t, a_<t) with a K-step truncated-BPTT window (module
    docstring) on ``torch.nn.LSTM``. ``act`` advances the LSTM state; ``observe`` learns and does
    not advance it."""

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
            raise TypeError("LSTMReference needs an LSTMConfig")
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


class BatchedLSTM(BatchedOnline):
    """N independent seeds of ``lstm`` stepped together (``baselines.batched``), so a seed gives
    the same numbers alone (N = 1, :class:`LSTMAgent`) and in any group. The algorithm is
    :class:`LSTMReference`'s; the LSTM cell is written out (gates i, f, g, o as ``nn.LSTM``'s:
    ``x W_ih^T + b_ih + h W_hh^T + b_hh``, c' = f c + i g, h' = o tanh(c')) with batched
    products and the batch-invariant sigmoid, where ``nn.LSTM`` calls one fused kernel, so it
    computes the reference's numbers to float32 rounding, not bit for bit.

    The window is kept per seed, right-aligned in [N, K, ...] buffers: the last K inputs, the
    LSTM states before each, and how many of them this episode has (``count``, <= K). Each
    update re-runs the LSTM over all K positions and x_{t+1} from the state before the oldest
    valid input; a seed with fewer than K inputs (its episode's first steps) holds that state
    through the positions before its first input, so its re-run is the reference's shorter one.
    """

    config_types = (LSTMConfig,)

    def __init__(self, observation_size, action_low, action_high, seeds, config=None,
                 **kwargs) -> None:  # fmt: skip
        config = config if config is not None else LSTMConfig()
        if type(config) is LSTMConfig:
            act = int(np.asarray(action_low).size)
            self.key_size = int(observation_size) + (0 if config.action_input == "none" else act)
        super().__init__(observation_size, action_low, action_high, seeds, config, **kwargs)
        self.lstm_names = [[k for k in self.param_names if k.startswith(f"{m}.")]
                           for m in ("lstm", "value_lstm") if hasattr(self._template, m)
                           and getattr(self._template, m) is not None]  # fmt: skip
        for names in self.lstm_names:  # the recurrent trunk(s) learn at lr * lstm_lr_scale
            self.scale_step(names, self.cfg.lstm_lr_scale)

    def _networks(self, gen: torch.Generator) -> nn.Module:
        return LSTMNetworks(self.obs_size, self.act_size, self.cfg, gen)

    def _lstm_count(self) -> int:
        return 1 if self.cfg.shared_lstm else 2

    def _rows(self) -> dict[str, torch.Tensor]:
        n, k, h, dev = self.n, self.cfg.window, self.cfg.lstm_units, self.device
        out = {"prev_a": torch.zeros(n, 1, self.act_size, device=dev),  # a_{t-1} (unbounded)
               "inputs": torch.zeros(n, k, self.key_size, device=dev),  # x_{t-K+1..t}
               "count": torch.zeros(n, dtype=torch.int64, device=dev)}  # fmt: skip
        for j in range(self._lstm_count()):  # per LSTM: (h, c) before x_t; before each input
            for part in ("h", "c"):
                out[f"{part}{j}"] = torch.zeros(n, 1, h, device=dev)
                out[f"start_{part}{j}"] = torch.zeros(n, k, h, device=dev)
        return out

    def _reset_rows(self, idx) -> None:
        names = ["prev_a", "inputs", "count"] + [
            f"{pre}{part}{j}"
            for pre in ("", "start_")
            for part in "hc"
            for j in range(self._lstm_count())
        ]
        for name in names:
            self.rows[name][idx] = 0

    @property
    def agent_class(self) -> type[LSTMAgent]:
        return LSTMAgent

    def _weights(self, j: int):
        """LSTM j's (0: pi's, 1: V's own) parameter views: W_ih, b_ih, W_hh, b_hh."""
        prefix = "lstm" if j == 0 else "value_lstm"
        return [self.params[f"{prefix}.{k}_l0"] for k in
                ("weight_ih", "bias_ih", "weight_hh", "bias_hh")]  # fmt: skip

    def _projection(self, j: int, x):
        """The input part of LSTM j's gates, x W_ih^T + b_ih, for all seeds and positions:
        x [N, L, in] -> [N, L, 4H]."""
        w_ih, b_ih, _, _ = self._weights(j)
        return batched_linear(x, w_ih, b_ih)

    def _input(self, s, prev_a):
        kind = self.cfg.action_input
        if kind == "none":
            return s
        return torch.cat([s, torch.tanh(0.5 * prev_a) if kind == "squashed" else prev_a], dim=-1)

    def _heads_input(self, s, h):
        return torch.cat([s, h], dim=-1) if self.cfg.skip_obs else h

    @torch.no_grad()
    def act(self, obs, mode: str = "composed", deterministic: bool = False, live=None):
        """Env-space actions [N, act_size] from pi(a | [s_t, h_t]); advances the live seeds'
        LSTM states and windows."""
        self.check_mode(mode)
        mask = self._live(live)
        rows, s = self.rows, self._obs(obs)
        x = self._input(s, rows["prev_a"])
        states = []
        for j in range(self._lstm_count()):
            _, _, w_hh, b_hh = self._weights(j)
            h, c, _ = _step(self._projection(j, x), rows[f"h{j}"], rows[f"c{j}"], w_hh, b_hh)
            states.append((h, c))
        a = self._draw(self.parts.student_t("policy", self._heads_input(s, states[0][0])),
                       deterministic, mask)  # fmt: skip
        new = {"inputs": torch.cat([rows["inputs"][:, 1:], x], dim=1),
               "count": (rows["count"] + 1).clamp(max=self.cfg.window),
               "prev_a": a, "last_a": a.clone(),  # (not one tensor: reset zeroes prev_a)
               "has_last": torch.ones_like(rows["has_last"])}  # fmt: skip
        for j, (h, c) in enumerate(states):
            for part, now, nxt in (("h", rows[f"h{j}"], h), ("c", rows[f"c{j}"], c)):
                new[f"start_{part}{j}"] = torch.cat([rows[f"start_{part}{j}"][:, 1:], now], dim=1)
                new[f"{part}{j}"] = nxt
        for name, value in new.items():
            self._set(name, value, mask)
        return self._to_env(a)

    def _observe(self, obs, reward, next_obs, terminated, truncated, mask):
        cfg, rows, n, k = self.cfg, self.rows, self.n, self.cfg.window
        s, s1 = self._obs(obs), self._obs(next_obs)
        x1 = self._input(s1, rows["last_a"])  # what act will feed at t+1
        seq = torch.cat([rows["inputs"], x1], dim=1)  # [N, K + 1, in], right-aligned
        first = k - rows["count"]  # [N]: the window's oldest valid position
        pick = first.clamp(max=k - 1).view(n, 1, 1).expand(n, 1, cfg.lstm_units)
        outs = []
        for j in range(self._lstm_count()):  # TBPTT over the window, from the stored state
            h = rows[f"start_h{j}"].gather(1, pick)
            c = rows[f"start_c{j}"].gather(1, pick)
            _, _, w_hh, b_hh = self._weights(j)
            hs = _Recurrence.apply(self._projection(j, seq), h, c, w_hh, b_hh, first)
            outs.append(hs[:, -2:])  # h_t, h_{t+1}
        h_pi, h_v = outs[0], outs[-1]
        s_both = torch.cat([s, s1], dim=1)  # t (learnt through the window) and t+1
        v_in = self._heads_input(s_both, h_v)
        with torch.no_grad():
            v_next = self.target_parts.value(v_in[:, 1:].detach())
        values = self.parts.value(v_in)
        pis = self.parts.student_t("policy", self._heads_input(s_both, h_pi))
        return self._learn(rows["inputs"][:, -1:], values, v_next, pis, reward, terminated, x1)


def _step(projected, h, c, w_hh, b_hh):
    """One LSTM step for all seeds from the projected input [N, 1, 4H] and h, c [N, 1, H]:
    gates = projected + h W_hh^T + b_hh, split i, f, g, o as ``nn.LSTM``'s; c' = f c + i g,
    h' = o tanh(c'). Returns h', c' and (sigmoid of the gates, tanh(g), tanh(c')) for the
    backward pass."""
    gates = projected + batched_linear(h, w_hh, b_hh)
    units = h.shape[-1]
    gate = invariant.sigmoid(gates)  # i, f, o (the g quarter's is not used)
    g = torch.tanh(gates[..., 2 * units : 3 * units])
    c = gate[..., units : 2 * units] * c + gate[..., :units] * g
    tanh_c = torch.tanh(c)
    return gate[..., 3 * units :] * tanh_c, c, (gate, g, tanh_c)


class _Recurrence(torch.autograd.Function):
    """The LSTM's recurrence over the window's L positions for all seeds: ``forward(projected
    [N, L, 4H], h0, c0 [N, 1, H], W_hh [N, 4H, H], b_hh [N, 4H], first [N])`` -> h [N, L, H],
    each seed starting from (h0, c0) at its position ``first`` and holding it before.

    Its backward is backpropagation through time written out: the gates' gradients of every
    position are gathered, and W_hh's gradient is one batched product of them with the states
    before each position (autograd's own backward of the loop formed one [4H, H] outer product
    per position and summed them: most of a step's time). h0 and c0 (a stored, detached state)
    and ``first`` get no gradient."""

    @staticmethod
    def forward(ctx, projected, h0, c0, w_hh, b_hh, first):
        n, length, _ = projected.shape
        h, c = h0, c0
        keep = {k: [] for k in ("h_prev", "c_prev", "gate", "g", "tanh_c", "on")}
        out = []
        for pos in range(length):
            h_new, c_new, (gate, g, tanh_c) = _step(projected[:, pos : pos + 1], h, c, w_hh, b_hh)
            on = (pos >= first).view(n, 1, 1)
            for k, v in zip(keep, (h, c, gate, g, tanh_c, on), strict=True):
                keep[k].append(v)
            h, c = torch.where(on, h_new, h), torch.where(on, c_new, c)
            out.append(h)
        ctx.keep, ctx.w_hh = keep, w_hh
        return torch.cat(out, dim=1)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_h):
        keep, w_hh = ctx.keep, ctx.w_hh
        units = w_hh.shape[-1]
        dh = torch.zeros_like(keep["h_prev"][0])
        dc = torch.zeros_like(dh)
        d_gates = [None] * grad_h.shape[1]
        for pos in reversed(range(grad_h.shape[1])):
            dh = dh + grad_h[:, pos : pos + 1]
            gate, g, tanh_c, on = (keep[k][pos] for k in ("gate", "g", "tanh_c", "on"))
            i, f, o = gate[..., :units], gate[..., units : 2 * units], gate[..., 3 * units :]
            dct = dc + dh * o * (1.0 - tanh_c * tanh_c)
            d = torch.cat(
                [
                    dct * g * (i * (1.0 - i)),
                    dct * keep["c_prev"][pos] * (f * (1.0 - f)),
                    dct * i * (1.0 - g * g),
                    dh * tanh_c * (o * (1.0 - o)),
                ],
                dim=-1,
            )
            d = torch.where(on, d, 0.0)  # a held position has no gates
            d_gates[pos] = d
            dh = torch.where(on, d.bmm(w_hh), dh)
            dc = torch.where(on, dct * f, dc)
        d_all = torch.cat(d_gates, dim=1)  # [N, L, 4H]
        grad_w = d_all.transpose(1, 2).bmm(torch.cat(keep["h_prev"], dim=1))
        grad_b = d_gates[0][:, 0]
        for d in d_gates[1:]:  # position by position: each seed's sum in the same order
            grad_b = grad_b + d[:, 0]
        return d_all, None, None, grad_w, grad_b, None


class LSTMAgent(OneSeed):
    """Recurrent actor-critic pi(a | s_<=t, a_<t) with a K-step truncated-BPTT window (module
    docstring); the N = 1 case of :class:`BatchedLSTM` (same code; ``nets`` is the seed's
    nn.Module copy, whose parameters view the batched buffers, for inspection). ``act`` advances
    the LSTM state; ``observe`` learns and does not advance it."""

    config_class = LSTMConfig
    batched_class = BatchedLSTM
