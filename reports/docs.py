"""The tables quoted in ``docs/fidelity.md``, each rebuilt from the committed results under
``reference-results/``, so that a quoted number cannot drift from its data.

A table in the document sits between ``<!-- table: NAME -->`` and ``<!-- end table -->``;
:data:`BLOCKS` says how each NAME is computed. After exporting new runs:

    python -m reports.docs            # rewrite every block of docs/fidelity.md from the data
    python -m reports.docs --check    # exit 1, naming each block that differs (what the tests do)
"""

from __future__ import annotations

import argparse
import re
import sys
from collections.abc import Callable
from pathlib import Path

import pandas as pd

__all__ = ["BLOCKS", "DOC", "ROOT", "blocks_in", "build", "main", "replace_block"]

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "fidelity.md"
_BLOCK = re.compile(r"(<!-- table: (?P<name>[^ ]+) -->\n)(?P<body>.*?)(<!-- end table -->)", re.S)


def _results(root: Path, name: str) -> Path:
    """``reference-results/NAME`` below ``root``, which must exist (the document quotes it)."""
    path = root / "reference-results" / name
    if not path.exists():
        raise FileNotFoundError(f"{path} is missing: docs/fidelity.md quotes it")
    return path


def _sensitivity(protocol: str, long: bool) -> Callable[[Path], str]:
    def build(root: Path) -> str:
        import protocols.sensitivity  # noqa: F401  (registers the study's variants)
        from reports import sensitivity

        store = _results(root, protocol)
        if long:
            return sensitivity.long_markdown(sensitivity.long_table(store))
        return sensitivity.markdown(sensitivity.early_table(store))

    return build


def _section(protocol: str, what: str) -> Callable[[Path], str]:
    """A protocol's tables of runs (``runs``, ``per-run``) or of its policies under each failure
    (``policies-protocol``: the protocol's own evaluations; ``policies``: ``fffb eval``'s)."""

    def build(root: Path) -> str:
        from reports import policies
        from reports.data import load_section

        section = load_section(_results(root, protocol))
        if what == "runs":
            return policies.runs_markdown(section)
        if what == "per-run":
            return policies.per_run_markdown(section)
        source = "protocol" if what == "policies-protocol" else "extra"
        return policies.markdown(policies.policy_table(section, source))

    return build


def _steps(log: str, **options) -> Callable[[Path], str]:
    def build(root: Path) -> str:
        from reports import steps

        path = _results(root, f"collapses/{log}.parquet")
        return steps.markdown(steps.table(pd.read_parquet(path), **options))

    return build


def _probes(files: dict[str, str]) -> Callable[[Path], str]:
    """The start-state probes (``protocols.probe``): label -> its committed ``--out``."""

    def build(root: Path) -> str:
        from protocols import probe

        frames = {label: pd.read_parquet(_results(root, f"collapses/{name}.parquet"))
                  for label, name in files.items()}  # fmt: skip
        return probe.markdown(probe.table(frames))

    return build


def _starts(protocols: tuple[str, ...]) -> Callable[[Path], str]:
    """The start states of the late collapses of these stores' finished runs
    (``reports.starts``)."""

    def build(root: Path) -> str:
        from reports import starts

        stores = [_results(root, p) for p in protocols]
        return starts.markdown(starts.table(stores, mixture_only=True))

    return build


def _ablations(what: str) -> Callable[[Path], str]:
    """The ablation table's per-method table (``table``: the report's, success under both
    rules, final-window IQM, episodes to threshold, probability of improvement over fffb) or
    the course of its runs (``course``: stage 2's metrics, reached, late collapses, final w,
    FF-dominant early) or where the heads end (``heads``: the final window's d, entropies, FF's
    scale, FF's own clean score, and the eta path's share of FB's gradient) or each policy's
    score under each failure relative to clean, with its interval (``robustness``)."""

    def build(root: Path) -> str:
        from protocols import markdown as md
        from reports import sensitivity, tables
        from reports.build import ablation_display
        from reports.data import load_section

        path = _results(root, "ablations")
        if what == "course":
            return sensitivity.long_markdown(sensitivity.long_table(path))
        if what == "heads":
            return sensitivity.heads_markdown(sensitivity.heads_table(path))
        if what == "robustness":
            section = load_section(path)
            return tables.robustness_intervals_markdown(tables.robustness_intervals(section))
        return md.frame(ablation_display(tables.ablation_table(load_section(path))))

    return build


#: every table of docs/fidelity.md: name -> the function that computes its Markdown from the root
#: of a checkout (``reference-results/`` below it)
BLOCKS: dict[str, Callable[[Path], str]] = {
    "ablations-table": _ablations("table"),
    "ablations-course": _ablations("course"),
    "ablations-heads": _ablations("heads"),
    "ablations-robustness": _ablations("robustness"),
    "sensitivity-early": _sensitivity("sensitivity-early", long=False),
    "sensitivity-cartpole-avx2": _sensitivity("sensitivity-cartpole-avx2", long=True),
    "sensitivity-cartpole-avx2-compiled": _sensitivity(
        "sensitivity-cartpole-avx2-compiled", long=True
    ),
    "collapse-fffb-seed7": _steps("sensitivity-cartpole-fffb-seed7-ep50-58"),
    "late-collapse-traces-off-seed3": _steps(
        "sensitivity-cartpole-fffb-traces-off-seed3-ep160-166", obs=(0,)
    ),
    "late-collapse-traces-off-seed3-bins": _steps(
        "sensitivity-cartpole-fffb-traces-off-seed3-ep160-166",
        obs=(0,),
        episodes=range(162, 163),
        bins=100,
    ),
    "late-collapse-traces-off-seed6": _steps(
        "sensitivity-cartpole-fffb-traces-off-seed6-ep165-168", obs=(0,)
    ),
    "late-collapse-traces-off-seed8": _steps(
        "sensitivity-cartpole-fffb-traces-off-seed8-ep164-167", obs=(0,)
    ),
    "late-collapse-traces-off-seed9": _steps(
        "sensitivity-cartpole-fffb-traces-off-seed9-ep212-215", obs=(0,)
    ),
    "late-collapse-fffb-seed4": _steps("sensitivity-cartpole-fffb-seed4-ep239-243", obs=(0,)),
    "late-collapse-tau-0.1-seed2": _steps(
        "sensitivity-cartpole-avx2-fffb-tau-0.1-seed2-ep245-251", obs=(0,)
    ),
    "late-collapse-tau-0.1-seed5": _steps(
        "sensitivity-cartpole-avx2-fffb-tau-0.1-seed5-ep263-268", obs=(0,)
    ),
    "late-collapse-tau-0.1-seed0": _steps(
        "sensitivity-cartpole-avx2-fffb-tau-0.1-seed0-ep116-122", obs=(0,)
    ),
    "probe-avx2": _probes(
        {
            "fffb-tau-0.1 seed 2": "probe-sensitivity-cartpole-avx2-fffb-tau-0.1-seed2-ep248",
            "fffb-tau-0.1 seed 5": "probe-sensitivity-cartpole-avx2-fffb-tau-0.1-seed5-ep266",
            "fffb-tau-0.1 seed 0": "probe-sensitivity-cartpole-avx2-fffb-tau-0.1-seed0-ep119",
        }
    ),
    "collapse-starts": _starts(("ablations", "sensitivity-cartpole-avx2", "sensitivity-cartpole")),
    "paper-cartpole-policies": _section("paper-cartpole", "policies-protocol"),
    "paper-snake-runs": _section("paper-snake", "runs"),
    "paper-snake-policies": _section("paper-snake", "policies"),
    "paper-snake-per-run": _section("paper-snake", "per-run"),
    "snake-drift-runs": _section("snake-drift", "runs"),
    "snake-drift-policies": _section("snake-drift", "policies-protocol"),
}


def blocks_in(text: str) -> dict[str, str]:
    """The table blocks of a document: name -> its body, stripped."""
    return {m["name"]: m["body"].strip() for m in _BLOCK.finditer(text)}


def replace_block(text: str, name: str, body: str) -> str:
    """``text`` with the body of block ``name`` replaced by ``body``."""
    found = [m for m in _BLOCK.finditer(text) if m["name"] == name]
    if len(found) != 1:
        raise KeyError(f"the document has {len(found)} blocks named {name!r}, not one")
    m = found[0]
    return text[: m.start("body")] + body.strip() + "\n" + text[m.end("body") :]


def build(name: str, root: Path = ROOT) -> str:
    """The Markdown of table ``name`` computed from the results below ``root``."""
    if name not in BLOCKS:
        raise KeyError(f"no table named {name!r}; known: {', '.join(sorted(BLOCKS))}")
    return BLOCKS[name](root).strip()


def main(argv: list[str] | None = None) -> int:
    raw = argparse.RawDescriptionHelpFormatter
    parser = argparse.ArgumentParser(
        "python -m reports.docs", description=__doc__, formatter_class=raw
    )
    parser.add_argument(
        "--check",
        action="store_true",
        help="change nothing; exit 1 if a block differs from its data",
    )
    parser.add_argument("--doc", type=Path, default=DOC, help="the document (default: %(default)s)")
    args = parser.parse_args(argv)
    text = args.doc.read_text()
    present = blocks_in(text)
    unknown = sorted(set(present) - set(BLOCKS))
    if unknown:
        print(
            f"{args.doc}: blocks with no builder in reports.docs.BLOCKS: {unknown}", file=sys.stderr
        )
        return 1
    stale = []
    for name, body in present.items():
        new = build(name)
        if new != body:
            stale.append(name)
            text = replace_block(text, name, new)
    if args.check:
        for name in stale:
            print(f"{args.doc}: table {name!r} differs from its data", file=sys.stderr)
        return 1 if stale else 0
    if stale:
        args.doc.write_text(text)
    names = f" ({', '.join(stale)})" if stale else ""
    print(f"{args.doc}: {len(stale)} of {len(present)} tables rewritten{names}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
