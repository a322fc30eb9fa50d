"""What starts a collapse: the learner as it was at the start of one episode, run again from
that episode's start state and from the start states of the episodes before it, frozen (acting
only) and learning online, each with several action-noise streams.

``python -m protocols.probe RUN_DIR --episode E --checkpoint C --out probe.parquet`` replays the
run (``protocols.replay``: every episode checked against the store) from checkpoint ``C`` to the
start of episode ``E`` and keeps the learner's state there. From that one state it then plays
episodes (each from the same state again):

- ``own``: from episode E's start state (its reset seed), ``--streams`` times, each with its
  own action-noise stream, frozen and learning;
- ``earlier``: from the start states of the ``--before`` episodes before E, one stream each
  (the same streams), frozen and learning;
- ``stored``: once from E's start state with the run's own generator, learning: this is the
  stored episode E, and its steps and score are checked against the store;
- with ``--policies fb,ff``: from E's own start, frozen, each of those policies acting alone
  (sampled, the same streams): condition ``frozen, fb alone``. Whether pi_FB alone falls where
  the composed policy falls says whether the mixture's hand-over to pi_FF is what fails
  (:data:`HANDOVER`, pre-declared in docs/fidelity.md).

A *fall* is an episode that ends before the time limit (``terminated``). Each row is one
episode: ``condition`` (frozen / learning), ``start`` (the episode whose start state it played),
``starts`` (own / earlier / stored), ``stream``, ``steps``, ``score``, ``fell``, and the range of
the first observation coordinate (the cart's position on cart-pole), ``obs0_min`` and
``obs0_max``. The printed table counts the falls per condition and start.

How to read it (the readings were written down in docs/fidelity.md before any probe ran): falls
from E's own start that are much more common than from the earlier starts point at the start
state; falls when learning but not when frozen point at what the learner learns within the
episode; falls from every start, frozen, point at a policy already fragile when E began.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd

from protocols import markdown as md
from protocols import methods
from protocols import replay as replay_mod

__all__ = [
    "HANDOVER",
    "READINGS",
    "handover",
    "main",
    "markdown",
    "probe",
    "reading",
    "summary",
    "table",
]


def _stream_seed(seed: int, stream: int) -> int:
    """The action-noise generator's seed of ``stream`` for the run's ``seed`` (its own
    SeedSequence branch: no stream repeats the run's or another stream's draws)."""
    seq = np.random.SeedSequence(int(seed), spawn_key=(7, int(stream)))
    return int(seq.generate_state(1, np.uint64)[0])


def probe(
    run_dir: Path,
    episode: int,
    *,
    checkpoint: Path | None = None,
    before: int = 10,
    streams: int = 10,
    policies: tuple[str, ...] = (),
    progress: Callable[[str], None] | None = None,
) -> pd.DataFrame:
    """The probe of the module docstring: one row per played episode."""
    if streams < 1 or before < 0:
        raise ValueError(f"streams must be >= 1 and before >= 0, got {streams} and {before}")
    policies = tuple(policies)
    session = replay_mod.start(run_dir, checkpoint)
    modes = methods.modes(session.spec.method)
    unknown = sorted(set(policies) - set(modes))
    if unknown:
        session.env.close()
        raise ValueError(f"policies {unknown}: {session.spec.method} acts with "
                         f"{', '.join(modes)}")  # fmt: skip
    if not session.episode <= episode < session.spec.episodes:
        raise ValueError(
            f"episode {episode}: the replay starts at episode {session.episode} and the run has "
            f"{session.spec.episodes}"
        )
    if episode - before < 0:
        raise ValueError(f"--before {before}: episode {episode} has only {episode} before it")
    rows: list[dict] = []
    try:
        replay_mod.advance(session, episode, progress=progress)
        core = session.core
        state = core.seed_state(0)

        def run(start_of: int, learn: bool, stream: int | None, starts: str,
                policy: str | None = None) -> None:  # fmt: skip
            core.load_seed_state(0, state)
            if stream is not None:
                core.gens[0].manual_seed(_stream_seed(session.spec.seed, stream))
            steps, score, log, fell = replay_mod.play(
                session, start_of, learn=learn, log=True, measure=False,
                mode=policy or "composed",
            )  # fmt: skip
            x = np.array([r["obs_0"] for r in log])
            x_lo, x_hi = float(x.min()), float(x.max())
            condition = "learning" if learn else "frozen"
            if policy is not None:
                condition += f", {policy} alone"
            rows.append({"condition": condition, "start": start_of,
                         "starts": starts, "stream": -1 if stream is None else stream,
                         "steps": steps, "score": score, "fell": fell, "obs0_min": x_lo,
                         "obs0_max": x_hi})  # fmt: skip
            if progress is not None:
                progress(f"{rows[-1]['condition']} from episode {start_of}'s start "
                         f"(stream {rows[-1]['stream']}): {steps} steps")  # fmt: skip

        run(episode, True, None, "stored")
        if episode in session.stored.index:
            want = session.stored.loc[episode]
            got = rows[-1]
            if int(want["steps"]) != got["steps"] or float(want["score"]) != got["score"]:
                raise replay_mod.ReplayMismatch(
                    f"episode {episode}: replayed {got['steps']} steps, score {got['score']}; "
                    f"stored {int(want['steps'])} steps, score {float(want['score'])}"
                )
        for learn in (False, True):
            for k in range(streams):
                run(episode, learn, k, "own")
            for k, start_of in enumerate(range(episode - before, episode)):
                run(start_of, learn, k % streams, "earlier")
        for policy in policies:
            for k in range(streams):
                run(episode, False, k, "own", policy)
    finally:
        session.env.close()
    return pd.DataFrame(rows)


def summary(rows: pd.DataFrame) -> pd.DataFrame:
    """Per condition and start (own / earlier / stored): episodes, falls, median steps."""
    g = rows.groupby(["condition", "starts"], sort=False)
    return pd.DataFrame({"episodes": g.size(), "falls": g["fell"].sum().astype(int),
                         "median steps": g["steps"].median()}).reset_index()  # fmt: skip


#: the pre-declared readings (docs/fidelity.md): name -> the condition on the fall shares of
#: frozen-own, frozen-earlier and learning-own episodes
READINGS = {
    "the start state": lambda fo, fe, lo: fo >= 0.7 and fe <= 0.3,
    "learning within the episode": lambda fo, fe, lo: fo <= 0.3 and lo >= 0.7,
    "already fragile": lambda fo, fe, lo: fe >= 0.7,
}


def _share(rows: pd.DataFrame, condition: str, starts: str) -> tuple[int, int]:
    cell = rows[(rows["condition"] == condition) & (rows["starts"] == starts)]
    return int(cell["fell"].sum()), len(cell)


def reading(rows: pd.DataFrame) -> str:
    """The pre-declared reading(s) of one probe (:data:`READINGS`), or "undecided"."""
    shares = [k / n if n else float("nan") for k, n in (
        _share(rows, "frozen", "own"), _share(rows, "frozen", "earlier"),
        _share(rows, "learning", "own"))]  # fmt: skip
    hits = [name for name, rule in READINGS.items() if rule(*shares)]
    return "; ".join(hits) if hits else "undecided"


#: the pre-declared readings of ``--policies fb`` (docs/fidelity.md): name -> the condition on
#: the fall shares from E's own start, frozen, of the composed policy and of pi_FB alone
HANDOVER = {
    "the hand-over to FF": lambda composed, fb: composed >= 0.7 and fb <= 0.3,
    "FB fails there too": lambda composed, fb: fb >= 0.7,
}


def handover(rows: pd.DataFrame) -> str:
    """The pre-declared reading of the FB-alone episodes (:data:`HANDOVER`), "undecided", or
    "" for a probe without them."""
    k, n = _share(rows, "frozen, fb alone", "own")
    if not n:
        return ""
    c, m = _share(rows, "frozen", "own")
    hits = [name for name, rule in HANDOVER.items() if rule(c / m, k / n)]
    return "; ".join(hits) if hits else "undecided"


def table(probes: dict[str, pd.DataFrame]) -> pd.DataFrame:
    """One row per probe (label -> its rows): the stored episode's steps, the falls of each
    cell as "k of n", and the reading."""
    out = []
    for label, rows in probes.items():
        stored = rows[rows["starts"] == "stored"]
        row = {"collapse": label, "E": int(stored["start"].iloc[0]),
               "stored episode E (steps)": int(stored["steps"].iloc[0])}  # fmt: skip
        for condition in ("frozen", "learning"):
            for starts in ("own", "earlier"):
                k, n = _share(rows, condition, starts)
                row[f"{condition}, {starts} start: falls"] = f"{k} of {n}"
        row["reading"] = reading(rows)
        alone = [c for c in rows["condition"].unique() if c.endswith(" alone")]
        for condition in alone:
            k, n = _share(rows, condition, "own")
            row[f"{condition}, own start: falls"] = f"{k} of {n}"
        if alone:
            row["FB alone: reading"] = handover(rows)
        out.append(row)
    return pd.DataFrame(out).fillna("-")  # a cell a probe did not play


def markdown(frame: pd.DataFrame) -> str:
    """A frame as a Markdown table (every cell as text)."""
    return md.frame(frame)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m protocols.probe",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("run_dir", type=Path, help="a stored run's directory")
    parser.add_argument("--episode", type=int, required=True, help="the episode E to probe")
    parser.add_argument(
        "--checkpoint",
        type=Path,
        default=None,
        help="start the replay from this checkpoint (default: episode 0)",
    )
    parser.add_argument(
        "--before",
        type=int,
        default=10,
        help="earlier start states: the episodes E-B..E-1 (default 10)",
    )
    parser.add_argument(
        "--streams",
        type=int,
        default=10,
        help="action-noise streams from E's own start (default 10)",
    )
    parser.add_argument(
        "--policies",
        default="",
        help="also play E's own start frozen with each of these policies alone, e.g. fb,ff",
    )
    parser.add_argument("--out", type=Path, required=True, help="one row per episode (.parquet)")
    args = parser.parse_args(argv)  # fmt: skip
    try:
        rows = probe(args.run_dir, args.episode, checkpoint=args.checkpoint, before=args.before,
                     streams=args.streams,
                     policies=tuple(p for p in args.policies.split(",") if p),
                     progress=lambda line: print(line, file=sys.stderr, flush=True))  # fmt: skip
    except ValueError as err:
        parser.error(str(err))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    rows.to_parquet(args.out)
    print(summary(rows).to_string(index=False))
    print(f"reading (docs/fidelity.md): {reading(rows)}")
    fb_alone = handover(rows)
    if fb_alone:
        print(f"FB alone (docs/fidelity.md): {fb_alone}")
    print(f"{len(rows)} episodes in {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
