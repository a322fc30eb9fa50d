"""The report's figures (matplotlib's object API on the Agg canvas: no pyplot, no global backend
change, nothing shown).

* ``learning`` - score and mixture ratio w per episode, successes and failures drawn separately,
  mean with a 95% band (the paper's Fig. 5)
* ``decomposition`` - d, H_FB and H_FF per episode, split the same way (the paper's Fig. 6)
* ``ablation`` - final-window score IQM with its 95% interval per method
* ``robustness`` - each policy's score under each failure relative to its clean score
* ``severity`` - robustness over a failure's severity, one panel per failure family
* ``save`` - write a figure as PNG with pinned metadata (two reports of one store are identical)
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np
import pandas as pd
import seaborn as sns
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from reports import metrics
from reports.data import Section, curves

__all__ = [
    "ablation",
    "decomposition",
    "learning",
    "robustness",
    "save",
    "severity",
    "unfinished",
]

#: the success rule's two groups ("unsuccessful": missed the rule; in this suite a "failure" is a
#: sensing failure)
SPLIT_COLORS = {"successful": "#1f77b4", "unsuccessful": "#d62728"}
POLICY_COLORS = {"composed": "#333333", "fb": "#1f77b4", "ff": "#ff7f0e",
                 "composed-held": "#7f7f7f", "composed-mode": "#9467bd"}  # fmt: skip
LABELS = {
    "score": "score (sum of rewards)",
    "w": "mixture ratio w",
    "d": "distance d",
    "H_fb": "entropy H_FB",
    "H_ff": "entropy H_FF",
    "coef_pos": "share of steps with c(delta) > 0",
    "value_bias": "V bias: mean V(s_t) - G_t",
    "scale_fb": "mean scale of pi_FB",
    "scale_ff": "mean scale of pi_FF",
    "g_pg_fb": "|c| |grad ln pi| on FB",
    "g_pg_ff": "|c| |grad ln pi| on FF",
    "g_reg_ff": "regularizer grad on FF",
    "g_eta_fb": "eta-path grad on FB",
    "g_step_fb": "applied (traced) PG step on FB",
}
#: the per-episode diagnostics of the method drawn in the report (``fffb.method.DIAGNOSTICS``,
#: ``SAMPLED``), and those drawn around a late collapse
DIAGNOSTIC_COLUMNS = ["coef_pos", "value_bias", "scale_fb", "scale_ff", "g_pg_fb", "g_pg_ff",
                      "g_reg_ff", "g_eta_fb"]  # fmt: skip
COLLAPSE_COLUMNS = ["score", "w", "d", "H_fb", "g_pg_fb", "g_eta_fb", "g_step_fb", "coef_pos"]
#: episodes drawn before and after a collapse
COLLAPSE_SPAN = (20, 10)
_STYLE = {**sns.axes_style("whitegrid"), **sns.plotting_context("notebook", font_scale=0.9)}


def _styled(func):
    """Run ``func`` under the seaborn style, without touching the global rcParams."""

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        with matplotlib.rc_context(_STYLE):
            return func(*args, **kwargs)

    return wrapper


def _figure(ncols: int, nrows: int = 1, *, width: float = 5.0, height: float = 3.6) -> Figure:
    fig = Figure(figsize=(width * ncols, height * nrows), layout="constrained")
    FigureCanvasAgg(fig)
    fig.subplots(nrows, ncols, squeeze=False)
    return fig


@_styled
def save(fig: Figure, path: Path) -> Path:
    """PNG at a fixed dpi, without the matplotlib version stamp."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png", dpi=100, metadata={"Software": None})
    return path


#: a band needs this many runs to say something: with fewer, a bootstrap interval of the mean is
#: little more than the runs' range, so only the runs themselves (thin lines) and their mean are
#: drawn; up to MAX_THIN_LINES runs are drawn as thin lines beside any band
MIN_BAND_RUNS = 5
MAX_THIN_LINES = 10


def _band(ax, x: np.ndarray, mat: np.ndarray, color: str, label: str) -> None:
    mean, lo, hi, n = metrics.bootstrap_band(mat)
    xs = x[: mean.size]
    if mat.shape[0] <= MAX_THIN_LINES:
        for run in mat:
            ax.plot(xs, run[: mean.size], color=color, lw=0.5, alpha=0.35)
    ax.plot(xs, mean, color=color, lw=1.6, label=label)
    few = n < MIN_BAND_RUNS
    ax.fill_between(xs, np.where(few, np.nan, lo), np.where(few, np.nan, hi), color=color,
                    alpha=0.2, lw=0)  # fmt: skip


def _episode_axis(ax) -> None:
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("episode")


@_styled
def _split_curves(
    section: Section, task: str, method: str, columns: list[str], threshold: float | None = None
) -> Figure | None:
    done = section.done
    runs = done[(done["task"] == task) & (done["method"] == method) & done["success"].notna()]
    columns = [
        c
        for c in columns
        if c in section.episodes
        and section.episodes.loc[section.episodes["run_id"].isin(runs["run_id"]), c].notna().any()
    ]
    if not len(runs) or not columns:
        return None
    ncols = min(4, len(columns))
    fig = _figure(ncols, -(-len(columns) // ncols))
    for ax in fig.axes[len(columns) :]:
        ax.set_visible(False)
    ok = runs["success"].astype(bool)
    groups = [("successful", list(runs.loc[ok, "run_id"])),
              ("unsuccessful", list(runs.loc[~ok, "run_id"]))]  # fmt: skip
    for ax, column in zip(fig.axes, columns, strict=False):
        for name, ids in groups:
            if ids:
                mat = curves(section.episodes, ids, column)
                _band(
                    ax,
                    np.arange(1, mat.shape[1] + 1),
                    mat,
                    SPLIT_COLORS[name],
                    f"{name} ({len(ids)})",
                )
        if column == "score" and threshold is not None:
            ax.axhline(threshold, color="grey", ls="--", lw=1, label=f"threshold {threshold:g}")
        if column == "w":
            ax.set_ylim(-0.02, 1.02)
        _episode_axis(ax)
        ax.set_ylabel(LABELS.get(column, column))
        ax.legend(loc="best", fontsize="small")
    fig.suptitle(f"{task} / {method}", wrap=True)
    return fig


@_styled
def learning(section: Section, task: str, method: str) -> Figure | None:
    """Score and w per episode, successes and failures separately (Fig. 5)."""
    rule = section.rules.get(task)
    return _split_curves(section, task, method, ["score", "w"], rule.threshold if rule else None)


@_styled
def unfinished(section: Section) -> Figure | None:
    """Score per episode of every run not done yet (as far as saved), one panel per task and
    method: the progress of a sweep that is still running or was interrupted."""
    eps = section.unfinished
    if eps.empty:
        return None
    runs = section.runs.set_index("run_id")
    keys = list(dict.fromkeys(zip(runs.loc[eps["run_id"], "task"],
                                  runs.loc[eps["run_id"], "method"], strict=True)))  # fmt: skip
    fig = _figure(len(keys))
    for ax, (task, method) in zip(fig.axes, keys, strict=True):
        ids = runs[(runs["task"] == task) & (runs["method"] == method)].index
        for run_id, g in eps[eps["run_id"].isin(ids)].groupby("run_id"):
            ax.plot(g["episode"] + 1, g["score"], lw=0.8,
                    label=f"seed {runs.loc[run_id, 'seed']}")  # fmt: skip
        _episode_axis(ax)
        ax.set_ylabel(LABELS["score"])
        ax.set_title(f"{task} / {method}", fontsize="medium", wrap=True)
        if ax.get_legend_handles_labels()[0] and len(ids) <= MAX_THIN_LINES:
            ax.legend(fontsize="small")
    fig.suptitle("runs not done yet: training episodes saved so far", wrap=True)
    return fig


@_styled
def decomposition(section: Section, task: str, method: str) -> Figure | None:
    """d, H_FB, H_FF per episode, successes and failures separately (Fig. 6); None for a
    method that records none of them."""
    return _split_curves(section, task, method, ["d", "H_fb", "H_ff"])


@_styled
def diagnostics(section: Section, task: str, method: str) -> Figure | None:
    """The method's per-episode diagnostics, successes and failures separately; None for runs
    that record none of them."""
    return _split_curves(section, task, method, DIAGNOSTIC_COLUMNS)


@_styled
def collapses(section: Section, task: str, method: str) -> Figure | None:
    """Around each late collapse (the trailing 10-episode score reached the threshold, then fell
    below half of it: ``metrics.first_collapse``): the score, w, d, H_FB and diagnostics of
    each collapsing run against episodes from its collapse, one line per run; None if no run
    collapses."""
    rule = section.rules.get(task)
    done = section.done
    runs = done[(done["task"] == task) & (done["method"] == method)]
    if rule is None or not len(runs):
        return None
    eps = section.episodes[section.episodes["run_id"].isin(runs["run_id"])]
    found = []
    for rid, g in eps.sort_values("episode").groupby("run_id", sort=False):
        at = metrics.first_collapse(g["score"].to_numpy(float), rule.threshold, 10)
        if at is not None:
            found.append((rid, at, g))
    columns = [c for c in COLLAPSE_COLUMNS if c in eps and eps[c].notna().any()]
    if not found or not columns:
        return None
    before, after = COLLAPSE_SPAN
    seeds = runs.set_index("run_id")["seed"]
    fig = _figure(4, -(-len(columns) // 4), width=4.2, height=3.0)
    for ax in fig.axes[len(columns) :]:
        ax.set_visible(False)
    for ax, column in zip(fig.axes, columns, strict=False):
        for rid, at, g in found:
            x = g["episode"].to_numpy(int) + 1 - at  # 0: the episode that completes the collapse
            keep = (x >= -before) & (x <= after)
            ax.plot(x[keep], g[column].to_numpy(float)[keep], lw=1.2,
                    label=f"seed {seeds[rid]} (at {at})")  # fmt: skip
        ax.axvline(0, color="red", ls=":", lw=1)
        ax.set_xlabel("episodes from the collapse")
        ax.set_ylabel(LABELS.get(column, column))
    fig.axes[0].legend(fontsize="x-small")
    fig.suptitle(f"{task} / {method}: late collapses ({len(found)} runs)", wrap=True)
    return fig


@_styled
def ablation(table: pd.DataFrame, task: str) -> Figure | None:
    rows = table[(table["task"] == task) & table["final_score_iqm"].notna()]
    if not len(rows):
        return None
    fig = _figure(1, width=6.0, height=0.6 * len(rows) + 1.4)
    ax = fig.axes[0]
    y = np.arange(len(rows))
    iqm = rows["final_score_iqm"].to_numpy(float)  # arrays: matplotlib floats a 1-row Series
    ax.errorbar(
        iqm,
        y,
        xerr=[
            iqm - rows["final_score_low"].to_numpy(float),
            rows["final_score_high"].to_numpy(float) - iqm,
        ],
        fmt="o",
        color="#333333",
        capsize=4,
    )
    ax.set_yticks(y, [f"{m} (n={n})" for m, n in zip(rows["method"], rows["done"], strict=True)])
    ax.invert_yaxis()
    ax.set_xlabel("final-window score: IQM and 95% bootstrap CI")
    ax.set_title(task, wrap=True)
    return fig


@_styled
def robustness(per_run: pd.DataFrame, task: str) -> Figure | None:
    """Each run's final-evaluation score (a point) per failure and policy, one panel per method,
    with the mean over runs (a bar); scores of any sign (``tables.robustness_runs``)."""
    rows = per_run[per_run["task"] == task]
    if not len(rows):
        return None
    methods = list(dict.fromkeys(rows["method"]))
    failures = list(dict.fromkeys(rows["failure"]))
    fig = _figure(1, len(methods), width=max(5.0, 1.1 * len(failures) + 2.5), height=2.8)
    for ax, method in zip(fig.axes, methods, strict=True):
        part = rows[rows["method"] == method]
        policies = list(dict.fromkeys(part["policy"]))
        palette = [POLICY_COLORS.get(p, "grey") for p in policies]
        common = dict(data=part, x="failure", y="score", hue="policy", hue_order=policies,
                      order=failures, palette=palette, ax=ax)  # fmt: skip
        sns.barplot(**common, errorbar=None, alpha=0.35, legend=False)
        sns.stripplot(**common, dodge=True, size=4, jitter=False, alpha=0.8, legend=True)
        ax.set_ylabel("score per run")
        ax.set_xlabel("failure" if ax is fig.axes[-1] else "")
        ax.set_title(method, fontsize="medium")
        ax.legend(title="policy", loc="upper left", bbox_to_anchor=(1.01, 1), fontsize="small")
    fig.suptitle(f"{task}: final evaluation, each run a point", wrap=True)
    return fig


@_styled
def severity(table: pd.DataFrame, task: str) -> Figure | None:
    rows = table[(table["task"] == task) & table["relative"].notna()]
    if not len(rows):
        return None
    families = list(dict.fromkeys(rows["family"]))
    fig = _figure(len(families))
    for ax, family in zip(fig.axes, families, strict=True):
        part = rows[rows["family"] == family]
        styles = dict(zip(dict.fromkeys(part["method"]), ["-", "--", ":", "-."] * 8, strict=False))
        for (method, policy), g in part.groupby(["method", "policy"], sort=False):
            ls = styles[method]
            ax.plot(
                g["value"],
                g["relative"],
                marker="o",
                ls=ls,
                color=POLICY_COLORS.get(policy, "grey"),
                label=f"{method} {policy}",
            )
        ax.axhline(1.0, color="grey", ls="--", lw=1)
        ax.set_xlabel(f"{part['param'].iloc[0]} ({family}; 0 = no failure)")
        ax.set_ylabel("score / clean score")
        ax.legend(fontsize="small")
    fig.suptitle(f"{task}: robustness over failure severity", wrap=True)
    return fig


@_styled
def extra_sweep(extra: pd.DataFrame, task: str, method: str, sweep: str) -> Figure | None:
    """``fffb eval --sweep``: each run's mean score per policy over the swept severity (a thin
    line per run and policy), the mean over runs (thick)."""
    rows = extra[(extra["task"] == task) & (extra["method"] == method) & (extra["sweep"] == sweep)]
    if rows.empty:
        return None
    fig = _figure(1, width=6.0, height=3.8)
    ax = fig.axes[0]
    per_run = rows.groupby(["policy", "run_id", "severity"], sort=False)["score"].mean()
    for policy in dict.fromkeys(rows["policy"]):
        color = POLICY_COLORS.get(policy, "grey")
        curves = per_run.loc[policy].unstack("severity").sort_index(axis=1)
        x = curves.columns.to_numpy(float)
        for _, curve in curves.iterrows():
            ax.plot(x, curve.to_numpy(float), color=color, lw=0.7, alpha=0.35)
        ax.plot(x, curves.mean(axis=0).to_numpy(float), color=color, lw=2.2, marker="o",
                label=f"{policy} (mean of {len(curves)} runs)")  # fmt: skip
    mode, _, param = sweep.partition(":")
    ax.set_xlabel(f"{param} ({mode})")
    ax.set_ylabel("score (mean over episodes)")
    ax.set_title(f"{task} / {method}: trained policies over {sweep}", wrap=True)
    ax.legend(fontsize="small")
    return fig


@_styled
def frame_strips(strips: dict[str, np.ndarray], title: str) -> Figure:
    """One row per policy: its annotated frames side by side (``protocols.render.strip``)."""
    width = max(s.shape[1] for s in strips.values())
    height = sum(s.shape[0] for s in strips.values())
    size = (min(14.0, width / 90), min(14.0, height / 90) + 0.4)
    fig = Figure(figsize=size, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(strips), 1, squeeze=False)[:, 0]
    for ax, (policy, img) in zip(axes, strips.items(), strict=True):
        ax.imshow(img)
        ax.set_axis_off()
        ax.set_title(policy, fontsize="small", loc="left")
    fig.suptitle(title, wrap=True)
    return fig


@_styled
def snake_paths(rollouts: dict[str, Any], region: tuple[float, float] | None,
                title: str) -> Figure:  # fmt: skip
    """The snake's true head path on the floor per policy (the paper's Fig. 8 picture), the
    occluded band of x shaded; right: each policy's joint stiffness (mean over the joints) over
    the episode, the failure's active steps shaded."""
    fig = _figure(2, width=5.5, height=3.6)
    ax_p, ax_k = fig.axes
    for policy, r in rollouts.items():
        xy = np.asarray(r.head_xy)
        color = POLICY_COLORS.get(policy, "grey")
        ax_p.plot(xy[:, 0], xy[:, 1], color=color, lw=1.5, label=f"{policy} ({r.score:.1f})")
        k = np.asarray(r.stiffness)
        ax_k.plot(np.arange(len(k)), k.mean(axis=1), color=color, lw=1.2, label=policy)
        active = np.asarray(r.active, dtype=bool)
        for start, stop in _runs_of(active):
            ax_k.axvspan(start, stop, color=color, alpha=0.08, lw=0)
    if region is not None:
        ax_p.axvspan(*region, color="red", alpha=0.12, lw=0, label="marker occluded")
    ax_p.set_xlabel("x (m)")
    ax_p.set_ylabel("y (m)")
    ax_p.set_aspect("equal", adjustable="datalim")
    ax_p.legend(fontsize="small")
    ax_k.set_xlabel("step")
    ax_k.set_ylabel("joint stiffness k (mean over joints)")
    ax_k.legend(fontsize="small")
    fig.suptitle(title, wrap=True)
    return fig


@_styled
def snake_joint_stiffness(rollouts: dict[str, Any], title: str) -> Figure:
    """The paper's Fig. 9 picture: each joint's stiffness (the actuator's state, after its lag)
    over the episode, one panel per joint, one line per policy; the steps where the failure is
    active for a policy shaded in its colour."""
    joints = next(len(r.stiffness[0]) for r in rollouts.values() if r.stiffness)
    cols = 2
    rows = -(-joints // cols)
    fig = _figure(cols, rows, width=4.6, height=1.5)
    for j, ax in enumerate(fig.axes):
        if j >= joints:
            ax.set_axis_off()
            continue
        for policy, r in rollouts.items():
            if not r.stiffness:
                continue
            k = np.asarray(r.stiffness)[:, j]
            color = POLICY_COLORS.get(policy, "grey")
            ax.plot(np.arange(len(k)), k, color=color, lw=1.0, label=policy)
            for start, stop in _runs_of(np.asarray(r.active, dtype=bool)):
                ax.axvspan(start, stop, color=color, alpha=0.1, lw=0)
        ax.set_ylim(-0.05, 1.05)
        ax.set_ylabel(f"k, joint {j}", fontsize="small")
        if j >= joints - cols:
            ax.set_xlabel("step")
    fig.axes[0].legend(fontsize="x-small", ncols=len(rollouts))
    fig.suptitle(title, wrap=True)
    return fig


def _runs_of(mask: np.ndarray) -> list[tuple[int, int]]:
    """The [start, stop) step ranges where ``mask`` is True."""
    edges = np.flatnonzero(np.diff(np.r_[0, mask.astype(int), 0]))
    return list(zip(edges[::2], edges[1::2], strict=True))
