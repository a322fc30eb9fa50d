"""The cart-pole sensitivity study: one table (variant x metric, with intervals) and one figure
per stage, from a results store of ``protocols/sensitivity-*.toml``. Metrics and windows were
fixed in the protocols before their runs.

Stage 1 (``early_table``, any store): a run is *FF-dominant* when its mean mixture ratio w over
training episodes 15-29 is below 0.5 (the composed policy acts with pi_FF more often than with
pi_FB). Per variant: the number of runs, the FF-dominant count and fraction with a 95% Wilson
interval, and the mean w and mean score over the same episodes with 95% percentile-bootstrap
intervals over runs.

Stage 2 (``long_table``, stores of runs of at least ``LONG`` episodes): success under the strict
rule (mean score of the final 30 episodes >= 950) and under the second reading (not an obvious
failure: that mean >= 500), each with a 95% Wilson interval; *reached*: the trailing 10-episode
mean score reaches 950 at some episode (and the median episode it first does); *late collapse*:
after reaching, the trailing 10-episode mean falls below 475 (half the threshold); final w (mean
over the final 30 episodes) with a bootstrap interval; FF-dominant early (stage 1's metric); the
last two are "-" for a method without a mixture ratio (a baseline of the ablation table).

    python -m reports.sensitivity reference-results/sensitivity-early [--out DIR]

prints the tables (Markdown) and writes ``sensitivity*.csv`` and ``sensitivity*.png`` to ``DIR``
(default: the store's ``report/``).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import pandas as pd

from protocols import markdown as md
from protocols import store
from reports import metrics
from reports.tables import final_evals

__all__ = [
    "LONG",
    "WINDOW",
    "NoFinishedRuns",
    "display",
    "early_table",
    "heads_markdown",
    "heads_table",
    "long_display",
    "long_table",
    "main",
    "method_order",
    "tables",
    "tables_of",
]

#: the training episodes (0-based, inclusive) over which w and the score are averaged (stage 1)
WINDOW = (15, 29)
#: stage 2: the success rule (final window, threshold), the obvious-failure bound, the trailing
#: window of "reached" and "collapse", and the shortest runs it is made for
FINAL_WINDOW, THRESHOLD, OBVIOUS_BELOW, TRAILING = 30, 950.0, 500.0, 10
LONG = 100


class NoFinishedRuns(ValueError):
    """The store has no finished run to tabulate."""


def _boot_mean(x: np.ndarray) -> tuple[float, float]:
    """95% percentile-bootstrap interval of the mean of ``x`` over runs (2000 resamples), of
    the values in sorted order, so that it does not depend on the order the runs were read in."""
    _, lo, hi, _ = metrics.bootstrap_band(np.sort(np.asarray(x, dtype=float))[:, None], reps=2000)
    return float(lo[0]), float(hi[0])


def _done(
    results_dir: Path, res: store.Results | None = None
) -> tuple[pd.DataFrame, pd.DataFrame, list[str]]:
    """The done runs, their episodes, and the methods in the protocol's order (from ``res``, the
    store already loaded, where given)."""
    res = res if res is not None else store.load(results_dir, include_incomplete=False)
    if res.runs.empty:
        raise NoFinishedRuns(
            f"{results_dir}: no finished runs yet (`fffb status {results_dir}` shows how far "
            "they are; resume them with the same `fffb run` command)"
        )
    done = res.runs[res.runs["status"] == "done"]
    episodes = res.episodes[res.episodes["run_id"].isin(done["run_id"])]
    stored = Path(results_dir) / store.PROTOCOL
    protocol = json.loads(stored.read_text()) if stored.exists() else None
    return done, episodes, method_order(done, protocol)


def method_order(done: pd.DataFrame, protocol: dict | None) -> list[str]:
    """The methods of ``done`` in the order the protocol (``protocol.json``) lists them, then any
    it does not list in the order they first appear."""
    order = list(dict.fromkeys(done["method"]))
    listed = (protocol or {}).get("protocol", {}).get("methods", [])
    return [m for m in listed if m in order] + [m for m in order if m not in listed]


def _early_w(episodes: pd.DataFrame) -> pd.DataFrame:
    lo, hi = WINDOW
    window = episodes[(episodes["episode"] >= lo) & (episodes["episode"] <= hi)]
    if "w" not in window:  # runs of methods without a mixture ratio only
        window = window.assign(w=np.nan)
    return window.groupby("run_id")[["w", "score"]].mean()


def tables(results_dir: Path) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Stage 1's and stage 2's tables from one read of the store."""
    return tables_of(*_done(results_dir))


def tables_of(
    done: pd.DataFrame, episodes: pd.DataFrame, order: list[str]
) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Both stages' tables from frames already loaded: ``done`` (one row per done run, with
    ``run_id`` and ``method``), their training ``episodes`` and the methods' ``order``."""
    return _early_table(done, episodes, order), _long_table(done, episodes, order)


def early_table(results_dir: Path) -> pd.DataFrame:
    """One row per method of the store's done runs (in the protocol's method order)."""
    return _early_table(*_done(results_dir))


def _early_table(done: pd.DataFrame, episodes: pd.DataFrame, order: list[str]) -> pd.DataFrame:
    per_run = _early_w(episodes).join(done.set_index("run_id")[["method"]])
    rows = []
    for method in order:
        part = per_run[per_run["method"] == method]
        n, k = len(part), int((part["w"] < 0.5).sum())
        f_lo, f_hi = metrics.wilson(k, n)
        w_lo, w_hi = _boot_mean(part["w"].to_numpy())
        s_lo, s_hi = _boot_mean(part["score"].to_numpy())
        rows.append({
            "method": method, "runs": n, "ff_dominant": k, "ff_dominant_fraction": k / n,
            "fraction_low": f_lo, "fraction_high": f_hi,
            "mean_w": float(part["w"].mean()), "w_low": w_lo, "w_high": w_hi,
            "mean_score": float(part["score"].mean()), "score_low": s_lo, "score_high": s_hi,
        })  # fmt: skip
    return pd.DataFrame(rows)


def run_outcome(scores: np.ndarray) -> dict[str, float]:
    """Stage 2's per-run metrics from its training scores (episode order).

    >>> up = [0.0] * 20 + [1000.0] * 280
    >>> o = run_outcome(np.array(up))
    >>> o["success"], o["obvious_failure"], o["reached_at"], o["collapse_at"]
    (True, False, 30.0, nan)
    >>> o = run_outcome(np.array(up[:200] + [100.0] * 100))
    >>> o["success"], o["obvious_failure"], o["collapse_at"]
    (False, True, 206.0)
    """
    final = float(scores[-FINAL_WINDOW:].mean())
    reached = metrics.first_reach(scores, THRESHOLD, TRAILING)
    collapse = metrics.first_collapse(scores, THRESHOLD, TRAILING)
    return {
        "success": final >= THRESHOLD,
        "obvious_failure": final < OBVIOUS_BELOW,
        "final_score": final,
        "reached_at": math.nan if reached is None else float(reached),
        "collapse_at": math.nan if collapse is None else float(collapse),
    }


def long_table(results_dir: Path) -> pd.DataFrame:
    """Stage 2: one row per method of the store's done runs (in the protocol's method order)."""
    return _long_table(*_done(results_dir))


def _long_table(done: pd.DataFrame, episodes: pd.DataFrame, order: list[str]) -> pd.DataFrame:
    early = _early_w(episodes)
    per_run = []
    for rid, g in episodes.sort_values("episode").groupby("run_id", sort=False):
        scores = g["score"].to_numpy(float)
        w = g["w"].to_numpy(float) if "w" in g else np.full(scores.size, np.nan)
        if scores.size < LONG:
            continue
        has_w = bool(np.isfinite(w).all())  # a method without a mixture (a baseline) has none
        per_run.append({"run_id": rid, **run_outcome(scores),
                        "final_w": float(w[-FINAL_WINDOW:].mean()) if has_w else math.nan,
                        "ff_dominant": float(early.loc[rid, "w"] < 0.5) if has_w else math.nan,
                        })  # fmt: skip
    if not per_run:
        return pd.DataFrame()
    per_run = pd.DataFrame(per_run).set_index("run_id").join(done.set_index("run_id")[["method"]])
    rows = []
    for method in order:
        part = per_run[per_run["method"] == method]
        n = len(part)
        if not n:
            continue
        k, kept = int(part["success"].sum()), int((~part["obvious_failure"]).sum())
        reached, collapsed = part["reached_at"].notna(), part["collapse_at"].notna()
        with_w = part["final_w"].notna()
        w_lo, w_hi = _boot_mean(part.loc[with_w, "final_w"].to_numpy()) if with_w.all() else (
            math.nan, math.nan)  # fmt: skip
        rows.append({
            "method": method, "runs": n,
            "successes": k, "success_low": metrics.wilson(k, n)[0],
            "success_high": metrics.wilson(k, n)[1],
            "not_obvious": kept, "not_obvious_low": metrics.wilson(kept, n)[0],
            "not_obvious_high": metrics.wilson(kept, n)[1],
            "reached": int(reached.sum()),
            "reached_at_median": float(part.loc[reached, "reached_at"].median())
            if reached.any() else math.nan,
            "collapsed": int(collapsed.sum()),
            "final_w": float(part["final_w"].mean()) if with_w.all() else math.nan,
            "final_w_low": w_lo, "final_w_high": w_hi,
            "ff_dominant_early": int(part["ff_dominant"].sum()) if with_w.all() else -1,
            "success_seeds": " ".join(str(int(s)) for s in sorted(
                done.set_index("run_id").loc[part.index[part["success"]], "seed"])) or "-",
        })  # fmt: skip
    return pd.DataFrame(rows)


def long_display(table: pd.DataFrame) -> pd.DataFrame:
    """Stage 2's table as the strings shown (the report's and :func:`long_markdown`'s)."""
    rows = []
    for r in table.itertuples():
        at = "-" if math.isnan(r.reached_at_median) else f"{r.reached_at_median:.0f}"
        rows.append([
            r.method, str(r.runs),
            f"{r.successes} ({r.successes / r.runs:.0%}) [{r.success_low:.0%}, "
            f"{r.success_high:.0%}]",
            f"{r.not_obvious} ({r.not_obvious / r.runs:.0%}) [{r.not_obvious_low:.0%}, "
            f"{r.not_obvious_high:.0%}]",
            f"{r.reached} ({at})", str(r.collapsed),
            "-" if math.isnan(r.final_w) else
            f"{r.final_w:.2f} [{r.final_w_low:.2f}, {r.final_w_high:.2f}]",
            "-" if r.ff_dominant_early < 0 else str(r.ff_dominant_early),
        ])  # fmt: skip
    columns = [
        "variant", "runs", f"success (final {FINAL_WINDOW} >= {THRESHOLD:g}) [95% Wilson]",
        f"not an obvious failure (>= {OBVIOUS_BELOW:g}) [95% Wilson]",
        f"reached {THRESHOLD:g} (median episode)", "late collapses", "final w [95% CI]",
        "FF-dominant early",
    ]  # fmt: skip
    return pd.DataFrame(rows, columns=columns)


def long_markdown(table: pd.DataFrame) -> str:
    return md.frame(long_display(table))


#: final w at or above this: the composed policy acts with pi_FB alone (heads_table)
FB_ALONE = 0.99


def heads_table(results_dir: Path) -> pd.DataFrame:
    """Where each method's two heads end: one row per method with a mixture ratio, over its done
    runs; each run's value is its mean over the final 30 training episodes (FINAL_WINDOW) of the
    distance d between the heads' means, their entropies H_FB and H_FF and FF's scale, given as
    the median and range over runs; ``fb_alone``: runs whose final w is at least FB_ALONE; and
    pi_FF's own score at the run's last evaluation without failure (mean over its evaluation
    episodes), where the store has evaluations; ``eta_over_pg``: what moves FB's parameters, the
    eta path's gradient norm on them over the policy gradient's (the ratio of the run's means
    over all its sampled steps, ``g_eta_fb`` and ``g_pg_fb``)."""
    res = store.load(results_dir, include_incomplete=False)
    done, episodes, order = _done(results_dir, res)
    evals = res.evals
    columns = [c for c in ("w", "d", "H_fb", "H_ff", "scale_ff") if c in episodes]
    if "w" not in columns:  # baselines only
        return pd.DataFrame()
    final = (episodes.sort_values("episode").groupby("run_id").tail(FINAL_WINDOW)
             .groupby("run_id")[columns].mean())  # fmt: skip
    if not evals.empty:
        last = final_evals(evals)
        clean = last[(last["policy"] == "ff") & (last["failure"] == "none")]
        final = final.join(clean.groupby("run_id")["score"].mean().rename("ff_score"))
    if {"g_eta_fb", "g_pg_fb"} <= set(episodes):
        means = episodes.groupby("run_id")[["g_eta_fb", "g_pg_fb"]].mean()
        final = final.join((means["g_eta_fb"] / means["g_pg_fb"]).rename("eta_over_pg"))
    final = final.join(done.set_index("run_id")[["method"]])
    rows = []
    for method in order:
        part = final[final["method"] == method]
        if part.empty or not np.isfinite(part["w"]).all():
            continue
        row = {"method": method, "runs": len(part), "fb_alone": int((part["w"] >= FB_ALONE).sum())}
        for col in ("d", "H_fb", "H_ff", "scale_ff", "ff_score", "eta_over_pg"):
            values = part[col] if col in part else pd.Series(math.nan, index=part.index)
            row[col], row[f"{col}_min"], row[f"{col}_max"] = (
                values.median(), values.min(), values.max())  # fmt: skip
        rows.append(row)
    return pd.DataFrame(rows)


def heads_markdown(table: pd.DataFrame) -> str:
    def cell(r, col, fmt):
        value = getattr(r, col)
        if math.isnan(value):
            return "-"
        lo, hi = getattr(r, f"{col}_min"), getattr(r, f"{col}_max")
        return f"{value:{fmt}} [{lo:{fmt}}, {hi:{fmt}}]"

    rows = [[r.method, str(r.runs), str(r.fb_alone), cell(r, "d", ".2f"), cell(r, "H_fb", ".2f"),
             cell(r, "H_ff", ".2f"), cell(r, "scale_ff", ".2f"), cell(r, "ff_score", ".1f"),
             cell(r, "eta_over_pg", ".3g")] for r in table.itertuples()]  # fmt: skip
    head = ["method", "runs", f"FB acts alone (final w >= {FB_ALONE})", "d", "H_FB", "H_FF",
            "FF scale", "FF's clean score, last evaluation",
            "eta path / policy gradient on FB, whole run"]  # fmt: skip
    return md.frame(pd.DataFrame(rows, columns=head))


def _err(point: np.ndarray, lo: pd.Series, hi: pd.Series) -> np.ndarray:
    """matplotlib's xerr [2, n] from an interval's bounds."""
    return np.stack([point - lo.to_numpy(float), hi.to_numpy(float) - point])


def _panels(table: pd.DataFrame):
    """A figure of two panels sharing one row per variant (top to bottom in the table's order),
    the variants named on the left: ``(fig, left, right, y)``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 0.45 * len(table) + 1.6), layout="constrained")
    FigureCanvasAgg(fig)
    left, right = fig.subplots(1, 2, sharey=True)
    y = np.arange(len(table))
    left.set_yticks(y, table["method"])
    left.invert_yaxis()
    left.set_xlim(0, 1)
    return fig, left, right, y


def long_figure(table: pd.DataFrame):
    fig, ax_r, ax_w, y = _panels(table)
    n = table["runs"].to_numpy(float)
    for col, lo, hi, color, label, dy in (
        ("successes", "success_low", "success_high", "#1f77b4", "success (strict)", -0.12),
        ("not_obvious", "not_obvious_low", "not_obvious_high", "#2ca02c", "not an obvious "
         "failure", 0.12),
    ):  # fmt: skip
        rate = table[col].to_numpy(float) / n
        ax_r.errorbar(rate, y + dy, xerr=_err(rate, table[lo], table[hi]), fmt="o",
                      color=color, capsize=4, label=label)  # fmt: skip
    ax_r.axvline(25 / 30, color="grey", ls=":", lw=1, label="paper: 25 of 30")
    ax_r.set_xlabel("share of runs, 95% Wilson interval")
    ax_r.legend(fontsize=8, loc="lower right")
    fw = table["final_w"].to_numpy(float)
    ax_w.errorbar(fw, y, xerr=_err(fw, table["final_w_low"], table["final_w_high"]), fmt="o",
                  color="#ff7f0e", capsize=4)  # fmt: skip
    ax_w.axvspan(0.6, 0.8, color="grey", alpha=0.15, lw=0)
    ax_w.set_xlim(0, 1)
    ax_w.set_xlabel(f"final w (mean over the last {FINAL_WINDOW} episodes), 95% bootstrap CI; "
                    "shaded: the paper's ~0.7")  # fmt: skip
    fig.suptitle("cart-pole sensitivity, stage 2: success and final w per variant", wrap=True)
    return fig


def display(table: pd.DataFrame) -> pd.DataFrame:
    """Stage 1's table as the strings shown (the report's and :func:`markdown`'s)."""
    lo, hi = WINDOW
    rows = [[
        r.method, str(r.runs),
        f"{r.ff_dominant} ({r.ff_dominant_fraction:.0%}) [{r.fraction_low:.0%}, "
        f"{r.fraction_high:.0%}]",
        f"{r.mean_w:.2f} [{r.w_low:.2f}, {r.w_high:.2f}]",
        f"{r.mean_score:.1f} [{r.score_low:.1f}, {r.score_high:.1f}]",
    ] for r in table.itertuples()]  # fmt: skip
    columns = ["variant", "runs", f"FF-dominant (mean w < 0.5, episodes {lo}-{hi}) [95% Wilson]",
               "mean w [95% CI]", f"mean score, episodes {lo}-{hi} [95% CI]"]  # fmt: skip
    return pd.DataFrame(rows, columns=columns)


def markdown(table: pd.DataFrame) -> str:
    return md.frame(display(table))


def figure(table: pd.DataFrame):
    fig, ax_f, ax_s, y = _panels(table)
    frac = table["ff_dominant_fraction"].to_numpy(float)
    ax_f.errorbar(frac, y, xerr=_err(frac, table["fraction_low"], table["fraction_high"]),
                  fmt="o", color="#ff7f0e", capsize=4)  # fmt: skip
    lo, hi = WINDOW
    ax_f.set_xlabel(f"FF-dominant runs (mean w < 0.5 over episodes {lo}-{hi}), 95% Wilson")
    score = table["mean_score"].to_numpy(float)
    ax_s.errorbar(score, y, xerr=_err(score, table["score_low"], table["score_high"]),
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

    out = Path(args.out) if args.out else root / "report"
    out.mkdir(parents=True, exist_ok=True)
    try:
        table, long = tables(root)
    except NoFinishedRuns as exc:
        parser.exit(1, f"{exc}\n")
    table.to_csv(out / "sensitivity.csv", index=False)
    figure(table).savefig(out / "sensitivity.png", dpi=100, metadata={"Software": None})
    print(markdown(table))
    print(f"wrote {out / 'sensitivity.csv'} and {out / 'sensitivity.png'}")
    if len(long):
        long.to_csv(out / "sensitivity-long.csv", index=False)
        long_figure(long).savefig(out / "sensitivity-long.png", dpi=100,
                                  metadata={"Software": None})  # fmt: skip
        print()
        print(long_markdown(long))
        print(f"wrote {out / 'sensitivity-long.csv'} and {out / 'sensitivity-long.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
