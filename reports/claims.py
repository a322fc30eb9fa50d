"""The paper's claims (a protocol's ``[[expect]]`` blocks), measured on the results store.

* ``METRICS`` - claim metric name -> the function that measures it (the vocabulary is listed in
  the ``reports`` package docstring)
* ``NotEvaluable`` - raised by a metric when the store lacks what it needs (the reason is shown)
* ``measure`` - the value of one claim's metric
* ``verdict`` - "reproduced" / "not reproduced" for a value against ``at_least`` / ``at_most`` /
  ``between`` (all given bounds must hold)
* ``claims_table`` - every claim of a section with its measured value and verdict

A claim selects runs with ``task`` (default: the section's only task) and ``method`` (default:
``fffb`` if present, else the only method), and evaluations with ``policy`` (default
``composed``), ``failure`` and ``relative_to``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pandas as pd

from reports import _rliable, metrics
from reports.data import Section, curves
from reports.tables import final_evals, paired

__all__ = [
    "METRICS",
    "NotEvaluable",
    "caveat",
    "claims_table",
    "describe_bounds",
    "measure",
    "verdict",
]

REPRODUCED, NOT_REPRODUCED, NOT_EVALUABLE = "reproduced", "not reproduced", "not evaluable"


class NotEvaluable(Exception):
    """The claim cannot be measured on this store; the message says why."""


def _pick(claim: dict[str, Any], key: str, present: list[str], default: str | None) -> str:
    if claim.get(key) is not None:
        if claim[key] not in present:
            raise NotEvaluable(
                f"no finished runs of {key} {claim[key]!r} (present: "
                f"{', '.join(present) or 'none'})"
            )
        return claim[key]
    if default in present:
        return default
    if len(present) == 1:
        return present[0]
    raise NotEvaluable(
        f"the claim names no {key} and the store has {len(present)}: {', '.join(present) or 'none'}"
    )


def _runs(section: Section, claim: dict[str, Any]) -> pd.DataFrame:
    done = section.done
    if len(done):
        done = done[done["success"].notna()]
    if not len(done):
        raise NotEvaluable("no finished runs (with a success rule) in the store")
    task = _pick(claim, "task", sorted(done["task"].unique()), None)
    done = done[done["task"] == task]
    method = _pick(claim, "method", sorted(done["method"].unique()), "fffb")
    return done[done["method"] == method]


def _successes(section: Section, claim: dict[str, Any]) -> pd.DataFrame:
    runs = _runs(section, claim)
    return runs[runs["success"].astype(bool)]


def _need(value: float, what: str) -> float:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        raise NotEvaluable(what)
    return float(value)


def _w_curves(section: Section, runs: pd.DataFrame, who: str) -> np.ndarray:
    if not len(runs):
        raise NotEvaluable(f"no {who} runs")
    mat = curves(section.episodes, list(runs["run_id"]), "w")
    if np.isnan(mat).all():
        raise NotEvaluable(
            f"the {who} runs of {runs['method'].iloc[0]!r} record no mixture ratio w (a baseline?)"
        )
    return mat


def _final_w(section: Section, claim: dict[str, Any], success: bool) -> float:
    runs = _runs(section, claim)
    runs = runs[runs["success"].astype(bool) == success]
    who = "successful" if success else "unsuccessful"
    _w_curves(section, runs, who)
    return _need(runs["final_w"].mean(), f"no w recorded in the {who} runs")


def _peak_w(section: Section, claim: dict[str, Any]) -> float:
    runs = _successes(section, claim)
    return _need(
        metrics.peak_of_mean(_w_curves(section, runs, "successful")),
        "no w recorded in the successful runs",
    )


def _final_score(section: Section, claim: dict[str, Any]) -> float:
    scores = _runs(section, claim)["final_score"].to_numpy(float).reshape(-1, 1)
    return _need(_rliable.iqm(scores), "no final scores")


def _poi(section: Section, claim: dict[str, Any]) -> float:
    runs = _runs(section, claim)
    ref_claim = {**claim, "method": claim.get("relative_to") or "fffb"}
    ref = _runs(section, ref_claim)
    if ref_claim["method"] == runs["method"].iloc[0]:
        raise NotEvaluable("method and relative_to are the same method")
    return _rliable.probability_of_improvement(
        runs["final_score"].to_numpy(float).reshape(-1, 1),
        ref["final_score"].to_numpy(float).reshape(-1, 1),
    )


def _pairs(section: Section, claim: dict[str, Any], policy: str) -> pd.DataFrame:
    runs = _runs(section, claim)
    if "failure" not in claim:
        raise NotEvaluable("the claim names no failure")
    final = final_evals(section.evals)
    if final.empty:
        raise NotEvaluable("the store has no evaluations")
    final = final[final["run_id"].isin(runs["run_id"])]
    pr = paired(final, policy, claim["failure"], claim.get("relative_to") or "none")
    if pr.empty:
        raise NotEvaluable(
            f"no paired evaluations of policy {policy!r} under "
            f"{claim['failure']!r} and {claim.get('relative_to') or 'none'!r}"
        )
    return pr


def _robustness(section: Section, claim: dict[str, Any], policy: str | None = None) -> float:
    pr = _pairs(section, claim, policy or claim.get("policy") or "composed")
    return _need(
        metrics.relative_score(pr["score"], pr["ref"]),
        "the clean score is not positive, so a ratio is meaningless: use the *_change metrics",
    )


def _change(section: Section, claim: dict[str, Any], policy: str | None = None) -> float:
    pr = _pairs(section, claim, policy or claim.get("policy") or "composed")
    return metrics.mean_change(pr["score"], pr["ref"])


def _ff_minus_fb(section: Section, claim: dict[str, Any]) -> float:
    return _robustness(section, claim, "ff") - _robustness(section, claim, "fb")


def _ff_minus_fb_change(section: Section, claim: dict[str, Any]) -> float:
    return _change(section, claim, "ff") - _change(section, claim, "fb")


def _eval_score(section: Section, claim: dict[str, Any]) -> float:
    claim = {"failure": "none", **claim}
    return float(_pairs(section, claim, claim.get("policy") or "composed")["score"].mean())


def _reached(section: Section, claim: dict[str, Any]) -> float:
    reached = _runs(section, claim)["reached_at"].dropna()
    return _need(
        float(reached.median()) if len(reached) else math.nan, "no run reached the threshold"
    )


def _not_obvious_failure_rate(section: Section, claim: dict[str, Any]) -> float:
    judged = _runs(section, claim)["obvious_failure"].dropna()
    if not len(judged):
        raise NotEvaluable("the task's success rule has no second reading (obvious_failure_below)")
    return float((~judged.astype(bool)).mean())


#: the metrics that compare a policy's score under a failure with its reference score, and the
#: policies each compares (None: the claim's ``policy``, by default ``composed``)
_AGAINST_REFERENCE: dict[str, tuple[str, ...] | None] = {
    "robustness": None,
    "change": None,
    "ff_minus_fb_robustness": ("ff", "fb"),
    "ff_minus_fb_change": ("ff", "fb"),
}


def caveat(section: Section, claim: dict[str, Any]) -> str:
    """A note on a measured claim that compares a policy under a failure with its reference score
    (``_AGAINST_REFERENCE``) where that policy fails without the failure too: its mean reference
    score at the final evaluation below the task's obvious-failure bound (the success rule's
    second reading). Such a number compares failures (a policy that falls at once "keeps" all
    of its score); the verdict stands, as the claim was declared, and the note says so."""
    name = claim.get("metric")
    if name not in _AGAINST_REFERENCE:
        return ""
    bounds = [
        rule.obvious_failure_below
        for task in _runs(section, claim)["task"].unique()
        if (rule := section.rules.get(task)) is not None and rule.obvious_failure_below is not None
    ]
    if not bounds:
        return ""
    reference = claim.get("relative_to") or "none"
    notes = []
    for policy in _AGAINST_REFERENCE[name] or (claim.get("policy") or "composed",):
        score = float(_pairs(section, claim, policy)["ref"].mean())
        if score < min(bounds):
            notes.append(
                f"policy {policy}'s score under {reference!r} ({score:.1f}) is below the task's "
                f"obvious-failure bound ({min(bounds):g}): it fails without the failure too, so "
                "this compares failures"
            )
    return "; ".join(notes)


METRICS: dict[str, Callable[[Section, dict[str, Any]], float]] = {
    "runs_done": lambda s, c: float(len(_runs(s, c))),
    "successes": lambda s, c: float(len(_successes(s, c))),
    "unsuccessful": lambda s, c: float(len(_runs(s, c)) - len(_successes(s, c))),
    "success_rate": lambda s, c: float(_runs(s, c)["success"].astype(bool).mean()),
    "not_obvious_failure_rate": _not_obvious_failure_rate,
    "final_w": lambda s, c: _final_w(s, c, True),
    "final_w_unsuccessful": lambda s, c: _final_w(s, c, False),
    "peak_w": _peak_w,
    "final_score": _final_score,
    "episodes_to_threshold": _reached,
    "probability_of_improvement": _poi,
    "eval_score": _eval_score,
    "robustness": _robustness,
    "ff_minus_fb_robustness": _ff_minus_fb,
    "change": _change,
    "ff_minus_fb_change": _ff_minus_fb_change,
}


def measure(section: Section, claim: dict[str, Any]) -> float:
    """The claim's metric on ``section``; raises :class:`NotEvaluable` with the reason."""
    name = claim.get("metric")
    if name not in METRICS:
        raise NotEvaluable(f"unknown metric {name!r}; known: {', '.join(sorted(METRICS))}")
    return METRICS[name](section, claim)


def verdict(value: float, claim: dict[str, Any]) -> str:
    """Whether ``value`` meets every bound the claim gives."""
    ok = True
    if "at_least" in claim:
        ok &= value >= claim["at_least"]
    if "at_most" in claim:
        ok &= value <= claim["at_most"]
    if "between" in claim:
        lo, hi = claim["between"]
        ok &= lo <= value <= hi
    return REPRODUCED if ok else NOT_REPRODUCED


def describe_bounds(claim: dict[str, Any]) -> str:
    parts = []
    if "at_least" in claim:
        parts.append(f">= {claim['at_least']:g}")
    if "at_most" in claim:
        parts.append(f"<= {claim['at_most']:g}")
    if "between" in claim:
        lo, hi = claim["between"]
        parts.append(f"in [{lo:g}, {hi:g}]")
    return " and ".join(parts)


def _scope(claim: dict[str, Any]) -> str:
    keys = ("task", "method", "policy", "failure", "relative_to")
    return ", ".join(f"{k}={claim[k]}" for k in keys if claim.get(k) is not None)


def claims_table(section: Section) -> pd.DataFrame:
    """One row per claim: ``metric, scope, description, paper, expected, measured, verdict,
    reason`` (why it is not evaluable, or a measured claim's :func:`caveat`)."""
    rows = []
    for claim in section.expect:
        row = {
            "metric": claim.get("metric"),
            "scope": _scope(claim),
            "description": claim.get("description", ""),
            "paper": claim.get("paper", ""),
            "expected": describe_bounds(claim),
            "measured": np.nan,
            "verdict": NOT_EVALUABLE,
            "reason": "",
        }
        try:
            row["measured"] = measure(section, claim)
            row["verdict"] = verdict(row["measured"], claim)
            row["reason"] = caveat(section, claim)
        except NotEvaluable as err:
            row["reason"] = str(err)
        rows.append(row)
    return pd.DataFrame(
        rows,
        columns=[
            "metric",
            "scope",
            "description",
            "paper",
            "expected",
            "measured",
            "verdict",
            "reason",
        ],
    )
