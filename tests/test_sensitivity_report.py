"""Stage 2 of the sensitivity study's report (``reports.sensitivity.long_table``) on a synthetic
store whose runs' outcomes are known by construction."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from protocols import store
from reports import metrics, sensitivity

EPISODES = 300


def _run(root, method: str, seed: int, scores: np.ndarray, w: np.ndarray, **extra) -> None:
    run = {"task": "cartpole-bullet", "method": method, "seed": seed, "episodes": EPISODES,
           "overrides": {}, "train_failure": [], "max_episode_steps": None,
           "eval": {"every": 0, "episodes": 0, "policies": [], "failures": []},
           "checkpoint_every": 0}  # fmt: skip
    rid = store.run_id(run)
    store.write_json(root / rid / store.SPEC, {"run_id": rid, "run": run})
    rows = pd.DataFrame({"episode": np.arange(EPISODES), "steps": 10, "score": scores,
                         **({} if w is None else {"w": w}), "wall_s": 0.0, "diverged": False,
                         **extra})  # fmt: skip
    store.write_parquet(root / rid / store.EPISODES, rows)
    store.mark_done(root / rid)


def test_long_table_counts_each_outcome(tmp_path):
    rise = np.r_[np.zeros(40), np.full(EPISODES - 40, 1000.0)]  # reaches at 50, succeeds
    collapse = np.r_[np.zeros(40), np.full(160, 1000.0), np.full(100, 600.0)]  # not obvious
    crash = np.r_[np.zeros(40), np.full(160, 1000.0), np.full(100, 100.0)]  # collapses at 206
    never = np.full(EPISODES, 20.0)
    w_fb, w_ff = np.full(EPISODES, 0.7), np.r_[np.full(30, 0.2), np.full(EPISODES - 30, 0.9)]
    for seed, (scores, w) in enumerate([(rise, w_fb), (collapse, w_fb), (crash, w_ff),
                                        (never, w_ff)]):  # fmt: skip
        _run(tmp_path, "fffb", seed, scores, w)
    _run(tmp_path, "fffb-tau-0.1", 0, rise, w_fb)
    store.write_json(tmp_path / "protocol.json",
                     {"protocol": {"methods": ["fffb-tau-0.1", "fffb"]}})  # fmt: skip

    table = sensitivity.long_table(tmp_path).set_index("method")
    assert list(table.index) == ["fffb-tau-0.1", "fffb"]  # the protocol's order
    row = table.loc["fffb"]
    assert (row["runs"], row["successes"], row["not_obvious"]) == (4, 1, 2)
    assert (row["success_low"], row["success_high"]) == pytest.approx(metrics.wilson(1, 4))
    assert (row["reached"], row["reached_at_median"], row["collapsed"]) == (3, 50.0, 1)
    assert row["final_w"] == pytest.approx((0.7 + 0.7 + 0.9 + 0.9) / 4)
    assert row["ff_dominant_early"] == 2  # w 0.2 over episodes 15-29
    assert row["success_seeds"] == "0"
    text = sensitivity.long_markdown(table.reset_index())
    assert "| fffb | 4 | 1 (25%)" in text and "| 3 (50) | 1 |" in text


def test_a_method_without_a_mixture_ratio_has_outcomes_and_no_w(tmp_path):
    """The ablation table's baselines record no w: their runs' outcomes are counted, their
    final w and FF-dominance are not (shown as "-"), and the mixture methods' are unchanged."""
    rise = np.r_[np.zeros(40), np.full(EPISODES - 40, 1000.0)]
    for seed in range(2):
        _run(tmp_path, "actor-critic", seed, rise, None)
    _run(tmp_path, "fffb", 0, rise, np.r_[np.full(30, 0.2), np.full(EPISODES - 30, 0.9)])
    table = sensitivity.long_table(tmp_path).set_index("method")
    ac, fffb = table.loc["actor-critic"], table.loc["fffb"]
    assert (ac["runs"], ac["successes"], ac["reached"]) == (2, 2, 2)
    assert np.isnan(ac["final_w"]) and ac["ff_dominant_early"] < 0
    assert fffb["final_w"] == pytest.approx(0.9) and fffb["ff_dominant_early"] == 1
    text = sensitivity.long_markdown(table.reset_index())
    assert (
        "| actor-critic | 2 | 2 (100%) [34%, 100%] | 2 (100%) [34%, 100%] | 2 (50) | 0 | - | - |"
        in text
    )
    only = tmp_path / "baselines"
    _run(only, "actor-critic", 0, rise, None)  # a store with no w column at all
    assert sensitivity.long_table(only).set_index("method").loc["actor-critic", "runs"] == 1


def test_runs_shorter_than_stage_2s_are_left_to_stage_1(tmp_path):
    _run(tmp_path, "fffb", 0, np.zeros(EPISODES), np.ones(EPISODES))
    assert len(sensitivity.long_table(tmp_path)) == 1
    short = tmp_path / "short"
    for seed in range(2):
        _run(short, "fffb", seed, np.zeros(EPISODES), np.ones(EPISODES))
    # a store of runs of 30 episodes (stage 1) has no stage-2 table
    for p in short.glob("*/episodes.parquet"):
        store.write_parquet(p, pd.read_parquet(p).iloc[:30])
    assert sensitivity.long_table(short).empty


def test_the_report_draws_the_diagnostics_and_each_late_collapse(tmp_path):
    import reports

    crash = np.r_[np.zeros(40), np.full(160, 1000.0), np.full(100, 100.0)]  # collapses at 206
    rise = np.r_[np.zeros(40), np.full(EPISODES - 40, 1000.0)]
    diag = {"coef_pos": np.full(EPISODES, 0.4), "g_pg_fb": np.linspace(0, 1, EPISODES),
            "d": np.r_[np.full(200, 0.1), np.full(100, 1.2)]}  # fmt: skip
    _run(tmp_path, "fffb", 0, crash, np.full(EPISODES, 0.7), **diag)
    _run(tmp_path, "fffb", 1, rise, np.full(EPISODES, 0.7), **diag)
    reports.build(tmp_path, tmp_path / "report", reps=20)
    figures = {p.name for p in (tmp_path / "report" / "figures").iterdir()}
    assert any(n.endswith("fffb-diagnostics.png") for n in figures)
    assert any(n.endswith("fffb-collapses.png") for n in figures)
    assert "fell below half of it" in (tmp_path / "report" / "report.md").read_text()


def test_a_store_without_finished_runs_says_so(tmp_path, capsys):
    _run(tmp_path, "fffb", 0, np.zeros(EPISODES), np.ones(EPISODES))
    for done in tmp_path.glob(f"*/{store.DONE}"):
        done.unlink()  # the run is unfinished
    with pytest.raises(sensitivity.NoFinishedRuns, match="no finished runs yet"):
        sensitivity.long_table(tmp_path)
    with pytest.raises(SystemExit) as exit_:
        sensitivity.main([str(tmp_path), "--out", str(tmp_path / "report")])
    assert exit_.value.code == 1
    assert f"fffb status {tmp_path}" in capsys.readouterr().err


def test_the_report_of_a_sensitivity_protocol_has_the_studys_tables(tmp_path):
    import reports

    rise = np.r_[np.zeros(40), np.full(EPISODES - 40, 1000.0)]
    for seed in range(2):
        _run(tmp_path, "fffb", seed, rise, np.full(EPISODES, 0.7))
    plain = tmp_path / "plain"
    reports.build(tmp_path, plain, reps=20)  # no protocol.json: not a sensitivity protocol
    assert "Sensitivity study" not in (plain / "report.md").read_text()
    store.write_json(tmp_path / "protocol.json", {"name": "s", "imports": ["protocols.sensitivity"],
                                                  "protocol": {"methods": ["fffb"]}})  # fmt: skip
    reports.build(tmp_path, tmp_path / "report", reps=20)
    text = (tmp_path / "report" / "report.md").read_text()
    assert "### Sensitivity study" in text
    assert "| fffb | 2 | 0 (0%) [0%, 66%] | 0.70 [0.70, 0.70] | 0.0 [0.0, 0.0] |" in text
    assert "| fffb | 2 | 2 (100%) [34%, 100%] | 2 (100%) [34%, 100%] | 2 (50) | 0 |" in text
    figures = {p.name for p in (tmp_path / "report" / "figures").iterdir()}
    assert {"s-sensitivity-stage-1.png", "s-sensitivity-stage-2.png"} <= figures


def test_methods_come_in_the_protocols_order_then_the_rest():
    done = pd.DataFrame({"method": ["a", "c", "b", "a"]})
    assert sensitivity.method_order(done, {"protocol": {"methods": ["b", "x", "a"]}}) == [
        "b", "a", "c"
    ]  # fmt: skip
    assert sensitivity.method_order(done, None) == ["a", "c", "b"]


def test_an_interval_does_not_depend_on_the_order_the_runs_were_read_in():
    from reports import sensitivity

    x = np.random.default_rng(3).normal(size=17)
    assert sensitivity._boot_mean(x) == sensitivity._boot_mean(x[::-1])
    assert sensitivity._boot_mean(x) == sensitivity._boot_mean(
        np.random.default_rng(4).permutation(x)
    )


def test_the_heads_table_reads_the_final_window_and_the_last_clean_evaluation(tmp_path):
    """Each run's values are its means over the final 30 episodes (the episodes before are
    different by construction); FF's score is pi_FF's clean one at the last evaluation; a
    method without a mixture ratio has no row."""

    def heads(final_w, d):
        early, late = EPISODES - 30, 30
        return {"d": np.r_[np.full(early, 9.0), np.full(late, d)],
                "H_fb": np.r_[np.full(early, 9.0), np.full(late, -1.0)],
                "H_ff": np.r_[np.full(early, 9.0), np.full(late, 2.0 * d)],
                "scale_ff": np.r_[np.full(early, 9.0), np.full(late, d / 2)],
                "w": np.r_[np.full(early, 0.1), np.full(late, final_w)],
                # the whole run's means (NaN: an episode without a sampled step): 3.0 / 1.5
                "g_eta_fb": np.r_[math.nan, np.full(EPISODES - 1, 3.0)],
                "g_pg_fb": np.r_[math.nan, np.full(149, 1.0), np.full(150, 2.0)]}  # fmt: skip

    rise = np.r_[np.zeros(40), np.full(EPISODES - 40, 1000.0)]
    for seed, (w, d) in enumerate([(1.0, 1.0), (0.7, 3.0)]):
        extra = heads(w, d)
        _run(tmp_path, "fffb", seed, rise, extra.pop("w"), **extra)
    _run(tmp_path, "actor-critic", 0, rise, None)
    run_dir = next(p.parent for p in tmp_path.glob("*/spec.json")
                   if '"seed": 0' in p.read_text() and '"fffb"' in p.read_text())  # fmt: skip
    evals = pd.DataFrame({
        "episode_trained": [100, 100, 300, 300, 300], "policy": ["ff", "ff", "ff", "ff", "fb"],
        "failure": ["none", "none", "none", "occlusion-x", "none"], "eval_seed": [0, 1, 0, 0, 0],
        "score": [50.0, 60.0, 12.0, 99.0, 1000.0], "steps": 1, "failure_fraction": 0.0,
    })  # fmt: skip
    store.write_parquet(run_dir / store.EVALS, evals)
    table = sensitivity.heads_table(tmp_path).set_index("method")
    assert list(table.index) == ["fffb"]
    row = table.loc["fffb"]
    assert (row["runs"], row["fb_alone"]) == (2, 1)
    assert (row["d"], row["d_min"], row["d_max"]) == (2.0, 1.0, 3.0)
    assert (row["H_fb"], row["H_ff"], row["scale_ff"]) == (-1.0, 4.0, 1.0)
    assert (row["ff_score"], row["ff_score_min"], row["ff_score_max"]) == (12.0, 12.0, 12.0)
    assert row["eta_over_pg"] == pytest.approx(3.0 / (149 + 300) * 299)
    text = sensitivity.heads_markdown(table.reset_index())
    assert "| fffb | 2 | 1 | 2.00 [1.00, 3.00] | -1.00 [-1.00, -1.00] | 4.00 [2.00, 6.00] |" in text
    only = tmp_path / "baselines"
    _run(only, "actor-critic", 0, rise, None)  # a store with no w column at all
    assert sensitivity.heads_table(only).empty
