"""`prepare paper` end to end at a toy size: every table and panel is written, and a rerun does no work."""

import csv

from click.testing import CliRunner

from prepare import cli
from prepare.rtvae import paper

TOY = ["paper.seeds=1", "paper.steps=3", "paper.recognizer_steps=3", "paper.repetitions=1", "paper.windows=3",
       "paper.curve_repetitions=1", "paper.lengths=60", "paper.curve_lengths=60,120", "paper.curve_actions=1,2",
       "paper.subset_classes=5", "paper.trainer=d_model=16,ff=32,heads=2,min_frames=30,num_frames=60"]


def test_the_paper_runs_end_to_end_resumes_and_redoes_what_changed(charades_work, tmp_path):
    shards, out = charades_work / "shards", tmp_path / "paper"
    said = []
    result = paper.run(shards, out, TOY, subset_shards=shards, jobs=2, say=said.append)
    assert any(m.startswith("trained") and m.endswith("RTVAE-Multi, seed 0") for m in said)
    for name, variants in {"table2": paper.MULTI, "table3": paper.SINGLE, "table4": paper.ABLATIONS,
                           "table5": paper.ABLATIONS, "table6": paper.MULTI}.items():
        with open(out / f"{name}.csv", newline="") as f:
            rows = list(csv.DictReader(f))
        assert [r["method"] for r in rows] == list(variants), name
        assert (out / f"{name}.md").read_text().startswith(f"## {paper.TITLES[name]}")
    accuracy = result["tables"]["table2"][1][0][3]  # accuracy_tr_gen of the first row: "mean ± spread" in %
    assert 0 <= float(accuracy.split(" ± ")[0]) <= 100
    assert set(result["curves"]) == {"figure5a", "figure5b", "figure5c"}
    assert (out / "figure5.png").stat().st_size > 10_000 and "figure5.png" in (out / "report.md").read_text()

    said.clear()
    again = paper.run(shards, out, TOY, subset_shards=shards, jobs=2, say=said.append)  # everything is kept: no work
    assert not any(m.startswith(("train", "evaluat", "running")) for m in said) and again["tables"] == result["tables"]

    said.clear()
    paper.run(shards, out, [*TOY, "paper.steps=4"], subset_shards=shards, jobs=2, say=said.append)
    retrained = [m for m in said if m.startswith("trained")]
    assert len(retrained) == len(paper.VARIANTS) + len(paper.MULTI) and not any("recogniser" in m for m in retrained)
    assert any(m.startswith("running") for m in said)  # and their evaluations


def test_a_bad_paper_setting_is_one_line_before_any_work(charades_work, tmp_path):
    for setting, problem in [("paper.seeds=0", "paper.seeds=0: must be a number >= 1"),
                             ("paper.lengths=60,x", "must be a list of integers"),
                             ("paper.trainer=d_model=abc", "d_model=abc: must be an integer")]:
        result = CliRunner().invoke(cli.main, ["paper", "--shards", str(charades_work / "shards"), "--out",
                                               str(tmp_path / "p"), "--set", setting], catch_exceptions=False)
        assert result.exit_code == 2 and problem in result.output and result.output.count("\n") == 1, result.output
        assert not (tmp_path / "p").exists()
