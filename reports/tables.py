"""The report's tables, as DataFrames (written as CSV and rendered in the report).

* ``status_table`` - runs done / incomplete / failed / diverged per task and method
* ``split_table`` - the success/failure split per task and method, with the seeds of each side
* ``runs_table`` - one row per run
* ``ablation_table`` - per method: success rate, final-window score IQM [95% CI], episodes to
  the threshold, probability of improvement over ``fffb`` [95% CI]
* ``final_evals``, ``paired`` - the final evaluation of each run; policy scores under a failure
  paired with the same eval seeds under a reference failure
* ``robustness_table`` - each policy's score under each failure relative to its clean score
* ``severity_table`` - the robustness rows of one-layer failures with their severity
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from reports import _rliable, metrics
from reports.data import Section, order_key

__all__ = [
    "POLICIES",
    "ablation_table",
    "final_evals",
    "paired",
    "robustness_table",
    "runs_table",
    "severity_table",
    "split_table",
    "status_table",
]

POLICIES = ("composed", "fb", "ff", "composed-held", "composed-mode")
_KEY = ["task", "method"]


def _seeds(values) -> str:
    return " ".join(str(int(s)) for s in sorted(values)) or "-"


def status_table(section: Section) -> pd.DataFrame:
    runs = section.runs
    if runs.empty:
        return pd.DataFrame(columns=[*_KEY, "runs", "done", "incomplete", "failed", "diverged"])
    rows = []
    for (task, method), g in runs.groupby(_KEY, sort=False):
        rows.append(
            {
                "task": task,
                "method": method,
                "runs": len(g),
                "done": int((g["status"] == "done").sum()),
                "incomplete": int((g["status"] == "incomplete").sum()),
                "failed": int((g["status"] == "failed").sum()),
                "diverged": int((g["diverged"] & (g["status"] == "done")).sum()),
            }
        )
    return pd.DataFrame(rows)


def split_table(section: Section) -> pd.DataFrame:
    """Successes and unsuccessful runs (done runs, by the task's success rule), and the obvious
    failures among the unsuccessful where the rule has that second reading (NA otherwise)."""
    cols = [
        *_KEY,
        "rule",
        "done",
        "successes",
        "unsuccessful",
        "obvious_failures",
        "success_seeds",
        "unsuccessful_seeds",
        "obvious_failure_seeds",
    ]
    done = section.done
    rows = []
    for (task, method), g in done.groupby(_KEY, sort=False) if len(done) else []:
        rule = section.rules.get(task)
        ok = g["success"].fillna(False).astype(bool)
        second = bool(g["obvious_failure"].notna().any())  # the rule has a second reading
        obvious = g["obvious_failure"].fillna(False).astype(bool)
        rows.append(
            {
                "task": task,
                "method": method,
                "rule": rule.describe() if rule else "none (unknown task)",
                "done": len(g),
                "successes": int(ok.sum()),
                "unsuccessful": int((~ok & g["success"].notna()).sum()),
                "obvious_failures": int(obvious.sum()) if second else pd.NA,
                "success_seeds": _seeds(g.loc[ok, "seed"]),
                "unsuccessful_seeds": _seeds(g.loc[~ok & g["success"].notna(), "seed"]),
                "obvious_failure_seeds": _seeds(g.loc[obvious, "seed"]) if second else "",
            }
        )
    return pd.DataFrame(rows, columns=cols)


def runs_table(section: Section) -> pd.DataFrame:
    cols = [
        "task",
        "method",
        "seed",
        "status",
        "episodes_done",
        "success",
        "final_score",
        "final_w",
        "reached_at",
        "diverged",
        "run_id",
    ]
    return section.runs.reindex(columns=cols)


def ablation_table(
    section: Section, *, reps: int = _rliable.DEFAULT_REPS, seed: int = 0, reference: str = "fffb"
) -> pd.DataFrame:
    """Per task and method. ``final_score_*``: IQM of the runs' final-window scores (the success
    rule's window) with rliable's 95% stratified-bootstrap interval; ``episodes_to_threshold``:
    median over the runs that reached the threshold (``never``: how many did not);
    ``poi_vs_<reference>``: rliable's probability of improvement over ``reference`` (a method of
    the same task) with its interval."""
    cols = [
        *_KEY,
        "done",
        "successes",
        "success_rate",
        "success_low",
        "success_high",
        "not_obvious_failure_rate",
        "not_obvious_failure_low",
        "not_obvious_failure_high",
        "final_score_iqm",
        "final_score_low",
        "final_score_high",
        "episodes_to_threshold",
        "never",
        f"poi_vs_{reference}",
        f"poi_vs_{reference}_low",
        f"poi_vs_{reference}_high",
    ]
    done = section.done
    if not len(done):
        return pd.DataFrame(columns=cols)
    done = done[done["success"].notna()]
    finals = {
        (t, m): g["final_score"].to_numpy(float).reshape(-1, 1)
        for (t, m), g in done.groupby(_KEY, sort=False)
    }
    keys = {f"{t}|{m}": v for (t, m), v in finals.items()}
    iqm = _rliable.iqm_intervals(keys, reps=reps, seed=seed)
    pairs = {
        f"{t}|{m}|{reference}": (v, finals[(t, reference)])
        for (t, m), v in finals.items()
        if m != reference and (t, reference) in finals
    }
    poi = _rliable.poi_intervals(pairs, reps=reps, seed=seed)
    rows = []
    for (task, method), g in done.groupby(_KEY, sort=False):
        point, lo, hi = iqm.get(f"{task}|{method}", (np.nan,) * 3)
        reached = g["reached_at"].dropna()
        p = poi.get(f"{task}|{method}|{reference}", (np.nan,) * 3)
        n, k = len(g), int(g["success"].astype(bool).sum())
        judged = g["obvious_failure"].dropna().astype(bool)
        kept = int((~judged).sum())
        second = (kept / len(judged), *metrics.wilson(kept, len(judged))) if len(judged) else (
            np.nan, np.nan, np.nan)  # fmt: skip
        rows.append(
            {
                "task": task,
                "method": method,
                "done": len(g),
                "successes": k,
                "success_rate": k / n,
                "success_low": metrics.wilson(k, n)[0],
                "success_high": metrics.wilson(k, n)[1],
                "not_obvious_failure_rate": second[0],
                "not_obvious_failure_low": second[1],
                "not_obvious_failure_high": second[2],
                "final_score_iqm": point,
                "final_score_low": lo,
                "final_score_high": hi,
                "episodes_to_threshold": float(reached.median()) if len(reached) else np.nan,
                "never": int(g["reached_at"].isna().sum()),
                f"poi_vs_{reference}": p[0],
                f"poi_vs_{reference}_low": p[1],
                f"poi_vs_{reference}_high": p[2],
            }
        )
    return pd.DataFrame(rows, columns=cols)


def final_evals(evals: pd.DataFrame) -> pd.DataFrame:
    """The rows of each run's last evaluation (its largest ``episode_trained``)."""
    if evals.empty:
        return evals
    last = evals.groupby("run_id")["episode_trained"].transform("max")
    return evals[evals["episode_trained"] == last]


def paired(
    final: pd.DataFrame,
    policy: str,
    failure: str,
    relative_to: str = "none",
    *,
    ref_policy: str | None = None,
) -> pd.DataFrame:
    """Scores of ``policy`` under ``failure`` beside the scores of ``ref_policy`` (default the
    same policy) under ``relative_to`` on the same run, evaluation time and eval seed: columns
    ``task, method, run_id, eval_seed, score, ref``."""
    key = ["run_id", "episode_trained", "eval_seed"]
    if final.empty:
        return pd.DataFrame(columns=["task", "method", *key, "score", "ref"])
    a = final[(final["policy"] == policy) & (final["failure"] == failure)]
    b = final[(final["policy"] == (ref_policy or policy)) & (final["failure"] == relative_to)]
    b = b[[*key, "score"]].rename(columns={"score": "ref"})
    return a[["task", "method", *key, "score"]].merge(b, on=key, how="inner")


def robustness_table(section: Section, relative_to: str = "none") -> pd.DataFrame:
    """Per task, method, policy and failure at the final evaluation: the mean score, the mean
    clean score on the same eval seeds, ``relative`` = their ratio (1: unaffected), defined only
    where the clean score is positive (a ratio of negative scores reads backwards: a worse score
    under failure would give a ratio above 1), and ``change`` = score - clean score (0:
    unaffected), defined for any sign."""
    cols = [*_KEY, "policy", "failure", "runs", "pairs", "score", "clean_score", "relative",
            "change", "change_sd"]  # fmt: skip
    final = final_evals(section.evals)
    if final.empty:
        return pd.DataFrame(columns=cols)
    order = list(section.eval_failures()) or sorted(final["failure"].unique())
    order += sorted(set(final["failure"]) - set(order))
    final = final.sort_values(_KEY, kind="stable", key=order_key)
    rows = []
    for (task, method), g in final.groupby(_KEY, sort=False):
        for policy in [p for p in POLICIES if p in set(g["policy"])]:
            for failure in [f for f in order if f in set(g["failure"])]:
                pr = paired(g, policy, failure, relative_to)
                per_run = (pr["score"] - pr["ref"]).groupby(pr["run_id"]).mean()
                rows.append(
                    {
                        "task": task,
                        "method": method,
                        "policy": policy,
                        "failure": failure,
                        "runs": pr["run_id"].nunique(),
                        "pairs": len(pr),
                        "score": pr["score"].mean(),
                        "clean_score": pr["ref"].mean(),
                        "relative": metrics.relative_score(pr["score"], pr["ref"]),
                        "change": metrics.mean_change(pr["score"], pr["ref"]),
                        # the spread over runs of each run's mean change
                        "change_sd": float(per_run.std()) if len(per_run) > 1 else float("nan"),
                    }
                )
    return pd.DataFrame(rows, columns=cols)


def robustness_intervals(
    section: Section,
    relative_to: str = "none",
    reps: int = 2000,
    level: float = 0.95,
    seed: int = 0,
) -> pd.DataFrame:
    """Per task, method, policy and failure at the final evaluation: ``relative`` = the mean over
    runs of each run's mean score under the failure over the mean over runs of each run's mean
    score under ``relative_to`` (what :func:`robustness_table` gives, its eval seeds paired),
    with a percentile-bootstrap ``level`` interval over runs (``low``, ``high``: runs resampled
    with replacement ``reps`` times, the ratio of the two means of each resample). NaN where the
    mean clean score is not positive (:func:`reports.metrics.relative_score`)."""
    cols = [*_KEY, "policy", "failure", "runs", "clean_score", "relative", "low", "high"]
    runs = robustness_runs(section)  # failures in the protocol's order
    if runs.empty:
        return pd.DataFrame(columns=cols)
    rows = []
    for (task, method, policy), g in runs.groupby([*_KEY, "policy"], sort=False, observed=True):
        wide = g.pivot_table(index="run_id", columns="failure", values="score", observed=True)
        if relative_to not in wide:
            continue
        order = [f for f in dict.fromkeys(runs["failure"]) if f in wide and f != relative_to]
        for failure in order:
            pair = wide[[failure, relative_to]].dropna().to_numpy(dtype=float)
            if not len(pair):
                continue
            point = metrics.relative_score(pair[:, 0], pair[:, 1])
            low = high = math.nan
            if not math.isnan(point) and len(pair) > 1:
                rng = np.random.default_rng(seed)  # per row: no row depends on the others
                idx = rng.integers(0, len(pair), size=(reps, len(pair)))
                clean = pair[idx, 1].mean(axis=1)
                positive = clean > 0
                ratios = pair[idx, 0].mean(axis=1) / np.where(positive, clean, 1.0)
                ratios[~positive] = np.nan
                low, high = np.nanpercentile(ratios, [50 * (1 - level), 50 * (1 + level)])
            rows.append({"task": task, "method": method, "policy": policy, "failure": failure,
                         "runs": len(pair), "clean_score": float(pair[:, 1].mean()),
                         "relative": point, "low": float(low), "high": float(high)})  # fmt: skip
    return pd.DataFrame(rows, columns=cols)


def robustness_intervals_markdown(table: pd.DataFrame) -> str:
    """One row per method and policy: its runs, mean clean score and, per failure, the relative
    score with its interval."""
    failures = list(dict.fromkeys(table["failure"]))
    head = ["method", "policy", "runs", "clean score", *[f"{f} [95% CI]" for f in failures]]
    lines = ["| " + " | ".join(head) + " |", "| " + " | ".join("---" for _ in head) + " |"]
    for (method, policy), g in table.groupby(["method", "policy"], sort=False, observed=True):
        by = {r.failure: r for r in g.itertuples()}
        first = g.iloc[0]
        cells = [str(method), str(policy), str(int(first["runs"])), f"{first['clean_score']:.1f}"]
        for f in failures:
            r = by.get(f)
            if r is None or math.isnan(r.relative):
                cells.append("-")
            elif math.isnan(r.low):
                cells.append(f"{r.relative:.2f}")
            else:
                cells.append(f"{r.relative:.2f} [{r.low:.2f}, {r.high:.2f}]")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def robustness_runs(section: Section) -> pd.DataFrame:
    """Each run's mean score per policy and failure at its final evaluation (the points of the
    robustness figure): columns ``task, method, run_id, policy, failure, score``."""
    cols = [*_KEY, "run_id", "policy", "failure", "score"]
    final = final_evals(section.evals)
    if final.empty:
        return pd.DataFrame(columns=cols)
    order = list(section.eval_failures()) or sorted(final["failure"].unique())
    order += sorted(set(final["failure"]) - set(order))
    out = final.groupby([*_KEY, "run_id", "policy", "failure"], sort=False)["score"].mean()
    out = out.reset_index()
    out["failure"] = pd.Categorical(out["failure"], categories=order, ordered=True)
    out["policy"] = pd.Categorical(
        out["policy"], categories=[p for p in POLICIES if p in set(out["policy"])], ordered=True
    )
    out = out.sort_values([*_KEY, "failure", "policy"], kind="stable")
    out["failure"], out["policy"] = out["failure"].astype(str), out["policy"].astype(str)
    return out[cols].reset_index(drop=True)


def severity_table(section: Section, robustness: pd.DataFrame) -> pd.DataFrame:
    """Robustness rows of failures with a severity, plus the clean rows at severity 0, for each
    failure family holding two or more severities (columns ``family, param, value`` added)."""
    specs = section.eval_failures()
    sev = {}
    for name in robustness["failure"].unique() if len(robustness) else []:
        s = metrics.severity(specs[name]) if name in specs else metrics.name_severity(name)
        if s is not None:
            sev[name] = s
    families: dict[str, list[str]] = {}
    for name, s in sev.items():
        families.setdefault(s.family, []).append(name)
    rows = []
    for family, names in sorted(families.items()):
        if len({sev[n].value for n in names}) < 2:
            continue
        param = sev[names[0]].param
        clean = robustness[robustness["failure"] == "none"].assign(value=0.0)
        part = robustness[robustness["failure"].isin(names)]
        part = part.assign(value=[sev[n].value for n in part["failure"]])
        rows.append(pd.concat([clean, part]).assign(family=family, param=param))
    if not rows:
        return pd.DataFrame(columns=[*robustness.columns, "value", "family", "param"])
    out = pd.concat(rows, ignore_index=True)
    return out.sort_values(
        ["family", "task", "method", "policy", "value"],
        kind="stable",
        ignore_index=True,
        key=order_key,
    )


def extra_table(section: Section) -> pd.DataFrame:
    """``fffb eval``'s evaluations of trained policies: per task, method, policy and failure,
    the runs evaluated, the mean over runs of each run's mean score, its standard deviation over
    runs, and the episodes per run."""
    cols = [*_KEY, "policy", "failure", "sweep", "severity", "runs", "episodes_per_run",
            "mean_score", "sd_over_runs"]  # fmt: skip
    extra = section.evals_extra
    if extra.empty:
        return pd.DataFrame(columns=cols)
    per_run = (
        extra.groupby([*_KEY, "policy", "failure", "sweep", "severity", "run_id"], sort=False,
                      dropna=False)["score"].agg(["mean", "size"]).reset_index()
    )  # fmt: skip
    names = [*_KEY, "policy", "failure", "sweep", "severity"]
    rows = []
    for key, g in per_run.groupby(names, sort=False, dropna=False):
        means = g["mean"]
        rows.append(
            {
                **dict(zip(names, key, strict=True)),
                "runs": len(g),
                "episodes_per_run": int(g["size"].median()),
                "mean_score": float(means.mean()),
                "sd_over_runs": float(means.std(ddof=1)) if len(g) > 1 else np.nan,
            }
        )
    return pd.DataFrame(rows, columns=cols)
