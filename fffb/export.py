"""A trained FB/FF policy as a standalone TorchScript module, for a robot's controller.

:class:`ExportedPolicy` holds one deterministic policy of a trained :class:`fffb.FFFBAgent`
(``"fb"``, ``"ff"`` or ``"composed"``) with its ESN state inside: call it once per control step
with the observation (``fb``, ``composed``) or with nothing (``ff``: the feedforward policy reads
only its own past actions), get the env-space action; ``reset()`` at an episode start. It is
plain tensor code (no autograd, no suite imports), so ``torch.jit.script`` compiles it and
``torch.jit.load`` runs it anywhere torch does::

    policy = torch.jit.load("ff.pt")
    policy.reset()
    while running:                       # a 50 Hz loop
        action = policy(None)            # FF: no observation needed; fb/composed: policy(obs)
        send(action); sleep_until_next_tick()

The math is the suite's (``BatchedFFFB.act`` with ``deterministic=True``): heads' locations
through [Linear -> LayerNorm -> SiLU] MLPs, w of eq. 28 from the heads' entropies and distance,
the composed policy taking FB where w >= 0.5, the action squashed into the bounds, h^a advanced
with the (squashed) action. Computed with torch's standard kernels rather than the suite's
batch-invariant ones, it agrees with the suite to float32 rounding (``tests/test_export.py``).
"""

import math
from typing import Optional  # TorchScript reads Optional, not X | None

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["ExportedPolicy", "export"]

_SQUASH = {"sigmoid": 0, "tanh": 1, "clip": 2}


def _mlp_weights(head, prefix: str, params: dict[str, torch.Tensor]) -> list[torch.Tensor]:
    """The head's Linear weights and biases in order: the MLP's layers, then the output."""
    names = [f"{prefix}.body.body.{3 * k}" for k in range(len(head.body.body) // 3)]
    out = []
    for name in [*names, f"{prefix}.head"]:
        out += [params[f"{name}.weight"], params[f"{name}.bias"]]
    return [t.detach().clone().contiguous() for t in out]


class ExportedPolicy(nn.Module):
    """One deterministic policy of a trained FB/FF agent, with its ESN state (see the module
    docstring)."""

    fb_weights: list[torch.Tensor]
    ff_weights: list[torch.Tensor]
    esn_in: list[torch.Tensor]
    esn_w: list[torch.Tensor]
    esn_b: list[torch.Tensor]

    def __init__(self, agent, mode: str) -> None:
        super().__init__()
        if mode not in ("fb", "ff", "composed"):
            raise ValueError(f"mode must be 'fb', 'ff' or 'composed', got {mode!r}")
        cfg, nets = agent.cfg, agent.nets
        if cfg.layer_norm_affine:
            raise ValueError("export covers layer_norm_affine=False (the paper's setting)")
        params = {k: v for k, v in nets.named_parameters()}
        self.mode = mode
        # plain tensor lists (TorchScript indexes a List[Tensor] attribute, not a ParameterList)
        self.fb_weights = _mlp_weights(nets.fb, "fb", params)
        self.ff_weights = _mlp_weights(nets.ff, "ff", params)
        self.depth = len(nets.fb.body.body) // 3
        self.act_size = int(agent.act_size)
        self.obs_size = int(agent.obs_size)
        self.scale_min, self.dof_min = float(nets.fb.scale_min), float(nets.fb.dof_min)
        self.learn_dof = bool(nets.fb.learn_dof)
        self.fixed_dof = float(nets.fb.fixed_dof)
        self.beta_t = float(cfg.beta_T)
        self.sum_composition = cfg.composition == "sum"
        esn = nets.esn_a
        self.units, self.layers, self.leak = int(esn.units), int(esn.layers), float(esn.leak_rate)
        self.concat = esn.readout == "concat"
        buffers = dict(esn.named_buffers())
        self.esn_in = [buffers[f"w_in{i}"].clone() for i in range(self.layers)]
        self.esn_w = [buffers[f"w{i}"].clone() for i in range(self.layers)]
        self.esn_b = [buffers[f"b{i}"].clone() for i in range(self.layers)]
        self.squashed_history = cfg.action_history_input == "squashed"
        self.squash = _SQUASH[cfg.action_squash]
        low = torch.as_tensor(agent.action_low, dtype=torch.float64)
        high = torch.as_tensor(agent.action_high, dtype=torch.float64)
        self.register_buffer("low", low)
        self.register_buffer("high", high)
        self.register_buffer("finite", torch.isfinite(low) & torch.isfinite(high))
        self.register_buffer("ha", torch.zeros(1, self.units * self.layers))

    @torch.jit.export
    def reset(self) -> None:
        """An episode start: h^a = 0."""
        self.ha.zero_()

    def _head(self, x: torch.Tensor, fb: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(loc, scale, df) of a head for one input row x [1, in]."""
        weights = self.fb_weights if fb else self.ff_weights
        n = self.act_size
        h = x
        for layer in range(self.depth):
            h = F.linear(h, weights[2 * layer], weights[2 * layer + 1])
            h = F.silu(F.layer_norm(h, [h.shape[-1]]))
        out = F.linear(h, weights[2 * self.depth], weights[2 * self.depth + 1])
        loc = out[:, :n]
        scale = F.softplus(out[:, n : 2 * n]) + self.scale_min
        if self.learn_dof:
            df = F.softplus(out[:, 2 * n :]) + self.dof_min
        else:
            df = torch.full_like(loc[:, :1], self.fixed_dof)
        return loc, scale, df.expand_as(loc)

    def _entropy(self, scale: torch.Tensor, df: torch.Tensor) -> torch.Tensor:
        lbeta = torch.lgamma(0.5 * df) + math.lgamma(0.5) - torch.lgamma(0.5 * (df + 1.0))
        h = (scale.log() + 0.5 * (df + 1.0) * (torch.digamma(0.5 * (df + 1.0))
             - torch.digamma(0.5 * df)) + 0.5 * df.log() + lbeta)  # fmt: skip
        return h.sum(-1)

    def _squash(self, a: torch.Tensor) -> torch.Tensor:
        x = a.double()[0]
        if self.squash == 0:
            y = self.low + (self.high - self.low) / (1.0 + torch.exp(-x))
        elif self.squash == 1:
            y = 0.5 * (self.high + self.low) + 0.5 * (self.high - self.low) * torch.tanh(x)
        else:
            y = x
        y = torch.where(self.finite, y, x)
        return torch.maximum(torch.minimum(y, self.high), self.low)

    def _esn_step(self, u: torch.Tensor) -> None:
        new: list[torch.Tensor] = []
        for i in range(self.layers):
            x = self.ha[:, i * self.units : (i + 1) * self.units]
            pre = u @ self.esn_in[i] + self.esn_b[i] + x @ self.esn_w[i]
            t = torch.tanh(pre)
            x = t if self.leak == 1.0 else torch.lerp(x, t, self.leak)
            new.append(x)
            u = x
        self.ha.copy_(torch.cat(new, dim=-1))

    def forward(self, obs: Optional[torch.Tensor] = None) -> torch.Tensor:  # noqa: UP045
        """The env-space action (float64 [act_size]) for this step; advances h^a."""
        features = self.ha if self.concat else self.ha[:, -self.units :]
        if self.mode == "ff":
            a = self._head(features, False)[0]
        else:
            if obs is None:
                raise RuntimeError("the fb and composed policies need the observation")
            s = obs.reshape(1, self.obs_size).float()
            loc_fb, scale_fb, df_fb = self._head(s, True)
            if self.mode == "fb":
                a = loc_fb
            else:
                loc_ff, scale_ff, df_ff = self._head(features, False)
                if self.sum_composition:
                    a = loc_fb + loc_ff
                else:
                    d = torch.linalg.vector_norm(loc_fb - loc_ff, dim=-1)
                    h_fb, h_ff = self._entropy(scale_fb, df_fb), self._entropy(scale_ff, df_ff)
                    w = torch.sigmoid((h_ff - h_fb) * d * self.beta_t)
                    a = loc_fb if bool(w[0] >= 0.5) else loc_ff
        u = torch.tanh(0.5 * a) if self.squashed_history else a
        self._esn_step(u)
        return self._squash(a)


def export(agent, mode: str, path, fmt: str = "torchscript"):
    """Write ``agent``'s ``mode`` policy to ``path`` (``torchscript``: ``torch.jit.save`` of the
    scripted :class:`ExportedPolicy`; ``onnx``: needs the ``onnx`` package, not a dependency of
    the suite). Returns the module written."""
    module = ExportedPolicy(agent, mode).eval()
    if fmt == "torchscript":
        scripted = torch.jit.script(module)
        torch.jit.save(scripted, str(path))
        return scripted
    if fmt == "onnx":
        try:
            import onnx  # noqa: F401
        except ImportError:
            raise RuntimeError("--format onnx needs the onnx package (pip install onnx)") from None
        example = torch.zeros(agent.obs_size)
        torch.onnx.export(module, (example,), str(path), dynamo=False)
        return module
    raise ValueError(f"format must be 'torchscript' or 'onnx', got {fmt!r}")
