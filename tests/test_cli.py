"""The ``fffb`` command's single-run trainer and its input errors, and the trainer's divergence
handling."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from fffb import FFFBAgent, FFFBConfig
from protocols import methods, store
from protocols.run import RunSpec
from protocols.train import train_run

ROOT = Path(__file__).resolve().parents[1]


def fffb(*args):
    return subprocess.run(
        [sys.executable, "-m", "fffb.cli", *args],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
    )


def test_train_writes_a_run(tmp_path):
    out = fffb(
        "train",
        "--task",
        "cartpole-bullet",
        "--method",
        "fffb-no-reg",
        "--seed",
        "2",
        "--episodes",
        "3",
        "--max-episode-steps",
        "20",
        "--set",
        "beta_T=5",
        "--out",
        str(tmp_path / "run"),
    )
    assert out.returncode == 0, out.stderr
    assert "3 episodes" in out.stdout
    assert "ep/s" in out.stderr or "it/s" in out.stderr or "3/3" in out.stderr  # progress bar
    run = tmp_path / "run"
    assert store.is_done(run)
    episodes = pd.read_parquet(run / store.EPISODES)
    assert episodes["episode"].tolist() == [0, 1, 2]
    for column in [
        "steps",
        "score",
        "w",
        "d",
        "H_fb",
        "H_ff",
        "delta",
        "loss_value",
        "loss_model",
        "loss_traj",
        "wall_s",
        "diverged",
    ]:
        assert column in episodes.columns
    spec = pd.read_json(run / store.SPEC, typ="series")
    assert spec["run"]["overrides"] == {"beta_T": 5}


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--method", "fffb-typo"], "unknown method 'fffb-typo'; valid methods: .*fffb-sum"),
        (["--task", "cartpol"], "unknown task 'cartpol'; valid tasks: .*cartpole-bullet"),
        (["--set", "beta_TT=5"], r"unknown config field\(s\) \[.beta_TT.\] for method .fffb."),
        (["--set", "eta=2"], r"eta must be in \[0, 1\], got 2"),
        (["--failure", "delay-three"], "delay-three"),
        (["--episodes", "0"], "episodes must be a positive integer, got 0"),
    ],
)
def test_train_input_errors_exit_2(tmp_path, args, message):
    base = {"--task": "cartpole-bullet", "--method": "fffb", "--episodes": "2"}
    for flag, value in zip(args[::2], args[1::2], strict=True):
        base[flag] = value
    argv = [x for kv in base.items() for x in kv if kv[0] != "--set"]
    argv += ["--set", base["--set"]] if "--set" in base else []
    out = fffb("train", *argv, "--out", str(tmp_path / "run"))
    assert out.returncode == 2, out.stdout + out.stderr
    import re

    assert re.search(message, out.stderr), out.stderr
    assert not (tmp_path / "run").exists()  # nothing written for bad input


class NanAfter(FFFBAgent):
    """Reports a NaN loss from its 15th update on."""

    calls = 0

    def observe(self, *args, **kwargs):
        metrics = super().observe(*args, **kwargs)
        NanAfter.calls += 1
        if NanAfter.calls >= 15:
            metrics["loss_value"] = math.nan
        return metrics


def test_divergence_stops_the_run_cleanly(tmp_path):
    if "test-nan" not in methods.names():
        methods.register(
            "test-nan",
            lambda n, low, high, seed, **kw: NanAfter(n, low, high, seed, FFFBConfig(**kw)),
            modes=("composed",),
            description="NaN loss after 15 updates (test)",
        )
    NanAfter.calls = 0
    spec = RunSpec(
        task="cartpole-bullet", method="test-nan", seed=0, episodes=50, max_episode_steps=10
    )
    result = train_run(spec, tmp_path / "run")
    assert result.diverged
    episodes = pd.read_parquet(tmp_path / "run" / store.EPISODES)
    # 10-step episodes: the 15th update is in episode 1, and the run stops there
    assert episodes["episode"].tolist() == [0, 1]
    assert episodes["diverged"].tolist() == [False, True]
    assert store.is_done(tmp_path / "run")


class Exited(Exception):
    """What the patched ``os._exit`` raises, with its status."""


@pytest.mark.parametrize(
    ("argv", "hard", "rc"),
    [
        (["methods"], True, 0),
        (["--import", "tasks", "tasks"], True, 0),  # an option's value is not the command
        (["status", "no-such-store"], True, 2),
        (["train", "--task", "cartpol", "--episodes", "1"], False, 2),
    ],
)
def test_the_script_ends_read_only_commands_without_teardown(monkeypatch, capsys, argv, hard, rc):
    from fffb import cli

    def _exit(status):
        raise Exited(status)

    monkeypatch.setattr(cli.os, "_exit", _exit)
    monkeypatch.setattr(sys, "argv", ["fffb", *argv])
    for watcher in ("gettrace", "getprofile"):  # as without coverage or a profiler
        monkeypatch.setattr(sys, watcher, lambda: None)
    with pytest.raises(Exited if hard else SystemExit) as caught:
        cli.console()
    assert (caught.value.args[0] if hard else caught.value.code) == rc
    commands = cli.build_parser()._subparsers._group_actions[0].choices
    assert set(cli.READ_ONLY) <= set(commands)  # no misspelt command


def test_the_script_reports_a_read_only_commands_status(tmp_path):
    out = fffb("status", str(tmp_path / "missing"))  # python -m fffb.cli: the script's path
    assert out.returncode == 2, out.stdout + out.stderr
    assert "missing" in out.stderr


def test_keep_checkpoints_reaches_the_trainers_through_the_environment(monkeypatch):
    from fffb import cli
    from protocols import run as run_mod

    monkeypatch.setenv(run_mod.KEEP_CHECKPOINTS, "0")  # off; as it was after the test
    assert not run_mod.keep_checkpoints()
    argv = ["train", "--keep-checkpoints", "--task", "cartpol", "--out", "unused"]
    assert cli.main(argv) == 2  # a bad task: nothing trained
    assert run_mod.keep_checkpoints()  # set for this process and the workers it starts


def test_the_script_exits_normally_under_a_profiler(monkeypatch):
    from fffb import cli

    def _exit(status):
        raise Exited(status)

    monkeypatch.setattr(cli.os, "_exit", _exit)
    monkeypatch.setattr(sys, "argv", ["fffb", "methods"])
    monkeypatch.setattr(sys, "getprofile", lambda: object())  # e.g. python -m cProfile
    with pytest.raises(SystemExit) as caught:
        cli.console()
    assert caught.value.code == 0
