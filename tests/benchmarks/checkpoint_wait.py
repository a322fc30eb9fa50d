"""What waiting at checkpoints cost a batched group, from committed runs' episode lengths.

A group steps its learning runs together; a batched step costs a fixed part plus a part per
seed. When every run left the batch at each checkpoint and waited there for the slowest, each
checkpoint interval took as many batched steps as its longest run had in it; now a run writes its
checkpoint and trains on (``protocols/batched.py``), so a group takes, per evaluation interval (the
runs still gather to be evaluated together), as many batched steps as its longest run has there.
For each group of committed runs (same protocol and method, up to 10 seeds, the episodes all of
them have), this prints the batched steps both ways (exact, from ``episodes.parquet``) and the
wall time both ways under a cost per batched step interpolated from ``COST_MS`` (the step is
cheaper as runs finish and leave the batch).

Run: python tests/benchmarks/checkpoint_wait.py [reference-results/sensitivity-cartpole ...]
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[2]
#: ms per batched step of the fused learner by seed count: README's "How long it takes here"
#: (ms per seed-step x N at 8, 15 and 30; one seed as measured on the same AVX2 machine)
COST_MS = {1: 37.0, 8: 95.2, 15: 150.0, 30: 219.0}


def _cost(n: int) -> float:
    return float(np.interp(n, list(COST_MS), list(COST_MS.values())))


def wall_s(lengths) -> float:
    """Seconds for runs that start together and take ``lengths`` batched steps each."""
    total, before, left = 0.0, 0, len(lengths)
    for length in sorted(lengths):
        total += (length - before) * _cost(left) / 1000.0
        before, left = length, left - 1
    return total


def groups(store: Path, size: int = 10):
    """(method, checkpoint interval, evaluation interval (0: none), [per-run episode steps]) per
    group of ``size`` runs."""
    runs: dict[str, list[np.ndarray]] = {}
    every = {}
    for spec_path in sorted(store.glob("*/spec.json")):
        run = json.loads(spec_path.read_text())["run"]
        steps = pd.read_parquet(spec_path.parent / "episodes.parquet")["steps"].to_numpy()
        runs.setdefault(run["method"], []).append(steps)
        ev = run.get("eval") or {}
        evals = int(ev.get("every") or 0) if int(ev.get("episodes") or 0) >= 1 else 0
        every[run["method"]] = (int(run.get("checkpoint_every") or 0), evals)
    for method, lengths in runs.items():
        for start in range(0, len(lengths), size):
            yield method, *every[method], lengths[start : start + size]


def _blocks(runs, n: int, every: int) -> list[list[int]]:
    """Each run's batched steps per interval of ``every`` episodes (all ``n`` if 0)."""
    every = every or n
    return [[int(r[b : b + every].sum()) for r in runs] for b in range(0, n, every)]


def main(argv: list[str]) -> int:
    stores = [Path(a) for a in argv] or [ROOT / "reference-results" / "sensitivity-cartpole"]
    print("| store | method | runs x episodes | checkpoint / evaluation every | batched steps, "
          "waiting | not waiting | wall s (modelled), waiting | not waiting | ratio |")  # fmt: skip
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for store in stores:
        for method, every, evals, runs in groups(store):
            n = min(len(r) for r in runs)
            if not every or n <= every:
                continue
            # waiting: a gathering at every checkpoint and evaluation point
            step = int(np.gcd(every, evals)) if evals else every
            waiting, now = _blocks(runs, n, step), _blocks(runs, n, evals)
            w1, w2 = sum(wall_s(b) for b in waiting), sum(wall_s(b) for b in now)
            print(f"| {store.name} | {method} | {len(runs)} x {n} | {every} / {evals or '-'} | "
                  f"{sum(max(b) for b in waiting)} | {sum(max(b) for b in now)} | {w1:.0f} | "
                  f"{w2:.0f} | {w1 / w2:.2f} |")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
