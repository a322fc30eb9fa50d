"""protocols.graft: a run continued from an identically trained run of another store is the run
its own sweep would have trained, evaluations included."""

import json
import shutil

import pandas as pd
import pytest

from protocols import store
from protocols.batched import train_group
from protocols.graft import GraftError, graft
from protocols.run import RunSpec, load_checkpoint

EVAL = {"every": 3, "episodes": 1, "policies": ["composed", "ff"],
        "failures": [{"name": "none", "spec": []},
                     {"name": "loss", "spec": {"mode": "packet_loss", "p": 0.3}}]}  # fmt: skip


def _spec(seed=0, **kw):
    base = dict(task="cartpole-bullet", method="fffb", seed=seed, episodes=7,
                max_episode_steps=30, checkpoint_every=3)  # fmt: skip
    return RunSpec(**{**base, **kw})


def _frames(run_dir):
    episodes = pd.read_parquet(run_dir / store.EPISODES).drop(columns="wall_s")
    return episodes, pd.read_parquet(run_dir / store.EVALS)


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    """A run never evaluated, stopped at episodes 3 and 6, each checkpoint archived."""
    root = tmp_path_factory.mktemp("graft")
    spec = _spec(eval=None)
    run_dir = root / "plain" / spec.run_id
    archive = root / "archive"
    archive.mkdir()
    for stop in (3, 6):
        train_group([spec], [run_dir], stop_after=stop)
        shutil.copy2(run_dir / store.CHECKPOINT, archive / f"{stop}.pt")
    return root, run_dir, archive


@pytest.fixture(scope="module")
def reference(source):
    """The evaluated run trained by its own sweep from start to end."""
    root = source[0]
    spec = _spec(eval=EVAL)
    run_dir = root / "direct" / spec.run_id
    train_group([spec], [run_dir])
    return _frames(run_dir)


def _fresh_dest(tmp_path, stop=None):
    spec = _spec(eval=EVAL)
    run_dir = tmp_path / "store" / spec.run_id
    train_group([spec], [run_dir], stop_after=stop if stop is not None else 0)
    return spec, run_dir


@pytest.mark.parametrize("own", [0, 3], ids=["fresh", "trained-to-3"])
def test_a_grafted_run_is_the_run_its_own_sweep_trains(tmp_path, source, reference, own):
    """Grafted at episode 6 (its evaluations after 3 and 6 from the archived states, or after 3
    its own), then resumed to the end: the same episodes and evaluations as training it whole."""
    _, src_dir, archive = source
    spec, dest = _fresh_dest(tmp_path, own)
    record = graft(src_dir, dest.parent, checkpoint=archive / "6.pt",
                   states=[archive / "3.pt", archive / "6.pt"])  # fmt: skip
    assert record["episode"] == 6 and record["evaluated"] == [3, 6]
    assert record["own_episodes"] == own
    train_group([spec], [dest])
    episodes, evals = _frames(dest)
    pd.testing.assert_frame_equal(episodes, reference[0])
    pd.testing.assert_frame_equal(evals, reference[1])
    recorded = json.loads((dest / store.SPEC).read_text())
    sessions = recorded["resumed"]
    assert sessions[-2]["episode"] == 6 and sessions[-2]["grafted_from"]["run_id"] != spec.run_id
    assert sessions[-1]["episode"] == 6 and "grafted_from" not in sessions[-1]


def test_graft_refuses_what_is_not_one_training_run(tmp_path, source):
    _, src_dir, archive = source
    # another seed: another training run
    other = _spec(seed=1, eval=EVAL)
    other_dir = tmp_path / "other" / other.run_id
    train_group([other], [other_dir], stop_after=0)
    with pytest.raises(GraftError, match=r"train differently.*seed"):
        graft(src_dir, other_dir, checkpoint=archive / "6.pt", states=[archive / "3.pt"])
    # an evaluation due with no state to compute it from
    _, dest = _fresh_dest(tmp_path)
    with pytest.raises(GraftError, match=r"after episodes \[3\] need the source's state"):
        graft(src_dir, dest, checkpoint=archive / "6.pt", states=[archive / "6.pt"])
    # a state that is not the source's (its rows are not the checkpoint's first rows)
    fake = tmp_path / "fake.pt"
    saved = load_checkpoint(archive / "3.pt")
    saved.rows[0]["score"] += 1.0
    import torch

    torch.save({"episode": saved.episode, "agent": saved.agent, "rows": saved.rows,
                "eval_rows": saved.eval_rows}, fake)  # fmt: skip
    with pytest.raises(GraftError, match="not a state of the source run"):
        graft(src_dir, dest, checkpoint=archive / "6.pt", states=[fake, archive / "6.pt"])
    with pytest.raises(GraftError, match="is not a checkpoint of"):
        graft(src_dir, dest, checkpoint=fake, states=[archive / "3.pt"])
    assert not (dest / store.CHECKPOINT).exists()  # nothing written by a refusal
    # a destination another process trains
    with store.claim([dest]) as (claimed, _):
        assert claimed == [dest]
        with pytest.raises(GraftError, match="being trained by another process"):
            graft(src_dir, dest, checkpoint=archive / "6.pt", states=[archive / "3.pt"])


def test_graft_checks_the_destinations_own_work(tmp_path, source):
    """The destination's own episodes must be the source's, and where it evaluated itself, the
    evaluation from the source's state must be its own."""
    _, src_dir, archive = source
    _, dest = _fresh_dest(tmp_path, 3)
    ckpt = dest / store.CHECKPOINT
    saved = load_checkpoint(ckpt)
    import torch

    def write(rows, evals):
        torch.save({"episode": saved.episode, "agent": saved.agent, "rows": rows,
                    "eval_rows": evals}, ckpt)  # fmt: skip

    bad_rows = [dict(r) for r in saved.rows]
    bad_rows[1]["steps"] += 1
    write(bad_rows, saved.eval_rows)
    with pytest.raises(GraftError, match="own 3 episodes differ"):
        graft(src_dir, dest, checkpoint=archive / "6.pt", states=[archive / "6.pt"])
    bad_evals = [dict(r) for r in saved.eval_rows]
    bad_evals[0]["score"] += 1.0
    write(saved.rows, bad_evals)
    with pytest.raises(GraftError, match=r"after episode 3 .* differs from"):
        graft(
            src_dir, dest, checkpoint=archive / "6.pt", states=[archive / "3.pt", archive / "6.pt"]
        )
    # without a state at 3 the destination's own evaluation there is kept, unchecked
    write(saved.rows, saved.eval_rows)
    record = graft(src_dir, dest, checkpoint=archive / "6.pt", states=[archive / "6.pt"])
    assert record["evaluated"] == [6]


def test_the_command_line_says_what_is_wrong(tmp_path, source, capsys):
    from protocols.graft import main

    _, src_dir, archive = source
    assert main([str(tmp_path / "nothing"), str(tmp_path)]) == 2
    assert "no spec.json (not a run directory)" in capsys.readouterr().err
    _, dest = _fresh_dest(tmp_path)
    assert main([str(src_dir), str(dest), "--checkpoint", str(tmp_path / "none.pt")]) == 2
    assert "no such checkpoint" in capsys.readouterr().err
    args = [str(src_dir), str(dest.parent), "--checkpoint", str(archive / "6.pt")]
    assert main([*args, "--state", str(archive / "3.pt"), "--state", str(archive / "6.pt")]) == 0
    assert "at episode 6" in capsys.readouterr().out
