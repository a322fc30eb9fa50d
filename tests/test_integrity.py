"""Nothing lost, nothing mixed, every bad input a clear error: a run directory holds one run, a
seed's numbers do not depend on how it was batched, an interrupted sweep saves its runs, files
follow the user's umask, and bad input exits 2 naming what is valid."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from protocols import methods, store
from protocols.run import RunSpec, computation
from protocols.train import train_run

ROOT = Path(__file__).resolve().parents[1]
SHORT = {"task": "cartpole-bullet", "episodes": 2, "max_episode_steps": 15}


def fffb(*args, **kwargs):
    return subprocess.run([sys.executable, "-m", "fffb.cli", *args], capture_output=True,
                          text=True, timeout=300, cwd=ROOT, **kwargs)  # fmt: skip


def _files(path: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(path.iterdir()) if p.is_file()}


# ---------------------------------------------------------------- one directory, one run
def test_train_refuses_a_directory_of_another_run_and_touches_nothing(tmp_path):
    run = tmp_path / "run"
    train_run(RunSpec(method="fffb", seed=0, **SHORT), run)
    before = _files(run)
    out = fffb("train", "--task", "cartpole-bullet", "--method", "fffb-no-reg", "--episodes", "2",
               "--max-episode-steps", "15", "--out", str(run))  # fmt: skip
    assert out.returncode == 2, out.stdout + out.stderr
    assert "holds another run" in out.stderr and "Traceback" not in out.stderr
    assert _files(run) == before


def test_train_refuses_a_non_empty_directory_that_holds_no_run(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    out = fffb("train", "--task", "cartpole-bullet", "--episodes", "1", "--out", str(tmp_path))
    assert out.returncode == 2 and "holds no run (notes.txt)" in out.stderr, out.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]


def test_train_of_the_same_finished_run_trains_nothing(tmp_path):
    run = tmp_path / "run"
    spec = RunSpec(method="fffb", seed=0, **SHORT)
    train_run(spec, run)
    before = _files(run)
    result = train_run(spec, run)
    assert result.already_done and len(result.episodes) == 2
    assert _files(run) == before


# ---------------------------------------------------------------- a seed's numbers
def test_a_seed_trained_alone_equals_the_same_seed_in_a_batched_sweep(tmp_path):
    """``fffb train`` of seed 1 gives the numbers of seed 1 in a sweep that batched it with other
    seeds (native kernels, no special mode)."""
    from protocols import runner, spec

    protocol = spec.loads(
        'name = "p"\ntasks = ["cartpole-bullet"]\nmethods = ["fffb"]\nseeds = 3\nepisodes = 3\n'
        "max_episode_steps = 40\n[eval]\nevery = 0\nepisodes = 0\n"
    )
    planned = runner.expand(protocol, tmp_path / "sweep")
    summary = runner.run(planned, workers=1, progress=False)
    assert summary.done == 3
    one = next(p for p in planned if p.spec.seed == 1)
    out = fffb("train", "--task", "cartpole-bullet", "--seed", "1", "--episodes", "3",
               "--max-episode-steps", "40", "--out", str(tmp_path / "alone"))  # fmt: skip
    assert out.returncode == 0, out.stderr
    drop = ["wall_s"]
    alone = pd.read_parquet(tmp_path / "alone" / store.EPISODES).drop(columns=drop)
    batched = pd.read_parquet(one.run_dir / store.EPISODES).drop(columns=drop)
    pd.testing.assert_frame_equal(alone, batched)


def test_a_run_computed_another_way_is_refused_not_resumed(tmp_path):
    run = tmp_path / "run"
    spec = RunSpec(method="fffb", seed=0, checkpoint_every=1, **{**SHORT, "episodes": 3})
    train_run(spec, run, stop_after=1)
    recorded = json.loads((run / store.SPEC).read_text())
    assert recorded["computation"] == computation(spec)
    recorded["computation"]["kernels"] = (
        "fused" if computation(spec)["kernels"] == "eager" else "eager"
    )
    store.write_json(run / store.SPEC, recorded)
    out = fffb("train", "--task", "cartpole-bullet", "--episodes", "3", "--max-episode-steps",
               "15", "--out", str(run))  # fmt: skip
    assert out.returncode == 2 and "computed another way" in out.stderr, out.stderr
    assert "kernels" in out.stderr


# ---------------------------------------------------------------- interrupted work is kept
def test_sigint_saves_each_running_run_and_a_rerun_resumes(tmp_path):
    """Ctrl-C in a sweep: exit 130, one line saying what was saved, no traceback; each run holds a
    checkpoint at the episode its training rows end, from which it resumes."""
    toml = tmp_path / "p.toml"
    toml.write_text('name = "p"\ntasks = ["cartpole-bullet"]\nmethods = ["fffb", "actor-critic"]\n'
                    "seeds = 1\nepisodes = 400\ncheckpoint_every = 0\nmax_episode_steps = 30\n"
                    "[eval]\nevery = 0\nepisodes = 0\n")  # fmt: skip
    cmd = [sys.executable, "-m", "fffb.cli", "run", str(toml), "--out", str(tmp_path / "r"),
           "--workers", "2", "--no-batch"]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)  # fmt: skip
    deadline = time.monotonic() + 240
    runs = tmp_path / "r" / "p"
    while time.monotonic() < deadline:  # both runs have started training
        specs = list(runs.glob("*/spec.json")) if runs.exists() else []
        if len(specs) == 2:
            break
        time.sleep(0.5)
    time.sleep(8.0)
    os.killpg(proc.pid, signal.SIGINT)  # as Ctrl-C does: the whole process group
    stdout, stderr = proc.communicate(timeout=240)
    assert proc.returncode == 130, stdout + stderr
    assert "Traceback" not in stderr and "KeyboardInterrupt" not in stderr, stderr
    lines = [ln for ln in stdout.splitlines() if ln.startswith("interrupted:")]
    assert len(lines) == 1 and "rerun the same command to resume" in lines[0], stdout
    import torch

    from protocols.runner import expand
    from protocols.spec import load

    for planned in expand(load(toml), tmp_path / "r"):
        run_dir = planned.run_dir
        assert (run_dir / "checkpoint.pt").exists() and not store.is_done(run_dir)
        saved = len(pd.read_parquet(run_dir / store.EPISODES))
        assert saved >= 1
        assert torch.load(run_dir / "checkpoint.pt", weights_only=True)["episode"] == saved
        result = train_run(planned.spec, run_dir, stop_after=saved + 1)  # resumes, one more
        assert len(result.episodes) == saved + 1


def test_protocols_and_single_runs_checkpoint_by_default():
    from protocols import spec

    protocol = spec.loads('name = "p"\ntasks = ["cartpole-bullet"]\nmethods = ["fffb"]\n'
                          "seeds = 1\nepisodes = 3\n")  # fmt: skip
    assert protocol.checkpoint_every == spec.DEFAULT_CHECKPOINT_EVERY == 25
    assert RunSpec(method="fffb", seed=0, **SHORT).checkpoint_every == 25


# ---------------------------------------------------------------- files and errors
def test_results_follow_the_umask(tmp_path):
    old = os.umask(0o022)
    try:
        store.write_json(tmp_path / "a.json", {"x": 1})
        store.write_parquet(tmp_path / "b.parquet", pd.DataFrame({"x": [1]}))
    finally:
        os.umask(old)
    for name in ("a.json", "b.parquet"):
        assert (tmp_path / name).stat().st_mode & 0o777 == 0o644, name


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("lr=abc", "config field 'lr' of method 'fffb' takes a number, got 'abc'"),
        (
            "hidden_sizes=abc",
            "config field 'hidden_sizes' of method 'fffb' takes a list of integers",
        ),
        ("traces=1", "config field 'traces' of method 'fffb' takes true or false, got 1"),
    ],
)
def test_a_set_value_of_the_wrong_type_names_the_field_and_type(tmp_path, override, message):
    out = fffb("train", "--task", "cartpole-bullet", "--episodes", "1", "--set", override,
               "--out", str(tmp_path / "run"))  # fmt: skip
    assert out.returncode == 2 and message in out.stderr, out.stderr
    assert "Traceback" not in out.stderr and not (tmp_path / "run").exists()


def test_a_protocol_override_of_the_wrong_type_fails_on_load():
    from protocols import spec

    with pytest.raises(spec.ProtocolError, match="takes a number, got 'abc'"):
        spec.loads('name = "p"\ntasks = ["cartpole-bullet"]\nmethods = ["fffb"]\nseeds = 1\n'
                   'episodes = 3\n[overrides.fffb]\nlr = "abc"\n')  # fmt: skip


def test_an_out_that_cannot_be_a_folder_is_a_usage_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    for args in (["train", "--task", "cartpole-bullet", "--episodes", "1"],
                 ["run", "protocols/smoke.toml", "--quick"]):  # fmt: skip
        out = fffb(*args, "--out", str(blocker / "sub"))
        assert out.returncode == 2 and "is a file, not a folder" in out.stderr, out.stderr


def test_status_of_a_folder_that_is_no_store_is_an_error(tmp_path):
    out = fffb("status", str(tmp_path))
    assert out.returncode == 2 and "holds no runs" in out.stderr, out.stdout + out.stderr


def test_status_of_a_finished_store_lists_every_run(tmp_path):
    run_dir = tmp_path / "p" / "abc"
    train_run(RunSpec(method="fffb", seed=4, **SHORT), run_dir)
    out = fffb("status", str(tmp_path / "p"))
    assert out.returncode == 0, out.stderr
    row = next(ln for ln in out.stdout.splitlines() if ln.startswith("done"))
    assert row.split()[:5] == ["done", "cartpole-bullet", "fffb", "4", "2/2"], row


def test_every_method_is_built_the_same_way_for_a_task():
    import tasks

    env = tasks.make("cartpole-bullet")
    for name in methods.names():
        agent = methods.make(
            name, env.observation_space, env.action_space, 0, task="cartpole-bullet"
        )
        assert agent.act(env.reset(seed=0)[0]).shape == (1,)
    with pytest.raises(ValueError, match="task=NAME"):
        methods.make("time-augmented", env.observation_space, env.action_space)
    env.close()


def test_status_and_report_show_an_unfinished_run_as_far_as_it_saved(tmp_path):
    """Training rows reach the disk at every checkpoint: an interrupted run's curve is in
    ``fffb status`` and in the report's figure of runs not done yet."""
    import reports

    root = tmp_path / "p"
    spec = RunSpec(method="fffb", seed=0, checkpoint_every=1, **{**SHORT, "episodes": 5})
    train_run(spec, root / spec.run_id, stop_after=3)
    out = fffb("status", str(root))
    assert "3/5" in out.stdout and "incomplete" in out.stdout, out.stdout + out.stderr
    report = reports.build(root, tmp_path / "report")
    assert (tmp_path / "report" / "figures").exists()
    md = Path(report.markdown).read_text()
    assert "unfinished.png" in md and "each run not done yet" in md


def test_export_copies_finished_runs_without_checkpoints(tmp_path):
    root = tmp_path / "p"
    done = RunSpec(method="fffb", seed=0, **SHORT)
    part = RunSpec(method="fffb", seed=1, checkpoint_every=1, **{**SHORT, "episodes": 4})
    train_run(done, root / done.run_id)
    train_run(part, root / part.run_id, stop_after=2)
    store.write_json(root / "protocol.json", {"name": "p"})
    out = fffb("export", str(root), str(tmp_path / "ref"))
    assert out.returncode == 0 and "copied 1 finished runs" in out.stdout, out.stderr
    copied = sorted(p.name for p in (tmp_path / "ref" / done.run_id).iterdir())
    assert copied == ["done", "episodes.parquet", "spec.json"]
    assert not (tmp_path / "ref" / part.run_id).exists()
    assert (tmp_path / "ref" / "protocol.json").exists()


def test_a_checkpoint_without_a_computation_record_is_not_resumed(tmp_path):
    run = tmp_path / "run"
    spec = RunSpec(method="fffb", seed=0, checkpoint_every=1, **{**SHORT, "episodes": 3})
    train_run(spec, run, stop_after=1)
    recorded = json.loads((run / store.SPEC).read_text())
    del recorded["computation"]
    store.write_json(run / store.SPEC, recorded)
    out = fffb("train", "--task", "cartpole-bullet", "--episodes", "3", "--max-episode-steps",
               "15", "--out", str(run))  # fmt: skip
    assert out.returncode == 2 and "does not record how it was computed" in out.stderr, out.stderr
