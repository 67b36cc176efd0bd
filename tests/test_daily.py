"""Everyday use of the command line: a WORK remembers its dataset and RAW, mistakes are answered at once and in
one line naming the file and the fix, what is read first is said first, and scripts get fields and exit codes."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from prepare import cli
from prepare.core import manifest
from prepare.pipeline import Context, parameters, recipe, run_all

PREPARE = str(Path(sys.executable).parent / "prepare")


def prepare(*args):
    return CliRunner().invoke(cli.main, [str(a) for a in args], catch_exceptions=False)


def copied(work: Path, tmp_path: Path) -> Path:
    into = tmp_path / "work"
    shutil.copytree(work, into, symlinks=True)
    return into


def test_a_work_remembers_its_dataset_and_raw(charades_work, tmp_path, monkeypatch):
    copied(charades_work, tmp_path)
    monkeypatch.chdir(tmp_path)
    raw = json.loads((tmp_path / "work" / "index" / "_manifest.json").read_text())["raw"]
    result = prepare("run", "--work", "work", "--no-report")
    assert result.exit_code == 0, result.output
    assert result.output.splitlines()[0] == f"using --dataset charades --raw {raw}, as work/index recorded"
    assert "index    up to date" in result.output and "shard    up to date" in result.output
    result = prepare("run", "--work", "work", "--dataset", "charades", "--no-report")  # the RAW alone taken
    assert result.output.splitlines()[0] == f"using --raw {raw}, as work/index recorded"
    other = tmp_path / "other-raw"
    shutil.copytree(raw, other)
    result = prepare("status", "--work", "work", "--raw", other)  # another RAW given: said, and read again
    assert result.exit_code == 0 and result.output.splitlines()[0] == (
        f"warning: --raw {other} is not the RAW that work/index recorded ({raw}): the index reads {other} again")
    assert "index    would run: its inputs changed" in result.output
    result = prepare("run", "--work", tmp_path / "new")
    assert result.exit_code == 2 and result.output.splitlines()[-1] == (f"Error: Missing option '--dataset' "
                                                                        f"({tmp_path / 'new'} has no complete index "
                                                                        "that records it; or give --recipe).")


def test_a_layout_under_another_name_is_the_same_dataset(charades_raw, tmp_path):
    """`sample` extends `charades` and changes nothing: one dataset. `wham` extends it too, but reads WHAM's fits."""
    work = tmp_path / "work"
    assert prepare("index", "--dataset", "sample", "--raw", charades_raw, "--work", work).exit_code == 0
    result = prepare("run", "--dataset", "charades", "--raw", charades_raw, "--work", work, "--until", "index")
    assert result.exit_code == 0, result.output
    assert json.loads((work / "index" / "_manifest.json").read_text())["dataset"] == "charades"
    result = prepare("index", "--dataset", "wham", "--work", work)
    assert result.exit_code == 1 and result.output.splitlines()[-1] == (
        f"Error: {work}: holds the charades dataset, not wham: give another --work (one WORK folder per dataset run)")


def test_trainer_mistakes_are_refused_before_torch_loads(tmp_path):
    work = tmp_path / "work"  # a WORK folder, as far as the trainer's check goes
    (work / "shards").mkdir(parents=True)
    (work / "shards" / "manifest.json").write_text("{}")
    run, new = tmp_path / "run", tmp_path / "new"
    run.mkdir()
    (run / "checkpoint.pt").write_bytes(b"")
    script = ("import sys\nfrom prepare import cli\ntry:\n    cli.main(sys.argv[1:])\nexcept SystemExit as exc:\n"
              "    print(exc.code, 'torch' in sys.modules)\n")
    cases = [(["--shards", work / "shards", "--out", run, "--resume", "--force"], 2,
              "Error: --resume continues the run in OUT and --force starts it again: give one"),
             (["--shards", work / "shards", "--out", run], 1,
              f"Error: {run}: already holds a run (checkpoint.pt); --resume continues it, --force starts it again "
              "from scratch (or give another --out)"),
             (["--shards", work, "--out", new], 1,
              f"Error: {work / 'manifest.json'}: no shard manifest; did you mean {work / 'shards'}?"),
             (["--shards", work / "shards", "--out", new, "--resume"], 1,
              f"Error: {new / 'checkpoint.pt'}: no checkpoint to resume from")]
    for args, code, line in cases:
        done = subprocess.run([sys.executable, "-c", script, "train", *map(str, args)], capture_output=True, text=True,
                              check=True)
        assert done.stdout.split() == [str(code), "False"], (args, done.stdout, done.stderr)
        assert done.stderr.strip().splitlines()[-1] == line
    assert not new.exists()


def test_a_bad_value_in_a_trainer_config_names_the_file_and_exits_1(tmp_path):
    config = tmp_path / "trainer.toml"
    config.write_text("[train]\nlrr = 1e-3\n")
    for args in (["params", "train", "--config", config],
                 ["train", "--shards", tmp_path, "--out", tmp_path / "run", "--config", config]):
        result = prepare(*args)
        assert result.exit_code == 1 and result.output.count("\n") == 1, result.output
        assert result.output.startswith(f"Error: {config}: train.lrr: unknown setting; did you mean train.lr? (known: ")
    assert not (tmp_path / "run").exists()


def test_a_stop_inside_a_stage_is_one_line_on_the_terminal(prox_raw, tmp_path):
    raw = tmp_path / "raw"
    shutil.copytree(prox_raw, raw, ignore=shutil.ignore_patterns("body_models"))
    work = tmp_path / "work"
    done = subprocess.run([PREPARE, "run", "--dataset", "prox", "--raw", str(raw), "--work", str(work)],
                          capture_output=True, text=True)
    errors = [line for line in done.stderr.splitlines() if not line.startswith(("index ", " "))]
    assert done.returncode == 1 and len(errors) == 1 and errors[0].startswith(
        f"Error: {raw / 'body_models' / 'smplx' / 'SMPLX_NEUTRAL.npz'}: the SMPLX model file is needed"), done.stderr
    assert " ERROR stopped: PrepareError: " in next((work / "logs").glob("run-*.log")).read_text()  # the log keeps it


def test_verify_names_the_shards_as_given_and_the_command_that_writes_them_again(charades_work, tmp_path, monkeypatch):
    copied(charades_work, tmp_path)
    monkeypatch.chdir(tmp_path)
    path = Path("work/shards/train-00000.h5")
    stamp = path.stat()
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    os.utime(path, ns=(stamp.st_atime_ns, stamp.st_mtime_ns))  # damaged in place: its size and time as written
    result = prepare("verify", "--shards", "work/shards")
    assert result.exit_code == 1 and result.output.splitlines() == [
        "work/shards/train-00000.h5: sha256 differs from the manifest (the file changed or is damaged); "
        "`prepare shard --work work --force` writes it again"]
    assert prepare("shard", "--work", "work", "--force").exit_code == 0
    assert prepare("verify", "--shards", "work/shards").exit_code == 0
    with open(path, "ab") as f:
        f.write(b"!")  # changed since the shard stage wrote it: `prepare run` sees it
    result = prepare("verify", "--shards", "work/shards", "--json")
    assert json.loads(result.stdout)["problems"] == [
        "work/shards/train-00000.h5: sha256 differs from the manifest (the file changed or is damaged); "
        "`prepare run --work work` writes it again"]
    assert prepare("run", "--work", "work").exit_code == 0
    assert prepare("verify", "--shards", "work/shards").exit_code == 0


def test_diff_says_first_that_two_builds_are_of_different_datasets_and_speaks_fields(charades_work, prox_work,
                                                                                     tmp_path):
    result = prepare("diff", charades_work, prox_work)
    assert result.exit_code == 1 and result.output.splitlines()[0] == "dataset: charades -> prox (different datasets)"
    found = json.loads(prepare("diff", charades_work, prox_work, "--json").stdout)["differences"]
    assert found[0] == {"kind": "dataset", "first": "charades", "second": "prox", "same_layout": False,
                        "line": "dataset: charades -> prox (different datasets)"}
    assert {"kind": "video", "video": "S0001", "only_in": "first", "line": "video S0001: only in the first"} in found
    first, second = tmp_path / "a.json", tmp_path / "b.json"
    made = recipe.build(charades_work)
    manifest.write_json(first, made)
    made["parameters"]["filter"]["tau"] = 2.0
    made["dataset"], made["layout"]["name"] = "sample", "sample"
    manifest.write_json(second, made)
    found = json.loads(prepare("diff", first, second, "--json").stdout)["differences"]
    assert found == [{"kind": "dataset", "first": "charades", "second": "sample", "same_layout": True,
                      "line": "dataset: charades -> sample (the same layout under two names)"},
                     {"kind": "parameter", "name": "filter.tau", "first": 1.0, "second": 2.0,
                      "line": "parameter filter.tau: 1.0 -> 2.0"}]


def test_what_is_out_of_date_is_said_first_and_as_it_happened(charades_work, tmp_path):
    work = copied(charades_work, tmp_path)
    assert prepare("filter", "--work", work, "--set", "filter.tau=2").exit_code == 0
    stale = (f"warning: {work / 'shards'} is out of date: `prepare filter` ran after it; run `prepare run` "
             "(or `prepare shard`, `prepare report`) to bring it up to date")
    assert prepare("inspect", "--work", work).output.splitlines()[0] == stale
    assert prepare("inspect", "--work", work, "S0002").output.splitlines()[0] == stale
    result = prepare("run", "--work", work, "--no-report")
    assert result.exit_code == 0 and result.output.splitlines()[-1] == (
        f"warning: {work / 'reports'} is out of date: this run stopped after shard; `prepare run` without --until "
        "or --no-report (or `prepare report`) brings it up to date")


def test_inspect_marks_runs_whose_frames_differ_and_suggests_close_video_ids(charades_work):
    lines = prepare("inspect", "--work", charades_work, "S0002").output.splitlines()
    assert "  frames 40–49 (10 frames)  no_keypoints  frame 44: no keypoint file for this frame  " \
           "(details vary: `--frames`)" in lines
    assert "  frames 80–89 (10 frames)  deviation (low confidence)  12 of 22 joints bad (more than 10): 0 beyond " \
           "tau 1 head sizes, 12 below min_confidence 0.1" in lines  # its frames all alike
    lines = prepare("inspect", "--work", charades_work, "S0002", "--frames").output.splitlines()
    assert "  frames 40–49 (10 frames)  no_keypoints  frame 44: no keypoint file for this frame  " \
           "(details vary: listed below)" in lines
    result = prepare("inspect", "--work", charades_work, "S000")
    assert result.exit_code == 1 and result.output == (
        f"Error: {charades_work / 'filter' / 'videos.csv'}: no video 'S000'; did you mean S0000, S0001 or S0002?\n")


def test_a_setting_without_its_stage_is_answered_with_the_settings_of_that_name(tmp_path):
    for args in (["params"], ["filter", "--work", tmp_path / "work"]):
        result = prepare(*args, "--set", "tau=1.5")
        assert result.exit_code == 2 and result.output == \
            "Error: --set tau: unknown stage 'tau' (a setting is STAGE.KEY); did you mean filter.tau?\n"
    result = prepare("params", "--set", "nothing=1")
    assert result.output == "Error: --set nothing: unknown stage 'nothing' (a setting is STAGE.KEY; stages: index, " \
                            "extract, filter, shard, report)\n"
    assert not (tmp_path / "work").exists()


def test_an_error_under_json_is_a_json_object_on_stdout_too(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    cases = [(["status", "--work", empty, "--json"], 2, f"{empty} holds no complete index: give --dataset and --raw"),
             (["status", "--work", tmp_path / "none", "--json"], 2,
              f"Invalid value for '--work': Directory '{tmp_path / 'none'}' does not exist."),
             (["inspect", "--work", empty, "--json"], 1, f"{empty / 'shards'}: not complete; run `prepare run` first"),
             (["diff", empty, empty, "--json"], 1,
              f"{empty / 'index'}: the index stage has not completed; run `prepare run` first"),
             (["params", "--set", "filter.tau=x", "--json"], 2, "--set filter.tau=x: must be a number")]
    for args, code, error in cases:
        result = prepare(*args)
        assert result.exit_code == code and json.loads(result.stdout) == {"error": error}, (args, result.output)
        assert result.stderr.splitlines()[-1] == f"Error: {error}"
    assert prepare("params", "--set", "filter.tau=x").stdout == ""  # without --json, stdout stays empty


def test_status_exit_code_tells_a_script_whether_work_is_pending(charades_work, tmp_path):
    work = copied(charades_work, tmp_path)
    assert prepare("status", "--work", work, "--exit-code").exit_code == 0
    assert prepare("status", "--work", work, "--set", "filter.tau=1.5").exit_code == 0  # without it: 0 either way
    result = prepare("status", "--work", work, "--set", "filter.tau=1.5", "--exit-code", "--json")
    assert result.exit_code == cli.PENDING == 3 and not json.loads(result.stdout)["stages"][2]["up_to_date"]


def test_output_cut_short_by_its_reader_ends_quietly(tmp_path):
    read, write = os.pipe()
    os.close(read)  # the reader has gone (`| head` after its lines)
    try:
        done = subprocess.run([PREPARE, "params"], stdout=write, stderr=subprocess.PIPE, text=True)
    finally:
        os.close(write)
    assert (done.returncode, done.stderr) == (cli.BROKEN_PIPE, "")


def test_a_recipe_rebuilds_in_one_library_call(charades_raw, charades_work, tmp_path):
    written = tmp_path / "recipe.json"
    manifest.write_json(written, recipe.build(charades_work))
    work, said = tmp_path / "again", []
    results = recipe.rebuild(written, charades_raw, lambda settings: Context(work, parameters(config=settings)),
                             lambda ctx, dataset: run_all(ctx, dataset, charades_raw, "shard"), say=said.append)
    assert [r.stage for r in results] == ["index", "extract", "filter", "shard"]
    assert said == ["the shards are byte-identical to the recipe's (2 shards)"]


def test_training_errors_name_the_shards_as_given_not_their_generation(charades_work):
    from prepare.core.errors import PrepareError
    from prepare.outputs.dataset import ShardDataset
    from prepare.rtvae.data import MotionDataset

    shards = charades_work / "shards"
    assert shards.resolve() != shards  # WORK/shards points to a generation folder
    for make, problem in ((lambda: MotionDataset(shards, "val"), "the validation split is held out of train"),
                          (lambda: ShardDataset(shards, "nope"), "no shards of split 'nope'")):
        with pytest.raises(PrepareError, match=problem) as caught:
            make()
        assert str(caught.value).startswith(str(shards)) and ".shards." not in str(caught.value)
