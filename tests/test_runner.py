"""The runner and the results store: the smoke protocol end to end, interruption and resume,
checkpoints, and the promised protocol errors."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from protocols import runner, spec, store
from protocols.run import RunSpec
from protocols.train import train_run

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "protocols" / "smoke.toml"


def fffb(*args, **kw):
    return subprocess.run(
        [sys.executable, "-m", "fffb.cli", *args],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=ROOT,
        **kw,
    )


def check_store(root: Path, protocol: spec.Protocol) -> store.Results:
    """Every run done exactly once: one directory per planned run, no partial or duplicated
    rows."""
    results = store.load(root)
    planned = runner.expand(protocol, root.parent)
    assert sorted(results.runs["run_id"]) == sorted(p.spec.run_id for p in planned)
    assert (results.runs["status"] == "done").all()
    for run_id, rows in results.episodes.groupby("run_id"):
        assert rows["episode"].tolist() == list(range(protocol.episodes)), run_id
    if protocol.eval.episodes:
        for run_id, rows in results.evals.groupby("run_id"):
            key = ["episode_trained", "policy", "failure", "eval_seed"]
            assert not rows.duplicated(key).any(), run_id
    for run_dir in store.iter_runs(root):
        leftovers = [p.name for p in run_dir.iterdir() if p.name.endswith(".tmp")]
        assert not leftovers and not (run_dir / "checkpoint.pt").exists()
    return results


def test_smoke_protocol_end_to_end(tmp_path):
    out = fffb("run", str(SMOKE), "--out", str(tmp_path), "--workers", "2", "--quiet")
    assert out.returncode == 0, out.stdout + out.stderr
    protocol = spec.load(SMOKE)
    results = check_store(tmp_path / "smoke", protocol)
    assert len(results.runs) == 4
    assert set(results.runs["method"]) == {"fffb", "fffb-sum"}
    ev = results.evals
    # every policy under every failure, after episodes 2 and 4, one episode each
    assert set(ev["failure"]) == {"none", "delay-3", "loss-50"}
    assert set(ev["episode_trained"]) == {2, 4}
    assert ev.groupby("run_id").size().min() == 2 * 3 * 3 * 1
    assert (ev.loc[ev["failure"] == "none", "failure_fraction"] == 0).all()
    assert (ev.loc[ev["failure"] == "loss-50", "failure_fraction"] > 0).all()
    # paired comparison: every policy and method meets the same evaluation seeds
    assert ev.groupby(["policy", "method"])["eval_seed"].apply(frozenset).nunique() == 1
    # the spec records provenance
    run_dir = Path(results.runs["path"].iloc[0])
    recorded = pd.read_json(run_dir / store.SPEC, typ="series")
    assert recorded["versions"]["torch"].startswith("2.")
    # a second invocation skips every run
    again = fffb("run", str(SMOKE), "--out", str(tmp_path), "--quiet")
    assert again.returncode == 0 and "skipped (already done) 4" in again.stdout
    # ... unless one was trained under another default: refused, saying which and why
    _record_old_default(run_dir, "lr", 0.123)
    stale = fffb("run", str(SMOKE), "--out", str(tmp_path), "--quiet")
    assert stale.returncode == 2, stale.stdout + stale.stderr
    assert "1 stored run(s) are stale" in stale.stderr and "lr: 0.123 then" in stale.stderr
    assert str(run_dir) in stale.stderr
    _record_old_default(run_dir, "lr", recorded["config"]["lr"])
    status = fffb("status", str(tmp_path / "smoke"))
    assert "4 done, 0 incomplete, 0 failed" in status.stdout


def _start_smoke_sweep(tmp_path: Path) -> subprocess.Popen:
    """`fffb run` of the smoke protocol with one worker, in its own session (so a test can kill
    the runner alone or its whole group)."""
    cmd = [sys.executable, "-m", "fffb.cli", "run", str(SMOKE), "--out", str(tmp_path)]
    return subprocess.Popen(
        [*cmd, "--workers", "1", "--quiet"],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )


def test_sigkill_mid_sweep_then_resume(tmp_path):
    """Kill the runner (and its workers) with SIGKILL mid-sweep; a second run finishes every run
    exactly once, without touching the runs that were already done."""
    proc = _start_smoke_sweep(tmp_path)
    root = tmp_path / "smoke"
    deadline = time.time() + 300
    # wait until one run is done and another one has started (mid-sweep)
    while time.time() < deadline:
        done = list(root.glob("*/done")) if root.exists() else []
        started = list(root.glob("*/spec.json")) if root.exists() else []
        if done and len(started) > len(done):
            break
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    done_before = {p.parent.name: p.stat().st_mtime_ns for p in root.glob("*/done")}
    assert 1 <= len(done_before) < 4
    out = fffb("run", str(SMOKE), "--out", str(tmp_path), "--quiet")
    assert out.returncode == 0, out.stdout + out.stderr
    assert f"skipped (already done) {len(done_before)}" in out.stdout
    for name, mtime in done_before.items():
        assert (root / name / "done").stat().st_mtime_ns == mtime  # not run again
    check_store(root, spec.load(SMOKE))


def _children(pid: int) -> list[int]:
    """Live (not zombie) processes whose parent is ``pid``, from /proc."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid and fields[0] != "Z":
            out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_workers_end_when_the_runner_is_killed_alone(tmp_path):
    """SIGKILL to the runner process only (not its group): its workers and the event queue's
    server end too, instead of training on as orphans that a restarted sweep would race."""
    proc = _start_smoke_sweep(tmp_path)
    try:
        deadline = time.time() + 300
        while time.time() < deadline and not list(tmp_path.glob("smoke/*/spec.json")):
            time.sleep(0.05)
        children = _children(proc.pid)
        assert len(children) >= 2, children  # the pool's worker and the manager, at least
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        deadline = time.time() + 20
        while time.time() < deadline and any(_alive(c) for c in children):
            time.sleep(0.1)
        assert not [c for c in children if _alive(c)]
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def test_resume_from_checkpoint_matches_uninterrupted(tmp_path):
    kwargs = dict(
        task="cartpole-bullet",
        method="fffb",
        seed=3,
        episodes=6,
        max_episode_steps=40,
        checkpoint_every=2,
        eval={
            "every": 3,
            "episodes": 1,
            "policies": ["composed", "ff"],
            "failures": [{"name": "none", "spec": []}],
        },
    )
    whole = train_run(RunSpec(**kwargs), tmp_path / "whole")
    interrupted = tmp_path / "interrupted"
    train_run(RunSpec(**kwargs), interrupted, stop_after=3)  # checkpoint after episode 2
    assert (interrupted / "checkpoint.pt").exists() and not store.is_done(interrupted)
    partial = pd.read_parquet(interrupted / store.EPISODES)
    assert partial["episode"].tolist() == [0, 1]  # what the checkpoint holds
    resumed = train_run(RunSpec(**kwargs), interrupted)
    drop = ["wall_s"]
    pd.testing.assert_frame_equal(
        whole.episodes.drop(columns=drop), resumed.episodes.drop(columns=drop)
    )
    pd.testing.assert_frame_equal(
        pd.read_parquet(tmp_path / "whole" / store.EVALS),
        pd.read_parquet(interrupted / store.EVALS),
    )
    # spec.json keeps the first session's provenance and adds one record per resumed session
    first = json.loads((tmp_path / "whole" / store.SPEC).read_text())
    recorded = json.loads((interrupted / store.SPEC).read_text())
    assert "resumed" not in first
    assert [r["episode"] for r in recorded["resumed"]] == [2]
    assert recorded["resumed"][0]["git_commit"] == first["git_commit"]
    assert recorded["config"] == recorded["resumed"][0]["config"] == first["config"]


def _record_old_default(run_dir: Path, field: str, value) -> None:
    """Make ``run_dir`` look trained by code whose default of ``field`` was ``value``."""
    recorded = json.loads((run_dir / store.SPEC).read_text())
    recorded["config"][field] = value
    store.write_json(run_dir / store.SPEC, recorded)


def test_a_run_stored_under_another_default_is_refused(tmp_path):
    """The run id hashes the protocol's overrides only: a store holding a run trained before a
    default changed must not pass it off as this code's run, neither skipped as done nor resumed
    from its checkpoint."""
    from fffb import FFFBConfig
    from protocols.run import StaleRunError

    kwargs = dict(task="cartpole-bullet", method="fffb", seed=1, episodes=4, max_episode_steps=20,
                  checkpoint_every=2)  # fmt: skip
    done_dir, cut_dir = tmp_path / "done", tmp_path / "cut"
    train_run(RunSpec(**kwargs), done_dir)
    train_run(RunSpec(**kwargs), cut_dir, stop_after=3)
    recorded = json.loads((done_dir / store.SPEC).read_text())
    assert recorded["config"]["beta_a"] == FFFBConfig().beta_a  # defaults are recorded
    assert recorded["config"]["hidden_sizes"] == list(FFFBConfig().hidden_sizes)
    planned = [runner.PlannedRun(RunSpec(**kwargs), d) for d in (done_dir, cut_dir)]
    runner.run(planned, workers=1, progress=False)  # unchanged configuration: accepted
    old = FFFBConfig().beta_a * 10
    _record_old_default(done_dir, "beta_a", old)
    changed = f"beta_a: {old!r} then, {FFFBConfig().beta_a!r} now"
    with pytest.raises(StaleRunError, match=re.escape(changed)):
        runner.run(planned, workers=1, progress=False)
    cut_dir = tmp_path / "cut2"
    train_run(RunSpec(**kwargs), cut_dir, stop_after=3)
    _record_old_default(cut_dir, "eta", 0.5)
    with pytest.raises(StaleRunError, match=re.escape("eta: 0.5 then")):
        train_run(RunSpec(**kwargs), cut_dir)
    # a run stored before configurations were recorded is not checked
    recorded = json.loads((cut_dir / store.SPEC).read_text())
    del recorded["config"]
    store.write_json(cut_dir / store.SPEC, recorded)
    assert store.is_done(train_run(RunSpec(**kwargs), cut_dir).run_dir)


def test_same_seed_identical_episodes(tmp_path):
    kwargs = dict(task="cartpole-bullet", method="fffb", seed=1, episodes=3, max_episode_steps=30)
    a = train_run(RunSpec(**kwargs), tmp_path / "a").episodes.drop(columns="wall_s")
    b = train_run(RunSpec(**kwargs), tmp_path / "b").episodes.drop(columns="wall_s")
    pd.testing.assert_frame_equal(a, b)
    for column in ["w", "d", "H_fb", "H_ff", "delta", "diverged"]:
        assert column in a.columns


BROKEN_METHOD = """
from fffb import FFFBAgent, FFFBConfig
from protocols import methods


class Broken(FFFBAgent):
    def observe(self, *args, **kwargs):
        raise RuntimeError("broken on purpose")


methods.register(
    "broken",
    lambda n, low, high, seed, **kw: Broken(n, low, high, seed, FFFBConfig(**kw)),
    modes=("composed",),
    description="raises in observe (test)",
)
"""


def test_failed_run_is_recorded_and_sweep_goes_on(tmp_path):
    """A run that raises is recorded with its error; the other runs finish; exit code 1."""
    (tmp_path / "broken.py").write_text(BROKEN_METHOD)
    text = SMOKE.read_text().replace(
        'methods = ["fffb", "fffb-sum"]', 'imports = ["broken.py"]\nmethods = ["fffb", "broken"]'
    )
    path = tmp_path / "bad.toml"
    path.write_text(text)
    out = fffb("run", str(path), "--out", str(tmp_path), "--quiet")
    assert out.returncode == 1, out.stdout + out.stderr
    assert "failed 2" in out.stdout
    groups = runner.status(tmp_path / "smoke")
    assert len(groups["failed"]) == 2 and len(groups["done"]) == 2
    assert "broken on purpose" in (groups["failed"][0] / "error.json").read_text()


def test_bad_override_value_fails_on_load(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text(SMOKE.read_text() + "\n[overrides.fffb]\nlr = -1.0\n")
    with pytest.raises(spec.ProtocolError, match=r"overrides.fffb: lr must be > 0, got -1.0"):
        spec.load(path)


BAD = {
    "typo in a key": (
        "episodes = 4",
        "episodess = 4",
        r"episodess: unknown key \(did you mean 'episodes'\?\)",
    ),
    "unknown method": (
        'methods = ["fffb", "fffb-sum"]',
        'methods = ["fffb", "fffb-summ"]',
        r"methods: unknown name 'fffb-summ' \(did you mean 'fffb-sum'\?\); valid: .*fffb-no-reg",
    ),
    "negative seeds": ("seeds = 2", "seeds = -2", r"seeds: must be an integer >= 1, got -2"),
    "unknown policy": (
        'policies = ["composed", "fb", "ff"]',
        'policies = ["mixed"]',
        r"eval.policies: unknown policy 'mixed'",
    ),
    "unknown failure": ('"delay-3"', '"delay-three"', r"eval.failures\[1\].*delay-three"),
    "unknown task": (
        'tasks = ["cartpole-bullet"]',
        'tasks = ["cartpole"]',
        r"tasks: unknown name 'cartpole'.*valid: .*cartpole-bullet",
    ),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_protocol_errors(case, tmp_path):
    old, new, message = BAD[case]
    text = SMOKE.read_text()
    assert old in text
    path = tmp_path / "p.toml"
    path.write_text(text.replace(old, new, 1))
    with pytest.raises(spec.ProtocolError, match=message) as info:
        spec.load(path)
    assert str(path) in str(info.value)
    out = fffb("run", str(path), "--out", str(tmp_path), "--quiet")
    assert out.returncode == 2 and str(path) in out.stderr


def test_quick_block_overrides(tmp_path):
    protocol = spec.load(ROOT / "protocols" / "paper-cartpole.toml", quick=True)
    full = spec.load(ROOT / "protocols" / "paper-cartpole.toml")
    assert len(full.seeds) == 30 and full.episodes == 300
    assert len(protocol.seeds) == 3 and protocol.episodes == 40 and protocol.eval.every == 20
    assert protocol.eval.policies == full.eval.policies  # untouched keys stay


def test_ray_backend_runs_smoke(tmp_path):
    pytest.importorskip("ray", reason="ray is an optional extra ('.[ray]') not installed here")
    protocol = spec.load(SMOKE)
    summary = runner.run(runner.expand(protocol, tmp_path), backend="ray", progress=False)
    assert summary.ok and summary.done == 4
    check_store(tmp_path / "smoke", protocol)


def _sessions(run_dir: Path) -> list[dict]:
    record = json.loads((run_dir / "spec.json").read_text())
    return [record, *record.get("resumed", [])]


def test_ray_cluster_spreads_runs_and_resumes_after_a_node_dies(tmp_path):
    """A two-node Ray cluster on this machine (``ray.cluster_utils.Cluster``: a head and a
    worker node, one CPU each): the smoke protocol's two groups run one on each node; the worker
    node is killed once one of its runs has a checkpoint; Ray retries that group on the head,
    which resumes it from the checkpoint in the shared store; the store ends with every run done
    exactly once, and the resumed run's sessions name both nodes."""
    pytest.importorskip("ray", reason="ray is an optional extra ('.[ray]') not installed here")
    import threading

    from ray.cluster_utils import Cluster

    text = SMOKE.read_text().replace("episodes = 4", "episodes = 8")
    path = tmp_path / "smoke.toml"
    path.write_text(text)
    protocol = spec.load(path)
    out = tmp_path / "out"
    root = out / protocol.name
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
    try:
        worker = cluster.add_node(num_cpus=1)
        cluster.wait_for_nodes()
        head_id, worker_id = cluster.head_node.node_id, worker.node_id
        killed: list[Path] = []

        def kill_worker_mid_run() -> None:
            deadline = time.monotonic() + 600
            while time.monotonic() < deadline:
                for ckpt in root.glob("*/checkpoint.pt"):
                    run_dir = ckpt.parent
                    try:
                        on_worker = _sessions(run_dir)[-1].get("ray_node") == worker_id
                    except (OSError, ValueError):
                        continue
                    if on_worker and not (run_dir / "done").exists():
                        killed.append(run_dir)
                        cluster.remove_node(worker, allow_graceful=False)
                        return
                time.sleep(0.05)

        killer = threading.Thread(target=kill_worker_mid_run, daemon=True)
        killer.start()
        summary = runner.run(runner.expand(protocol, out), backend="ray", address=cluster.address,
                             workers=2, progress=False)  # fmt: skip
        killer.join(timeout=5)
    finally:
        cluster.shutdown()
    assert killed, "no run on the worker node was caught between its checkpoint and its end"
    assert summary.ok and summary.done == 4, summary
    check_store(root, protocol)
    first = {_sessions(d)[0]["ray_node"] for d in store.iter_runs(root)}
    assert first == {head_id, worker_id}  # the two groups started on the two nodes
    resumed = _sessions(killed[0])
    assert [s["ray_node"] for s in resumed] == [worker_id, head_id]
    assert 0 < resumed[1]["episode"] < protocol.episodes


@pytest.mark.parametrize("path", sorted((ROOT / "protocols").glob("*.toml")), ids=lambda p: p.name)
def test_shipped_protocols_load(path):
    """Every protocol file of the suite validates, in full and in its quick variant."""
    full = spec.load(path)
    quick = spec.load(path, quick=True)
    assert full.name == quick.name == path.stem
    assert len(runner.expand(full, Path("results"))) >= len(runner.expand(quick, Path("results")))


def test_stale_temp_files_of_a_killed_write_are_removed_on_restart(tmp_path):
    """A process killed inside an atomic write leaves its temporary file; the next run of that
    directory removes it (and keeps every real file)."""
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    stale = run_dir / ".evals.parquet.0qv38702.tmp"
    stale.write_bytes(b"half a parquet file")
    spec_ = RunSpec(task="cartpole-bullet", method="fffb", seed=0, episodes=1, max_episode_steps=5)
    train_run(spec_, run_dir)
    assert not stale.exists()
    assert store.is_done(run_dir) and (run_dir / store.EPISODES).exists()


def test_status_shows_how_far_an_incomplete_run_has_come(tmp_path):
    """`fffb status` lists each incomplete run with its task, method, seed, the episodes saved so
    far and their recent mean score, read from the store alone."""
    run_dir = tmp_path / "p" / "abc123"
    run = {"task": "cartpole-bullet", "method": "lstm", "seed": 2, "episodes": 300}
    store.write_json(run_dir / store.SPEC, {"run": run, "run_id": "abc123"})
    assert runner.progress_line(run_dir) == "cartpole-bullet lstm seed 2: 0/300 episodes saved"
    scores = [10.0] * 20 + [100.0] * 30
    store.write_parquet(run_dir / store.EPISODES, pd.DataFrame({"score": scores}))
    line = "cartpole-bullet lstm seed 2: 50/300 episodes saved, mean score of the last 30: 100.0"
    assert runner.progress_line(run_dir) == line
    out = fffb("status", str(tmp_path / "p"))
    assert out.returncode == 0, out.stdout + out.stderr
    assert "1 runs: 0 done, 1 incomplete, 0 failed" in out.stdout
    row = next(ln for ln in out.stdout.splitlines() if ln.startswith("incomplete"))
    assert row.split() == ["incomplete", "cartpole-bullet", "lstm", "2", "50/300", "100.0"]
    holder = _hold(run_dir)  # now a process on this machine trains it
    try:
        out = fffb("status", str(tmp_path / "p"))
    finally:
        holder.kill()
        holder.wait()
    assert "1 runs: 0 done, 1 running, 0 incomplete, 0 failed" in out.stdout, out.stdout
    assert f"running: trained now by pid {holder.pid} on" in out.stdout
    row = next(ln for ln in out.stdout.splitlines() if ln.startswith("running"))
    assert row.split()[3:] == ["2", "50/300", "100.0"]
    assert runner.status_rows(tmp_path / "p")[0]["status"] == "incomplete"  # the holder ended


def test_progress_bar_of_a_resumed_run_counts_only_this_sessions_episodes():
    """A run resumed at episode 200 starts its bar there, so the rate (and the ETA) is not the
    200 earlier episodes divided by this session's seconds; nor is the first episode reported
    (it ended before the bar existed) divided by the bar's ~0 s of age."""
    from types import SimpleNamespace

    planned = SimpleNamespace(run_dir=Path("/r"), spec=SimpleNamespace(episodes=300), label="r")
    prog = runner._Progress([planned], 0, enabled=True, tty=True)
    try:
        prog.episode("/r", 200, 5.0, 0.5)
        assert "?ep/s" in str(prog.bars["/r"])  # no rate from one episode of unknown length
        prog.episode("/r", 201, 5.0, 0.5)
        bar = prog.bars["/r"].format_dict
        assert (bar["n"], bar["initial"], bar["total"]) == (202, 201, 300)
    finally:
        prog.close()


def test_progress_off_a_terminal_is_plain_lines_with_the_sweep_eta():
    """In a log file: no escape codes, one line per period and per finished run, with the
    episodes still to train in this sweep (a resumed run's earlier ones left out) and an ETA."""
    import io
    from types import SimpleNamespace

    runs = [SimpleNamespace(run_dir=Path(f"/r{i}"), spec=SimpleNamespace(episodes=100),
                            label=f"r{i}") for i in range(2)]  # fmt: skip
    stream = io.StringIO()
    prog = runner._Progress(runs, 1, enabled=True, stream=stream, every_s=0.0, tty=False)
    prog.episode("/r0", 0, 5.0, 0.5)
    prog.episode("/r1", 40, 5.0, 0.5)  # resumed at episode 40
    prog.finished("/r0")
    prog.close()
    text = stream.getvalue()
    assert "\x1b" not in text and "\r" not in text
    lines = text.strip().splitlines()
    assert len(lines) == 3 and all("ETA" in ln for ln in lines)
    assert "episodes 2/160 of this sweep" in lines[1]
    assert lines[-1].split("] ")[1].startswith("runs 2/3 done")


def test_a_run_counts_as_done_at_its_last_episode_and_once():
    """A group writes each run as it ends and reports them all when the group ends: the progress
    counts a run done at its last episode, not again at the group's report, and a run's running
    count drops then."""
    import io
    from types import SimpleNamespace

    runs = [SimpleNamespace(run_dir=Path(f"/r{i}"), spec=SimpleNamespace(episodes=3),
                            label=f"r{i}") for i in range(2)]  # fmt: skip
    stream = io.StringIO()
    prog = runner._Progress(runs, 0, enabled=True, stream=stream, every_s=1e9, tty=False)
    for episode in range(3):
        prog.episode("/r0", episode, 5.0, 0.5)
    prog.episode("/r1", 0, 5.0, 0.5)
    assert prog.runs_done == 1
    prog._line()
    assert "runs 1/2 done, 1 running" in stream.getvalue().splitlines()[-1]
    prog.finished("/r0")  # the group's report
    prog.finished("/r1", done=False)  # interrupted
    assert prog.runs_done == 1
    prog.close()


def test_the_eta_also_says_how_long_if_every_episode_left_runs_to_its_step_limit(monkeypatch):
    """Learning runs' episodes grow (cart-pole: ~20 steps to 1,000), so the sweep's ETA at the
    episodes' lengths so far is too short; the line adds the time at the step limit."""
    import io
    from types import SimpleNamespace

    clock = [1000.0]
    monkeypatch.setattr(runner.time, "monotonic", lambda: clock[0])

    def planned(name, task, episodes):
        spec = SimpleNamespace(episodes=episodes, task=task, max_episode_steps=None)
        return SimpleNamespace(run_dir=Path(name), label=name, spec=spec)

    runs = [planned(f"/r{i}", "cartpole-bullet", 100) for i in range(2)]
    stream = io.StringIO()
    prog = runner._Progress(runs, 0, enabled=True, stream=stream, every_s=1e9, tty=False)
    prog.episode("/r0", 0, 10.0, 0.5, 10)
    prog.episode("/r1", 40, 30.0, 0.5, 30)  # resumed at episode 40: 60 episodes left to train
    clock[0] += 100.0  # 2 episodes, 40 steps in 100 s
    # 158 episodes left: at 0.02 ep/s 7,900 s; at their limit (1,000 steps) and 0.4 steps/s
    # (99 + 59) x 1,000 / 0.4 = 395,000 s
    assert prog.eta() == ("0.02 ep/s; ETA 2 h 11 min at the episode lengths so far, 109 h 43 "
                          "min if every episode left runs to its step limit")  # fmt: skip
    # a run of an unregistered task has no known limit: only the first ETA
    other = runner._Progress(
        [planned("/x", "no-such-task", 10)], 0, enabled=True, stream=stream, every_s=1e9, tty=False
    )
    other.episode("/x", 0, 5.0, None, 5)
    clock[0] += 10.0
    assert other.eta() == "0.10 ep/s; ETA 1 min 30 s"
    prog.close()
    other.close()


def test_work_that_reaches_a_worker_after_the_stop_does_not_start(tmp_path):
    """The pool hands a worker its next item before the last one ends, so after a stop queued
    items still arrive: a run or a group that arrives then reports ``not started`` and writes
    nothing, rather than train an episode first."""
    import threading

    stop = threading.Event()
    stop.set()
    specs = [RunSpec(task="cartpole-bullet", method="fffb", seed=s, episodes=2,
                     max_episode_steps=10) for s in (0, 1)]  # fmt: skip
    dirs = [tmp_path / s.run_id for s in specs]
    out = runner._execute(specs[0], dirs[0], stop=stop)
    assert out == {"run_dir": str(dirs[0]), "status": "not started", "wall_s": 0.0}
    outs = runner._execute_group(specs, dirs, stop=stop)
    assert [o["status"] for o in outs] == ["not started"] * 2
    assert not any(d.exists() for d in dirs)


def test_a_resumed_sweep_runs_the_work_nearest_to_finished_first(tmp_path):
    """Work items go out in order of the share of their episodes already saved (largest first),
    the protocol's order among equals: a sweep stopped with a group half done finishes that group
    before it starts groups that have not begun."""
    protocol = spec.load(SMOKE)
    planned = runner.expand(protocol, tmp_path)
    items = runner.plan_groups(planned, workers=1, batch=False)
    assert runner.resumed_first(items) == items  # nothing saved: the protocol's order

    def save(p: runner.PlannedRun, episodes: int) -> None:
        p.run_dir.mkdir(parents=True, exist_ok=True)
        pd.DataFrame({"episode": range(episodes), "score": 1.0}).to_parquet(
            p.run_dir / store.EPISODES
        )

    last, middle = items[-1][0], items[len(items) // 2][0]
    save(last, 1)
    save(middle, protocol.episodes)  # all saved, not marked done: its eval or finish is left
    order = runner.resumed_first(items)
    assert [item[0] for item in order[:2]] == [middle, last]
    assert [item for item in order[2:]] == [i for i in items if i[0] not in (middle, last)]
    assert runner.saved_episodes(last.run_dir) == 1
    assert runner.saved_episodes(tmp_path / "nowhere") == 0


# ------------------------------------------------------- one run, one process at a time
HOLD = """
import sys, time
from pathlib import Path
from protocols import store
with store.claim([Path(p) for p in sys.argv[1:]]) as (claimed, busy):
    print(len(claimed), len(busy), flush=True)
    time.sleep(600)
"""


def _hold(*run_dirs: Path) -> subprocess.Popen:
    """Another process that claims ``run_dirs`` (as a second sweep's worker would) and waits."""
    holder = subprocess.Popen([sys.executable, "-c", HOLD, *map(str, run_dirs)], cwd=ROOT,
                              stdout=subprocess.PIPE, text=True)  # fmt: skip
    assert holder.stdout.readline().split() == [str(len(run_dirs)), "0"]
    return holder


def test_a_claim_is_exclusive_and_ends_with_its_holder_however_it_ends(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    holder = _hold(a)
    try:
        with store.claim([a, b]) as (claimed, busy):
            assert claimed == [b] and list(busy) == [a]
            assert busy[a] == f"pid {holder.pid} on {os.uname().nodename}"
    finally:
        holder.kill()  # SIGKILL: no cleanup runs; the kernel drops the lock
        holder.wait()
    with store.claim([a, b]) as (claimed, busy):
        assert claimed == [a, b] and busy == {}
        with store.claim([a]) as (again, busy_again):  # a second claim in this process: refused
            assert again == [] and list(busy_again) == [a]


@pytest.mark.parametrize("batch", [False, True], ids=["single", "batched"])
def test_a_second_sweep_leaves_a_run_another_process_trains_to_it(tmp_path, batch):
    """Two sweeps over one store never train the same run: a run another process holds is left
    to it (reported busy, not done, nothing written), the rest train (as a smaller batch); once
    the holder ends, the same sweep trains it."""
    protocol = spec.load(SMOKE)
    planned = runner.expand(protocol, tmp_path)
    held = planned[1]
    holder = _hold(held.run_dir)
    try:
        summary = runner.run(planned, workers=1, progress=False, batch=batch)
    finally:
        holder.kill()
        holder.wait()
    assert summary.ok and summary.done == len(planned) - 1
    assert list(summary.busy) == [str(held.run_dir)]
    assert sorted(p.name for p in held.run_dir.iterdir()) == [store.LOCK]
    summary = runner.run(planned, workers=1, progress=False, batch=batch)
    assert (summary.done, summary.skipped, summary.busy) == (1, len(planned) - 1, {})
    check_store(tmp_path / protocol.name, protocol)


def test_a_run_finished_by_another_sweep_after_this_one_planned_it_is_not_trained_again(tmp_path):
    protocol = spec.load(SMOKE)
    p = runner.expand(protocol, tmp_path)[0]
    train_run(p.spec, p.run_dir)
    before = (p.run_dir / store.EPISODES).read_bytes()
    assert runner._execute(p.spec, p.run_dir)["status"] == "skipped"
    out = runner._execute_group([p.spec], [p.run_dir])
    assert [r["status"] for r in out] == ["skipped"]
    assert (p.run_dir / store.EPISODES).read_bytes() == before


def test_train_leaves_a_run_another_process_trains_alone(tmp_path):
    run = tmp_path / "run"
    holder = _hold(run)
    try:
        out = fffb("train", "--task", "cartpole-bullet", "--episodes", "1", "--out", str(run))
    finally:
        holder.kill()
        holder.wait()
    assert out.returncode == 2, out.stdout + out.stderr
    assert f"being trained by another process (pid {holder.pid} on" in out.stderr
    assert sorted(p.name for p in run.iterdir()) == [store.LOCK]


def test_run_of_some_methods_of_a_protocol(tmp_path):
    out = fffb("run", str(SMOKE), "--out", str(tmp_path), "--methods", "fffb-sum", "--quiet")
    assert out.returncode == 0, out.stdout + out.stderr
    assert "smoke: 2 runs (1 tasks x 1 methods x 2 seeds" in out.stdout
    results = store.load(tmp_path / "smoke")
    assert sorted(results.runs["method"]) == ["fffb-sum", "fffb-sum"]
    saved = json.loads((tmp_path / "smoke" / store.PROTOCOL).read_text())
    assert saved["protocol"]["methods"] == ["fffb", "fffb-sum"]  # the whole protocol's
    bad = fffb("run", str(SMOKE), "--out", str(tmp_path), "--methods", "fffb-sum,lstm")
    assert bad.returncode == 2
    assert "--methods 'fffb-sum,lstm': lstm not in smoke; its methods: fffb, fffb-sum" in bad.stderr


def test_runs_left_to_another_process_leave_the_sweeps_totals():
    import io
    from types import SimpleNamespace

    runs = [SimpleNamespace(run_dir=Path(f"/r{i}"), spec=SimpleNamespace(episodes=3, task=None),
                            label=f"r{i}") for i in range(3)]  # fmt: skip
    stream = io.StringIO()
    prog = runner._Progress(runs, 0, enabled=True, stream=stream, every_s=1e9, tty=False)
    assert (prog.runs_total, prog.episodes_total) == (3, 9)
    prog.finished("/r2", done=False, left_to_other=True)
    assert (prog.runs_total, prog.episodes_total, prog.runs_done) == (2, 6, 0)
    prog.episode("/r0", 0, 5.0, 0.5)
    prog._line()
    assert "runs 0/2 done" in stream.getvalue().splitlines()[-1]
    assert "episodes 1/6 of this sweep" in stream.getvalue().splitlines()[-1]
    prog.close()
