"""The report generator on a synthetic results store with known values.

The store is written by hand with ``protocols.store`` helpers: task ``cartpole-bullet`` (its
success rule overridden by the protocol: window 5, threshold 900), methods ``fffb`` (seeds 0-4;
seeds 1 and 3 fail), ``fffb-sum`` (seeds 0-2, all succeed) and a baseline ``ac`` (no w / d / H
columns, composed policy only), 20 episodes each, evaluated after 10 and 20 episodes.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import reports
import tasks
from protocols import store
from reports import _rliable, claims, figures, metrics, tables
from reports.data import load_section

EPISODES = 20
FAILURES = [
    {"name": "none", "spec": []},
    {"name": "delay-1", "spec": [{"mode": "delay", "steps": 1}]},
    {"name": "delay-3", "spec": [{"mode": "delay", "steps": 3}]},
    {"name": "delay-7", "spec": [{"mode": "delay", "steps": 7}]},
    {
        "name": "occlusion-x",
        "spec": [
            {
                "mode": "occlusion",
                "dims": ["x"],
                "window": None,
                "p": None,
                "burst": None,
                "fill": "constant",
                "value": 0.5,
                "region": None,
            }
        ],
    },
]
#: final-evaluation score of each policy under each failure (clean: 1000)
FINAL = {
    "composed": {"none": 1000, "delay-1": 900, "delay-3": 600, "delay-7": 300, "occlusion-x": 500},
    "fb": {"none": 1000, "delay-1": 800, "delay-3": 400, "delay-7": 100, "occlusion-x": 200},
    "ff": {"none": 1000, "delay-1": 950, "delay-3": 900, "delay-7": 850, "occlusion-x": 900},
}
EXPECT = [
    {"metric": "successes", "paper": "25 of 30", "at_least": 3},
    {"metric": "final_w", "paper": "about 0.7", "between": [0.6, 0.8]},
    {"metric": "peak_w", "paper": "near 1", "at_least": 0.99},
    {
        "metric": "robustness",
        "paper": "FF robust",
        "policy": "ff",
        "failure": "delay-3",
        "at_least": 0.85,
    },
    {
        "metric": "ff_minus_fb_robustness",
        "paper": "FF > FB",
        "failure": "occlusion-x",
        "at_least": 0.5,
    },
    {"metric": "robustness", "paper": "-", "failure": "loss-10", "at_least": 0.5},
    {"metric": "final_w", "paper": "-", "method": "ac", "at_least": 0.5},
]


def _episodes(seed: int, success: bool, with_w: bool) -> list[dict]:
    rng = np.random.default_rng(seed)
    rows = []
    for e in range(EPISODES):
        score = (1000.0 if e >= 8 else 100.0 * e) if success else (50.0 if e >= 8 else 100.0 * e)
        row = {
            "episode": e,
            "steps": int(score),
            "score": score + float(rng.uniform(0, 1)),
            "wall_s": 0.01,
            "diverged": False,
            "loss": 0.1,
        }
        if with_w:
            # successes: w rises to 0.95 at episode 5, settles at 0.7; failures: stays near 1
            row["w"] = (0.95 if e == 5 else 0.7 if e >= 10 else 0.9) if success else 0.98
            row["d"] = 0.1 if success else (0.1 if e < 8 else 2.0)
            row["H_fb"], row["H_ff"] = (0.5, 0.8) if success else (0.5 + e / 20, 3.0)
        rows.append(row)
    return rows


def _evals(seed: int, method: str) -> list[dict]:
    rows = []
    policies = ["composed"] if method == "ac" else ["composed", "fb", "ff"]
    for trained in (10, EPISODES):
        for policy in policies:
            for f in FAILURES:
                for k in range(2):
                    score = FINAL[policy][f["name"]] if trained == EPISODES else 1.0
                    rows.append(
                        {
                            "episode_trained": trained,
                            "policy": policy,
                            "failure": f["name"],
                            "eval_seed": 1000 * seed + k,
                            "score": float(score + k),
                            "steps": 100,
                            "failure_fraction": 0.0 if f["name"] == "none" else 1.0,
                        }
                    )
    return rows


def write_run(
    root: Path,
    method: str,
    seed: int,
    *,
    success: bool = True,
    status: str = "done",
    commit: str = "abc123",
) -> Path:
    run = {
        "task": "cartpole-bullet",
        "method": method,
        "seed": seed,
        "episodes": EPISODES,
        "overrides": {},
        "train_failure": [],
        "max_episode_steps": None,
        "eval": {
            "every": 10,
            "episodes": 2,
            "policies": ["composed", "fb", "ff"],
            "failures": FAILURES,
        },
        "checkpoint_every": 0,
    }
    rid = store.run_id(run)
    run_dir = root / rid
    store.write_json(
        run_dir / store.SPEC,
        {
            "run_id": rid,
            "run": run,
            "versions": {"numpy": "2.4.6", "torch": "2.4.0"},
            "python": "3.11.9",
            "platform": "Linux-test",
            "git_commit": commit,
        },
    )
    rows = _episodes(seed, success, with_w=method != "ac")
    if status == "incomplete":
        rows = rows[:7]
    store.write_parquet(run_dir / store.EPISODES, pd.DataFrame(rows))
    if status != "incomplete":
        store.write_parquet(run_dir / store.EVALS, pd.DataFrame(_evals(seed, method)))
    if status == "done":
        store.mark_done(run_dir)
    if status == "failed":
        store.write_json(run_dir / store.ERROR, {"error": "RuntimeError: boom", "traceback": ""})
    return run_dir


def make_store(root: Path, *, expect=EXPECT, extra: bool = False) -> Path:
    proto = root / "synthetic"
    store.write_json(
        proto / "protocol.json",
        {
            "name": "synthetic",
            "hash": "0123456789ab",
            "source": "protocols/synthetic.toml",
            "protocol": {
                "name": "synthetic",
                "tasks": ["cartpole-bullet"],
                "methods": ["fffb", "fffb-sum", "ac"],
                "seeds": 5,
                "episodes": EPISODES,
                "success": {"window": 5, "threshold": 900},
                "expect": expect,
            },
        },
    )
    for seed in range(5):
        write_run(proto, "fffb", seed, success=seed not in (1, 3))
    for seed in range(3):
        write_run(proto, "fffb-sum", seed)
        write_run(proto, "ac", seed, success=seed != 2)
    if extra:
        write_run(proto, "fffb-sum", 3, status="incomplete")
        write_run(proto, "fffb-sum", 4, status="failed")
    return proto


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("store")
    proto = make_store(root, extra=True)
    out = root / "report"
    report = reports.build(proto, out, reps=200)
    return proto, out, report


# ---- pure functions, on arrays small enough to check by hand ---------------------------------


def test_metrics_by_hand():
    assert metrics.tail_mean(np.array([0.0, 1000, 950, 950]), 3) == pytest.approx(2900 / 3)
    assert metrics.tail_mean(np.array([1.0, 2.0, np.nan]), 5) == 1.5
    assert metrics.first_reach(np.array([0.0, 10, 10, 10]), 10, 2) == 3
    assert metrics.first_reach(np.array([10.0]), 10, 2) is None
    mean, lo, hi, n = metrics.mean_band(np.array([[1.0, 2.0], [3.0, np.nan]]))
    assert mean.tolist() == [2.0, 2.0] and n.tolist() == [2, 1]
    assert lo[0] < 2.0 < hi[0] and np.isnan(lo[1])
    assert metrics.peak_of_mean(np.array([[0.5, 1.0], [0.5, 0.8]])) == pytest.approx(0.9)
    assert metrics.severity([{"mode": "delay", "steps": 7}]).value == 7.0
    assert metrics.severity([{"mode": "delay", "steps": 1}, {"mode": "delay", "steps": 2}]) is None
    assert metrics.name_severity("loss-10").value == pytest.approx(0.1)


def test_iqm_by_hand():
    # rliable's docstring example: [[1, 2], [2, 2], [1, 1], [2, 1]] -> IQM 1.5
    point, lo, hi = _rliable.iqm_intervals(
        {"k": np.array([[1, 2], [2, 2], [1, 1], [2, 1]])}, reps=100
    )["k"]
    assert point == 1.5 and 1.0 <= lo <= point <= hi <= 2.0


# ---- the report on the synthetic store -------------------------------------------------------


def test_split_counts_and_membership(built):
    proto, out, _ = built
    section = load_section(proto)
    split = tables.split_table(section).set_index("method")
    assert split.loc["fffb", ["done", "successes", "unsuccessful"]].tolist() == [5, 3, 2]
    assert split.loc["fffb", "success_seeds"] == "0 2 4"
    assert split.loc["fffb", "unsuccessful_seeds"] == "1 3"
    assert split.loc["fffb-sum", ["done", "successes"]].tolist() == [3, 3]  # 2 not done
    assert split.loc["ac", "unsuccessful_seeds"] == "2"
    assert "mean of last 5 >= 900" in split.loc["fffb", "rule"]
    md = (out / "report.md").read_text()
    assert "figures/synthetic-cartpole-bullet-fffb-learning.png" in md
    assert "successful (3) and unsuccessful (2: missed the success rule)" in md
    assert "Failure (" not in md
    assert (out / "figures/synthetic-cartpole-bullet-fffb-decomposition.png").exists()
    assert not (out / "figures/synthetic-cartpole-bullet-ac-decomposition.png").exists()


def test_the_second_reading_of_success_counts_obvious_failures(built, tmp_path):
    """cart-pole's rule reads a final-window mean below 500 as an obvious failure: the
    synthetic failures (final 50) are; the rates carry Wilson intervals; a protocol can move
    the bound, and the claim metric follows."""
    proto, out, _ = built
    section = load_section(proto)
    split = tables.split_table(section).set_index("method")
    assert split.loc["fffb", "obvious_failures"] == 2
    assert split.loc["fffb", "obvious_failure_seeds"] == "1 3"
    assert "obvious failure: that mean < 500" in split.loc["fffb", "rule"]
    table = tables.ablation_table(section, reps=50).set_index("method")
    row = table.loc["fffb"]
    assert row["not_obvious_failure_rate"] == pytest.approx(0.6)
    assert (row["success_low"], row["success_high"]) == pytest.approx(metrics.wilson(3, 5))
    assert (row["not_obvious_failure_low"], row["not_obvious_failure_high"]) == pytest.approx(
        metrics.wilson(3, 5)
    )
    assert claims.measure(section, {"metric": "not_obvious_failure_rate"}) == pytest.approx(0.6)
    assert "not an obvious failure" in (out / "report.md").read_text()

    moved = make_store(tmp_path)
    spec = json.loads((moved / "protocol.json").read_text())
    spec["protocol"]["success"]["obvious_failure_below"] = 40
    store.write_json(moved / "protocol.json", spec)
    section = load_section(moved)
    assert tables.split_table(section).set_index("method").loc["fffb", "obvious_failures"] == 0
    assert claims.measure(section, {"metric": "not_obvious_failure_rate"}) == 1.0


def test_a_rule_without_a_second_reading_leaves_it_unmeasured():
    rule = tasks.get("cartpole-bullet").success.replace(obvious_failure_below=None)
    assert rule.obvious_failure([0.0] * 40) is None
    assert "obvious" not in rule.describe()
    with pytest.raises(ValueError, match="at most the threshold"):
        rule.replace(obvious_failure_below=2000.0)


def test_ablation_matches_rliable(built):
    proto, out, _ = built
    section = load_section(proto)
    state = np.random.get_state()  # noqa: NPY002  (rliable's RNG, on purpose)
    table = tables.ablation_table(section, reps=300, seed=7).set_index("method")
    after = np.random.get_state()  # noqa: NPY002  (rliable's RNG, on purpose)
    assert all(np.array_equal(a, b) for a, b in zip(state[1:3], after[1:3], strict=True))
    library, rmetrics = _rliable.rliable()
    finals = section.done.set_index(["method", "seed"])["final_score"]
    x = finals.loc["fffb"].to_numpy().reshape(-1, 1)
    key = "cartpole-bullet|fffb"
    np.random.seed(_rliable._key_seed(7, key))  # noqa: NPY002  (rliable's RNG, on purpose)
    point, ci = library.get_interval_estimates(
        {key: x}, lambda s: np.array([rmetrics.aggregate_iqm(s)]), reps=300
    )
    np.random.set_state(state)  # noqa: NPY002  (rliable's RNG, on purpose)
    assert table.loc["fffb", "final_score_iqm"] == pytest.approx(point[key][0])
    assert table.loc["fffb", ["final_score_low", "final_score_high"]].tolist() == pytest.approx(
        ci[key].reshape(2).tolist()
    )
    # the final scores themselves: the success rule's mean of the last 5 episodes
    assert finals.loc[("fffb", 1)] == pytest.approx(50.0, abs=1)
    assert table.loc["fffb", "success_rate"] == pytest.approx(0.6)
    # episodes to threshold: the 5-episode mean of successes is (700 + 4 * 1000) / 5 >= 900
    # after 12 episodes (the first 8 score 0, 100, ..., 700)
    assert table.loc["fffb", "episodes_to_threshold"] == 12 and table.loc["fffb", "never"] == 2
    y = finals.loc["fffb-sum"].to_numpy().reshape(-1, 1)
    assert table.loc["fffb-sum", "poi_vs_fffb"] == pytest.approx(
        rmetrics.probability_of_improvement(y, x)
    )
    assert np.isnan(table.loc["fffb", "poi_vs_fffb"])
    assert (out / "tables/synthetic-ablation.csv").exists()


def test_robustness_and_severity(built):
    proto, _, _ = built
    section = load_section(proto)
    rob = tables.robustness_table(section).set_index(["method", "policy", "failure"])
    # final evaluation only, paired on eval seeds: (600 + 601) / (1000 + 1001)
    assert rob.loc[("fffb", "composed", "delay-3"), "relative"] == pytest.approx(1201 / 2001)
    assert rob.loc[("fffb", "ff", "occlusion-x"), "relative"] == pytest.approx(1801 / 2001)
    assert rob.loc[("fffb", "fb", "none"), "relative"] == 1.0
    assert rob.loc[("fffb", "composed", "delay-3"), "pairs"] == 10
    assert rob.loc[("fffb", "composed", "delay-3"), "change"] == pytest.approx(600 - 1000)
    assert ("ac", "ff", "delay-3") not in rob.index  # baselines: composed only
    sev = tables.severity_table(section, rob.reset_index())
    curve = sev[(sev["method"] == "fffb") & (sev["policy"] == "fb")]
    assert curve["value"].tolist() == [0, 1, 3, 7]
    assert curve["relative"].tolist() == pytest.approx([1, 1601 / 2001, 801 / 2001, 201 / 2001])
    assert "occlusion-x" not in set(sev["failure"])
    per_run = tables.robustness_runs(section)
    fffb_runs = per_run[(per_run["method"] == "fffb") & (per_run["policy"] == "composed")]
    assert fffb_runs.groupby("failure")["run_id"].nunique().min() == 5  # one point per run
    assert figures.robustness(per_run, "cartpole-bullet") is not None


def test_robustness_intervals_are_the_tables_ratios_with_bootstrap_intervals_over_runs(built):
    proto, _, _ = built
    section = load_section(proto)
    rob = tables.robustness_table(section).set_index(["method", "policy", "failure"])
    ci = tables.robustness_intervals(section).set_index(["method", "policy", "failure"])
    assert "none" not in set(ci.index.get_level_values("failure"))
    for key, row in ci.iterrows():
        assert row["relative"] == pytest.approx(rob.loc[key, "relative"])
        assert row["low"] <= row["relative"] + 1e-12 <= row["high"] + 2e-12
    again = tables.robustness_intervals(section).set_index(["method", "policy", "failure"])
    pd.testing.assert_frame_equal(ci, again)  # seeded: the same intervals every time
    table = tables.robustness_intervals_markdown(ci.reset_index())
    assert table.splitlines()[0].startswith("| method | policy | runs | clean score |")
    section.evals["score"] -= 3000.0  # every clean score negative: no ratio, no interval
    assert tables.robustness_intervals(section)["relative"].isna().all()


def test_robustness_figure_is_drawn_for_negative_scores_and_changes_keep_their_digits(built):
    """A cost-like task (every score negative): the ratio is undefined, yet the figure has each
    run's points and the table shows a 1e-3 change with three significant digits."""
    from reports.build import _change

    proto, _, _ = built
    section = load_section(proto)
    section.evals["score"] -= 3000.0
    per_run = tables.robustness_runs(section)
    assert (per_run["score"] < 0).all()
    assert figures.robustness(per_run, "cartpole-bullet") is not None
    assert _change(-0.00123, 0.0004) == "-0.00123 ± 0.0004 (change)"
    assert tables.robustness_table(section)["change_sd"].notna().any()


def test_bands_stay_inside_the_runs_and_few_runs_get_no_band():
    curves = np.array([[0.0, 0.1, 0.2], [0.0, 0.0, 0.0], [0.05, 0.0, 3.0]])
    _, lo, hi, n = metrics.bootstrap_band(curves)
    assert (lo >= curves.min(0) - 1e-12).all() and (hi <= curves.max(0) + 1e-12).all()
    assert np.array_equal(n, [3, 3, 3]) and figures.MIN_BAND_RUNS == 5


def test_robustness_of_negative_scores_is_a_change_not_a_ratio(built):
    """With costs for scores (negative, the snake's), score / clean score reads backwards: the
    ratio is left undefined, the robustness claim says why, and the change metrics measure."""
    proto, _, _ = built
    section = load_section(proto)
    section.evals["score"] -= 3000.0  # every score negative, every difference unchanged
    rob = tables.robustness_table(section).set_index(["method", "policy", "failure"])
    assert rob["relative"].isna().all()
    assert rob.loc[("fffb", "fb", "delay-3"), "change"] == pytest.approx(400 - 1000)
    with pytest.raises(claims.NotEvaluable, match="not positive"):
        claims.measure(section, {"metric": "robustness", "policy": "ff", "failure": "delay-3"})
    claim = {"metric": "ff_minus_fb_change", "failure": "occlusion-x"}
    assert claims.measure(section, claim) == pytest.approx((900 - 1000) - (200 - 1000))


def test_claims_verdicts(built):
    _, out, report = built
    table = report.claims["synthetic"]
    verdicts = table["verdict"].tolist()
    assert verdicts == [
        "reproduced",
        "reproduced",
        "not reproduced",
        "reproduced",
        "reproduced",
        "not evaluable",
        "not evaluable",
    ]
    assert table["measured"].tolist()[:3] == pytest.approx([3, 0.7, 0.95])
    assert table["measured"].iloc[4] == pytest.approx((1801 - 401) / 2001)
    assert "loss-10" in table["reason"].iloc[5]
    assert "no mixture ratio w" in table["reason"].iloc[6]
    md = (out / "report.md").read_text()
    assert "4 reproduced, 1 not reproduced, 2 not evaluable" in md
    assert "| peak_w |  | " in md and "| 0.95 | not reproduced |" in md


def test_claim_edge_cases(tmp_path):
    proto = make_store(tmp_path, expect=[{"metric": "nonsense", "at_least": 1}])
    section = load_section(proto)
    row = claims.claims_table(section).iloc[0]
    assert row["verdict"] == "not evaluable" and "successes" in row["reason"]
    assert claims.verdict(0.5, {"between": [0.6, 0.8]}) == "not reproduced"
    assert claims.verdict(0.7, {"at_least": 0.6, "at_most": 0.8}) == "reproduced"
    # a claim on a two-task store that names no task is ambiguous
    other = write_run(proto, "fffb", 9)
    spec = json.loads((other / store.SPEC).read_text())
    spec["run"]["task"] = "cartpole-mujoco"
    store.write_json(other / store.SPEC, spec)
    with pytest.raises(claims.NotEvaluable, match="names no task"):
        claims.measure(load_section(proto), {"metric": "successes", "at_least": 1})


def test_partial_store_says_so(built):
    _, out, report = built
    md = (out / "report.md").read_text()
    assert "13 runs of 15 planned: 11 done, 1 incomplete, 1 failed" in md
    assert "incomplete: cartpole-bullet / fffb-sum seed 3" in md
    assert "7 of 20 episodes recorded" in md
    assert "RuntimeError: boom" in md
    status = tables.status_table(report.sections[0]).set_index("method")
    assert status.loc["fffb-sum", ["runs", "done", "incomplete", "failed"]].tolist() == [5, 3, 1, 1]


def test_two_reports_identical(built, tmp_path):
    proto, out, _ = built
    again = tmp_path / "again"
    reports.build(proto, again, reps=200)
    files = sorted(p.relative_to(out) for p in out.rglob("*") if p.is_file())
    assert {f.suffix for f in files} >= {".md", ".html", ".csv", ".png"}
    assert files == sorted(p.relative_to(again) for p in again.rglob("*") if p.is_file())
    for f in files:
        assert (out / f).read_bytes() == (again / f).read_bytes(), f


def test_cli_main(built, tmp_path, capsys):
    proto, _, _ = built
    assert reports.cli_main(tmp_path / "missing") == 2
    assert "no such results directory" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert reports.cli_main(tmp_path / "empty") == 2
    out = tmp_path / "r"
    assert reports.cli_main(proto.parent, out, reps=50) == 0  # a root of protocol dirs
    assert "11 done, 1 incomplete, 1 failed" in capsys.readouterr().out
    assert "Protocol synthetic" in (out / "report.md").read_text()
    assert reports.cli_main(proto, out, reps=50, check=True) == 1  # a claim is not reproduced


def test_provenance(built):
    _, out, _ = built
    md = (out / "report.md").read_text()
    assert "hash `0123456789ab`" in md and "`abc123` (13 runs)" in md
    assert "| numpy | 2.4.6 (13) |" in md
    assert "| cartpole-bullet | fffb | 0 1 2 3 4 |" in md


def test_resumed_runs_are_named_in_the_provenance():
    from reports.build import resumed_line

    first = {"git_commit": "abc", "python": "3.11.9", "versions": {"torch": "2.13.0"}}
    same = {**first, "resumed": [{"episode": 150, **first}]}
    moved = {**first, "resumed": [{"episode": 175, **first, "git_commit": "def"}]}
    assert resumed_line([first, first]) is None
    assert resumed_line([first, same]) == (
        "resumed from a checkpoint: 1 runs (1 resumptions, at episode 150), under git commit "
        "`abc` (1)."
    )
    line = resumed_line([same, moved, first])
    assert "2 runs (2 resumptions, at episode 150-175)" in line
    assert "`abc` (1); `def` (1)" in line and "first session: git commit in 1**" in line
    grafted = {**first, "resumed": [{"episode": 275, **first, "grafted_from": {"run_id": "x"}},
                                    {"episode": 275, **first}]}  # fmt: skip
    line = resumed_line([grafted, same])
    assert "3 resumptions" in line and "1 of the resumptions continued an identically" in line
    assert "at episode 275:" in line
    # a session recording what the first did not (older stores lack the configuration) is no change
    assert "changed" not in resumed_line(
        [{**first, "resumed": [{"episode": 9, **first, "config": {}}]}]
    )


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.mark.skipif(
    CHROMIUM is None,
    reason="chromium is not installed (apt-get install chromium): the HTML report is not rendered",
)
def test_html_renders_in_chromium(built, tmp_path):
    from PIL import Image

    _, out, _ = built
    page = (out / "report.html").read_text()
    assert page.count("data:image/png;base64,") >= 5
    assert not re.search(r'(src|href)="(?!data:)', page)  # self-contained: nothing to fetch
    shot = tmp_path / "shot.png"
    proc = subprocess.run(
        [
            CHROMIUM,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            f"--user-data-dir={tmp_path / 'profile'}",
            f"--screenshot={shot}",
            "--window-size=1200,3000",
            (out / "report.html").as_uri(),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0 and shot.exists(), proc.stderr[-2000:]
    pixels = np.asarray(Image.open(shot).convert("RGB"), dtype=float)
    assert pixels.shape[:2] == (3000, 1200)
    assert pixels.std() > 20  # not blank
    # colour from the figures (the success band is blue), not just black text on white
    blue = (pixels[..., 2] > 150) & (pixels[..., 0] < 120)
    assert blue.sum() > 500


def test_a_robustness_claim_on_a_policy_that_fails_clean_says_so(tmp_path, monkeypatch):
    """A claim that compares a policy under a failure with its clean score keeps its verdict, but
    where the policy fails clean too (below the task's obvious-failure bound) the table says the
    number compares failures."""
    expect = [
        {"metric": "ff_minus_fb_robustness", "failure": "occlusion-x", "at_least": 0.05},
        {"metric": "change", "policy": "fb", "failure": "occlusion-x", "at_least": -1000},
    ]
    clean = claims.claims_table(load_section(make_store(tmp_path / "clean", expect=expect)))
    assert clean["reason"].tolist() == ["", ""]
    monkeypatch.setitem(FINAL, "ff", dict.fromkeys(FINAL["ff"], 20))
    table = claims.claims_table(load_section(make_store(tmp_path / "failing", expect=expect)))
    assert table["verdict"].tolist() == ["reproduced", "reproduced"]  # the verdict stands
    assert table["measured"].iloc[0] == pytest.approx(1.0 - 401 / 2001)  # ff 1.0, fb 0.2
    assert (
        "policy ff's score under 'none' (20.5) is below the task's obvious-failure bound (500)"
        in (table["reason"].iloc[0])
    )
    assert "policy fb" not in table["reason"].iloc[0]
    assert table["reason"].iloc[1] == ""  # fb balances clean


@pytest.mark.parametrize("shape", [(10, 1), (7, 3), (1, 1), (30, 2)])
def test_statistics_are_rliables(shape):
    """The report's IQM and probability of improvement are rliable's, to the last bit, also
    with ties (scores of 1000 and 9.8 repeat in real tables) and several tasks."""
    _, rmetrics = _rliable.rliable()
    poi = _rliable.probability_of_improvement
    rng = np.random.default_rng(sum(shape))
    for _ in range(50):
        x = rng.choice([9.8, 500.0, 1000.0, *rng.normal(500, 300, 3)], size=shape)
        y = rng.choice([9.8, 1000.0, *rng.normal(600, 300, 4)], size=(shape[0] + 2, shape[1]))
        assert _rliable.iqm(x) == rmetrics.aggregate_iqm(x)
        assert poi(x, y) == rmetrics.probability_of_improvement(x, y)
        assert poi(y, x) == rmetrics.probability_of_improvement(y, x)
        assert poi(x, x) == 0.5
    assert np.isnan(_rliable.iqm(np.empty((0, 1))))


def test_bootstrap_band_is_the_plain_percentile_bootstrap():
    """``bootstrap_band``'s interval is numpy's ``nanquantile`` of the resampled means, to the
    last bit, with runs of unequal length (NaN tails) and episodes only one run reached."""
    rng = np.random.default_rng(3)
    x = rng.normal(500, 200, size=(7, 60))
    x[2:, 50:], x[1, 55:] = np.nan, np.nan  # 2 runs from episode 50, 1 from 55
    _, lo, hi, n = metrics.bootstrap_band(x, reps=400, seed=5)
    idx = np.random.default_rng(5).integers(0, 7, size=(400, 7))
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        alpha = (1.0 - 0.95) / 2.0  # as the band computes it (0.025 + 2e-17)
        boot = np.nanmean(x[idx], axis=1)
        want_lo, want_hi = np.nanquantile(boot, [alpha, 1.0 - alpha], axis=0)
    ok = n >= 2
    assert ok[:55].all() and not ok[55:].any()
    assert np.isnan(boot[:, 50]).any()  # the NaN-column path is taken
    np.testing.assert_array_equal(lo[ok], want_lo[ok])
    np.testing.assert_array_equal(hi[ok], want_hi[ok])
    assert np.isnan(lo[~ok]).all()
