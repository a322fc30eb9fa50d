"""docs/adding-a-task.md, followed literally: its files are written to a temporary directory as
they stand in the guide, and its commands are run there."""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
GUIDE = ROOT / "docs" / "adding-a-task.md"
BLOCK = re.compile(r"<!-- (file: (?P<name>\S+)|run) -->\n```\w*\n(?P<body>.*?)```", re.S)


def test_guide_is_linked_from_readme():
    assert "docs/adding-a-task.md" in (ROOT / "README.md").read_text()


def test_follow_the_guide(tmp_path):
    blocks = list(BLOCK.finditer(GUIDE.read_text()))
    assert sum(b["name"] is not None for b in blocks) == 2 and len(blocks) == 4
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    outputs = []
    for block in blocks:
        if block["name"]:
            (tmp_path / block["name"]).write_text(block["body"])
            continue
        for line in block["body"].strip().splitlines():
            argv = shlex.split(line)
            assert argv[0] == "fffb"
            out = subprocess.run(
                [sys.executable, "-m", "fffb.cli", *argv[1:]],
                cwd=tmp_path,
                env=env,
                capture_output=True,
                text=True,
                timeout=600,
            )
            assert out.returncode == 0, f"{line}\n{out.stdout}\n{out.stderr}"
            outputs.append(out.stdout)
    assert "theta_dot" in outputs[0]
    assert "gyro-dropout" in outputs[1]
    assert "2 done, 0 incomplete, 0 failed" in outputs[3]
    assert "not in the task registry" not in outputs[4]
    report = (tmp_path / "results" / "pendulum-demo" / "report" / "report.md").read_text()
    assert "pendulum" in report and "not in the task registry" not in report
    runs = list((tmp_path / "results" / "pendulum-demo").glob("*/done"))
    assert len(runs) == 2
    evals = pd.concat(pd.read_parquet(r.parent / "evals.parquet") for r in runs)
    assert set(evals["failure"]) == {"none", "gyro-dropout", "delay-3"}
    assert set(evals["policy"]) == {"composed", "fb", "ff"}
    assert evals.loc[evals["failure"] == "gyro-dropout", "failure_fraction"].gt(0).all()
