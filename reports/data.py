"""The results store, read for a report: one :class:`Section` per protocol directory.

* ``find_sections`` - the protocol directories of a results path
* ``load_section`` - a protocol directory as a :class:`Section` (runs with their success split)
* ``curves`` - one column of the training episodes as a curve matrix (``reports.metrics``)

A results path is a protocol directory (it holds ``protocol.json``), a root holding several
(each is one section of the report), or a directory of runs without ``protocol.json`` (e.g. the
output of ``fffb train``): one section with the tasks' own success rules and no claims.

Only finished runs (``done``) enter the success split, the curves and the tables; incomplete and
failed runs are counted and listed. Reports read the store only: nothing here runs an agent.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

import tasks
from protocols import store
from reports import metrics

__all__ = ["PROTOCOL", "Section", "curves", "find_sections", "load_section", "order_key"]

PROTOCOL = store.PROTOCOL


@dataclass
class Section:
    """One protocol's results, ready for the tables."""

    name: str
    path: Path
    #: ``protocol.json`` (``{"name", "hash", "source", "protocol"}``), None for a bare store
    protocol: dict[str, Any] | None
    #: one row per run: ``run_id, status, task, method, seed, ...`` and, for done runs,
    #: ``episodes_done, success, obvious_failure`` (NA: no second reading), ``final_score,
    #: final_w, reached_at`` (episodes trained when the success window first reached the
    #: threshold; NaN: never), ``diverged``
    runs: pd.DataFrame
    #: training episodes of done runs (``protocols.store.load`` columns)
    episodes: pd.DataFrame
    #: evaluation episodes of done runs
    evals: pd.DataFrame
    #: task -> its success rule with the protocol's overrides applied (None: unknown task)
    rules: dict[str, tasks.SuccessRule | None]
    #: run id -> the run's ``spec.json``
    specs: dict[str, dict[str, Any]] = field(repr=False)
    #: notes for the reader (unknown tasks, missing files)
    notes: list[str] = field(default_factory=list)
    #: training episodes saved so far by runs not done (at their last checkpoint), for the
    #: report's progress figure only
    unfinished: pd.DataFrame = field(default_factory=pd.DataFrame, repr=False)
    #: evaluations of done runs' trained policies after training (``fffb eval``), never mixed
    #: into ``evals``
    evals_extra: pd.DataFrame = field(default_factory=pd.DataFrame, repr=False)

    @property
    def done(self) -> pd.DataFrame:
        return self.runs[self.runs["status"] == "done"] if len(self.runs) else self.runs

    @property
    def expect(self) -> list[dict[str, Any]]:
        return list(((self.protocol or {}).get("protocol") or {}).get("expect", []))

    def eval_failures(self) -> dict[str, list[dict[str, Any]]]:
        """Evaluation failure name -> normalized spec (layers), from the runs' specs."""
        out: dict[str, list[dict[str, Any]]] = {}
        for spec in self.specs.values():
            for entry in ((spec.get("run") or {}).get("eval") or {}).get("failures", []):
                out.setdefault(entry["name"], entry.get("spec", []))
        return out


def find_sections(results_dir: Path) -> list[Path]:
    """Protocol directories of ``results_dir``, sorted; ``[results_dir]`` for a bare store."""
    root = Path(results_dir)
    if (root / PROTOCOL).exists():
        return [root]
    found = sorted(p.parent for p in root.glob(f"*/{PROTOCOL}"))
    if found:
        return found
    return [root] if any(store.iter_runs(root)) else []


def order_key(column: pd.Series) -> pd.Series:
    """A ``sort_values`` key: the method ``fffb`` first, then the others by name."""
    if column.name != "method":
        return column
    return column.map(lambda m: ("0" if m == "fffb" else "1") + str(m))


def _rule(task: str, overrides: dict[str, Any]) -> tasks.SuccessRule | None:
    try:
        rule = tasks.get(task).success
        if overrides:
            given = ", ".join(f"{k}={v}" for k, v in sorted(overrides.items()))
            source = f"{rule.source}; " if rule.source else ""
            rule = rule.replace(**overrides, source=f"{source}protocol [success] {given}")
        return rule
    except (tasks.UnknownTaskError, KeyError, TypeError, ValueError):
        return None


def curves(episodes: pd.DataFrame, run_ids: list[str], column: str) -> np.ndarray:
    """``(len(run_ids), max episodes)`` curve matrix of ``column`` (NaN-padded; a run without
    the column is all NaN)."""
    if not run_ids or episodes.empty or column not in episodes:
        return np.full((len(run_ids), 0 if episodes.empty else 1), np.nan)
    rows = episodes[episodes["run_id"].isin(run_ids)]
    length = int(rows["episode"].max()) + 1 if len(rows) else 0
    out = np.full((len(run_ids), length), np.nan)
    index = {rid: i for i, rid in enumerate(run_ids)}
    for rid, r in rows.groupby("run_id", sort=False):
        out[index[rid], r["episode"].to_numpy(int)] = r[column].to_numpy(float)
    return out


def _split(
    runs: pd.DataFrame, episodes: pd.DataFrame, rules: dict[str, tasks.SuccessRule | None]
) -> pd.DataFrame:
    extra = {
        k: []
        for k in (
            "episodes_done",
            "success",
            "obvious_failure",
            "final_score",
            "final_w",
            "reached_at",
            "diverged",
        )
    }
    by_run = dict(tuple(episodes.groupby("run_id", sort=False))) if not episodes.empty else {}
    for _, run in runs.iterrows():
        rule = rules.get(run["task"])
        rows = by_run.get(run["run_id"], episodes.iloc[:0])
        rows = rows.sort_values("episode")
        scores = rows["score"].to_numpy(float) if len(rows) else np.array([])
        done = run["status"] == "done" and rule is not None and scores.size > 0
        extra["episodes_done"].append(int(scores.size))
        extra["success"].append(bool(rule(scores)) if done else pd.NA)
        obvious = rule.obvious_failure(scores) if done else None
        extra["obvious_failure"].append(pd.NA if obvious is None else obvious)
        extra["final_score"].append(rule.final_score(scores) if done else np.nan)
        w = rows["w"].to_numpy(float) if done and "w" in rows else np.array([])
        extra["final_w"].append(metrics.tail_mean(w, rule.window) if w.size else np.nan)
        reach = metrics.first_reach(scores, rule.threshold, rule.window) if done else None
        extra["reached_at"].append(np.nan if reach is None else float(reach))
        extra["diverged"].append(
            bool(rows["diverged"].astype(bool).any()) if len(rows) and "diverged" in rows else False
        )
    out = runs.assign(**extra)
    out["success"] = out["success"].astype("boolean")
    out["obvious_failure"] = out["obvious_failure"].astype("boolean")
    return out


def load_section(path: Path) -> Section:
    """Read one protocol directory (or bare store) of the results store."""
    path = Path(path)
    protocol = json.loads((path / PROTOCOL).read_text()) if (path / PROTOCOL).exists() else None
    overrides = ((protocol or {}).get("protocol") or {}).get("success", {}) or {}
    results = store.load(path)
    specs = {}
    for run_dir in store.iter_runs(path):
        spec = json.loads((run_dir / store.SPEC).read_text())
        specs[spec.get("run_id", run_dir.name)] = spec
    runs = results.runs
    notes = []
    if runs.empty:
        runs = pd.DataFrame(columns=["run_id", "path", "status", "task", "method", "seed"])
    runs = runs.sort_values(["task", "method", "seed", "run_id"], kind="stable", key=order_key)
    runs = runs.reset_index(drop=True)
    rules = {t: _rule(t, overrides) for t in sorted(runs["task"].dropna().unique())}
    for task, rule in rules.items():
        if rule is None:
            notes.append(
                f"task {task!r} is not in the task registry: no success rule, its runs "
                "are left out of the success split"
            )
    split = _split(runs, results.episodes, rules)  # incomplete runs: episodes so far
    done_ids = set(runs.loc[runs["status"] == "done", "run_id"])
    episodes = results.episodes
    evals = results.evals
    unfinished = pd.DataFrame()
    if not episodes.empty:
        unfinished = episodes[~episodes["run_id"].isin(done_ids)].reset_index(drop=True)
        episodes = episodes[episodes["run_id"].isin(done_ids)].reset_index(drop=True)
    if not evals.empty:
        evals = evals[evals["run_id"].isin(done_ids)].reset_index(drop=True)
    extra = results.evals_extra
    if not extra.empty:
        extra = extra[extra["run_id"].isin(done_ids)].reset_index(drop=True)
    name = (protocol or {}).get("name") or path.name
    return Section(
        name=name,
        path=path,
        protocol=protocol,
        runs=split,
        episodes=episodes,
        evals=evals,
        rules=rules,
        specs=specs,
        notes=notes,
        unfinished=unfinished,
        evals_extra=extra,
    )
