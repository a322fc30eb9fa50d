"""The learner on another device (``fffb.device``, ``BatchedFFFB(device=...)``, ``--device``).

This machine has no GPU, so the placement is tested on the CPU with torch's default device set
to ``meta``: every tensor the learner makes without naming its device lands there, and the first
operation that meets it and a CPU tensor raises. A learner that computes the same numbers with
the default device moved away names the device of every tensor it makes, which is what a GPU
learner needs (where a CUDA device is present, the tests at the end run the learner there; the
module imports only ``fffb`` at the top, so on a GPU machine without the simulators
``pytest tests/test_device.py -k cuda`` runs them).
"""

import numpy as np
import pytest
import torch

from fffb import device as device_mod
from fffb.config import FFFBConfig
from fffb.method import BatchedFFFB

SMALL = {"hidden_sizes": (16, 16, 16), "esn_units": 12, "latent_size": 3}
CONFIGS = {
    "default": {},
    "sum": {"composition": "sum"},
    "no-traces-mse": {"traces": False, "value_loss": "mse"},
    "adaptive-tau-fb-first": {"tau_mode": "adaptive", "fb_first_episodes": 1, "w_clip": 0.05},
}


def _steps(learner: BatchedFFFB, rng: np.random.Generator, steps: int) -> list[np.ndarray]:
    """Training steps (one seed waiting on some), the evaluation modes, and the group
    operations the trainers use; every number they return."""
    n, out = learner.n, []
    learner.reset(seed=3)
    for t in range(steps):
        obs, nxt = rng.normal(size=(n, 4)), rng.normal(size=(n, 4))
        live = None if t % 5 else np.arange(n) != 1
        action = learner.act(obs, live=live)
        metrics = learner.observe(obs, action, rng.normal(size=n), nxt, np.zeros(n, bool),
                                  np.full(n, t == 7), live=live)  # fmt: skip
        out += [action, *metrics.values()]
    for mode in ("fb", "ff", "composed-held", "composed-mode"):
        out.append(learner.act(rng.normal(size=(n, 4)), mode=mode, deterministic=True))
    part = learner.subset([n - 1, 0])
    out.append(part.act(rng.normal(size=(2, 4))))
    learner.assign([n - 1, 0], part)
    learner.load_seed_state(0, learner.seed_state(n - 1))
    learner.load_policy_state(1, learner.policy_state(0))
    out.append(learner.is_finite())
    learner.select([2, 0])
    learner.reset([1], seed=4)
    out.append(learner.act(rng.normal(size=(2, 4))))
    state = learner.state_dict()
    assert all(v.device.type == "cpu" for v in state["tensors"].values())
    out += [v.numpy().ravel() for v in state["tensors"].values()]
    return out


def _learner(config: dict, **kwargs) -> BatchedFFFB:
    cfg = FFFBConfig(**SMALL, **config)
    return BatchedFFFB(4, np.array([-1.0]), np.array([1.0]), [0, 1, 2], cfg, **kwargs)


@pytest.mark.parametrize("name", list(CONFIGS))
def test_the_learner_names_the_device_of_every_tensor_it_makes(name):
    reference = _steps(_learner(CONFIGS[name]), np.random.default_rng(0), 12)
    learner = _learner(CONFIGS[name], device="cpu")
    torch.set_default_device("meta")
    try:
        moved = _steps(learner, np.random.default_rng(0), 12)
    finally:
        torch.set_default_device(None)
    assert len(moved) == len(reference)
    for a, b in zip(reference, moved, strict=True):
        np.testing.assert_array_equal(a, b)


def test_a_learner_built_with_the_default_device_elsewhere_starts_as_on_the_cpu():
    reference = _learner({})
    torch.set_default_device("meta")
    try:
        built = _learner({}, device="cpu")
    finally:
        torch.set_default_device(None)
    assert built.flat.device.type == "cpu"
    assert torch.equal(built.flat, reference.flat)


def test_a_bad_device_says_what_is_valid(monkeypatch):
    monkeypatch.setenv("FFFB_DEVICE", "tpu")
    with pytest.raises(ValueError, match="cpu, cuda, cuda:K"):
        device_mod.default_device()
    monkeypatch.setenv("FFFB_DEVICE", "mps")
    with pytest.raises(ValueError, match="valid devices are cpu, cuda and cuda:K"):
        device_mod.default_device()
    monkeypatch.delenv("FFFB_DEVICE")
    assert device_mod.default_device() == torch.device("cpu")


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a CUDA device")
def test_cuda_without_a_cuda_device_is_refused(monkeypatch):
    monkeypatch.setenv("FFFB_DEVICE", "cuda")
    with pytest.raises(ValueError, match=r"sees no CUDA device.*valid here: cpu"):
        device_mod.default_device()


def test_the_compiled_program_refuses_another_device():
    with pytest.raises(ValueError, match="runs on the CPU"):
        _learner({}, device="cuda", compiled=True)


def test_a_cpu_run_records_no_device(monkeypatch):
    """CPU runs keep the computation they recorded before devices existed (a store's runs stay
    resumable); only another device is part of it."""
    from protocols import run as run_mod
    from protocols.run import RunSpec

    monkeypatch.setenv("FFFB_DEVICE", "cpu")
    spec = RunSpec(task="cartpole-bullet", method="fffb", seed=0, episodes=1)
    assert set(run_mod.computation(spec)) == {"kernels", "cpu_capability", "blas", "torch"}


def test_the_cli_refuses_a_bad_device(tmp_path, capsys, monkeypatch):
    from fffb.cli import main

    monkeypatch.setenv("FFFB_DEVICE", "cpu")  # main() sets it for its workers: restored after

    args = ["train", "--task", "cartpole-bullet", "--episodes", "1", "--out", str(tmp_path)]
    assert main([*args, "--device", "tpu"]) == 2
    assert "valid: cpu, cuda, cuda:K" in capsys.readouterr().err
    if not torch.cuda.is_available():
        assert main([*args, "--device", "cuda"]) == 2
        assert "sees no CUDA device" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


# ---------------------------------------------------------------- on a CUDA device, where present
cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device here")


@cuda
def test_on_cuda_the_learner_follows_the_cpu_within_float_rounding():
    """The same draws (each seed's generator stays on the CPU) and the same math on a GPU: the
    numbers follow the CPU's to float32 rounding over a few steps (a GPU rounds otherwise)."""
    cpu = _steps(_learner({}), np.random.default_rng(0), 6)
    gpu_learner = _learner({}, device="cuda")
    assert gpu_learner.flat.device.type == "cuda"
    gpu = _steps(gpu_learner, np.random.default_rng(0), 6)
    for a, b in zip(cpu, gpu, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-4)


@cuda
def test_a_state_saved_on_cuda_loads_on_the_cpu():
    gpu = _learner({}, device="cuda")
    rng = np.random.default_rng(1)
    obs = rng.normal(size=(3, 4))
    gpu.observe(obs, gpu.act(obs), np.ones(3), obs, np.zeros(3, bool), np.zeros(3, bool))
    cpu = _learner({})
    cpu.load_state_dict(gpu.state_dict())
    assert torch.equal(cpu.flat, gpu.flat.cpu())
