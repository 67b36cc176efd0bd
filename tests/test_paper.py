"""`prepare paper` end to end at a toy size: every table and panel is written, and a rerun does no work."""

import csv
import re

import pytest
from click.testing import CliRunner

from prepare import cli
from prepare.rtvae import paper

TOY = ["paper.seeds=2", "paper.steps=3", "paper.recognizer_steps=3", "paper.repetitions=1", "paper.windows=3",
       "paper.semantic_repetitions=1", "paper.lengths=60", "paper.curve_lengths=60,120", "paper.curve_actions=1,2",
       "paper.references=8", "paper.subset_classes=5",
       "paper.trainer=d_model=16,ff=32,heads=2,min_frames=30,num_frames=60,validate_every=3"]


def test_the_paper_runs_end_to_end_resumes_and_redoes_what_changed(charades_work, tmp_path):
    shards, out = charades_work / "shards", tmp_path / "paper"
    said = []
    # The gpu profile's plumbing, at a toy size on the CPU: its file goes under the settings, --set over it.
    result = paper.run(shards, out, TOY, subset_shards=shards, jobs=2, say=said.append, profile="gpu")
    assert any(re.fullmatch(r"trained \d+/\d+: RTVAE-Multi, seed 0 \(\d+ s\)", m) for m in said)  # with its seconds
    timed = [f"{v}{'' if v in paper.TAKES_SPANS else ' ' + paper.NOT_TIMED}" for v in paper.TIMED]
    for name, variants in {"table2": paper.MULTI, "table2_timed": timed, "table3": paper.SINGLE,
                           "table4": paper.ABLATIONS, "table5": paper.ABLATIONS, "table6": paper.MULTI,
                           "table6_timed": timed}.items():
        with open(out / f"{name}.csv", newline="") as f:
            rows = list(csv.DictReader(f))
        assert [r["method"] for r in rows] == list(variants), name
        text = (out / f"{name}.md").read_text()
        assert text.startswith(f"## {paper.TITLES[name]}") and "action segments of at least 15" in text.splitlines()[0]
        assert ("untimed" in text.splitlines()[0]) == (not name.endswith("timed") and name != "table3")
    header, rows = result["tables"]["table2_timed"]
    for row in rows:  # a model trained without spans is marked, not scored against spans it never saw
        scored = row[1] in paper.TAKES_SPANS
        assert all((cell != "–") == scored for cell in row[2:]), row
    header, rows = result["tables"]["table2"]
    assert "accuracy_tr_gt" in header and "frames_tr_gen" in header and all(r[2] != "–" for r in rows)
    header, rows = result["tables"]["table2_posterior"]
    assert [r[1] for r in rows] == ["RTVAE-Multi, prior", "RTVAE-Multi, posterior mean"]
    for name, column in (("table2_floors", "accuracy_tr_gen_swapped"), ("table4_floors", "accuracy_tr_gen_reversed"),
                         ("table2_durations", "boundary_tr_even"), ("table5", "semantic_tr_chance")):
        assert column in result["tables"][name][0], name
    with open(out / "table2-values.csv", newline="") as f:  # every seed's and repetition's figure
        values = list(csv.DictReader(f))
    assert {(r["method"], r["seed"]) for r in values} == {(m, s) for m in paper.MULTI for s in ("0", "1")}
    assert (out / "durations.png").stat().st_size > 5_000 and "durations.png" in (out / "report.md").read_text()
    header, rows = result["latents"]
    assert {r[0] for r in rows} >= set(paper.VARIANTS) and all(float(r[1].split(" ± ")[0]) >= 0 for r in rows)
    verdicts = ("holds", "does not hold", "missing)")
    verdicts = (*verdicts, "not distinguishable")
    assert len(result["ordering"]) == 3 + 1 + 2 * (len(paper.ABLATIONS) - 1)
    assert all(line.endswith(verdicts) for line in result["ordering"])
    report = (out / "report.md").read_text()
    assert "(gpu profile)" in report and '"curve_windows": 200' in report  # the gpu file's own value
    assert "## Does the paper's ordering hold here?" in report and result["ordering"][0] in report
    assert set(result["curves"]) == {"figure5a", "figure5b", "figure5c"}
    assert (out / "figure5.png").stat().st_size > 10_000 and "figure5.png" in (out / "report.md").read_text()

    said.clear()
    again = paper.run(shards, out, TOY, subset_shards=shards, jobs=2, say=said.append, profile="gpu")  # kept: no work
    assert not any(m.startswith(("train", "evaluat", "running")) for m in said) and again["tables"] == result["tables"]

    said.clear()
    paper.run(shards, out, [*TOY, "paper.steps=4"], subset_shards=shards, jobs=2, say=said.append, profile="gpu")
    retrained = [m for m in said if m.startswith("trained")]
    assert len(retrained) == 2 * (len(paper.VARIANTS) + len(paper.TIMED)) and not any("recogniser" in m for m in retrained)
    assert any(m.startswith("running") for m in said)  # and their evaluations


def test_the_gpu_profile_sizes_the_run_for_one_device():
    cpu, gpu = paper.profile_settings("cpu"), paper.profile_settings("gpu", ["paper.seeds=4"])
    assert gpu["jobs"] > 1 and gpu["steps"] > cpu["steps"] and gpu["seeds"] == 4
    assert cpu["steps"] >= 2000 and cpu["seeds"] >= 3 and cpu["windows"] >= 200 and cpu["min_segment"] == 15 and cpu["references"] == 0


def test_a_bad_paper_setting_is_one_line_before_any_work(charades_work, tmp_path):
    for setting, problem in [("paper.seeds=1", "paper.seeds=1: must be a number >= 2"),
                             ("paper.lengths=60,x", "must be a list of integers"),
                             ("paper.trainer=d_model=abc", "d_model=abc: must be an integer")]:
        result = CliRunner().invoke(cli.main, ["paper", "--shards", str(charades_work / "shards"), "--out",
                                               str(tmp_path / "p"), "--set", setting], catch_exceptions=False)
        assert result.exit_code == 2 and problem in result.output and result.output.count("\n") == 1, result.output
        assert not (tmp_path / "p").exists()


def _seeds(metric: str, *values: float) -> list[dict]:
    """Per-seed results of one evaluation: the metric's mean (a share, shown in %) per seed."""
    return [{"metrics": {metric: {"mean": v / 100, "interval": 0.01}}} for v in values]


def test_a_cell_is_the_seeds_mean_with_its_student_t_interval():
    mean, interval = paper.combine(_seeds("accuracy_tr_gen", 60.0, 70.0), "accuracy_tr_gen")
    # n = 2: t(0.975, 1) = 12.706, s = 7.071 (ddof 1): 12.706 * 7.071 / sqrt(2) = 63.53 (1.96 sigma / sqrt(2): 6.9)
    assert mean == pytest.approx(65.0) and interval == pytest.approx(12.7062 * 5.0, rel=1e-4)
    assert paper.within(_seeds("accuracy_tr_gen", 60.0, 70.0), "accuracy_tr_gen") == pytest.approx(1.0)


def test_orderings_are_decided_on_paired_differences():
    p = paper.profile_settings("cpu", ["paper.lengths=60", "paper.ablation_length=60"])
    rtvae, actor = paper.Evaluation("RTVAE-Multi", 60, max_actions=8), paper.Evaluation("ACTOR-Multi", 60, max_actions=8)

    def line(ours, theirs):
        results = {rtvae: _seeds("accuracy_tr_gen", *ours), actor: _seeds("accuracy_tr_gen", *theirs)}
        return paper.ordering(p, {}, results)[0]

    # Overlapping seeds: the seeds differ by more than the models do.
    assert line([60, 70, 65], [62, 66, 67]).endswith("not distinguishable")
    # Seed by seed the gap is steady (9-11 points), though the two sets of seeds overlap: the paired test resolves it.
    assert line([60, 70, 65], [50, 61, 54]).endswith(": holds")
    assert line([50, 61, 54], [60, 70, 65]).endswith(": does not hold")
    assert "paired difference +10.0" in line([60, 70, 65], [50, 61, 54])
    assert line([60], [50]).endswith("missing)")  # one seed: no paired interval
    # Two seeds 0.7 apart twice over: the seeds' interval is 0, yet regenerating moves each figure by 1 point.
    assert line([61.7, 60.7], [61.0, 60.0]).endswith("not distinguishable")


def test_parity_holds_only_when_the_paired_interval_lies_inside_the_margin():
    p = paper.profile_settings("cpu", ["paper.lengths=60"])
    single, actor = paper.Evaluation("RTVAE-Single", 60), paper.Evaluation("ACTOR", 60)

    def line(ours, theirs):
        results = {single: _seeds("accuracy_tr_gen", *ours), actor: _seeds("accuracy_tr_gen", *theirs)}
        return next(x for x in paper.ordering(p, {}, results) if "one action" in x)

    assert line([76.4, 76.0, 76.2], [76.6, 76.2, 76.4]).endswith(": holds")  # a steady 0.2 points: on par
    # Seeds that scatter: the difference is not resolved, which is not evidence of parity.
    assert line([70, 80, 76], [76, 74, 78]).endswith("not resolved at ±5 points")
    assert line([70, 71, 69], [80, 81, 80]).endswith(": does not hold")  # 10 points apart, steadily


def test_figure5_shows_its_scale_and_names_the_points_it_cannot_read():
    a, b = paper.Evaluation("RTVAE-Multi", 120, actions=2), paper.Evaluation("RTVAE-Multi", 120, actions=4)
    scored = {a: {"semantic_tr_gen": 14, "semantic_tr_gt": 16, "semantic_tr_chance": 0.1},
              b: {"semantic_tr_gen": 0, "semantic_tr_gt": 0, "semantic_tr_chance": 0}}
    results = {e: [{"metrics": {k: {"mean": v / 100, "interval": 0.0} for k, v in m.items()}}] * 2
               for e, m in scored.items()}
    panels = paper.curves({"figure5a": [], "figure5b": [], "figure5c": [a, b]}, results)
    assert [x for x, *_ in panels["figure5c"]["real, left out"]] == [2, 4] and "chance" in panels["figure5c"]
    notes = paper.unreadable(panels)
    assert len(notes) == 1 and "figure5c, x = 4" in notes[0]  # K = 2 is readable: real beats chance


def test_the_sweep_chooses_on_held_out_videos_and_the_report_shows_it(charades_work, tmp_path):
    shards, out = charades_work / "shards", tmp_path / "paper"
    toy = [*TOY, "paper.holdout=0.5", "paper.sweep_lr=1e-3,2e-3", "paper.sweep_kl_weight=1e-3", "paper.sweep_repetitions=2"]
    said = []
    swept = paper.sweep(shards, out, toy, jobs=2, say=said.append)
    assert [r[:3] for r in swept["rows"]] == [[v, lr, 1e-3] for v in paper.SWEPT for lr in (1e-3, 2e-3)]
    assert sum(r[-1] == "yes" for r in swept["rows"]) == 2 and set(swept["chosen"]) == set(paper.SWEPT)
    assert "accuracy_val_gen" in (out / "sweep.md").read_text() and "50% of the train videos held out" in said[-2]
    for folder in (out / "sweep").iterdir():  # each trained on train less the held-out videos
        assert '"holdout": 0.5' in (folder / "config.json").read_text()
    paper.run(shards, out, TOY, jobs=2, say=lambda _: None)
    assert "## Tuning: `prepare paper --sweep`" in (out / "report.md").read_text()
