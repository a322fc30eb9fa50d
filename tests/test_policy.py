"""A finished run keeps its trained policy (``policy.pt``, :mod:`protocols.policy`): loaded
alone, it acts exactly as the trained agent did at the end of training."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from protocols import methods, policy, store
from protocols.run import RunSpec, agent_seed, make_env, method_overrides
from protocols.store import CHECKPOINT
from protocols.train import train_run

SHORT = {"task": "cartpole-bullet", "max_episode_steps": 15}


def _trained_agent(spec: RunSpec, checkpoint):
    """The agent of a checkpoint, built as the trainer builds it."""
    env = make_env(spec)
    agent = methods.make(spec.method, env.observation_space, env.action_space,
                         seed=agent_seed(spec.seed), **method_overrides(spec))  # fmt: skip
    agent.load_state_dict(torch.load(checkpoint, weights_only=True)["agent"])
    return agent, env


@pytest.mark.parametrize("method", ["fffb", "actor-critic", "lstm"])
def test_the_policy_of_a_finished_run_acts_as_the_trained_agent(tmp_path, method):
    # a seed's first two episodes do not depend on how many follow: the 2-episode run's final
    # policy is the 3-episode run's agent after two episodes (its checkpoint there)
    longer = RunSpec(method=method, seed=0, episodes=3, checkpoint_every=1, **SHORT)
    train_run(longer, tmp_path / "long", stop_after=2)
    agent, env = _trained_agent(longer, tmp_path / "long" / CHECKPOINT)
    done = RunSpec(method=method, seed=0, episodes=2, **SHORT)
    train_run(done, tmp_path / "run")
    assert (tmp_path / "run" / store.POLICY).exists() and store.is_done(tmp_path / "run")
    assert (tmp_path / "run" / store.POLICY).stat().st_size < 3_000_000

    loaded, info = policy.load(tmp_path / "run")
    assert info["info"] == {"run_id": done.run_id, "method": method, "task": "cartpole-bullet",
                            "episodes_trained": 2}  # fmt: skip
    assert type(loaded) is type(agent)
    for mode in methods.modes(method):
        agent.reset(), loaded.reset()
        obs, _ = env.reset(seed=5)
        for _ in range(30):
            want = agent.act(obs, mode=mode, deterministic=True)
            got = loaded.act(obs, mode=mode, deterministic=True)
            assert np.array_equal(want, got), mode
            obs, _, term, trunc, _ = env.step(want)
            if term or trunc:
                obs, _ = env.reset(seed=6)


def test_a_run_without_a_policy_says_why(tmp_path):
    with pytest.raises(policy.PolicyError, match="only once it has finished"):
        policy.load(tmp_path)
    with pytest.raises(policy.PolicyError, match="no such file"):
        policy.load(tmp_path / "policy.pt")


def test_a_policy_file_names_only_the_suites_classes(tmp_path):
    spec = RunSpec(method="fffb", seed=1, episodes=1, **SHORT)
    train_run(spec, tmp_path / "run")
    contents = torch.load(tmp_path / "run" / store.POLICY, weights_only=True)
    assert "opt.exp_avg" not in contents["state"] and set(contents["state"]) >= {"flat"}
    contents["agent_class"] = "os:system"
    policy.save(tmp_path / "bad", contents)
    with pytest.raises(policy.PolicyError, match="classes of"):
        policy.load(tmp_path / "bad")
    contents["format"] = 99
    policy.save(tmp_path / "bad", contents)
    with pytest.raises(policy.PolicyError, match="format 99"):
        policy.load(tmp_path / "bad")


# ---------------------------------------------------------------- fffb eval
ROOT = Path(__file__).resolve().parents[1]


def _cli(*args):
    root = ROOT
    return subprocess.run([sys.executable, "-m", "fffb.cli", *args], capture_output=True,
                          text=True, timeout=600, cwd=root)  # fmt: skip


def test_fffb_eval_repeats_the_final_evaluation_and_keeps_its_rows_apart(tmp_path):
    import pandas as pd

    delay = {"name": "delay-3", "spec": [{"mode": "delay", "steps": 3}]}
    schedule = {"every": 0, "episodes": 2, "policies": ["composed", "fb", "ff"],
                "failures": [{"name": "none", "spec": []}, delay]}  # fmt: skip
    spec = RunSpec(method="fffb", seed=2, episodes=2, eval=schedule, **SHORT)
    run = tmp_path / "store" / spec.run_id
    train_run(spec, run)
    before = (run / store.EVALS).read_bytes()

    out = _cli("eval", str(run), "--failure", "none", "--failure", "delay-3", "--episodes", "2",
               "--sweep", "packet_loss:p=0,0.5")  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert "[1/1]" in out.stdout
    assert (run / store.EVALS).read_bytes() == before  # the protocol's evaluations untouched
    extra = pd.read_parquet(run / store.EVALS_EXTRA)
    final = pd.read_parquet(run / store.EVALS)
    cols = ["policy", "failure", "eval_seed", "score", "steps"]
    same = extra[extra["failure"].isin(["none", "delay-3"])][cols]
    key = ["policy", "failure", "eval_seed"]
    pd.testing.assert_frame_equal(  # the trained agent, on the same traces
        same.sort_values(key).reset_index(drop=True),
        final[cols].sort_values(key).reset_index(drop=True),
    )
    sweep = extra[extra["sweep"] == "packet_loss:p"]
    assert sorted(sweep["failure"].unique()) == ["packet_loss:p=0", "packet_loss:p=0.5"]
    assert sorted(sweep["severity"].unique()) == [0.0, 0.5]
    assert len(sweep) == 2 * 3 * 2  # values x policies x episodes

    again = _cli("eval", str(run.parent), "--failure", "none", "--episodes", "2")
    assert again.returncode == 0, again.stderr
    assert len(pd.read_parquet(run / store.EVALS_EXTRA)) == len(extra)  # replaced, not added

    import reports

    reports.build(run.parent, tmp_path / "report", reps=50)
    md = (tmp_path / "report" / "report.md").read_text()
    assert "Trained policies under further failures (fffb eval)" in md
    assert list((tmp_path / "report").glob("figures/*packet_loss-p-sweep.png"))


def test_fffb_eval_names_what_is_wrong(tmp_path):
    spec = RunSpec(method="fffb", seed=0, episodes=1, **SHORT)
    run = tmp_path / spec.run_id
    train_run(spec, run)
    out = _cli("eval", str(run), "--failure", "delay-99")
    assert out.returncode == 2 and "delay-99" in out.stderr and "delay-3" in out.stderr
    out = _cli("eval", str(run), "--sweep", "delay:steps=a,b")
    assert out.returncode == 2 and "not a number" in out.stderr
    out = _cli("eval", str(run), "--failure", "none", "--policies", "fb,xx")
    assert out.returncode == 2 and "valid: composed, fb, ff" in out.stderr
    out = _cli("eval", str(run))
    assert out.returncode == 2 and "--failure" in out.stderr
    (run / store.POLICY).unlink()
    out = _cli("eval", str(run), "--failure", "none")
    assert out.returncode == 2 and "no policy.pt" in out.stdout


# ---------------------------------------------------------------- fffb render
@pytest.mark.parametrize("suffix", [".gif", ".mp4"])
def test_fffb_render_writes_an_annotated_clip(tmp_path, suffix):
    import imageio.v2 as imageio

    spec = RunSpec(method="fffb", seed=0, episodes=1, **SHORT)
    run = tmp_path / spec.run_id
    train_run(spec, run)
    out = _cli("render", str(run), "--policy", "ff", "--failure", "occlusion-x", "--every", "1",
               "--out", str(tmp_path / f"clip{suffix}"))  # fmt: skip
    assert out.returncode == 0, out.stderr
    frames = imageio.mimread(tmp_path / f"clip{suffix}")
    counts = out.stdout.split(": ")[1].split()  # "<frames> frames of <steps> steps, ..."
    assert len(frames) == int(counts[0]) == int(counts[3]) >= 5  # a frame a step
    assert frames[0].std() > 5  # not blank
    assert any(np.abs(f.astype(int) - frames[0].astype(int)).max() > 0 for f in frames[1:])


def test_a_rollout_marks_the_failure_and_reads_w(tmp_path):
    from protocols import render

    spec = RunSpec(method="fffb", seed=0, episodes=1, **SHORT)
    run = tmp_path / spec.run_id
    train_run(spec, run)
    clean = render.rollout(run, "composed", "none", at=[0, 3])
    assert clean.frame_steps == [0, 3] and not any(clean.active)
    assert all(0.0 <= w <= 1.0 for w in clean.w) and len(clean.w) == clean.steps
    always = render.rollout(run, "fb", {"mode": "occlusion", "dims": ["x"], "fill": "constant",
                                        "value": 0.5}, at=[1])  # fmt: skip
    assert all(always.active)
    marked = render.annotate(always.frames[0], "x", True)
    assert tuple(marked[30, 1]) == (220, 0, 0)  # the border
    assert tuple(render.annotate(clean.frames[0], "x", False)[30, 1]) != (220, 0, 0)
    with pytest.raises(ValueError, match="has no policy"):
        render.rollout(run, "lstm", "none")


# ---------------------------------------------------------------- the report watches a run
@pytest.mark.parametrize(("task", "failure"), [("cartpole-bullet", "occlusion-x"),
                                               ("snake", "marker-occlusion")])  # fmt: skip
def test_the_report_shows_frames_of_a_run_that_kept_its_policy(tmp_path, task, failure):
    import reports
    from protocols.failures import validate

    schedule = {"every": 0, "episodes": 1, "policies": ["composed", "fb", "ff"],
                "failures": [{"name": failure, "spec": validate(failure, task)}]}  # fmt: skip
    spec = RunSpec(method="fffb", seed=0, episodes=1, eval=schedule, task=task,
                   max_episode_steps=25)  # fmt: skip
    train_run(spec, tmp_path / "store" / spec.run_id)
    reports.build(tmp_path / "store", tmp_path / "report", reps=20)
    md = (tmp_path / "report" / "report.md").read_text()
    assert "Watching the trained policies" in md
    assert list((tmp_path / "report").glob(f"figures/*watch-{failure}.png"))
    paths = list((tmp_path / "report").glob(f"figures/*paths-{failure}.png"))
    assert bool(paths) == (task == "snake")  # the head's path: the snake's picture
    joints = list((tmp_path / "report").glob(f"figures/*stiffness-{failure}.png"))
    assert bool(joints) == (task == "snake")  # each joint's stiffness (Fig. 9): a region failure


def test_bad_input_to_the_policy_commands_exits_2_naming_it(tmp_path):
    spec = RunSpec(method="actor-critic", seed=0, episodes=1, **SHORT)
    run = tmp_path / spec.run_id
    train_run(spec, run)
    out = _cli("render", str(tmp_path / "nope"), "--out", str(tmp_path / "x.gif"))
    assert out.returncode == 2 and "not a run directory" in out.stderr
    out = _cli("render", str(run), "--policy", "ff", "--out", str(tmp_path / "x.gif"))
    assert out.returncode == 2 and "has no policy 'ff'" in out.stderr
    out = _cli("render", str(run), "--failure", "nope", "--out", str(tmp_path / "x.gif"))
    assert out.returncode == 2 and "nope" in out.stderr
    out = _cli("eval", str(run), "--failure", "none", "--policies", "ff")
    assert out.returncode == 2 and "none of the policies ff" in out.stderr
    out = _cli("eval", str(tmp_path / "nope"), "--failure", "none")
    assert out.returncode == 2 and "no such run" in out.stderr
    out = _cli("export", str(run), "--policy", "ff", "--out", str(tmp_path / "ff.pt"))
    assert out.returncode == 2 and "FB/FF method" in out.stderr


def test_a_sweep_of_one_severity_draws_no_curve(tmp_path):
    import reports

    spec = RunSpec(method="fffb", seed=0, episodes=1, **SHORT)
    run = tmp_path / "store" / spec.run_id
    train_run(spec, run)
    assert _cli("eval", str(run), "--sweep", "delay:steps=2", "--episodes", "1").returncode == 0
    reports.build(run.parent, tmp_path / "report", reps=20)
    assert "fffb eval" in (tmp_path / "report" / "report.md").read_text()  # the table
    assert not list((tmp_path / "report").glob("figures/*sweep.png"))


def test_the_readmes_python_example_runs(tmp_path):
    readme = (ROOT / "README.md").read_text()
    block = re.search(r"a test runs this block\):\n\n```python\n(.*?)```", readme, re.S).group(1)
    spec = RunSpec(method="fffb", seed=0, episodes=1, **SHORT)
    train_run(spec, tmp_path / "smoke" / spec.run_id)
    code = block.replace('"results/smoke"', repr(str(tmp_path / "smoke")))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "FF under occlusion-x:" in out.stdout


def test_a_task_that_cannot_render_leaves_frames_out_and_says_why(tmp_path, monkeypatch):
    import gymnasium

    from protocols import render

    spec = RunSpec(method="fffb", seed=0, episodes=1, **SHORT)
    run = tmp_path / spec.run_id
    train_run(spec, run)

    def no_renderer(self):
        raise gymnasium.error.DependencyNotInstalled("no renderer here")

    monkeypatch.setattr(gymnasium.Wrapper, "render", no_renderer)
    r = render.rollout(run, "fb", "none", every=1)
    assert r.steps > 1 and not r.frames and "no renderer here" in r.render_error
    with pytest.raises(ValueError, match="no renderer here"):
        render.write_video(r, tmp_path / "x.gif")
