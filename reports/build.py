"""Assemble a report from a results store and write it: ``report.md``, ``report.html``,
``figures/*.png``, ``tables/*.csv``.

* ``build`` - write the report of a results path into a directory; returns a :class:`Report`
* ``cli_main`` - the body of ``fffb report RESULTS_DIR [--out DIR]`` (an exit code)
"""

from __future__ import annotations

import json
import re
import sys
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from protocols import store
from reports import _rliable, claims, figures, tables
from reports.data import Section, find_sections, load_section
from reports.render import Code, Heading, Image, Table, Text, fmt, html, markdown

__all__ = ["Report", "ablation_display", "build", "cli_main"]

FIGURES, TABLES = "figures", "tables"


@dataclass
class Report:
    out_dir: Path
    sections: list[Section]
    #: section name -> its claims table
    claims: dict[str, pd.DataFrame] = field(default_factory=dict)

    @property
    def markdown(self) -> Path:
        return self.out_dir / "report.md"

    @property
    def html(self) -> Path:
        return self.out_dir / "report.html"

    def not_reproduced(self) -> int:
        return sum(int((c["verdict"] != claims.REPRODUCED).sum()) for c in self.claims.values())


def _slug(*parts: str) -> str:
    return "-".join(re.sub(r"[^A-Za-z0-9._-]+", "_", str(p)) for p in parts)


class _Writer:
    """Collects blocks; writes each table as CSV and each figure as PNG on the way."""

    def __init__(self, out_dir: Path, prefix: str):
        self.out_dir, self.prefix, self.blocks = out_dir, prefix, []

    def add(self, *blocks) -> None:
        self.blocks.extend(blocks)

    def table(
        self,
        frame: pd.DataFrame,
        name: str,
        caption: str = "",
        display: pd.DataFrame | None = None,
        **formats: str,
    ) -> None:
        """Write ``frame`` as CSV; show ``display`` (default ``frame``) in the report."""
        path = self.out_dir / TABLES / f"{_slug(self.prefix, name)}.csv"
        path.parent.mkdir(parents=True, exist_ok=True)
        frame.to_csv(path, index=False, lineterminator="\n")
        self.add(
            Table(
                frame if display is None else display,
                caption=f"{caption} ({TABLES}/{path.name})".strip(),
                formats=formats,
            )
        )

    def figure(self, fig, name: str, caption: str) -> None:
        if fig is None:
            return
        rel = Path(FIGURES) / f"{_slug(self.prefix, name)}.png"
        figures.save(fig, self.out_dir / rel)
        self.add(Image(rel, caption))


def _runs_status(w: _Writer, s: Section) -> None:
    runs = s.runs
    counts = Counter(runs["status"]) if len(runs) else Counter()
    diverged = int((runs["diverged"] & (runs["status"] == "done")).sum()) if len(runs) else 0
    planned = ""
    proto = (s.protocol or {}).get("protocol") or {}
    if proto:
        seeds = proto.get("seeds", 1)
        n = (
            (len(seeds) if isinstance(seeds, list) else int(seeds))
            * len(proto.get("tasks", []))
            * len(proto.get("methods", []))
        )
        planned = f" of {n} planned"
    w.add(
        Heading("Runs", 3),
        Text(
            f"**{len(runs)} runs{planned}: {counts['done']} done, {counts['incomplete']} "
            f"incomplete, {counts['failed']} failed** ({diverged} of the done runs diverged). "
            "Only done runs enter the tables and figures below; the runs not done yet are "
            "drawn as far as they have saved (every checkpoint, and where an interruption "
            "stopped them)."
        ),
    )
    w.table(tables.status_table(s), "status")
    w.figure(figures.unfinished(s), f"{s.name}-unfinished",
             "score per training episode of each run not done yet, as saved so far.")  # fmt: skip
    for _, run in runs[runs["status"] != "done"].iterrows() if len(runs) else []:
        detail = f"{run['episodes_done']} of {run.get('episodes', '?')} episodes recorded"
        err = Path(run["path"]) / store.ERROR
        if err.exists():
            detail += ": " + json.loads(err.read_text()).get("error", "")
        w.add(
            Text(
                f"- {run['status']}: {run['task']} / {run['method']} seed {run['seed']} "
                f"(run {run['run_id']}), {detail}"
            )
        )
    for note in s.notes:
        w.add(Text(f"Note: {note}"))


def _claims(w: _Writer, s: Section) -> pd.DataFrame:
    table = claims.claims_table(s)
    w.add(Heading("The paper's claims", 3))
    if not len(table):
        w.add(Text("The protocol states no claims ([[expect]] blocks)."))
        return table
    c = Counter(table["verdict"])
    w.add(
        Text(
            f"**{c[claims.REPRODUCED]} reproduced, {c[claims.NOT_REPRODUCED]} not reproduced, "
            f"{c[claims.NOT_EVALUABLE]} not evaluable** of {len(table)} claims."
        )
    )
    w.table(table, "claims", "measured on this store beside the paper's value")
    return table


def _split(w: _Writer, s: Section) -> None:
    w.add(Heading("Success / failure split (Fig. 5)", 3))
    split = tables.split_table(s)
    w.table(split, "split", "done runs split by the task's success rule")
    if split["obvious_failures"].notna().any():
        w.add(
            Text(
                "Two readings of success: the strict rule (the primary claim) and, where the "
                "task's rule has one, a second one, *not an obvious failure* (rule column: its "
                "bound and where it comes from). Runs between the two bounds are neither "
                "successes nor obvious failures."
            )
        )
    for _, row in split.iterrows():
        has_w = (
            "w" in s.episodes
            and s.episodes.loc[
                s.episodes["run_id"].isin(s.done.loc[s.done["method"] == row["method"], "run_id"]),
                "w",
            ]
            .notna()
            .any()
        )
        what = "score and mixture ratio w" if has_w else "score"
        w.figure(
            figures.learning(s, row["task"], row["method"]),
            f"{row['task']}-{row['method']}-learning",
            f"{row['task']} / {row['method']}: {what} per training episode; successful "
            f"({row['successes']}) and unsuccessful ({row['unsuccessful']}: missed the success "
            f"rule) runs drawn separately: each run a thin line, their mean a thick one, and, "
            f"for groups of {figures.MIN_BAND_RUNS}+ runs, a 95% percentile-bootstrap band of "
            "the mean.",
        )
    w.add(Heading("Decomposition of w into d, H_FB, H_FF (Fig. 6)", 3))
    drawn = 0
    for _, row in split.iterrows():
        fig = figures.decomposition(s, row["task"], row["method"])
        drawn += fig is not None
        w.figure(
            fig,
            f"{row['task']}-{row['method']}-decomposition",
            f"{row['task']} / {row['method']}: distance d and entropies H_FB, H_FF per "
            "episode, split as above.",
        )
    if not drawn:
        w.add(Text("No run records d, H_fb or H_ff."))
    for _, row in split.iterrows():
        task, method = row["task"], row["method"]
        w.figure(
            figures.diagnostics(s, task, method),
            f"{task}-{method}-diagnostics",
            f"{task} / {method}: the method's per-episode diagnostics, split as above: the share "
            "of steps with c(delta) > 0, V's bias against the discounted return, the heads' "
            "scales, and the gradient norms of eq. 32's terms (policy gradient |c| |grad ln pi| "
            "on FB and FF, the regularizer's on FF, the eta path's on FB; sampled every 20th "
            "update).",
        )
        w.figure(
            figures.collapses(s, task, method),
            f"{task}-{method}-collapses",
            f"{task} / {method}: each run that reached the threshold (trailing 10-episode mean) "
            "and then fell below half of it, around that collapse: one line per run, episode 0 "
            "the one that completes it.",
        )


def _ablation(w: _Writer, s: Section, reps: int, seed: int) -> None:
    w.add(
        Heading("Ablation", 3),
        Text(
            f"Final-window score: IQM over runs with a 95% stratified-bootstrap interval (rliable, "
            f"{reps} replications, seed {seed}). episodes_to_threshold: median episodes trained "
            "until the rolling success-window mean first reached the threshold, over the runs "
            "that did; never: runs that did not. poi_vs_fffb: rliable's probability of "
            "improvement of the method's final scores over fffb's, with its interval. Rates: "
            "95% Wilson intervals; 'not an obvious failure' is the success rule's second "
            "reading, where the task's rule has one (see the split above)."
        ),
    )
    table = tables.ablation_table(s, reps=reps, seed=seed)
    w.table(
        table,
        "ablation",
        "the CSV has the interval bounds as columns",
        display=ablation_display(table),
    )
    for task in sorted(table["task"].unique()):
        w.figure(
            figures.ablation(table, task),
            f"{task}-ablation",
            f"{task}: final-window score IQM per method with 95% bootstrap CI.",
        )


def _sensitivity(w: _Writer, s: Section) -> None:
    """The sensitivity study's tables and figures (``reports.sensitivity``), for a protocol that
    imports its variants (``protocols.sensitivity``)."""
    if "protocols.sensitivity" not in (s.protocol or {}).get("imports", ()) or s.done.empty:
        return
    from reports import sensitivity

    w.add(
        Heading("Sensitivity study", 3),
        Text(
            f"The study's pre-declared metrics (reports.sensitivity; docs/fidelity.md). Stage 1: "
            f"a run is FF-dominant when its mean w over episodes {sensitivity.WINDOW[0]}-"
            f"{sensitivity.WINDOW[1]} is below 0.5. Stage 2 (runs of at least "
            f"{sensitivity.LONG} episodes): success (both readings), reaching the threshold "
            "(trailing 10-episode mean), late collapses (after reaching, that mean below half "
            "the threshold), final w."
        ),
    )
    done = s.done
    episodes = s.episodes[s.episodes["run_id"].isin(done["run_id"])]
    early, long = sensitivity.tables_of(done, episodes, sensitivity.method_order(done, s.protocol))
    w.table(early, "sensitivity-stage-1", display=sensitivity.display(early))
    w.figure(sensitivity.figure(early), "sensitivity-stage-1",
             "Stage 1: FF-dominant share and mean score per variant.")  # fmt: skip
    if len(long):
        w.table(long, "sensitivity-stage-2", display=sensitivity.long_display(long))
        w.figure(sensitivity.long_figure(long), "sensitivity-stage-2",
                 "Stage 2: success (both readings) and final w per variant.")  # fmt: skip


def _interval(point, lo, hi) -> str:
    return "-" if pd.isna(point) else f"{fmt(point)} [{fmt(lo)}, {fmt(hi)}]"


#: below this many runs a bootstrap interval over runs is (nearly) their range: said beside it
FEW_RUNS = 5
FEW_RUNS_NOTE = "< 5 runs: the interval is about the runs' range"


def ablation_display(t: pd.DataFrame) -> pd.DataFrame:
    """The ablation table (:func:`reports.tables.ablation_table`) as the strings shown."""
    return pd.DataFrame(
        {
            "task": t["task"],
            "method": t["method"],
            "done": t["done"],
            "successes": t["successes"],
            "success rate [95% CI]": [
                _rate(*r)
                for r in zip(t["success_rate"], t["success_low"], t["success_high"], strict=True)
            ],
            "not an obvious failure [95% CI]": [
                _rate(*r)
                for r in zip(
                    t["not_obvious_failure_rate"],
                    t["not_obvious_failure_low"],
                    t["not_obvious_failure_high"],
                    strict=True,
                )
            ],
            "final score IQM [95% CI]": [
                _interval(*r) + (f" ({FEW_RUNS_NOTE})" if n < FEW_RUNS else "")
                for *r, n in zip(
                    t["final_score_iqm"],
                    t["final_score_low"],
                    t["final_score_high"],
                    t["done"],
                    strict=True,
                )
            ],
            "episodes to threshold (median)": [
                "-" if pd.isna(x) else f"{x:.0f}" for x in t["episodes_to_threshold"]
            ],
            "never reached": t["never"],
            "P(improvement over fffb) [95% CI]": [
                _interval(*r)
                for r in zip(
                    t["poi_vs_fffb"], t["poi_vs_fffb_low"], t["poi_vs_fffb_high"], strict=True
                )
            ],
        }
    )


def _rate(point, lo, hi) -> str:
    """A proportion with its interval, in percent ("-": not measured)."""
    return "-" if pd.isna(point) else f"{point:.0%} [{lo:.0%}, {hi:.0%}]"


def _change(change: float, sd: float) -> str:
    """A change in score with three significant digits (a -0.001 effect must not read -0.0)
    and its spread over runs."""
    if pd.isna(change):
        return "-"
    spread = "" if pd.isna(sd) else f" ± {sd:.2g}"
    return f"{change:+.3g}{spread} (change)"


def _robustness_display(t: pd.DataFrame) -> pd.DataFrame:
    """One row per task, method and policy; one column per failure (relative score)."""
    if not len(t):
        return t
    rows = []
    for (task, method, policy), g in t.groupby(["task", "method", "policy"], sort=False):
        clean = g.loc[g["failure"] == "none", "clean_score"]
        row = {
            "task": task,
            "method": method,
            "policy": policy,
            "runs": int(g["runs"].max()),
            "clean score": clean.iloc[0] if len(clean) else float("nan"),
        }
        row.update(
            {  # the ratio; where it is undefined (clean score not positive), the change
                f: fmt(r, ".2f") if pd.notna(r) else _change(c, sd)
                for f, r, c, sd in zip(
                    g["failure"], g["relative"], g["change"], g["change_sd"], strict=True
                )
                if f != "none"
            }
        )
        rows.append(row)
    return pd.DataFrame(rows).fillna("-")


def _robustness(w: _Writer, s: Section) -> None:
    w.add(
        Heading("Robustness to sensing failures", 3),
        Text(
            "At each run's final evaluation: the mean score of each policy under each failure and "
            "its mean score without failure on the same evaluation seeds (the same initial states "
            "and failure traces for every policy); relative = their ratio. Where the clean score "
            "is not positive (a cost, e.g. the snake's) a ratio reads backwards: the table shows "
            "the change (score - clean score) instead, with its standard deviation over runs (±). "
            "Baselines have the composed policy only."
        ),
    )
    table = tables.robustness_table(s)
    w.table(
        table,
        "robustness",
        "score / clean score per failure; the CSV has the mean scores",
        display=_robustness_display(table),
    )
    per_run = tables.robustness_runs(s)
    for task in sorted(table["task"].unique()):
        w.figure(
            figures.robustness(per_run, task),
            f"{task}-robustness",
            f"{task}: each run's mean score at its final evaluation (a point) under each failure, "
            "per policy; bars: the mean over runs.",
        )
    sev = tables.severity_table(s, table)
    if len(sev):
        w.table(sev, "severity", "robustness over severity (value 0: no failure)")
        for task in sorted(sev["task"].unique()):
            w.figure(
                figures.severity(sev, task),
                f"{task}-severity",
                f"{task}: robustness curves over failure severity.",
            )
    elif len(table):
        w.add(Text("No failure family is evaluated at two or more severities: no severity curve."))


def resumed_line(specs: list[dict]) -> str | None:
    """A line on the runs resumed from a checkpoint (``spec.json``'s ``resumed`` records: the
    episode and the code, versions and configuration of each later session), or None if none
    was: the provenance above is each run's first session's."""
    records = [(sp, r) for sp in specs for r in sp.get("resumed", [])]
    if not records:
        return None
    runs = len({id(sp) for sp, _ in records})
    episodes = [int(r["episode"]) for _, r in records]
    commits = Counter(str(r.get("git_commit")) for _, r in records)
    keys = ("git_commit", "versions", "python", "platform", "config")
    changed = Counter(
        k for sp, r in records for k in keys if k in sp and k in r and sp[k] != r[k]
    )  # a key the first session did not record (older stores lack config) is not a change
    span = (
        f"{min(episodes)}" if min(episodes) == max(episodes) else f"{min(episodes)}-{max(episodes)}"
    )
    line = (
        f"resumed from a checkpoint: {runs} runs ({len(records)} resumptions, at episode {span}), "
        "under git commit " + "; ".join(f"`{c}` ({n})" for c, n in sorted(commits.items()))
    )
    names = {"git_commit": "git commit", "versions": "package versions", "python": "Python",
             "platform": "platform", "config": "method configuration"}  # fmt: skip
    if changed:
        line += (
            " (**changed from the run's first session: "
            + ", ".join(f"{names[k]} in {n}" for k, n in sorted(changed.items()))
            + "**)"
        )
    grafted = [(sp, r) for sp, r in records if "grafted_from" in r]
    if grafted:
        at = sorted({int(r["episode"]) for _, r in grafted})
        line += (
            f"; {len(grafted)} of the resumptions continued an identically trained run of another "
            f"store (`protocols.graft`, at episode {', '.join(map(str, at))}: the episodes before "
            "are that run's, the evaluations up to there computed from its saved states)"
        )
    return line + "."


def _provenance(w: _Writer, s: Section) -> None:
    w.add(Heading("Provenance", 3))
    p = s.protocol
    if p:
        w.add(
            Text(f"Protocol **{p.get('name')}**, hash `{p.get('hash')}`, from `{p.get('source')}`.")
        )
    else:
        w.add(Text("No protocol.json: a bare store (the tasks' own success rules, no claims)."))
    specs = [s.specs[k] for k in sorted(s.specs)]
    for key, label in (
        ("git_commit", "git commit"),
        ("python", "Python"),
        ("platform", "platform"),
    ):
        seen = Counter(str(sp.get(key)) for sp in specs)
        w.add(
            Text(
                f"{label}: "
                + "; ".join(f"`{v}` ({n} runs)" for v, n in sorted(seen.items()))
                + (" (**differs between runs**)" if len(seen) > 1 else "")
            )
        )
    resumed = resumed_line(specs)
    if resumed:
        w.add(Text(resumed))
    versions: dict[str, Counter] = {}
    for sp in specs:
        for pkg, v in (sp.get("versions") or {}).items():
            versions.setdefault(pkg, Counter())[str(v)] += 1
    w.table(
        pd.DataFrame(
            [
                {"package": k, "versions": "; ".join(f"{v} ({n})" for v, n in sorted(c.items()))}
                for k, c in sorted(versions.items())
            ],
            columns=["package", "versions"],
        ),
        "versions",
        "package versions recorded by the runs (runs per version)",
    )
    seeds = (
        [
            {"task": t, "method": m, "seeds": tables._seeds(g["seed"])}
            for (t, m), g in s.runs.groupby(["task", "method"], sort=False)
        ]
        if len(s.runs)
        else []
    )
    w.table(pd.DataFrame(seeds, columns=["task", "method", "seeds"]), "seeds")
    if p:
        w.add(
            Text("The resolved protocol:"),
            Code(json.dumps(p.get("protocol"), indent=2, sort_keys=True, default=str)),
        )


def _extra(w: _Writer, s: Section) -> None:
    """``fffb eval``'s evaluations of the trained policies (only when a store has them)."""
    table = tables.extra_table(s)
    if not len(table):
        return
    w.add(
        Heading("Trained policies under further failures (fffb eval)", 3),
        Text(
            "Evaluations made after training with `fffb eval`, apart from the protocol's own "
            "(each run's evals-extra.parquet): deterministic episodes of each trained policy, "
            "every policy on the same reset seeds and failure traces. Per run, the mean over its "
            "episodes; here the mean over runs and its standard deviation."
        ),
    )
    w.table(table, "extra-evals", "mean score over runs per policy and failure")
    extra = s.evals_extra
    for (task, method, sweep), g in extra[extra["sweep"] != ""].groupby(
        ["task", "method", "sweep"], sort=False
    ):
        if g["severity"].nunique() < 2:
            continue  # one severity is a point, not a curve: the table has it
        w.figure(
            figures.extra_sweep(extra, task, method, sweep),
            f"{task}-{method}-{sweep.replace(':', '-')}-sweep",
            f"{task} / {method}: score over {sweep} for each trained policy; a thin line per "
            "run, the thick line their mean.",
        )


#: frames per policy in the report's strips, chosen evenly among those taken every
#: ``STRIP_EVERY`` steps (one pass over the episode)
STRIP_FRAMES, STRIP_EVERY = 6, 10


def _watched_run(s: Section) -> pd.Series | None:
    """The run the report watches: the lowest-seed successful done run with a policy.pt, of
    fffb where there is one."""
    done = s.done
    if not len(done) or "path" not in done:
        return None
    has = done[[(Path(p) / store.POLICY).exists() for p in done["path"]]]
    if not len(has):
        return None
    has = has.assign(_fffb=has["method"] != "fffb", _ok=~has["success"].fillna(False).astype(bool))
    return has.sort_values(["_fffb", "_ok", "seed"]).iloc[0]


def _watch(w: _Writer, s: Section) -> None:
    """Frames of one run's trained policies under the protocol's failures (and the snake's head
    path), when the store keeps policies (``policy.pt``)."""
    from protocols import policy, render

    run = _watched_run(s)
    if run is None:
        return
    failures = s.eval_failures() or {"none": []}
    agent, _ = policy.load(run["path"])
    w.add(
        Heading("Watching the trained policies", 3),
        Text(
            f"Run seed {run['seed']} of {run['task']} / {run['method']} "
            f"({'successful' if run['success'] is True else 'unsuccessful'}), its trained policies "
            "acting deterministically from the first evaluation episode's initial state, under "
            f"each failure of the protocol; {STRIP_FRAMES} frames spread over each episode, a red "
            "border while the failure is active. `fffb render` writes the whole episode."
        ),
    )
    errors = set()
    for name, spec in failures.items():
        strips, rollouts = {}, {}
        for mode in [m for m in ("composed", "fb", "ff") if m in agent.modes]:
            r = render.rollout(run["path"], mode, spec, agent=agent, every=STRIP_EVERY, name=name)
            keep = np.unique(np.linspace(0, len(r.frames) - 1, STRIP_FRAMES).round().astype(int))
            r.frames = [r.frames[i] for i in keep] if r.frames else []
            r.frame_steps = [r.frame_steps[i] for i in keep] if r.frame_steps else []
            if r.frames:
                strips[f"{mode}: score {r.score:.1f}"] = render.strip(r)
            if r.render_error:
                errors.add(r.render_error)
            rollouts[mode] = r
        if strips:
            title = f"{run['task']} / {run['method']} seed {run['seed']}: failure {name}"
            w.figure(
                figures.frame_strips(strips, title),
                f"{run['task']}-{run['method']}-watch-{name}",
                f"the trained policies under failure {name}",
            )
        if rollouts and all(r.head_xy for r in rollouts.values()):
            region = next((tuple(layer["region"][1:]) for layer in spec
                           if layer.get("region")), None)  # fmt: skip
            title = f"{run['task']} seed {run['seed']}: the head's path under {name}"
            w.figure(
                figures.snake_paths(rollouts, region, title),
                f"{run['task']}-{run['method']}-paths-{name}",
                f"left: the true head path of each policy under {name} (score in brackets), the "
                "band where the marker is occluded shaded; right: the joints' mean stiffness (the "
                "actuators' state, after their lag), the failure's active steps shaded.",
            )
            if region is not None and all(r.stiffness for r in rollouts.values()):
                w.figure(
                    figures.snake_joint_stiffness(
                        rollouts,
                        f"{run['task']} seed {run['seed']}: each joint's stiffness under {name}",
                    ),
                    f"{run['task']}-{run['method']}-stiffness-{name}",
                    f"each joint's stiffness under {name} (the paper's Fig. 9), per policy; the "
                    "steps where the marker reads wrong shaded in the policy's colour.",
                )
    if errors:
        w.add(
            Text(
                f"No frames: the {run['task']} env could not render ({'; '.join(sorted(errors))})."
            )
        )


def _section(out_dir: Path, s: Section, reps: int, seed: int, many: bool):
    w = _Writer(out_dir, s.name)
    w.add(Heading(f"Protocol {s.name}" if many or s.protocol else f"Results {s.name}", 2))
    desc = ((s.protocol or {}).get("protocol") or {}).get("description")
    if desc:
        w.add(Text(desc))
    _runs_status(w, s)
    claim_table = _claims(w, s)
    _split(w, s)
    _ablation(w, s, reps, seed)
    _sensitivity(w, s)
    _robustness(w, s)
    _extra(w, s)
    _watch(w, s)
    w.add(Heading("Runs, one by one", 3))
    w.table(tables.runs_table(s), "runs")
    _provenance(w, s)
    return w.blocks, claim_table


def build(
    results_dir: Path, out_dir: Path, *, reps: int = _rliable.DEFAULT_REPS, seed: int = 0
) -> Report:
    """Write the report of ``results_dir`` (a protocol directory, or a root holding several:
    one section each) into ``out_dir``. Raises FileNotFoundError when there is nothing to
    report."""
    results_dir, out_dir = Path(results_dir), Path(out_dir)
    paths = find_sections(results_dir)
    if not paths:
        raise FileNotFoundError(f"{results_dir}: no protocol.json and no runs below it")
    sections = [load_section(p) for p in paths]
    report = Report(out_dir=out_dir, sections=sections)
    blocks: list = [
        Heading("fffb-bench report", 1),
        Text(
            f"Results: `{results_dir.as_posix()}` ({len(sections)} "
            f"section{'s' if len(sections) != 1 else ''}: {', '.join(s.name for s in sections)}). "
            "Generated from the results store alone by `fffb report`."
        ),
    ]
    for s in sections:
        section_blocks, report.claims[s.name] = _section(out_dir, s, reps, seed, len(sections) > 1)
        blocks += section_blocks
    out_dir.mkdir(parents=True, exist_ok=True)
    report.markdown.write_text(markdown(blocks))
    report.html.write_text(html(blocks, out_dir, "fffb-bench report"))
    return report


def cli_main(
    results_dir: str | Path,
    out_dir: str | Path | None = None,
    *,
    reps: int = _rliable.DEFAULT_REPS,
    seed: int = 0,
    check: bool = False,
) -> int:
    """``fffb report RESULTS_DIR [--out DIR]``: write the report (default ``RESULTS_DIR/report``)
    and print where. Returns 0; 2 when ``RESULTS_DIR`` holds no results; with ``check``, 1 when a
    claim is not reproduced or not evaluable."""
    results_dir = Path(results_dir)
    if not results_dir.is_dir():
        print(f"fffb report: error: no such results directory: {results_dir}", file=sys.stderr)
        return 2
    out = Path(out_dir) if out_dir is not None else results_dir / "report"
    try:
        report = build(results_dir, out, reps=reps, seed=seed)
    except FileNotFoundError as err:
        print(f"fffb report: error: {err}", file=sys.stderr)
        return 2
    for s in report.sections:
        c = Counter(s.runs["status"]) if len(s.runs) else Counter()
        v = Counter(report.claims[s.name]["verdict"])
        print(
            f"{s.name}: {len(s.runs)} runs ({c['done']} done, {c['incomplete']} incomplete, "
            f"{c['failed']} failed); claims: {v[claims.REPRODUCED]} reproduced, "
            f"{v[claims.NOT_REPRODUCED]} not reproduced, {v[claims.NOT_EVALUABLE]} not "
            "evaluable"
        )
    print(f"wrote {report.markdown} and {report.html}")
    return 1 if check and report.not_reproduced() else 0
