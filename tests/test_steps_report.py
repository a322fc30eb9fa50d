"""reports.steps: the per-episode and per-bin tables of a replay's per-step log, on a log whose
numbers are known by construction; bad input is refused with what is valid."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from reports import steps as steps_mod


def _log() -> pd.DataFrame:
    # episode 3: 4 steps; episode 4: 2 steps
    return pd.DataFrame({
        "episode": [3, 3, 3, 3, 4, 4],
        "step": [0, 1, 2, 3, 0, 1],
        "coef": [-0.01, 0.02, 0.0, 0.03, -0.5, 0.5],
        "H_fb": [-2.0, -1.5, -1.0, -0.5, 0.25, 0.5],
        "scale_fb": [0.1, 0.1, 0.2, 0.2, 1.0, 2.0],
        "g_pg_fb": [1.0, 4.0, 0.0, 3.0, 5.0, 10.0],
        "g_step_fb": [2.0, 2.0, 2.0, 6.0, 1.0, 1.0],
        "g_reg_fb": [0.1, 0.1, 0.1, 0.1, 0.2, 0.4],
        "g_eta_fb": [0.0, 0.0, 0.0, 0.4, 0.0, 0.0],
        "obs_0": [0.0, 0.5, -0.25, 1.0, 0.0, 0.1],
    })  # fmt: skip


def test_one_row_per_episode():
    tab = steps_mod.table(_log(), obs=(0,)).set_index("episode")
    r = tab.loc[3]
    assert r["steps"] == 4
    assert r["mean_c"] == pytest.approx(0.01)
    assert r["share_c_pos"] == 0.5 and r["mean_abs_c"] == pytest.approx(0.015)
    assert (r["H_fb_first"], r["H_fb_last"]) == (-2.0, -0.5)
    assert r["scale_fb"] == pytest.approx(0.15)
    # |grad ln pi| = g_pg_fb / |c| over the steps with c != 0: 100, 200, 100
    assert r["grad_ln_pi_fb"] == pytest.approx(100.0)
    assert (r["pg_fb"], r["step_fb"], r["reg_fb"], r["eta_fb"]) == pytest.approx(
        (2.0, 3.0, 0.1, 0.1)
    )
    assert (r["obs_0_min"], r["obs_0_max"]) == (-0.25, 1.0)
    assert tab.loc[4, "grad_ln_pi_fb"] == pytest.approx(15.0)  # median of 10 and 20
    text = steps_mod.markdown(tab.reset_index())
    row = "| 3 | 4 | +0.0100 | 0.50 | 0.0150 | -2.00 / -0.50 | 0.150 | 100 | 2.00 | 3.00 | 0.1000 "
    assert row in text
    assert text.splitlines()[0].endswith("| obs_0 min / max |")


def test_bins_split_an_episode_and_episodes_select():
    tab = steps_mod.table(_log(), episodes=range(3, 4), bins=2)
    assert tab[["episode", "step", "steps"]].values.tolist() == [[3, 0, 2], [3, 2, 2]]
    assert tab["mean_c"].tolist() == pytest.approx([0.005, 0.015])
    assert np.isnan(steps_mod.table(_log().assign(coef=0.0))["grad_ln_pi_fb"]).all()
    assert "| steps from |" in steps_mod.markdown(tab)


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="not a replay's per-step log"):
        steps_mod.table(_log().drop(columns="g_eta_fb"))
    with pytest.raises(ValueError, match="no logged steps in episodes 7-8"):
        steps_mod.table(_log(), episodes=range(7, 9))
    with pytest.raises(ValueError, match="no obs_5"):
        steps_mod.table(_log(), obs=(5,))


def test_the_command_prints_the_table_and_draws_the_steps(tmp_path, capsys):
    path = tmp_path / "steps.parquet"
    _log().to_parquet(path)
    png = tmp_path / "fig" / "steps.png"
    assert steps_mod.main([str(path), "--obs", "0", "--figure", str(png)]) == 0
    out = capsys.readouterr().out
    assert out.startswith("| episode | steps |") and f"wrote {png}" in out
    assert png.stat().st_size > 10_000
    with pytest.raises(SystemExit):
        steps_mod.main([str(path), "--bins", "0"])
    with pytest.raises(SystemExit):
        steps_mod.main([str(path), "--episodes", "x"])
