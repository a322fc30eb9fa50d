"""protocols.replay: a stored run replays exactly (checked episode by episode) and logs every
step of the episodes asked for; a replay that differs from the store stops with an error."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from protocols import replay as replay_mod
from protocols.batched import train_group
from protocols.run import RunSpec


@pytest.fixture(scope="module")
def stored(tmp_path_factory):
    root = tmp_path_factory.mktemp("store")
    specs = [RunSpec(task="cartpole-bullet", method="fffb", seed=s, episodes=3,
                     max_episode_steps=30, checkpoint_every=2) for s in (0, 1)]  # fmt: skip
    dirs = [root / s.run_id for s in specs]
    train_group(specs, dirs)
    return dirs


def test_a_run_of_a_group_replays_alone_and_logs_every_step(stored):
    run = stored[1]
    lines: list[str] = []
    steps = replay_mod.replay(run, range(1, 3), progress=lines.append)
    episodes = pd.read_parquet(run / "episodes.parquet").set_index("episode")
    assert sorted(steps["episode"].unique()) == [1, 2]
    for ep, rows in steps.groupby("episode"):
        assert len(rows) == episodes.loc[ep, "steps"]
        assert rows["reward"].sum() == episodes.loc[ep, "score"]
        assert rows["step"].tolist() == list(range(len(rows)))
    # the gradient norms a training run samples every DIAGNOSE_EVERY-th update: every step here
    assert np.isfinite(steps["g_pg_fb"]).all() and np.isfinite(steps["g_eta_ff"]).all()
    assert {"w", "H_fb", "coef", "obs_0", "action_0"} <= set(steps.columns)
    # one progress line per replayed episode, each checked against the store
    assert len(lines) == 3 and lines[0].startswith("episode 0/2: ")
    assert all("(as stored)" in line for line in lines)
    assert "logged" not in lines[0] and lines[2].endswith(", logged")
    import fffb.method

    assert fffb.method.DIAGNOSE_EVERY == 20  # restored


def test_a_replay_that_differs_from_the_store_stops(stored, tmp_path):
    import shutil

    run = tmp_path / stored[0].name
    shutil.copytree(stored[0], run)
    episodes = pd.read_parquet(run / "episodes.parquet")
    episodes.loc[episodes["episode"] == 1, "score"] += 1.0
    episodes.to_parquet(run / "episodes.parquet")
    with pytest.raises(replay_mod.ReplayMismatch, match="episode 1"):
        replay_mod.replay(run, range(2, 3))


def test_bad_ranges_are_refused(stored):
    with pytest.raises(ValueError, match="the run has 3"):
        replay_mod.replay(stored[0], range(2, 5))
    with pytest.raises(SystemExit):
        replay_mod.main([str(stored[0]), "--log", "x-y", "--out", "o.parquet"])


def _copy(run, tmp_path):
    import shutil

    shutil.copytree(run, tmp_path / run.name)
    return tmp_path / run.name


def test_a_run_computed_another_way_is_refused_unless_asked(stored, tmp_path, capsys):
    import json

    run = _copy(stored[1], tmp_path)
    record = json.loads((run / "spec.json").read_text())
    record["computation"]["cpu_capability"] = "avx512-elsewhere"
    (run / "spec.json").write_text(json.dumps(record))
    with pytest.raises(ValueError, match=r"avx512-elsewhere.*--any-computation"):
        replay_mod.replay(run, range(0, 1))
    # the computation is in fact this machine's, so the replay asked for matches the store
    steps = replay_mod.replay(run, range(0, 2), any_computation=True)
    assert sorted(steps["episode"].unique()) == [0, 1]
    # an episode that differs is then a finding: exit status 1 and the episode, no traceback
    episodes = pd.read_parquet(run / "episodes.parquet")
    episodes.loc[episodes["episode"] == 1, "steps"] += 1
    episodes.to_parquet(run / "episodes.parquet")
    out = tmp_path / "o.parquet"
    args = [str(run), "--log", "0-2", "--out", str(out)]
    assert replay_mod.main([*args, "--any-computation"]) == 1
    assert "differs from the store: episode 1:" in capsys.readouterr().out
    assert not out.exists()
    with pytest.raises(ValueError, match="computed with"):
        replay_mod.main(args)


def test_kept_checkpoints_replay_as_the_store_and_stay_out_of_exports(tmp_path, monkeypatch):
    from protocols import run as run_mod
    from protocols import store

    specs = [RunSpec(task="cartpole-bullet", method="fffb", seed=s, episodes=3,
                     max_episode_steps=30, checkpoint_every=1) for s in (2, 3)]  # fmt: skip
    monkeypatch.setenv(run_mod.KEEP_CHECKPOINTS, "0")
    plain = tmp_path / "plain" / specs[0].run_id
    train_group(specs[:1], [plain])
    assert not (plain / store.CHECKPOINTS).exists()  # kept only when asked
    monkeypatch.setenv(run_mod.KEEP_CHECKPOINTS, "1")
    dirs = [tmp_path / "kept" / s.run_id for s in specs]
    train_group(specs, dirs)
    for run in dirs:  # one per checkpoint (after episodes 1 and 2; none at the end), the run done
        assert sorted(p.name for p in (run / store.CHECKPOINTS).iterdir()) == [
            "episode-0001.pt", "episode-0002.pt"]  # fmt: skip
        assert store.is_done(run) and not (run / store.CHECKPOINT).exists()
    # the same numbers as without keeping them
    pd.testing.assert_frame_equal(
        *(pd.read_parquet(d / "episodes.parquet").drop(columns="wall_s") for d in (plain, dirs[0]))
    )
    kept = run_mod.kept_checkpoint(dirs[1], 1)
    assert run_mod.load_checkpoint(kept).episode == 1
    steps = replay_mod.replay(dirs[1], range(1, 3), checkpoint=kept)  # checked against the store
    assert sorted(steps["episode"].unique()) == [1, 2]
    exported = store.export_finished(tmp_path / "kept", tmp_path / "export")
    assert len(exported) == 2 and not any((d / store.CHECKPOINTS).exists() for d in exported)
