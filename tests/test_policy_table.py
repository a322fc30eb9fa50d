"""reports.policies: per-run means, Student-t intervals over runs, paired changes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from reports import policies
from reports.data import Section


def _section(extra: pd.DataFrame) -> Section:
    empty = pd.DataFrame()
    return Section(name="s", path=Path("."), protocol=None, runs=empty, episodes=empty,
                   evals=empty, rules={}, specs={}, evals_extra=extra)  # fmt: skip


def _rows():
    rows = []
    # two runs, two eval seeds; fb loses 10 (run a) and 20 (run b) under "occ"; ff loses nothing
    for run, base in (("a", -10.0), ("b", -30.0)):
        for seed, jitter in ((0, 0.0), (1, 2.0)):
            for policy, loss in (("fb", {"a": 10.0, "b": 20.0}[run]), ("ff", 0.0)):
                for failure, drop in (("none", 0.0), ("occ", loss)):
                    rows.append({"task": "t", "method": "m", "run_id": run, "eval_seed": seed,
                                 "episode_trained": 10, "policy": policy, "failure": failure,
                                 "sweep": "" if seed else None,  # fffb eval writes ""
                                 "score": base + jitter - drop})  # fmt: skip
    return pd.DataFrame(rows)


def test_means_intervals_and_paired_changes():
    table = policies.policy_table(_section(_rows()))
    fb = table[(table.policy == "fb")].set_index("failure")
    # run means: a -9, b -29 -> mean -19, t interval over 2 runs
    half = stats.t.ppf(0.975, 1) * np.std([-9.0, -29.0], ddof=1) / np.sqrt(2)
    assert fb.loc["none", "mean"] == pytest.approx(-19.0)
    assert fb.loc["none", "high"] - fb.loc["none", "mean"] == pytest.approx(half)
    assert fb.loc["occ", "change"] == pytest.approx(-15.0)  # paired: -10 and -20
    ff = table[(table.policy == "ff")].set_index("failure")
    assert ff.loc["occ", "change"] == 0.0 and ff.loc["occ", "change_low"] == 0.0
    assert (table["runs"] == 2).all() and (table["episodes_per_run"] == 2).all()
    text = policies.markdown(table)
    assert text.splitlines()[0] == (
        "| policy | runs | none [95% CI] | occ [95% CI] | change [95% CI] |"
    )
    assert "| fb | 2 | -19.0 [" in text and "-15.0 [" in text


def test_sweeps_are_left_out_and_bad_source_is_refused():
    rows = _rows()
    sweep = rows.assign(sweep="delay", failure="delay:steps=1")
    table = policies.policy_table(_section(pd.concat([rows, sweep])))
    assert set(table["failure"]) == {"none", "occ"}
    with pytest.raises(ValueError, match="'extra' or 'protocol'"):
        policies.policy_table(_section(rows), source="other")
