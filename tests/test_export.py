"""``fffb export RUN --policy P``: the trained policy as a standalone TorchScript module that keeps
its ESN state inside, and the 50 Hz example that runs it."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import tasks
from protocols import policy
from protocols.run import RunSpec
from protocols.train import train_run

ROOT = Path(__file__).resolve().parents[1]


def _cli(*args, cmd=("-m", "fffb.cli")):
    return subprocess.run([sys.executable, *cmd, *args], capture_output=True, text=True,
                          timeout=600, cwd=ROOT)  # fmt: skip


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("export")
    spec = RunSpec(task="cartpole-bullet", method="fffb", seed=0, episodes=3, max_episode_steps=40)
    train_run(spec, root / spec.run_id)
    return root / spec.run_id


@pytest.mark.parametrize("mode", ["fb", "ff", "composed"])
def test_the_exported_policy_acts_as_the_suites_for_200_steps(trained, tmp_path, mode):
    out = _cli("export", str(trained), "--policy", mode, "--out", str(tmp_path / f"{mode}.pt"))
    assert out.returncode == 0, out.stderr
    module = torch.jit.load(str(tmp_path / f"{mode}.pt"))
    agent, _ = policy.load(trained)
    env = tasks.make("cartpole-bullet")
    obs, _ = env.reset(seed=3)
    agent.reset(), module.reset()
    worst = 0.0
    for t in range(200):
        want = agent.act(obs, mode=mode, deterministic=True)
        got = module(None if mode == "ff" else torch.as_tensor(obs)).numpy()
        worst = max(worst, float(np.abs(want - got).max()))
        obs, _, terminated, truncated, _ = env.step(want)  # the suite's action drives both
        if terminated or truncated:
            obs, _ = env.reset(seed=100 + t)
            agent.reset(), module.reset()
    # torch's standard kernels vs the suite's batch-invariant ones: float32 rounding only
    assert worst < 1e-5, worst


def test_the_example_runs_an_exported_policy_in_a_50_hz_loop(trained, tmp_path):
    assert (
        _cli("export", str(trained), "--policy", "ff", "--out", str(tmp_path / "ff.pt")).returncode
        == 0
    )
    out = _cli(str(tmp_path / "ff.pt"), "--steps", "25", cmd=("examples/run_exported_policy.py",))
    assert out.returncode == 0, out.stderr
    assert "25 steps at 50 Hz" in out.stdout


def test_export_says_what_it_needs(trained, tmp_path):
    out = _cli("export", str(trained), "--policy", "ff")
    assert out.returncode == 2 and "--out" in out.stderr
    out = _cli("export", str(trained))
    assert out.returncode == 2 and "DEST" in out.stderr
    lonely = tmp_path / "run"
    lonely.mkdir()
    out = _cli("export", str(lonely), "--policy", "fb", "--out", str(tmp_path / "x.pt"))
    assert out.returncode == 2 and "policy.pt" in out.stderr
