"""Tables and a figure from a replay's per-step log (``python -m protocols.replay``): what each
term of the update did to pi_FB, episode by episode or in bins of steps, around a collapse.

Per group of steps (an episode, or ``--bins B`` steps of one episode), from the metrics the
replay logs at every step (``fffb.method.METRICS``, ``DIAGNOSTICS``, ``SAMPLED``):

- ``steps``; ``mean_c`` and ``share_c_pos``: the mean of c(delta) and the share of steps with
  c > 0; ``mean_abs_c``: the mean of |c|;
- ``H_fb_first`` / ``H_fb_last``: pi_FB's entropy at the group's first and last step;
  ``scale_fb``: its mean scale;
- ``grad_ln_pi_fb``: the median of |grad ln pi| on FB's parameters over steps with c != 0
  (``g_pg_fb`` / |c|): how sharp pi_FB is;
- ``pg_fb``, ``reg_fb``, ``eta_fb``: the mean norm, on FB's parameters, of the policy gradient
  through c (|c| |grad ln pi|), the regularizer's and the eta path's gradients (each times
  c + tau); ``step_fb``: of the policy-gradient step the update applied (|c| |e2| with traces,
  the policy gradient itself without);
- ``obs_<i>_min`` / ``obs_<i>_max`` for each observation index asked for (``--obs``).

    python -m reports.steps STEPS.parquet [--episodes 160-166] [--bins 100 --episodes 162]
        [--obs 0] [--figure OUT.png]

prints the table as Markdown; ``--figure`` draws the per-step traces (pi_FB's scale, |c|, the
three gradient norms and the observations asked for), one panel each, the episodes laid end to
end.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pandas as pd

from protocols import markdown as md
from protocols.replay import episode_range

__all__ = ["figure", "main", "markdown", "table"]

#: the figure's rolling-mean window (steps) and the floor of its log axes (zeros are drawn there)
SMOOTH, FLOOR = 25, 1e-6
#: the table's columns, in order, and their Markdown headers
COLUMNS = {
    "steps": "steps",
    "mean_c": "mean c(delta)",
    "share_c_pos": "share c > 0",
    "mean_abs_c": "mean \\|c\\|",
    "H_fb": "H_FB first / last step",
    "scale_fb": "FB scale",
    "grad_ln_pi_fb": "median \\|grad ln pi\\| on FB",
    "pg_fb": "policy gradient \\|c\\| \\|grad ln pi\\|",
    "step_fb": "applied (traced) policy-gradient step",
    "reg_fb": "regularizer (c + tau) \\|grad\\|",
    "eta_fb": "eta path (c + tau) \\|grad\\|",
}


def _groups(steps: pd.DataFrame, bins: int | None):
    if bins is None:
        return steps.groupby("episode", sort=True)
    return steps.groupby([steps["episode"], steps["step"] // bins], sort=True)


def table(
    steps: pd.DataFrame,
    *,
    episodes: range | None = None,
    bins: int | None = None,
    obs: tuple[int, ...] = (),
) -> pd.DataFrame:
    """One row per episode (or per ``bins`` steps of an episode) of a replay's per-step log."""
    missing = {"episode", "step", "coef", "H_fb", "scale_fb", "g_pg_fb", "g_step_fb",
               "g_reg_fb", "g_eta_fb"} - set(steps.columns)  # fmt: skip
    if missing:
        raise ValueError(
            f"not a replay's per-step log (python -m protocols.replay): no {sorted(missing)}"
        )
    if episodes is not None:
        steps = steps[steps["episode"].isin(list(episodes))]
        if steps.empty:
            raise ValueError(f"no logged steps in episodes {episodes.start}-{episodes.stop - 1}")
    for i in obs:
        if f"obs_{i}" not in steps:
            raise ValueError(f"--obs {i}: the log has no obs_{i}")
    rows = []
    for _, g in _groups(steps.sort_values(["episode", "step"]), bins):
        c = g["coef"]
        nonzero = c.abs() > 0
        row = {
            "episode": int(g["episode"].iloc[0]),
            "step": int(g["step"].iloc[0]),
            "steps": len(g),
            "mean_c": float(c.mean()),
            "share_c_pos": float((c > 0).mean()),
            "mean_abs_c": float(c.abs().mean()),
            "H_fb_first": float(g["H_fb"].iloc[0]),
            "H_fb_last": float(g["H_fb"].iloc[-1]),
            "scale_fb": float(g["scale_fb"].mean()),
            "grad_ln_pi_fb": float((g["g_pg_fb"][nonzero] / c.abs()[nonzero]).median())
            if nonzero.any()
            else np.nan,
            "pg_fb": float(g["g_pg_fb"].mean()),
            "step_fb": float(g["g_step_fb"].mean()),
            "reg_fb": float(g["g_reg_fb"].mean()),
            "eta_fb": float(g["g_eta_fb"].mean()),
        }
        for i in obs:
            row[f"obs_{i}_min"] = float(g[f"obs_{i}"].min())
            row[f"obs_{i}_max"] = float(g[f"obs_{i}"].max())
        rows.append(row)
    out = pd.DataFrame(rows)
    if bins is None:
        out = out.drop(columns="step")
    return out


def _g(x: float, digits: int) -> str:
    return f"{x:.{digits}f}"


def markdown(tab: pd.DataFrame) -> str:
    """The table as Markdown (the form ``docs/fidelity.md`` quotes)."""
    binned = "step" in tab
    obs = sorted({c[: -len("_min")] for c in tab if c.startswith("obs_") and c.endswith("_min")})
    head = ["episode"] + (["steps from"] if binned else []) + list(COLUMNS.values())
    head += [f"{o} min / max" for o in obs]
    align = ["---:"] * (len(head) - len(obs)) + ["---"] * len(obs)
    rows = []
    for r in tab.itertuples(index=False):
        r = r._asdict()
        cells = [str(r["episode"])] + ([str(r["step"])] if binned else [])
        cells += [
            str(r["steps"]),
            f"{r['mean_c']:+.4f}",
            _g(r["share_c_pos"], 2),
            _g(r["mean_abs_c"], 4),
            f"{r['H_fb_first']:+.2f} / {r['H_fb_last']:+.2f}",
            _g(r["scale_fb"], 3),
            "-" if np.isnan(r["grad_ln_pi_fb"]) else f"{r['grad_ln_pi_fb']:.0f}",
            _g(r["pg_fb"], 2),
            _g(r["step_fb"], 2),
            _g(r["reg_fb"], 4),
            _g(r["eta_fb"], 4),
        ]
        cells += [f"{r[f'{o}_min']:+.2f} / {r[f'{o}_max']:+.2f}" for o in obs]
        rows.append(cells)
    return md.table(head, rows, align)


def figure(steps: pd.DataFrame, *, episodes: range | None = None, obs: tuple[int, ...] = ()):
    """Per-step traces of the logged episodes, laid end to end (episode starts marked)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    if episodes is not None:
        steps = steps[steps["episode"].isin(list(episodes))]
    steps = steps.sort_values(["episode", "step"]).reset_index(drop=True)
    x = np.arange(len(steps))
    panels = [("scale_fb", "pi_FB's scale", True), ("abs_c", "|c(delta)|", True),
              ("grads", "gradient norms on FB", True)]  # fmt: skip
    panels += [(f"obs_{i}", f"observation {i}", False) for i in obs]
    fig = Figure(figsize=(10, 1.9 * len(panels) + 0.6), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(panels), 1, sharex=True, squeeze=False)[:, 0]
    starts = steps.index[steps["step"] == 0]

    def draw(ax, y, color, name=None):  # each step faint, a 25-step rolling mean over it
        ax.plot(x, y, lw=0.4, color=color, alpha=0.3)
        ax.plot(x, y.rolling(SMOOTH, min_periods=1).mean(), lw=1.0, color=color, label=name)

    for ax, (key, label, log) in zip(axes, panels, strict=True):
        if key == "abs_c":
            draw(ax, steps["coef"].abs().clip(lower=FLOOR), "#333333")
        elif key == "grads":
            for col, name, color in (("g_pg_fb", "policy gradient |c| |grad ln pi|", "#d62728"),
                                     ("g_reg_fb", "regularizer", "#1f77b4"),
                                     ("g_eta_fb", "eta path", "#2ca02c")):  # fmt: skip
                draw(ax, steps[col].clip(lower=FLOOR), color, name)
            ax.legend(loc="upper left", fontsize=7, ncol=3)
        else:
            ax.plot(x, steps[key], lw=0.8, color="#333333")
        if log:
            ax.set_yscale("log")
        if key in ("abs_c", "grads"):
            ax.set_ylim(bottom=FLOOR)
        ax.set_ylabel(label, fontsize=8)
        for s in starts:
            ax.axvline(s, color="#aaaaaa", lw=0.6, ls=":")
    for s in starts:
        axes[0].annotate(f"ep {int(steps.loc[s, 'episode'])}", (s, 1.0), xycoords=("data",
                         "axes fraction"), fontsize=7, va="bottom")  # fmt: skip
    axes[-1].set_xlabel(
        f"online step (the logged episodes end to end; dotted: an episode starts)\n"
        f"faint: each step; solid: {SMOOTH}-step rolling mean; zeros drawn at {FLOOR:g}",
        fontsize=8,
    )
    return fig


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m reports.steps",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("steps", type=Path, help="a replay's per-step log (.parquet)")
    parser.add_argument(
        "--episodes", type=episode_range("--episodes"), default=None, help="A-B: only these"
    )
    parser.add_argument("--bins", type=int, default=None, help="rows of B steps, not episodes")
    parser.add_argument("--obs", type=int, nargs="*", default=(), help="observation indices")
    parser.add_argument("--figure", type=Path, default=None, help="also draw the steps (PNG)")
    args = parser.parse_args(argv)
    if args.bins is not None and args.bins < 1:
        parser.error(f"--bins {args.bins}: at least 1 step per row")
    steps = pd.read_parquet(args.steps)
    try:
        tab = table(steps, episodes=args.episodes, bins=args.bins, obs=tuple(args.obs))
    except ValueError as exc:
        parser.error(str(exc))
    print(markdown(tab))
    if args.figure is not None:
        args.figure.parent.mkdir(parents=True, exist_ok=True)
        fig = figure(steps, episodes=args.episodes, obs=tuple(args.obs))
        fig.savefig(args.figure, dpi=100, metadata={"Software": None})
        print(f"wrote {args.figure}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
