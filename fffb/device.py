"""Where the FB/FF learner's tensors live: ``FFFB_DEVICE`` (``--device`` on ``fffb train`` and
``fffb run``), by default the CPU.

On another device (``cuda``, ``cuda:1``) :class:`fffb.method.BatchedFFFB` keeps its parameters,
optimizer, traces, target and recurrent states there and runs every update there, while what
makes a seed a seed stays on the CPU: its initial values (built there from its generator), its
generator and every draw from it (copied to the device each step), the envs and the checkpoints
(state dicts are CPU tensors, so a run saved on a GPU resumes anywhere the computation allows).
The device is part of how a run is computed (:func:`describe`, recorded in ``spec.json``): a GPU
rounds otherwise than a CPU, so its runs are other runs, and a store refuses to mix them.
"""

from __future__ import annotations

import os

import torch

__all__ = ["default_device", "describe"]


def default_device() -> torch.device:
    """The learner's device in this process: ``FFFB_DEVICE`` (``cpu``, ``cuda`` or ``cuda:K``;
    unset: ``cpu``), checked here so that a bad value fails before anything is built."""
    value = os.environ.get("FFFB_DEVICE", "cpu")
    try:
        device = torch.device(value)
    except RuntimeError:
        raise ValueError(
            f"FFFB_DEVICE={value!r} is not a device; valid: cpu, cuda, cuda:K"
        ) from None
    if device.type not in ("cpu", "cuda"):
        raise ValueError(f"FFFB_DEVICE={value!r}: valid devices are cpu, cuda and cuda:K")
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(
                f"FFFB_DEVICE={value!r}, but this torch ({torch.__version__}) sees no CUDA "
                "device (torch.cuda.is_available() is False); valid here: cpu"
            )
        count = torch.cuda.device_count()
        if device.index is not None and device.index >= count:
            raise ValueError(
                f"FFFB_DEVICE={value!r}: this machine has {count} CUDA device(s), "
                f"cuda:0 to cuda:{count - 1}"
            )
    return device


def describe(device: torch.device | str) -> dict[str, str]:
    """What of ``device`` decides a run's numbers, for its recorded computation: nothing for the
    CPU (its SIMD width and BLAS are recorded beside), else the device's kind, name and compute
    capability and the CUDA version torch was built with."""
    device = torch.device(device)
    if device.type == "cpu":
        return {}
    major, minor = torch.cuda.get_device_capability(device)
    return {
        "device": device.type,
        "gpu": f"{torch.cuda.get_device_name(device)} (sm_{major}{minor})",
        "cuda": str(torch.version.cuda),
    }
