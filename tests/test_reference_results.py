"""Today's code computes the committed reference results: the first episodes of one committed
run of each method, trained again here, equal the committed rows in every column but the wall
time.

A refactor that changes a method's numbers, by one rounding, changes its runs: the committed
runs would then be results of code that no longer exists, and a resumed store would mix the two.
The runs are trained again as a group of one seed (a seed's numbers do not depend on its group)
with the kernels they record (the fused ones, where the tests otherwise use the eager ones), and
only on a machine that computes as theirs did (``spec.json``'s ``computation``: e.g. AVX2
kernels; elsewhere the test skips, as ``protocols.replay`` refuses such a run). A method whose
runs are not committed yet is skipped.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pandas as pd
import pytest

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "reference-results"
#: episodes trained again per run (the first episodes are short: a few seconds each)
EPISODES = 4
CASES = [
    ("ablations", "fffb"),
    ("ablations", "fffb-no-reg"),
    ("ablations", "fffb-sum"),
    ("ablations", "fffb-full-graph"),
    ("ablations", "fffb-mse-value"),
    ("ablations", "actor-critic"),
    ("ablations", "time-augmented"),
    ("ablations", "lstm"),
    ("sensitivity-cartpole-avx2", "fffb-tau-0.1"),
    ("sensitivity-cartpole-avx2", "fffb-traces-off"),
    ("sensitivity-cartpole-avx2", "fffb-accumulating-trace"),
    ("sensitivity-cartpole-avx2", "fffb-traces-off-tau-0.1"),
]


def first_run(store: str, method: str) -> tuple[Path, dict]:
    """The committed finished run of ``method`` in ``store`` with the lowest seed."""
    found = []
    for path in sorted((RESULTS / store).glob("*/spec.json")):
        record = json.loads(path.read_text())
        if record["run"]["method"] == method and (path.parent / "done").exists():
            found.append((record["run"]["seed"], path.parent, record))
    if not found:
        pytest.skip(f"no finished {method} run committed under reference-results/{store} yet")
    _, run_dir, record = min(found, key=lambda f: f[0])
    return run_dir, record


@pytest.mark.parametrize(("store", "method"), CASES)
def test_todays_code_computes_the_committed_runs(store, method, tmp_path, monkeypatch):
    from protocols import run as run_mod
    from protocols.batched import train_group
    from protocols.spec import import_plugins

    run_dir, record = first_run(store, method)
    import_plugins(tuple(json.loads((RESULTS / store / "protocol.json").read_text())["imports"]))
    monkeypatch.setenv("FFFB_KERNELS", record["computation"]["kernels"])
    # the first episodes alone, no evaluation (the protocols' first is after episode 100)
    spec = dataclasses.replace(run_mod.RunSpec(**record["run"]), episodes=EPISODES, eval=None)
    here = run_mod.resolve(spec).computation
    if here != record["computation"]:
        pytest.skip(f"{run_dir.name} was computed with {record['computation']}; this machine "
                    f"computes {here}")  # fmt: skip
    train_group([spec], [tmp_path / "run"])
    mine = pd.read_parquet(tmp_path / "run" / "episodes.parquet").drop(columns="wall_s")
    theirs = pd.read_parquet(run_dir / "episodes.parquet").drop(columns="wall_s")
    pd.testing.assert_frame_equal(mine, theirs.iloc[:EPISODES])
