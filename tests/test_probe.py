"""protocols.probe: from a replayed run's state at the start of an episode, episodes played
again from its own and earlier start states, frozen and learning; the run's own draws
reproduce the stored episode, and a store that differs stops the probe."""

from __future__ import annotations

import shutil

import pandas as pd
import pytest

from protocols import probe as probe_mod
from protocols import replay as replay_mod
from protocols.batched import train_group
from protocols.run import RunSpec

LIMIT = 30


@pytest.fixture(scope="module")
def stored(tmp_path_factory):
    root = tmp_path_factory.mktemp("store")
    spec = RunSpec(task="cartpole-bullet", method="fffb", seed=3, episodes=3,
                   max_episode_steps=LIMIT, checkpoint_every=2)  # fmt: skip
    train_group([spec], [root / spec.run_id])
    return root / spec.run_id


def test_the_probe_plays_each_cell_from_one_state(stored):
    rows = probe_mod.probe(stored, 2, before=2, streams=2)
    episodes = pd.read_parquet(stored / "episodes.parquet").set_index("episode")
    assert len(rows) == 1 + 2 * (2 + 2)
    first = rows.iloc[0]
    assert (first["starts"], first["condition"], first["stream"]) == ("stored", "learning", -1)
    assert first["steps"] == episodes.loc[2, "steps"] and first["score"] == episodes.loc[2, "score"]
    for condition in ("frozen", "learning"):
        part = rows[rows["condition"] == condition]
        own, earlier = part[part["starts"] == "own"], part[part["starts"] == "earlier"]
        assert own["start"].tolist() == [2, 2] and own["stream"].tolist() == [0, 1]
        assert earlier["start"].tolist() == [0, 1] and earlier["stream"].tolist() == [0, 1]
    assert (rows["fell"] == (rows["steps"] < LIMIT)).all()
    assert (rows["obs0_min"] <= rows["obs0_max"]).all()
    own = rows[rows["starts"] == "own"]
    assert own["obs0_max"].nunique() > 1  # the streams draw differently
    # every episode starts from the same state: the probe repeats exactly
    pd.testing.assert_frame_equal(rows, probe_mod.probe(stored, 2, before=2, streams=2))
    table = probe_mod.summary(rows)
    assert table["episodes"].sum() == len(rows)
    assert set(table["starts"]) == {"stored", "own", "earlier"}


def test_a_store_that_differs_from_the_probes_own_draws_stops_it(stored, tmp_path):
    run = tmp_path / stored.name
    shutil.copytree(stored, run)
    episodes = pd.read_parquet(run / "episodes.parquet")
    episodes.loc[episodes["episode"] == 2, "score"] += 1.0
    episodes.to_parquet(run / "episodes.parquet")
    with pytest.raises(replay_mod.ReplayMismatch, match="episode 2"):
        probe_mod.probe(run, 2, before=1, streams=1)


def test_bad_input_says_what_is_valid(stored, capsys):
    with pytest.raises(ValueError, match="the run has 3"):
        probe_mod.probe(stored, 3)
    with pytest.raises(ValueError, match="only 1 before it"):
        probe_mod.probe(stored, 1, before=2)
    with pytest.raises(ValueError, match="streams must be >= 1"):
        probe_mod.probe(stored, 2, streams=0)
    with pytest.raises(SystemExit):
        probe_mod.main([str(stored), "--episode", "9", "--out", "o.parquet"])
    assert "the run has 3" in capsys.readouterr().err


def _cells(frozen_own: int, frozen_earlier: int, learning_own: int, n: int = 10) -> pd.DataFrame:
    rows = [{"condition": "learning", "starts": "stored", "start": 7, "steps": 86, "fell": True}]
    for condition, starts, falls in (("frozen", "own", frozen_own),
                                     ("frozen", "earlier", frozen_earlier),
                                     ("learning", "own", learning_own),
                                     ("learning", "earlier", 0)):  # fmt: skip
        rows += [{"condition": condition, "starts": starts, "start": 7 if starts == "own" else 6,
                  "steps": 50 if j < falls else 1000, "fell": j < falls}
                 for j in range(n)]  # fmt: skip
    return pd.DataFrame(rows)


@pytest.mark.parametrize(("falls", "want"), [
    ((7, 3, 0), "the start state"),
    ((6, 3, 0), "undecided"),
    ((3, 0, 7), "learning within the episode"),
    ((4, 0, 9), "undecided"),
    ((5, 7, 0), "already fragile"),
    ((0, 8, 8), "learning within the episode; already fragile"),
    ((0, 0, 3), "undecided"),
])  # fmt: skip
def test_the_readings_are_the_pre_declared_thresholds(falls, want):
    assert probe_mod.reading(_cells(*falls)) == want


def test_the_table_has_one_row_per_probe():
    frame = probe_mod.table({"a": _cells(0, 0, 2), "b": _cells(7, 1, 0)})
    assert frame["collapse"].tolist() == ["a", "b"]
    assert frame.loc[0, "learning, own start: falls"] == "2 of 10"
    assert frame.loc[1, "frozen, own start: falls"] == "7 of 10"
    assert frame["reading"].tolist() == ["undecided", "the start state"]
    assert frame.loc[0, "stored episode E (steps)"] == 86 and frame.loc[0, "E"] == 7
    text = probe_mod.markdown(frame)
    assert text.splitlines()[0].startswith("| collapse | E |") and len(text.splitlines()) == 4


def test_policies_alone_play_the_own_start_frozen_with_the_same_streams(stored):
    rows = probe_mod.probe(stored, 2, before=1, streams=2, policies=("fb", "ff"))
    base = probe_mod.probe(stored, 2, before=1, streams=2)
    pd.testing.assert_frame_equal(rows.iloc[: len(base)], base)  # the other cells unchanged
    for policy in ("fb", "ff"):
        part = rows[rows["condition"] == f"frozen, {policy} alone"]
        assert part["starts"].tolist() == ["own", "own"] and part["stream"].tolist() == [0, 1]
        assert part["start"].tolist() == [2, 2]
    with pytest.raises(ValueError, match="policies \\['nope'\\]: fffb acts with"):
        probe_mod.probe(stored, 2, policies=("nope",))


def _with_fb(cells: pd.DataFrame, falls: int, n: int = 10) -> pd.DataFrame:
    alone = [{"condition": "frozen, fb alone", "starts": "own", "start": 7,
              "steps": 50 if j < falls else 1000, "fell": j < falls} for j in range(n)]  # fmt: skip
    return pd.concat([cells, pd.DataFrame(alone)], ignore_index=True)


@pytest.mark.parametrize(("composed", "fb", "want"), [
    (7, 3, "the hand-over to FF"),
    (9, 4, "undecided"),
    (6, 0, "undecided"),
    (9, 7, "FB fails there too"),
    (2, 8, "FB fails there too"),
])  # fmt: skip
def test_the_fb_alone_readings_are_the_pre_declared_thresholds(composed, fb, want):
    rows = _with_fb(_cells(composed, 0, 0), fb)
    assert probe_mod.handover(rows) == want
    frame = probe_mod.table({"a": rows})
    assert frame.loc[0, "frozen, fb alone, own start: falls"] == f"{fb} of 10"
    assert frame.loc[0, "FB alone: reading"] == want
    assert probe_mod.handover(_cells(composed, 0, 0)) == ""
    assert "FB alone: reading" not in probe_mod.table({"a": _cells(composed, 0, 0)})
    mixed = probe_mod.table({"a": rows, "b": _cells(composed, 0, 0)})
    assert mixed.loc[1, "FB alone: reading"] == "-"  # a cell the second probe did not play
