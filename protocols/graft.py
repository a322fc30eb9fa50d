"""Continue a run in another store from the training of an identical run that was evaluated
differently: its episodes and learner state are reused, its evaluations computed from saved
states.

Two protocols whose runs differ only in their evaluation schedule (e.g. the sensitivity study's
``fffb`` seeds, never evaluated, and the ablation table's, evaluated under four failures every
100 episodes) train the same computation: evaluation leaves the learner's state as it found it
(``tests/test_batched.py::test_evaluations_do_not_change_what_a_run_trains``). So the second run
need not train what the first has trained:

    python -m protocols.graft SOURCE_RUN DEST [--checkpoint FILE] [--state FILE ...]

writes, into ``DEST`` (the destination run's directory, or a store holding it), a checkpoint at
the source's episode K (``--checkpoint``: an archived copy of the source's checkpoint; default its
own ``checkpoint.pt``) with the source's episode rows and learner state, and the destination's
evaluations due at episodes <= K, each computed from the source's state at that episode (a
``--state`` file: an archived checkpoint of the source at that episode) exactly as a training run
computes them (``protocols.batched``: a group of one seed, deterministic acting). The
destination's own sweep (``fffb run``, ``fffb train``) then resumes it from K like any
checkpoint, and evaluates the rest in-run.

What is checked before anything is written (each failure names what differs and writes nothing):

- the two runs are one training run: the same task, method, seed, episodes, overrides, training
  failure and episode limit (everything but ``eval``), the same method configuration and the same
  computation, which is also this machine's (the evaluations computed here must be the ones the
  source's machine would have computed);
- the checkpoint is the source's (its episode rows are the first rows of the source's
  ``episodes.parquet``), and so is every ``--state`` (its rows are the first rows of the
  checkpoint's);
- what the destination has trained itself agrees: its episode rows are the source's first rows
  (every column but ``wall_s``), and where it has evaluated itself, the evaluation computed from
  the source's state at that episode (when a ``--state`` gives it) is its own, row for row; its
  own evaluations are kept;
- every evaluation due at episodes <= K is either the destination's own or has a ``--state``.

``spec.json`` records the graft as a session of the run (in ``resumed``, with ``grafted_from``:
the source run's id and directory, its ``spec.json`` sessions, the checkpoint and state files and
the episodes evaluated here), so a report can tell which episodes were trained where. The source
run's ``wall_s`` are kept: they are the time those episodes took to train.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import pandas as pd
import torch

from protocols import methods, store
from protocols import run as run_mod
from protocols.run import RunSpec

__all__ = ["GraftError", "find_dest", "graft", "main"]

#: what may differ between two rows of one episode trained in two processes
_TIMING = ("wall_s",)


class GraftError(ValueError):
    """The source cannot continue the destination: nothing was written."""


def _record(run_dir: Path) -> dict[str, Any]:
    path = Path(run_dir) / store.SPEC
    if not path.exists():
        raise GraftError(f"{run_dir}: no {store.SPEC} (not a run directory)")
    return json.loads(path.read_text())


def _training(spec: RunSpec) -> dict[str, Any]:
    """What makes a run's training: its identity without the evaluation schedule."""
    out = spec.identity()
    del out["eval"]
    return out


def find_dest(source_run: Path, dest: Path) -> Path:
    """``dest`` itself when it is a run directory, else the run directory in the store ``dest``
    whose training is the source's (it must exist: its sweep creates it when it starts the run)."""
    dest = Path(dest)
    if (dest / store.SPEC).exists():
        return dest
    want = _training(RunSpec(**_record(source_run)["run"]))
    matches = [d for d in store.iter_runs(dest)
               if _training(RunSpec(**_record(d)["run"])) == want]  # fmt: skip
    if len(matches) != 1:
        found = "none" if not matches else ", ".join(m.name for m in matches)
        raise GraftError(
            f"{dest}: {len(matches)} run directories train what {source_run} trains ({found}); "
            "give the destination run's directory (a sweep creates it when it starts the run)"
        )
    return matches[0]


def _sessions(record: dict[str, Any]) -> list[dict[str, Any]]:
    return [record, *record.get("resumed", [])]


def _check_same_training(src: dict[str, Any], dst: dict[str, Any], here: dict[str, Any]) -> None:
    a, b = RunSpec(**src["run"]), RunSpec(**dst["run"])
    ta, tb = _training(a), _training(b)
    if ta != tb:
        diff = {k: (ta[k], tb[k]) for k in ta if ta[k] != tb.get(k)}
        raise GraftError(f"the two runs train differently (source, destination): {diff}")
    for what in ("config", "computation"):
        values = {json.dumps(s.get(what), sort_keys=True)
                  for s in [*_sessions(src), *_sessions(dst)]}  # fmt: skip
        values.add(json.dumps(here[what], sort_keys=True))
        if len(values) != 1:
            raise GraftError(
                f"the runs' sessions and this machine differ in their {what}: "
                + "; ".join(sorted(values))
            )


def _rows_equal(a: list[dict[str, Any]], b: list[dict[str, Any]], *, timing: bool) -> bool:
    fa, fb = pd.DataFrame(a), pd.DataFrame(b)
    if not timing:
        fa, fb = (f.drop(columns=[c for c in _TIMING if c in f]) for f in (fa, fb))
    if list(fa.columns) != list(fb.columns) or len(fa) != len(fb):
        return False
    return fa.reset_index(drop=True).equals(fb.reset_index(drop=True))


def _evaluate(spec: RunSpec, resolved, state: dict[str, Any], episode: int) -> list[dict]:
    """The evaluation due after ``episode`` episodes, from the learner state ``state``, as a
    training run computes it (:func:`protocols.batched.evaluate_group`, a group of one)."""
    from protocols.batched import evaluate_group

    torch.set_num_threads(1)
    env = run_mod.make_env(spec)
    eval_envs = run_mod.make_eval_envs(spec)
    try:
        seeds = [run_mod.agent_seed(spec.seed)]
        core = methods.make_batched(spec.method, env.observation_space, env.action_space,
                                    seeds, **resolved.overrides)  # fmt: skip
        core.load_seed_state(0, state)
        rows: list[list[dict]] = [[]]
        evaluate_group(core, [0], [spec], [eval_envs], rows, [episode],
                        methods.modes(spec.method))  # fmt: skip
    finally:
        run_mod.close_envs(env, eval_envs)
    return rows[0]


def graft(
    source_run: Path,
    dest: Path,
    *,
    checkpoint: Path | None = None,
    states: list[Path] = (),
    progress=None,
) -> dict[str, Any]:
    """The graft of the module docstring; returns what it recorded (``grafted_from``, with the
    destination's directory). The destination is claimed (:func:`protocols.store.claim`) from
    the first read to the last write, so no sweep trains it meanwhile."""
    source_run = Path(source_run)
    dest = find_dest(source_run, dest)
    with store.claim([dest]) as (_, busy):
        if busy:
            raise GraftError(f"{dest} is being trained by another process ({busy[dest]}): "
                             "stop it first")  # fmt: skip
        record = _graft(source_run, dest, checkpoint, states, progress)
    return {**record, "dest": str(dest)}


def _graft(source_run: Path, dest: Path, checkpoint, states, progress) -> dict[str, Any]:
    src, dst = _record(source_run), _record(dest)
    spec = RunSpec(**dst["run"])
    if not methods.batchable(spec.method):
        raise GraftError(f"method {spec.method!r} has no seed-batched implementation")
    resolved = run_mod.resolve(spec)
    _check_same_training(src, dst, {"config": resolved.config,
                                    "computation": resolved.computation})  # fmt: skip
    checkpoint = Path(checkpoint) if checkpoint is not None else source_run / store.CHECKPOINT
    if not checkpoint.exists():
        raise GraftError(
            f"{checkpoint}: no such checkpoint (a finished run keeps none: give an archived copy "
            "with --checkpoint)"
        )
    base = run_mod.load_checkpoint(checkpoint)
    stored = (pd.read_parquet(source_run / store.EPISODES).to_dict("records")
              if (source_run / store.EPISODES).exists() else [])  # fmt: skip
    if not _rows_equal(base.rows, stored[: len(base.rows)], timing=True):
        raise GraftError(f"{checkpoint} is not a checkpoint of {source_run}: its episodes are not "
                         "the run's first episodes")  # fmt: skip
    if store.is_done(dest):
        raise GraftError(f"{dest} is done: nothing to continue")

    own = (run_mod.load_checkpoint(dest / store.CHECKPOINT)
           if (dest / store.CHECKPOINT).exists() else None)  # fmt: skip
    own_rows = own.rows if own is not None else []
    own_evals = own.eval_rows if own is not None else []
    if len(own_rows) > base.episode:
        raise GraftError(f"{dest} has trained {len(own_rows)} episodes, the source's checkpoint "
                         f"{base.episode}: nothing to gain")  # fmt: skip
    if not _rows_equal(own_rows, base.rows[: len(own_rows)], timing=False):
        raise GraftError(
            f"{dest}'s own {len(own_rows)} episodes differ from the source's: they are not one "
            "training run"
        )

    by_episode: dict[int, tuple[Path, dict[str, Any]]] = {}
    for path in map(Path, states):
        saved = run_mod.load_checkpoint(path)
        if saved.episode > base.episode or not _rows_equal(
            saved.rows, base.rows[: saved.episode], timing=True
        ):
            raise GraftError(f"{path} (episode {saved.episode}) is not a state of the source run "
                             f"that led to {checkpoint}")  # fmt: skip
        by_episode[saved.episode] = (path, saved.agent)

    due = ([] if spec.eval is None else
           [e for e in range(1, base.episode + 1) if spec.eval.due(e, spec.episodes)])  # fmt: skip
    own_at = {int(r["episode_trained"]) for r in own_evals}
    missing = [e for e in due if e not in own_at and e not in by_episode]
    if missing:
        raise GraftError(
            f"evaluations due after episodes {missing} need the source's state there: give "
            "--state FILE (its checkpoint at that episode) for each"
        )
    eval_rows: list[dict[str, Any]] = []
    evaluated: list[int] = []
    for e in due:
        mine = [r for r in own_evals if int(r["episode_trained"]) == e]
        if e in by_episode:
            if progress is not None:
                progress(f"evaluating the state after episode {e} ({by_episode[e][0]})")
            computed = _evaluate(spec, resolved, by_episode[e][1], e)
            if mine and not _rows_equal(mine, computed, timing=True):
                raise GraftError(
                    f"the evaluation after episode {e} from {by_episode[e][0]} differs from "
                    f"{dest}'s own: the source's states do not give this run's evaluations"
                )
            evaluated.append(e)
            eval_rows += mine or computed
        else:
            eval_rows += mine

    record = {
        "run_id": src["run_id"],
        "run_dir": str(source_run.resolve()),
        "sessions": [
            {k: v for k, v in s.items() if k not in ("run", "resumed")} for s in _sessions(src)
        ],
        "checkpoint": str(checkpoint.resolve()),
        "states": {str(e): str(p.resolve()) for e, (p, _) in sorted(by_episode.items())},
        "episode": base.episode,
        "evaluated": evaluated,
        "own_episodes": len(own_rows),
    }
    run_mod.save_checkpoint(dest, base.episode, base.agent, base.rows, eval_rows)
    session = {"config": resolved.config, "computation": resolved.computation,
               **store.provenance()}  # fmt: skip
    dst.setdefault("resumed", []).append({"episode": base.episode, **session,
                                          "grafted_from": record})  # fmt: skip
    store.write_json(dest / store.SPEC, dst)
    return record


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m protocols.graft", description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    parser.add_argument("source", type=Path, help="the run whose training is reused")
    parser.add_argument("dest", type=Path, help="the destination run's directory, or its store")
    parser.add_argument("--checkpoint", type=Path, help="the source's checkpoint to continue from "
                        "(default: its checkpoint.pt)")  # fmt: skip
    parser.add_argument("--state", type=Path, action="append", default=[],
                        help="an archived checkpoint of the source at an episode where the "
                        "destination's evaluation is due (repeatable)")  # fmt: skip
    args = parser.parse_args(argv)
    try:
        record = graft(args.source, args.dest, checkpoint=args.checkpoint, states=args.state,
                       progress=lambda m: print(m, file=sys.stderr))  # fmt: skip
    except (GraftError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"grafted {record['run_id']} at episode {record['episode']} into {record['dest']} "
          f"(its own episodes: {record['own_episodes']}); evaluated here after episodes "
          f"{record['evaluated'] or 'none'}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
