"""Shared test settings: one torch thread (as the runner uses), no display for MuJoCo, and the
eager kernels for training (FFFB_KERNELS=eager; inherited by the runner's workers and CLI
subprocesses): compiling the fused kernels costs 7-25 s per process and per parameter layout,
and runs are batch-invariant under either. Tests of the fused kernels ask for them directly
(``BatchedFFFB(..., fused=True)``)."""

import os

os.environ.setdefault("MUJOCO_GL", "disable")
os.environ.setdefault("FFFB_KERNELS", "eager")

import torch

torch.set_num_threads(1)


def pytest_addoption(parser):
    parser.addoption(
        "--compiled",
        action="store_true",
        help="also run the tests of fffb.compiled (each configuration compiles for minutes "
        "on a fresh machine; inductor's cache makes a second run quick)",
    )


def pytest_collection_modifyitems(config, items):
    if config.getoption("--compiled"):
        return
    import pytest

    skip = pytest.mark.skip(reason="fffb.compiled: run with --compiled (compiles for minutes)")
    for item in items:
        if "compiled" in item.keywords:
            item.add_marker(skip)
