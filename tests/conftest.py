"""Shared test settings: one torch thread (as the runner uses), no display for MuJoCo, and the
eager kernels for training (FFFB_FUSED=0; inherited by the runner's workers and CLI
subprocesses): compiling the fused kernels costs 7-25 s per process and per parameter layout,
and runs are batch-invariant under either. Tests of the fused kernels ask for them directly
(``BatchedFFFB(..., fused=True)``)."""

import os

os.environ.setdefault("MUJOCO_GL", "disable")
os.environ.setdefault("FFFB_FUSED", "0")

import torch

torch.set_num_threads(1)
