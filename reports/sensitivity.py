"""Stage 1 of the sensitivity study: how often the state-blind FF policy dominates early.

A run is *FF-dominant* when its mean mixture ratio w over training episodes 15-29 is below 0.5
(w < 0.5: the composed policy acts with pi_FF more often than with pi_FB). Per variant (method):
the number of runs, the FF-dominant count and fraction with a 95% Wilson interval, and the mean
w and mean score over the same episodes with 95% percentile-bootstrap intervals over runs.
Metric and window were fixed in ``protocols/sensitivity-early.toml`` before its runs.

    python -m reports.sensitivity reference-results/sensitivity-early [--out DIR]

prints the table (Markdown) and writes ``sensitivity.csv`` and ``sensitivity.png`` to ``DIR``
(default: the store's ``report/``).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import pandas as pd

from protocols import store
from reports import metrics

__all__ = ["WINDOW", "early_table", "main", "wilson"]

#: the training episodes (0-based, inclusive) over which w and the score are averaged
WINDOW = (15, 29)


def wilson(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion k / n (95% by default).

    >>> [round(x, 3) for x in wilson(5, 10)]
    [0.237, 0.763]
    """
    if n == 0:
        return math.nan, math.nan
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def _boot_mean(x: np.ndarray) -> tuple[float, float]:
    """95% percentile-bootstrap interval of the mean of ``x`` over runs (2000 resamples)."""
    _, lo, hi, _ = metrics.bootstrap_band(np.asarray(x, dtype=float)[:, None], reps=2000)
    return float(lo[0]), float(hi[0])


def early_table(results_dir: Path) -> pd.DataFrame:
    """One row per method of the store's done runs (in the protocol's method order)."""
    res = store.load(results_dir, include_incomplete=False)
    done = res.runs[res.runs["status"] == "done"]
    episodes = res.episodes[res.episodes["run_id"].isin(done["run_id"])]
    lo, hi = WINDOW
    window = episodes[(episodes["episode"] >= lo) & (episodes["episode"] <= hi)]
    per_run = window.groupby("run_id")[["w", "score"]].mean()
    per_run = per_run.join(done.set_index("run_id")[["method"]])
    order = list(dict.fromkeys(done["method"]))
    stored = Path(results_dir) / "protocol.json"
    if stored.exists():  # the protocol's order of its methods
        import json

        listed = json.loads(stored.read_text()).get("protocol", {}).get("methods", [])
        order = [m for m in listed if m in order] + [m for m in order if m not in listed]
    rows = []
    for method in order:
        part = per_run[per_run["method"] == method]
        n, k = len(part), int((part["w"] < 0.5).sum())
        f_lo, f_hi = wilson(k, n)
        w_lo, w_hi = _boot_mean(part["w"].to_numpy())
        s_lo, s_hi = _boot_mean(part["score"].to_numpy())
        rows.append({
            "method": method, "runs": n, "ff_dominant": k, "ff_dominant_fraction": k / n,
            "fraction_low": f_lo, "fraction_high": f_hi,
            "mean_w": float(part["w"].mean()), "w_low": w_lo, "w_high": w_hi,
            "mean_score": float(part["score"].mean()), "score_low": s_lo, "score_high": s_hi,
        })  # fmt: skip
    return pd.DataFrame(rows)


def markdown(table: pd.DataFrame) -> str:
    lo, hi = WINDOW
    lines = [
        f"| variant | runs | FF-dominant (mean w < 0.5, episodes {lo}-{hi}) [95% Wilson] | "
        f"mean w [95% CI] | mean score, episodes {lo}-{hi} [95% CI] |",
        "| --- | --- | --- | --- | --- |",
    ]
    for r in table.itertuples():
        lines.append(
            f"| {r.method} | {r.runs} | {r.ff_dominant} ({r.ff_dominant_fraction:.0%}) "
            f"[{r.fraction_low:.0%}, {r.fraction_high:.0%}] | {r.mean_w:.2f} "
            f"[{r.w_low:.2f}, {r.w_high:.2f}] | {r.mean_score:.1f} "
            f"[{r.score_low:.1f}, {r.score_high:.1f}] |"
        )
    return "\n".join(lines)


def figure(table: pd.DataFrame):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 0.45 * len(table) + 1.6), layout="constrained")
    FigureCanvasAgg(fig)
    ax_f, ax_s = fig.subplots(1, 2, sharey=True)
    y = np.arange(len(table))
    frac = table["ff_dominant_fraction"].to_numpy(float)
    ax_f.errorbar(frac, y, xerr=[frac - table["fraction_low"], table["fraction_high"] - frac],
                  fmt="o", color="#ff7f0e", capsize=4)  # fmt: skip
    ax_f.set_yticks(y, table["method"])
    ax_f.invert_yaxis()
    ax_f.set_xlim(0, 1)
    lo, hi = WINDOW
    ax_f.set_xlabel(f"FF-dominant runs (mean w < 0.5 over episodes {lo}-{hi}), 95% Wilson")
    score = table["mean_score"].to_numpy(float)
    ax_s.errorbar(score, y, xerr=[score - table["score_low"], table["score_high"] - score],
                  fmt="o", color="#333333", capsize=4)  # fmt: skip
    ax_s.set_xlabel(f"mean score over episodes {lo}-{hi}, 95% bootstrap CI")
    fig.suptitle("cart-pole sensitivity, stage 1: early FF dominance per variant", wrap=True)
    return fig


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m reports.sensitivity", description=__doc__)
    parser.add_argument("dir", help="the sensitivity-early results store")
    parser.add_argument("--out", default=None, help="output folder (default: DIR/report)")
    args = parser.parse_args(argv)
    root = Path(args.dir)
    import protocols.sensitivity  # noqa: F401  (registers the variants)

    table = early_table(root)
    out = Path(args.out) if args.out else root / "report"
    out.mkdir(parents=True, exist_ok=True)
    table.to_csv(out / "sensitivity.csv", index=False)
    figure(table).savefig(out / "sensitivity.png", dpi=100, metadata={"Software": None})
    print(markdown(table))
    print(f"wrote {out / 'sensitivity.csv'} and {out / 'sensitivity.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
