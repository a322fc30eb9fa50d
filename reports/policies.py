"""Each policy under each failure, with 95% intervals over runs: the table ``docs/fidelity.md``
quotes for the snake, from the evaluations of ``fffb eval`` (``evals-extra.parquet``) or a
protocol's final evaluation.

A run is the unit: each run's mean over its evaluation episodes is one value, and the interval
is Student's t over the runs (with 4 runs a bootstrap over runs would be far too narrow). The
change under a failure is paired: each run's mean of (score under the failure - clean score on
the same evaluation seed), then the same interval over runs.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd
from scipy import stats

from protocols import markdown as md
from reports.data import Section
from reports.tables import POLICIES, final_evals, paired

__all__ = ["main", "markdown", "per_run_markdown", "policy_table", "runs_markdown", "t_interval"]

COLUMNS = ["task", "method", "policy", "failure", "runs", "episodes_per_run", "mean", "low",
           "high", "change", "change_low", "change_high"]  # fmt: skip


def t_interval(values, level: float = 0.95) -> tuple[float, float, float]:
    """(mean, low, high): Student's t interval of the mean of ``values`` (NaN bounds for fewer
    than two values)."""
    x = np.asarray(values, dtype=float)
    mean = float(x.mean()) if len(x) else float("nan")
    if len(x) < 2:
        return mean, float("nan"), float("nan")
    half = stats.t.ppf(0.5 + level / 2, len(x) - 1) * x.std(ddof=1) / np.sqrt(len(x))
    return mean, mean - float(half), mean + float(half)


def _evaluations(section: Section, source: str) -> pd.DataFrame:
    """``fffb eval``'s evaluations of plain failures (its sweeps left out: their ``sweep`` is
    set, a plain failure's is "") or each run's final protocol evaluation."""
    if source == "extra":
        evals = section.evals_extra
        if not evals.empty and "sweep" in evals:
            evals = evals[evals["sweep"].fillna("") == ""]
        return evals
    if source == "protocol":
        return final_evals(section.evals)
    raise ValueError(f"source must be 'extra' or 'protocol', got {source!r}")


def _run_changes(evals: pd.DataFrame, policy: str, failure: str, clean: str) -> pd.Series:
    """Each run's mean paired change of ``policy`` under ``failure`` against ``clean``."""
    pr = paired(evals, policy, failure, clean)
    return (pr["score"] - pr["ref"]).groupby(pr["run_id"]).mean()


def policy_table(section: Section, source: str = "extra", clean: str = "none") -> pd.DataFrame:
    """Per task, method, policy and failure: the mean over runs of each run's mean score with its
    t interval, and the paired change against ``clean`` with its interval. ``source``: "extra"
    (``fffb eval``'s plain failures; sweeps left out) or "protocol" (each run's final
    evaluation)."""
    evals = _evaluations(section, source)
    if evals.empty:
        return pd.DataFrame(columns=COLUMNS)
    rows = []
    for (task, method), g in evals.groupby(["task", "method"], sort=False):
        failures = [clean, *sorted(set(g["failure"]) - {clean})]
        for policy in [p for p in POLICIES if p in set(g["policy"])]:
            mine = g[g["policy"] == policy]
            for failure in [f for f in failures if f in set(mine["failure"])]:
                part = mine[mine["failure"] == failure]
                per_run = part.groupby("run_id")["score"].mean()
                mean, low, high = t_interval(per_run)
                change = _run_changes(g, policy, failure, clean)
                c, c_low, c_high = t_interval(change) if len(change) else (np.nan,) * 3
                rows.append({"task": task, "method": method, "policy": policy,
                             "failure": failure, "runs": len(per_run),
                             "episodes_per_run": int(part.groupby("run_id").size().median()),
                             "mean": mean, "low": low, "high": high, "change": c,
                             "change_low": c_low, "change_high": c_high})  # fmt: skip
    return pd.DataFrame(rows, columns=COLUMNS)


def markdown(table: pd.DataFrame, clean: str = "none") -> str:
    """The table as markdown: one row per policy, per failure its score [95% CI] and, for the
    failures, the change against ``clean`` [95% CI]."""
    failures = [clean, *[f for f in dict.fromkeys(table["failure"]) if f != clean]]
    head = ["policy", "runs", f"{clean} [95% CI]"]
    head += [f"{f} [95% CI] | change [95% CI]" for f in failures[1:]]
    rows = []
    for policy, g in table.groupby("policy", sort=False):
        by = g.set_index("failure")
        cells = [policy, str(int(by["runs"].max()))]
        for f in failures:
            if f not in by.index:
                cells += ["-"] if f == clean else ["-", "-"]
                continue
            r = by.loc[f]
            cells.append(f"{r['mean']:.1f} [{r['low']:.1f}, {r['high']:.1f}]")
            if f != clean:
                cells.append(
                    f"{r['change']:+.1f} [{r['change_low']:+.1f}, {r['change_high']:+.1f}]"
                )
        rows.append(cells)
    # a failure's header cell spans its two columns (score, change)
    return md.table(head, rows, ["---"] * (2 + 2 * len(failures) - 1))


def runs_markdown(section: Section, blocks: int = 10) -> str:
    """One row per done run: its training score averaged over consecutive blocks of ``blocks``
    episodes, its final score (the task's success window) and mean w over that window."""
    done = section.done.sort_values("seed")
    head, rows = None, []
    for r in done.itertuples():
        ep = section.episodes[section.episodes["run_id"] == r.run_id].sort_values("episode")
        score = ep["score"].to_numpy(float)
        means = [score[i : i + blocks].mean() for i in range(0, len(score), blocks)]
        if head is None:  # the first run's episodes name the blocks
            spans = [f"{i}-{min(i + blocks, len(score)) - 1}" for i in range(0, len(score), blocks)]
            head = ["seed", f"score, mean of episodes {' / '.join(spans)}", "final score",
                    "final w"]  # fmt: skip
        rows.append([r.seed, " / ".join(f"{m:.0f}" for m in means), f"{r.final_score:.1f}",
                     f"{r.final_w:.2f}"])  # fmt: skip
    return "" if head is None else md.table(head, rows)


def per_run_markdown(section: Section, clean: str = "none") -> str:
    """One row per done run (``fffb eval``'s plain failures): each policy's clean mean score,
    then each policy's mean paired change under each failure."""
    extra = _evaluations(section, "extra")
    if extra.empty:
        return "(no fffb eval evaluations)"
    pols = [p for p in POLICIES if p in set(extra["policy"])]
    failures = sorted(set(extra["failure"]) - {clean})
    clean_means = extra[extra["failure"] == clean].groupby(["run_id", "policy"])["score"].mean()
    changes = {(f, p): _run_changes(extra, p, f, clean) for f in failures for p in pols}
    head = ["seed", *[f"{p} ({clean})" for p in pols]]
    head += [f"{p}: change, {f}" for f in failures for p in pols]
    rows = []
    seeds = section.done.set_index("run_id")["seed"]
    for run_id in sorted(set(extra["run_id"]), key=lambda r: seeds.get(r, -1)):
        cells = [str(seeds.get(run_id, "?"))]
        cells += [f"{clean_means.get((run_id, p), np.nan):.1f}" for p in pols]
        cells += [f"{changes[f, p].get(run_id, np.nan):+.1f}" for f in failures for p in pols]
        rows.append(cells)
    return md.table(head, rows)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m reports.policies", description=__doc__)
    parser.add_argument("dir", help="a protocol's results store")
    parser.add_argument(
        "--source",
        choices=["extra", "protocol"],
        default="extra",
        help="fffb eval's evaluations (default) or the protocol's final ones",
    )
    args = parser.parse_args(argv)
    from reports.data import load_section

    section = load_section(Path(args.dir))
    print(runs_markdown(section))
    print()
    print(markdown(policy_table(section, args.source)))
    if args.source == "extra":
        print()
        print(per_run_markdown(section))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
