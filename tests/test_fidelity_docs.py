"""The tables of docs/fidelity.md are what the commands beside them compute from the committed
results under reference-results/ (so a quoted number cannot drift from its data)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "fidelity.md"


def _block(text: str, name: str) -> str:
    match = re.search(rf"<!-- table: {re.escape(name)} -->\n(.*?)<!-- end table -->", text, re.S)
    assert match, f"docs/fidelity.md has no table block {name!r}"
    return match.group(1).strip()


def test_the_stage_1_table_is_rebuilt_from_the_committed_results():
    import protocols.sensitivity  # noqa: F401  (registers the variants)
    from reports import sensitivity

    store = ROOT / "reference-results" / "sensitivity-early"
    if not store.exists():
        pytest.fail("reference-results/sensitivity-early is missing: docs/fidelity.md quotes it")
    table = sensitivity.early_table(store)
    assert len(table) >= 1 and (table["runs"] == 30).all()  # only whole variants are committed
    assert _block(DOC.read_text(), "sensitivity-early") == sensitivity.markdown(table)


def test_the_stage_2_table_so_far_is_rebuilt_from_the_committed_results():
    import protocols.sensitivity  # noqa: F401  (registers the variants)
    from reports import sensitivity

    store = ROOT / "reference-results" / "sensitivity-cartpole-avx2"
    if not store.exists():
        pytest.fail(f"{store.relative_to(ROOT)} is missing: docs/fidelity.md quotes it")
    table = sensitivity.long_table(store)
    assert _block(DOC.read_text(), "sensitivity-cartpole-avx2") == sensitivity.long_markdown(table)


SNAKE_TABLES = {
    "paper-snake-runs": ("paper-snake", lambda p, s: p.runs_markdown(s)),
    "paper-snake-policies": ("paper-snake", lambda p, s: p.markdown(p.policy_table(s))),
    "paper-snake-per-run": ("paper-snake", lambda p, s: p.per_run_markdown(s)),
    "snake-drift-runs": ("snake-drift", lambda p, s: p.runs_markdown(s)),
    "snake-drift-policies": ("snake-drift", lambda p, s: p.markdown(p.policy_table(s, "protocol"))),
}


@pytest.mark.parametrize("name", sorted(SNAKE_TABLES))
def test_the_snake_tables_are_rebuilt_from_the_committed_results(name):
    from reports import policies
    from reports.data import load_section

    protocol, build = SNAKE_TABLES[name]
    store = ROOT / "reference-results" / protocol
    if not store.exists():
        pytest.fail(f"reference-results/{protocol} is missing: docs/fidelity.md quotes it")
    section = load_section(store)
    assert len(section.done) == 4  # the protocol's 4 seeds, all finished
    assert _block(DOC.read_text(), name) == build(policies, section)


COLLAPSES = ROOT / "reference-results" / "collapses"
STEP_TABLES = {
    "collapse-fffb-seed7": ("sensitivity-cartpole-fffb-seed7-ep50-58", {}),
    "late-collapse-traces-off-seed3": ("sensitivity-cartpole-fffb-traces-off-seed3-ep160-166",
                                       {"obs": (0,)}),
    "late-collapse-traces-off-seed3-bins": (
        "sensitivity-cartpole-fffb-traces-off-seed3-ep160-166",
        {"obs": (0,), "episodes": range(162, 163), "bins": 100},
    ),
    "late-collapse-traces-off-seed6": ("sensitivity-cartpole-fffb-traces-off-seed6-ep165-168",
                                       {"obs": (0,)}),
    "late-collapse-traces-off-seed8": ("sensitivity-cartpole-fffb-traces-off-seed8-ep164-167",
                                       {"obs": (0,)}),
    "late-collapse-traces-off-seed9": ("sensitivity-cartpole-fffb-traces-off-seed9-ep212-215",
                                       {"obs": (0,)}),
    "late-collapse-fffb-seed4": ("sensitivity-cartpole-fffb-seed4-ep239-243", {"obs": (0,)}),
}  # fmt: skip


@pytest.mark.parametrize("name", sorted(STEP_TABLES))
def test_the_collapse_tables_are_rebuilt_from_the_committed_replay_logs(name):
    import pandas as pd

    from reports import steps

    log, options = STEP_TABLES[name]
    path = COLLAPSES / f"{log}.parquet"
    if not path.exists():
        pytest.fail(f"{path.relative_to(ROOT)} is missing: docs/fidelity.md quotes it")
    table = steps.table(pd.read_parquet(path), **options)
    assert _block(DOC.read_text(), name) == steps.markdown(table)
