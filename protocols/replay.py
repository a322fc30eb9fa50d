"""Replay a stored run step by step: reproduce its episodes and log every online step of some.

``python -m protocols.replay RUN_DIR --log 54-58 --out steps.parquet`` retrains the run of
``RUN_DIR`` (a run of a seed-batched method, e.g. fffb) as a group of one seed, from episode 0
or from a checkpoint of it (``--checkpoint``: the run's own, or an archived copy), with its own
seeds, configuration and kernels. A seed's numbers do not depend on its group
(``protocols.batched``), so the replay is the stored run: every replayed episode's steps and
score are checked against the stored row (``episodes.parquet``, or the checkpoint's rows of an
unfinished run), and the first mismatch stops the replay with an error. In the episodes of
``--log`` every step's metrics (``fffb.method.METRICS``, ``DIAGNOSTICS`` and the gradient norms
of ``SAMPLED``, which a training run samples every ``DIAGNOSE_EVERY``-th update and the replay
measures at every step) are written to ``--out``, one row per step with its episode and step.
Measuring the gradient norms at every step changes nothing the run learns: they are extra
backward passes whose results only the metrics read.

A run computed another way than this machine computes (``spec.json``'s ``computation``: e.g.
AVX-512 kernels there, AVX2 here) is refused: its replay would not be the run.
``--any-computation`` replays it anyway and reports the first episode that differs, which
measures how far a run's numbers carry to this machine.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from protocols import methods, store
from protocols import run as run_mod
from protocols.run import RunSpec

__all__ = [
    "ReplayMismatch",
    "Session",
    "advance",
    "episode_range",
    "main",
    "play",
    "replay",
    "start",
]


class ReplayMismatch(RuntimeError):
    """A replayed episode differs from the stored one."""


def _stored_rows(run_dir: Path) -> pd.DataFrame:
    path = run_dir / store.EPISODES
    if path.exists():
        return pd.read_parquet(path)
    ckpt = run_dir / store.CHECKPOINT
    if ckpt.exists():
        return pd.DataFrame(run_mod.load_checkpoint(ckpt).rows)
    raise FileNotFoundError(f"{run_dir}: neither {store.EPISODES} nor {store.CHECKPOINT}")


@dataclass
class Session:
    """A stored run set up to be replayed: its spec, an env, the learner (a group of one seed),
    the stored episode rows (indexed by episode) and the episode the learner is at."""

    spec: RunSpec
    env: Any
    core: Any
    stored: pd.DataFrame
    episode: int


def start(
    run_dir: Path, checkpoint: Path | None = None, *, any_computation: bool = False
) -> Session:
    """Set up the run of ``run_dir`` for replaying: from episode 0, or from ``checkpoint``
    (the run's own, or an archived copy). Raises ``ValueError`` for a run that cannot be
    replayed here: not seed-batched, or computed differently from this machine
    (:func:`protocols.run.computation`) unless ``any_computation``, which replays it anyway to
    find where this machine's numbers depart from the store's."""
    from protocols.spec import import_plugins

    run_dir = Path(run_dir)
    record = json.loads((run_dir / store.SPEC).read_text())
    protocol = run_dir.parent / store.PROTOCOL  # its plugins (e.g. a study's variants)
    if protocol.exists():
        import_plugins(tuple(json.loads(protocol.read_text()).get("imports", ())))
    spec = RunSpec(**record["run"])
    if not methods.batchable(spec.method):
        raise ValueError(f"method {spec.method!r} has no seed-batched implementation to replay")
    resolved = run_mod.resolve(spec)
    if resolved.computation != record.get("computation") and not any_computation:
        raise ValueError(
            f"{run_dir} was computed with {record.get('computation')}, this machine computes "
            f"{resolved.computation}: the replay would not be the run (--any-computation "
            "replays it anyway, to find the first episode that differs)"
        )
    stored = _stored_rows(run_dir).set_index("episode")
    torch.set_num_threads(1)
    env = run_mod.make_env(spec)
    core = methods.make_batched(spec.method, env.observation_space, env.action_space,
                                [run_mod.agent_seed(spec.seed)], **resolved.overrides)  # fmt: skip
    episode = 0
    if checkpoint is not None:
        saved = run_mod.load_checkpoint(Path(checkpoint))
        core.load_seed_state(0, saved.agent)
        episode = saved.episode
    return Session(spec, env, core, stored, episode)


def play(
    session: Session,
    start_of: int,
    *,
    learn: bool = True,
    log: bool = False,
    measure: bool | None = None,
    mode: str = "composed",
) -> tuple[int, float, list[dict[str, Any]], bool]:
    """One episode from the start state of episode ``start_of`` (its reset seed), the learner
    learning online as in training (``learn``) or only acting, with the policy ``mode`` (the
    composed one, as in training, or e.g. ``fb`` alone, sampled); returns its steps, score, with
    ``log`` one row per step (metrics, observation, action), and whether it ended by
    termination (not the time limit). ``measure`` (default: ``log``): the gradient norms at
    every step rather than every ``DIAGNOSE_EVERY``-th. Leaves ``session.episode`` alone."""
    import fffb.method

    core, env = session.core, session.env
    every = fffb.method.DIAGNOSE_EVERY
    fffb.method.DIAGNOSE_EVERY = 1 if (log if measure is None else measure) else every
    out: list[dict[str, Any]] = []
    try:
        core.reset(0)
        obs, _ = env.reset(seed=run_mod.episode_seed(session.spec.seed, start_of))
        score, steps, done, term = 0.0, 0, False, False
        while not done:
            action = core.act(obs[None], mode=mode)
            nxt, reward, term, trunc, _ = env.step(action[0])
            if learn:
                metrics = core.observe(obs[None], action, np.array([float(reward)]), nxt[None],
                                       np.array([term]), np.array([trunc]))  # fmt: skip
            if log:
                row = {"episode": start_of, "step": steps, "reward": float(reward)}
                if learn:
                    row.update({k: float(v[0]) for k, v in metrics.items()})
                row.update({f"obs_{j}": float(x) for j, x in enumerate(obs)})
                row.update({f"action_{j}": float(x) for j, x in enumerate(action[0])})
                out.append(row)
            score += float(reward)
            steps += 1
            obs, done = nxt, bool(term or trunc)
    finally:
        fffb.method.DIAGNOSE_EVERY = every
    return steps, score, out, bool(term)


def advance(
    session: Session,
    until: int,
    log: range = range(0),
    progress: Callable[[str], None] | None = None,
) -> list[dict[str, Any]]:
    """Train the session's learner on its episodes up to ``until`` as the run did, checking
    each against the stored row (:class:`ReplayMismatch` at the first that differs); returns
    the per-step rows of the episodes in ``log``."""
    if until > session.spec.episodes:
        raise ValueError(f"replay until episode {until}: the run has {session.spec.episodes}")
    if len(log) and log.start < session.episode:
        raise ValueError(f"--log starts at episode {log.start}, the checkpoint at "
                         f"{session.episode}")  # fmt: skip
    out: list[dict[str, Any]] = []
    while session.episode < until:
        episode = session.episode
        steps, score, rows, _ = play(session, episode, log=episode in log)
        out.extend(rows)
        if episode in session.stored.index:
            want = session.stored.loc[episode]
            if int(want["steps"]) != steps or float(want["score"]) != score:
                raise ReplayMismatch(
                    f"episode {episode}: replayed {steps} steps, score {score}; stored "
                    f"{int(want['steps'])} steps, score {float(want['score'])}"
                )
        if progress is not None:
            check = "as stored" if episode in session.stored.index else "not stored"
            progress(
                f"episode {episode}/{until - 1}: {steps} steps, score {score:g} ({check})"
                + (", logged" if episode in log else "")
            )
        session.episode += 1
    return out


def replay(
    run_dir: Path,
    log: range,
    *,
    checkpoint: Path | None = None,
    until: int | None = None,
    progress: Callable[[str], None] | None = None,
    any_computation: bool = False,
) -> pd.DataFrame:
    """Replay the run of ``run_dir`` up to episode ``until`` (default: the end of ``log``) and
    return the per-step rows of the episodes in ``log``; raise :class:`ReplayMismatch` at the
    first episode whose steps or score differ from the stored one. ``progress``, if given, is
    called with one line per replayed episode; ``any_computation``: as in :func:`start`."""
    until = (log.stop if until is None else until) if len(log) else until
    if until is None:
        raise ValueError("replay needs an episode to replay until (a --log range or until)")
    session = start(run_dir, checkpoint, any_computation=any_computation)
    try:
        return pd.DataFrame(advance(session, until, log, progress))
    finally:
        session.env.close()


def episode_range(option: str) -> Callable[[str], range]:
    """An argparse ``type`` for ``option``: ``A-B`` (episodes A to B, inclusive) or ``A``."""

    def parse(text: str) -> range:
        lo, _, hi = text.partition("-")
        try:
            start, stop = int(lo), int(hi or lo) + 1
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{option} takes A-B or A (episodes), got {text!r}"
            ) from None
        if start < 0 or stop <= start:
            raise argparse.ArgumentTypeError(f"{option} {text!r}: an empty or negative range")
        return range(start, stop)

    return parse


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m protocols.replay",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("run_dir", type=Path, help="a stored run's directory")
    parser.add_argument(
        "--log", type=episode_range("--log"), required=True, help="episodes to log, A-B"
    )
    parser.add_argument("--out", type=Path, required=True, help="per-step rows (.parquet)")
    parser.add_argument(
        "--checkpoint",
        type=Path,
        default=None,
        help="start from this checkpoint of the run (default: episode 0)",
    )
    parser.add_argument(
        "--any-computation",
        action="store_true",
        help="replay a run computed another way than this machine computes (e.g. another "
        "CPU capability): it stops, with exit status 1, at the first episode that differs",
    )
    args = parser.parse_args(argv)
    try:
        steps = replay(
            args.run_dir,
            args.log,
            checkpoint=args.checkpoint,
            progress=lambda line: print(line, file=sys.stderr, flush=True),
            any_computation=args.any_computation,
        )
    except ReplayMismatch as err:
        if not args.any_computation:
            raise
        print(f"differs from the store: {err}")
        return 1
    args.out.parent.mkdir(parents=True, exist_ok=True)
    steps.to_parquet(args.out)
    print(
        f"replayed to episode {args.log.stop} (every episode as stored); {len(steps)} steps of "
        f"episodes {args.log.start}-{args.log.stop - 1} in {args.out}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
