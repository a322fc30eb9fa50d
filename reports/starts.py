"""The start states of late collapses: is the first failing episode's start unusual?

Every training episode of a run starts from the env's reset for that episode's seed
(``protocols.run.episode_seed``), so its start state is known without training, and is the same
on every computation. On cart-pole the reset draws one number, the pole's tilt (``obs_3``, the
sine of its angle; the cart starts at rest at x = 0). For each late collapse (stage 2's
definition, :func:`reports.sensitivity.run_outcome`) of the finished runs of some stores, this
ranks the start state of E, the episode that begins it (the first below 1000 after the last
episode of 1000 before the trailing mean falls below 475), among the starts the run survived
balancing (the episodes from its first reach of 950 up to E - 1 that scored 1000), by |tilt|
(docs/fidelity.md, "Is the first failing episode's start state unusual?", declares the reading).

    python -m reports.starts reference-results/ablations reference-results/sensitivity-cartpole-avx2
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import pandas as pd

from protocols import run as run_mod
from protocols import store
from reports import metrics
from reports.sensitivity import THRESHOLD, TRAILING

__all__ = ["TILT", "collapse_start", "main", "markdown", "start_states", "table"]

#: the observation that holds the reset's one random number on cart-pole (the pole's sine)
TILT = 3
#: a run's score in an episode it balanced to the time limit
FULL = 1000.0


def collapse_start(scores: np.ndarray) -> tuple[int, int, int] | None:
    """(reached, collapse, E) of a run's training scores: the episodes trained when the trailing
    mean first reached the threshold and first fell below half of it after, and E, the first
    episode below 1000 after the last episode of 1000 before that fall; None without a late
    collapse (or without an episode of 1000 before it).

    >>> collapse_start(np.array([0.0] * 5 + [1000.0] * 15 + [10.0] * 10))
    (15, 26, 20)
    """
    scores = np.asarray(scores, dtype=float)
    reached = metrics.first_reach(scores, THRESHOLD, TRAILING)
    collapse = metrics.first_collapse(scores, THRESHOLD, TRAILING)
    if reached is None or collapse is None:
        return None
    full = np.flatnonzero(scores[:collapse] >= FULL)
    if not full.size:
        return None
    return reached, collapse, int(full[-1]) + 1


def start_states(spec: run_mod.RunSpec, episodes) -> np.ndarray:
    """The start observations [len(episodes), obs] of a run's training ``episodes``."""
    env = run_mod.make_env(spec)
    try:
        return np.stack([env.reset(seed=run_mod.episode_seed(spec.seed, int(e)))[0]
                         for e in episodes])  # fmt: skip
    finally:
        env.close()


def table(stores: list[Path], *, mixture_only: bool = False) -> pd.DataFrame:
    """One row per late collapse among the finished runs of ``stores`` (a run committed in two
    stores, the same method, seed and computation, counted once, from the first store);
    ``mixture_only``: of the FB/FF methods' runs only (those that record a mixture ratio w)."""
    from protocols.spec import import_plugins

    rows, seen = [], set()
    for results in stores:
        protocol = Path(results) / store.PROTOCOL  # its plugins (e.g. a study's variants)
        if protocol.exists():
            import_plugins(tuple(json.loads(protocol.read_text()).get("imports", ())))
        for spec_path in sorted(Path(results).glob(f"*/{store.SPEC}")):
            run_dir = spec_path.parent
            if not store.is_done(run_dir):
                continue
            record = json.loads(spec_path.read_text())
            spec = run_mod.RunSpec(**record["run"])
            computation = record.get("computation", {}).get("cpu_capability", "?")
            key = (spec.method, json.dumps(spec.overrides, sort_keys=True), spec.seed, computation)
            if key in seen:
                continue
            seen.add(key)
            episodes = pd.read_parquet(run_dir / store.EPISODES)
            if mixture_only and "w" not in episodes:
                continue
            scores = episodes["score"].to_numpy()
            found = collapse_start(scores)
            if found is None:
                continue
            reached, collapse, e = found
            # the episodes the trailing window that first reached 950 ends with (0-based)
            survived = [k for k in range(reached - 1, e) if scores[k] >= FULL]
            tilt = start_states(spec, [e, *survived])[:, TILT]
            mine, others = tilt[0], tilt[1:]
            side = others[np.sign(others) == np.sign(mine)]
            rows.append({
                "method": spec.method, "seed": spec.seed, "computation": computation,
                "run": run_dir.name, "reached": reached, "collapse": collapse, "E": e,
                "tilt_E": float(mine), "survived": len(others),
                "rank": float((np.abs(others) < abs(mine)).mean()) if len(others) else math.nan,
                "max_same_side": float(np.abs(side).max()) if side.size else math.nan,
            })  # fmt: skip
    return pd.DataFrame(rows)


def markdown(frame: pd.DataFrame) -> str:
    """The table of docs/fidelity.md: one row per collapse, then k (ranks >= 0.9)."""
    head = (
        "| run | E (trailing mean < 475 at) | E's tilt | survived starts "
        "| rank of E's \\|tilt\\| | largest survived \\|tilt\\| on E's side |"
    )
    lines = [head, "| --- | ---: | ---: | ---: | ---: | ---: |"]
    for r in frame.itertuples():
        side = "none" if math.isnan(r.max_same_side) else f"{r.max_same_side:.3f}"
        lines.append(
            f"| {r.method} seed {r.seed} ({r.computation}) | {r.E} ({r.collapse}) | "
            f"{r.tilt_E:+.3f} | {r.survived} | {r.rank:.2f} | {side} |"
        )
    k = int((frame["rank"] >= 0.9).sum())
    lines.append(f"| k (rank >= 0.9) | {k} of {len(frame)} | | | | |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m reports.starts",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("stores", nargs="+", type=Path, help="results directories (protocols)")
    parser.add_argument("--mixture-only", action="store_true",
                        help="the FB/FF methods' runs only (not the baselines')")  # fmt: skip
    args = parser.parse_args(argv)
    print(markdown(table(args.stores, mixture_only=args.mixture_only)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
