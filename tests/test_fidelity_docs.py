"""The tables of docs/fidelity.md are what ``reports.docs`` computes from the committed results
under reference-results/ (so a quoted number cannot drift from its data; ``python -m reports.docs``
rewrites them after new runs are exported)."""

from __future__ import annotations

import pytest

from reports import docs


def test_every_table_of_the_document_has_a_builder_and_every_builder_a_table():
    assert set(docs.blocks_in(docs.DOC.read_text())) == set(docs.BLOCKS)


@pytest.mark.parametrize("name", sorted(docs.BLOCKS))
def test_the_table_is_rebuilt_from_the_committed_results(name):
    assert docs.blocks_in(docs.DOC.read_text())[name] == docs.build(name)


def test_the_stage_1_table_holds_only_whole_variants():
    import protocols.sensitivity  # noqa: F401  (registers the variants)
    from reports import sensitivity

    table = sensitivity.early_table(docs.ROOT / "reference-results" / "sensitivity-early")
    assert len(table) >= 1 and (table["runs"] == 30).all()


@pytest.mark.parametrize("protocol", ["paper-snake", "snake-drift"])
def test_the_snake_tables_hold_every_seed_of_their_protocol_finished(protocol):
    from reports.data import load_section

    assert len(load_section(docs.ROOT / "reference-results" / protocol).done) == 4


def test_replace_block_rewrites_one_block_and_the_check_names_a_stale_one(tmp_path, capsys):
    text = (
        "a\n<!-- table: x -->\nold\n<!-- end table -->\n"
        "b\n<!-- table: y -->\nkeep\n<!-- end table -->\n"
    )
    new = docs.replace_block(text, "x", "| new |")
    assert docs.blocks_in(new) == {"x": "| new |", "y": "keep"}
    assert new.startswith("a\n") and "\nb\n" in new
    with pytest.raises(KeyError, match="0 blocks named 'z'"):
        docs.replace_block(text, "z", "")
    with pytest.raises(KeyError, match="known: "):
        docs.build("z")
    doc = tmp_path / "doc.md"
    body = docs.build("sensitivity-early")
    doc.write_text("<!-- table: sensitivity-early -->\nstale\n<!-- end table -->\n")
    assert docs.main(["--check", "--doc", str(doc)]) == 1
    assert "'sensitivity-early' differs" in capsys.readouterr().err
    assert docs.main(["--doc", str(doc)]) == 0
    assert docs.blocks_in(doc.read_text()) == {"sensitivity-early": body}
    assert docs.main(["--check", "--doc", str(doc)]) == 0
    doc.write_text("<!-- table: nobody -->\nx\n<!-- end table -->\n")
    assert docs.main(["--check", "--doc", str(doc)]) == 1


def test_the_ablation_tables_fffb_seeds_are_paper_cartpoles():
    """docs/fidelity.md: the ablation table's fffb runs are paper-cartpole's seeds 0-9."""
    from protocols import runner, spec

    def ids(name: str) -> dict[int, str]:
        planned = runner.expand(spec.load(docs.ROOT / "protocols" / f"{name}.toml"), docs.ROOT)
        return {p.spec.seed: p.spec.run_id for p in planned if p.spec.method == "fffb"}

    ablations, paper = ids("ablations"), ids("paper-cartpole")
    assert sorted(ablations) == list(range(10))
    assert all(paper[seed] == run_id for seed, run_id in ablations.items())


def test_the_ablation_tables_grafted_runs_train_their_own_episodes_as_stage_2_did():
    """docs/fidelity.md: the ablation table's fffb runs continue stage 2's (``protocols.graft``)
    and train their last episodes themselves; stage 2 trained them too, and the two must agree
    row for row (every column but the wall time), over every committed pair."""
    import json

    import pandas as pd

    root = docs.ROOT / "reference-results"

    def fffb_runs(name: str) -> dict[int, tuple]:
        out = {}
        for d in sorted((root / name).glob("*/spec.json")):
            record = json.loads(d.read_text())
            if record["run"]["method"] == "fffb" and not record["run"]["overrides"]:
                out[record["run"]["seed"]] = (d.parent, record)
        return out

    stage2 = fffb_runs("sensitivity-cartpole-avx2")
    pairs = [
        (run, record, stage2[seed][0])
        for seed, (run, record) in fffb_runs("ablations").items()
        if seed in stage2 and any("grafted_from" in r for r in record.get("resumed", []))
    ]
    if not pairs:
        pytest.skip("no grafted ablation run and its stage 2 run are committed yet")
    for run, record, source in pairs:
        graft = next(r for r in record["resumed"] if "grafted_from" in r)
        assert graft["grafted_from"]["run_id"] == source.name
        mine, theirs = (pd.read_parquet(d / "episodes.parquet").drop(columns="wall_s")
                        for d in (run, source))  # fmt: skip
        assert len(mine) == len(theirs) > graft["episode"]
        pd.testing.assert_frame_equal(mine, theirs)


def test_the_readmes_stage_2_rates_are_the_studys():
    """The success rates the README quotes for stage 2's default and `fffb-traces-off` (each
    "k of n ... (p% [low, high])", both rules) are the study's table's."""
    import re

    from reports import sensitivity

    table = sensitivity.long_table(docs.ROOT / "reference-results" / "sensitivity-cartpole-avx2")
    readme = " ".join((docs.ROOT / "README.md").read_text().split())
    quoted = [r for r in table.itertuples() if r.method in ("fffb", "fffb-traces-off")]
    assert len(quoted) == 2
    for r in quoted:
        for k, low, high in ((r.successes, r.success_low, r.success_high),
                             (r.not_obvious, r.not_obvious_low, r.not_obvious_high)):  # fmt: skip
            rate = f"({k / r.runs:.0%} [{low:.0%}, {high:.0%}]"
            pattern = re.escape(f"{k} of {r.runs} ") + r"[^()]{0,60}" + re.escape(rate)
            assert re.search(pattern, readme), (r.method, k, rate)
