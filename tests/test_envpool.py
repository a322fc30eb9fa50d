"""protocols.envpool: a seed-batched group's envs stepped in worker processes give the numbers the
envs in the learner's process give; an env that raises in a worker, and a worker that dies,
are errors in the learner's process that name the run; the CLI refuses a negative count."""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from protocols import envpool, store
from protocols.batched import train_group
from protocols.envpool import TRAINING, EnvPool, EnvWorkerError, LocalEnvs
from protocols.run import RunSpec
from protocols.spec import import_plugins
from tasks import registry

#: the evaluation failures: an occlusion and a packet loss whose random triggers are drawn by
#: generators that live inside the env (seeded at its reset)
FAILURES = [{"name": "occlusion-theta-burst", "spec": "occlusion-theta-burst"},
            {"name": "loss-30", "spec": "loss-30"}]  # fmt: skip


@pytest.fixture(autouse=True)
def eager_kernels(monkeypatch):
    """The learner's eager kernels: the fused ones take seconds to load in a fresh process, and
    where the envs step is independent of how the learner computes."""
    monkeypatch.setenv("FFFB_KERNELS", "eager")


def _spec(seed: int, **kw) -> RunSpec:
    schedule = {"every": 2, "episodes": 1, "policies": ["composed"], "failures": FAILURES}
    base = dict(task="cartpole-bullet", method="fffb", seed=seed, episodes=3, max_episode_steps=25,
                checkpoint_every=2, train_failure="loss-10", eval=schedule)  # fmt: skip
    return RunSpec(**{**base, **kw})


def _env_workers() -> list[mp.Process]:
    return [p for p in mp.active_children() if p.name.startswith("fffb-env-worker")]


def test_pooled_group_writes_what_the_in_process_group_writes(tmp_path):
    """Three seeds, their envs in this process and in two workers (one holding two runs' envs):
    every file, and every column of episodes.parquet and evals.parquet but the wall times."""
    specs = [_spec(s) for s in (0, 1, 2)]
    local = [tmp_path / "local" / s.run_id for s in specs]
    pooled = [tmp_path / "pooled" / s.run_id for s in specs]
    train_group(specs, local)
    train_group(specs, pooled, env_workers=2)
    assert not _env_workers()  # the pool is closed with the group
    for a, b in zip(local, pooled, strict=True):
        assert store.is_done(b)
        assert sorted(p.name for p in a.iterdir()) == sorted(p.name for p in b.iterdir())
        episodes = [pd.read_parquet(d / store.EPISODES).drop(columns="wall_s") for d in (a, b)]
        pd.testing.assert_frame_equal(*episodes)
        evals = [pd.read_parquet(d / store.EVALS) for d in (a, b)]
        pd.testing.assert_frame_equal(*evals)
        assert len(evals[0]) == 2 * len(FAILURES)  # after episodes 2 and 3
    evals = pd.concat(pd.read_parquet(d / store.EVALS) for d in pooled)
    occluded = evals.loc[evals["failure"] == "occlusion-theta-burst", "failure_fraction"]
    assert occluded.gt(0).any()  # the failure's generator ran in the workers


BROKEN_TASK = '''
import gymnasium as gym
import numpy as np

from tasks import SuccessRule, TaskSpec, register


class BrokenStep(gym.Env):
    """Raises at its third step."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(1, np.float32), {}

    def step(self, action):
        self.t += 1
        if self.t == 3:
            raise RuntimeError("the broken task's third step")
        return np.zeros(1, np.float32), 0.0, False, False, {}


def make_broken(max_episode_steps=10):
    return gym.wrappers.TimeLimit(BrokenStep(), max_episode_steps)


register(TaskSpec(name="broken-step", description="raises at its third step",
                  factory=make_broken, obs_labels=("x",), action_size=1, max_episode_steps=10,
                  success=SuccessRule(threshold=0.0, window=1)))
'''


def test_an_env_that_raises_in_a_worker_names_its_run(tmp_path, monkeypatch):
    """A task of a plugin file (imported in the worker too) whose step raises: the group raises
    EnvWorkerError naming the run and its env (the first of the worker's two runs), and its
    worker is gone."""
    monkeypatch.setattr(registry, "_REGISTRY", dict(registry._REGISTRY))  # the task goes after
    plugin = tmp_path / "broken_task.py"
    plugin.write_text(BROKEN_TASK)
    import_plugins([str(plugin)])
    specs = [_spec(s, task="broken-step", eval=None, max_episode_steps=None) for s in (4, 5)]
    dirs = [tmp_path / s.run_id for s in specs]
    with pytest.raises(EnvWorkerError, match=r"broken-step fffb seed 4 \(run \w+\), step of its "
                       r"training env: RuntimeError: the broken task's third step"):  # fmt: skip
        train_group(specs, dirs, env_workers=1)
    assert not _env_workers()


def test_a_worker_returns_what_the_env_returns_and_a_dead_worker_raises():
    """A pooled reset and step give what the same env in this process gives (info included);
    a worker ignores SIGINT and SIGTERM (a Ctrl-C reaches the process group: the learner's
    process stops its runs at an episode end, which needs the envs); a worker killed under the
    pool makes the next step raise, naming its runs, not hang."""
    spec = _spec(3)
    local = LocalEnvs.build([spec])
    pool = EnvPool([spec], 1)
    try:
        assert pool.spaces(0) == local.spaces(0)
        for envs in (local, pool):
            assert envs.reset(0, "loss-30", 11).shape == (5,)
        a, b = (
            np.stack(envs.reset_many([(0, TRAINING, 7), (0, "loss-30", 8)]))
            for envs in (local, pool)
        )
        np.testing.assert_array_equal(a, b)
        action = np.array([0.3], dtype=np.float32)
        for t in range(5):
            if t == 3:
                os.kill(pool.pids[0], signal.SIGINT)
                os.kill(pool.pids[0], signal.SIGTERM)
            commands = [(0, TRAINING, action), (0, "loss-30", action)]
            for got, want in zip(pool.step(commands), local.step(commands), strict=True):
                np.testing.assert_array_equal(got[0], want[0])
                assert got[1:4] == want[1:4]
                assert got[4].keys() == want[4].keys() and got[4]["failure"] == want[4]["failure"]
                np.testing.assert_array_equal(got[4]["true_obs"], want[4]["true_obs"])
        os.kill(pool.pids[0], signal.SIGKILL)
        with pytest.raises(
            EnvWorkerError, match=r"env worker 0 .* ended .*cartpole-bullet fffb seed 3"
        ):
            pool.step([(0, TRAINING, action)])
    finally:
        pool.close()
        local.close()
    assert not _env_workers()


def test_a_negative_count_is_refused(tmp_path, capsys):
    from fffb import cli

    with pytest.raises(ValueError, match=r"env_workers must be a non-negative integer .* got -1"):
        envpool.open_envs([_spec(0)], -1)
    smoke = str(Path(__file__).resolve().parents[1] / "protocols" / "smoke.toml")
    out = tmp_path / "out"
    for argv in (["train", "--task", "cartpole-bullet", "--out", str(out)],
                 ["run", smoke, "--out", str(out)]):  # fmt: skip
        assert cli.main([*argv, "--env-workers", "-1"]) == 2
        err = capsys.readouterr().err
        assert "--env-workers must be >= 0 (0: the envs step in the learner's process" in err, err
        assert "got -1" in err
    assert not out.exists()
