import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import click
import pytest
from click.testing import CliRunner

from prepare import cli


def all_commands(group=cli.main, prefix=()):
    for name, command in group.commands.items():
        yield prefix + (name,), command
        if isinstance(command, click.Group):
            yield from all_commands(command, prefix + (name,))


@pytest.mark.parametrize("path, command", list(all_commands()), ids=lambda v: " ".join(v) if isinstance(v, tuple) else "")
def test_every_command_has_help(path, command):
    result = CliRunner().invoke(cli.main, [*path, "--help"], catch_exceptions=False)
    assert result.exit_code == 0
    assert command.help and len(command.help.split()) >= 5
    assert result.output.startswith("Usage: ") and " ".join(path) in result.output.splitlines()[0]
    assert " ".join(command.help.split("\n")[0].split()) in " ".join(result.output.split())  # the help is shown


def test_sample_index_and_run_through_the_cli(tmp_path):
    runner = CliRunner()
    raw, work = tmp_path / "raw", tmp_path / "work"
    assert runner.invoke(cli.main, ["sample", "--dataset", "charades", "--out", str(raw), "--videos", "3"], catch_exceptions=False).exit_code == 0
    result = runner.invoke(cli.main, ["index", "--dataset", "charades", "--raw", str(raw), "--work", str(work)], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    assert (work / "index" / "videos.csv").read_text().count("\n") == 4
    result = runner.invoke(cli.main, ["run", "--dataset", "charades", "--raw", str(raw), "--work", str(work),
                                      "--jobs", "1", "--set", "filter.min_length=20"], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    assert json.loads((work / "filter" / "_manifest.json").read_text())["parameters"]["min_length"] == 20
    assert runner.invoke(cli.main, ["verify", "--shards", str(work / "shards")], catch_exceptions=False).exit_code == 0
    result = runner.invoke(cli.main, ["inspect", "--work", str(work)], catch_exceptions=False)
    assert result.exit_code == 0 and "frames in" in result.output
    result = runner.invoke(cli.main, ["inspect", "--work", str(work), "S0002"], catch_exceptions=False)
    assert result.exit_code == 0 and "S0002_1  frames 50–79 (30 frames)  c150 frames 0–" in result.output


BAD_SETTINGS = {"filter.tua=2": "filter.tua: unknown parameter", "filter.tau=high": "filter.tau=high: must be a number",
                "filter.excluded_joints=Nek": "must be names from Nose", "shard.shard_size_mb=0": "must be a number > 0",
                "shard.fps=0.0001": "0 (each video's own rate) or a rate from 1 to 1000",
                "shard.fps=1e300": "0 (each video's own rate) or a rate from 1 to 1000"}


def _stage_commands(raw, work):
    yield ["index", "--dataset", "charades", "--raw", str(raw), "--work", str(work)]
    for name in ("extract", "filter", "shard", "report"):
        yield [name, "--work", str(work)]
    yield ["run", "--dataset", "charades", "--raw", str(raw), "--work", str(work)]


@pytest.mark.parametrize("setting", list(BAD_SETTINGS))
def test_a_bad_setting_is_one_line_and_exit_2_before_any_stage_runs(setting, charades_raw, tmp_path):
    for args in _stage_commands(charades_raw, tmp_path / "work"):
        result = CliRunner().invoke(cli.main, [*args, "--set", setting], catch_exceptions=False)
        assert result.exit_code == 2, (args, result.output)
        assert result.output.strip().count("\n") == 0 and BAD_SETTINGS[setting] in result.output, result.output
        assert not (tmp_path / "work").exists()  # nothing ran


@pytest.mark.parametrize("setting, problem", [("steps=abc", "steps=abc: must be an integer"),
                                              ("d_model=abc", "d_model=abc: must be an integer"),
                                              ("lr=fast", "lr=fast: must be a number"),
                                              ("d_model=-4", "d_model=-4: must be a number >= 1"),
                                              ("heads=3", "d_model=128: must divide by heads=3")])
def test_a_bad_trainer_setting_is_one_line_and_exit_2(setting, problem, charades_work, tmp_path):
    result = CliRunner().invoke(cli.main, ["train", "--shards", str(charades_work / "shards"), "--out",
                                           str(tmp_path / "run"), "--set", setting], catch_exceptions=False)
    assert result.exit_code == 2 and problem in result.output and result.output.strip().count("\n") == 0, result.output
    assert not (tmp_path / "run").exists()


def test_bad_usage_exits_2_and_domain_errors_exit_1(tmp_path):
    runner = CliRunner()
    result = runner.invoke(cli.main, ["filter", "--work", str(tmp_path)], catch_exceptions=False)
    assert result.exit_code == 1 and "the extract stage has not completed; run `prepare extract` first" in result.output
    (tmp_path / "raw").mkdir()
    result = runner.invoke(cli.main, ["index", "--dataset", "charades", "--raw", str(tmp_path / "raw"),
                                      "--work", str(tmp_path / "w")], catch_exceptions=False)
    assert result.exit_code == 1 and "no annotation file found" in result.output
    result = runner.invoke(cli.main, ["verify", "--shards", str(tmp_path)], catch_exceptions=False)
    assert result.exit_code == 1 and "manifest.json: not found" in result.output


def test_module_entry_point():
    import subprocess
    import sys
    done = subprocess.run([sys.executable, "-m", "prepare", "--help"], capture_output=True, text=True)
    assert done.returncode == 0 and "Turn action-recognition recordings" in done.stdout


def test_the_environment_gets_one_line(charades_work, tmp_path):
    work = tmp_path / "work"
    shutil.copytree(charades_work, work)
    for damage in ('{"shards": [', '{"shards": ' + "[" * 100_000 + "]" * 100_000 + "}"):  # cut short; nested deep
        (work / "shards" / "manifest.json").write_text(damage)
        for args in (["verify", "--shards", str(work / "shards")], ["inspect", "--work", str(work)]):
            result = CliRunner().invoke(cli.main, args, catch_exceptions=False)
            assert result.exit_code == 1 and "manifest.json: damaged: not valid JSON" in result.output, result.output
            assert result.output.strip().count("\n") == 0
    blocked = tmp_path / "a-file"
    blocked.write_text("")  # WORK cannot be made below a file (as root, a read-only folder would not stop us)
    result = CliRunner().invoke(cli.main, ["index", "--dataset", "charades", "--raw", str(charades_work), "--work",
                                           str(blocked / "w")], catch_exceptions=False)
    assert result.exit_code == 1 and result.output == f"Error: {blocked / 'w'}: Not a directory\n", result.output


def test_an_empty_classes_file_is_an_error(charades_raw, tmp_path):
    raw = tmp_path / "raw"
    shutil.copytree(charades_raw, raw)
    (raw / "Charades_v1_classes.txt").write_text("\n")
    result = CliRunner().invoke(cli.main, ["index", "--dataset", "charades", "--raw", str(raw), "--work",
                                           str(tmp_path / "w")], catch_exceptions=False)
    assert result.exit_code == 1 and "Charades_v1_classes.txt: no entries" in result.output


def test_a_stage_run_alone_says_what_is_now_out_of_date_and_an_empty_result_warns(charades_work, tmp_path):
    runner = CliRunner()
    work = tmp_path / "work"
    shutil.copytree(charades_work, work, symlinks=True)
    result = runner.invoke(cli.main, ["filter", "--work", str(work), "--set", "filter.tau=0.01"], catch_exceptions=False)
    assert result.exit_code == 0
    assert "warning: no frame kept; most (1305 of 1690) were dropped as deviation: is filter.tau" in result.output
    stale = f"warning: {work / 'shards'} is out of date: `prepare filter` ran after it"
    assert stale in result.output
    assert stale in runner.invoke(cli.main, ["verify", "--shards", str(work / "shards")], catch_exceptions=False).output
    assert stale in runner.invoke(cli.main, ["inspect", "--work", str(work)], catch_exceptions=False).output
    trained = runner.invoke(cli.main, ["train", "--shards", str(work / "shards"), "--out", str(tmp_path / "run"),
                                       "--steps", "1", "--set", "model.d_model=16", "--set", "model.ff=16",
                                       "--set", "model.layers=1", "--set", "model.heads=2"], catch_exceptions=False)
    assert trained.exit_code == 0 and stale in trained.output
    result = runner.invoke(cli.main, ["shard", "--work", str(work)], catch_exceptions=False)
    assert result.exit_code == 0 and "out of date" in result.output  # the report is now behind the shards
    assert "out of date" not in runner.invoke(cli.main, ["report", "--work", str(work)], catch_exceptions=False).output


def test_the_shards_record_the_settings_their_inputs_were_made_with(charades_work, tmp_path):
    """A stage records the settings of the stages before it from their manifests, never from its own command
    line; a single-stage command refuses a --set of another stage, which would apply nowhere."""
    from prepare.pipeline import run as run_stage
    from conftest import make_context

    work = tmp_path / "work"
    shutil.copytree(charades_work, work, symlinks=True)
    result = CliRunner().invoke(cli.main, ["shard", "--work", str(work), "--force", "--set", "filter.tau=9"],
                                catch_exceptions=False)
    assert result.exit_code == 2 and result.output.count("\n") == 1, result.output
    assert "filter.tau=9: `prepare shard` runs the shard stage alone, on filter's outputs" in result.output
    run_stage(make_context(work, ["filter.tau=9", "shard.compression=gzip"], force=True), "shard")
    recorded = json.loads((work / "shards" / "manifest.json").read_text())["parameters"]
    assert recorded["filter"]["tau"] == 1.0 and recorded["shard"]["compression"] == "gzip"
    assert recorded["filter"] == json.loads((work / "filter" / "_manifest.json").read_text())["parameters"]


def test_a_work_keeps_its_settings_so_that_the_suggested_prepare_run_does_not_undo_them(charades_work, charades_raw,
                                                                                         tmp_path):
    """As DVC keeps params.yaml beside its pipeline: a --set is kept in WORK/params.toml, `prepare run` (which the
    out-of-date warning suggests) starts from it, `prepare params --work` shows it, and setting a value back to the
    stage file's removes it."""
    runner = CliRunner()
    work = tmp_path / "work"
    shutil.copytree(charades_work, work, symlinks=True)
    kept = work / "params.toml"
    result = runner.invoke(cli.main, ["filter", "--work", str(work), "--set", "filter.tau=0.5"], catch_exceptions=False)
    assert result.exit_code == 0
    assert f"{kept}: filter.tau 1.0 -> 0.5 (kept: the next runs in this WORK start from it)" in result.output
    assert "[filter]\ntau = 0.5\n" in kept.read_text()
    run = ["run", "--dataset", "charades", "--raw", str(charades_raw), "--work", str(work)]
    result = runner.invoke(cli.main, run, catch_exceptions=False)
    assert result.exit_code == 0 and "params.toml" not in result.output
    assert "filter   up to date" in result.output and "shard    done" in result.output
    assert json.loads((work / "filter" / "_manifest.json").read_text())["parameters"]["tau"] == 0.5
    shown = runner.invoke(cli.main, ["params", "filter", "--work", str(work)], catch_exceptions=False).output
    assert f"filter.tau = 0.5    # {kept}" in shown and "filter.min_length = 30    # stages/filter.toml" in shown
    result = runner.invoke(cli.main, [*run, "--set", "filter.tau=1.0"], catch_exceptions=False)
    assert f"{kept}: filter.tau 0.5 -> 1.0 (kept" in result.output and "filter   done" in result.output
    assert "tau" not in kept.read_text()
    dry = runner.invoke(cli.main, ["filter", "--work", str(work), "--set", "filter.tau=3", "--dry-run"],
                        catch_exceptions=False)
    assert dry.exit_code == 0 and "params.toml" not in dry.output and "tau" not in kept.read_text()


@pytest.mark.parametrize("where", ["before", "after"])
def test_quiet_leaves_only_warnings_and_where_the_results_are(charades_work, charades_raw, tmp_path, where):
    from prepare.core import executor

    work = tmp_path / "work"
    shutil.copytree(charades_work, work, symlinks=True)
    args = ["run", "--dataset", "charades", "--raw", str(charades_raw), "--work", str(work)]
    loud = CliRunner().invoke(cli.main, args, catch_exceptions=False)
    quiet = CliRunner().invoke(cli.main, ["-q", *args] if where == "before" else [*args, "-q"], catch_exceptions=False)
    assert loud.exit_code == quiet.exit_code == 0
    assert "index    up to date" in loud.output and "rejected" in loud.output
    assert quiet.output.splitlines() == [f"report: {work / 'reports' / 'index.html'}"]
    assert executor.QUIET not in os.environ  # the command's end restores the environment
    with executor.progress(range(3), 3, "videos", show=True) as shown:
        assert not shown.disable
    os.environ[executor.QUIET] = "1"
    try:
        with executor.progress(range(3), 3, "videos", show=True) as hidden:
            assert hidden.disable
    finally:
        del os.environ[executor.QUIET]


def test_run_until_a_stage_stops_there(charades_raw, tmp_path):
    work = tmp_path / "work"
    result = CliRunner().invoke(cli.main, ["run", "--dataset", "charades", "--raw", str(charades_raw), "--work",
                                           str(work), "--until", "filter"], catch_exceptions=False)
    assert result.exit_code == 0 and (work / "filter" / "_manifest.json").exists()
    assert not (work / "shards").exists() and "report:" not in result.output
    result = CliRunner().invoke(cli.main, ["run", "--dataset", "charades", "--raw", str(charades_raw), "--work",
                                           str(work), "--no-report"], catch_exceptions=False)
    assert result.exit_code == 0 and (work / "shards" / "manifest.json").exists() and not (work / "reports").exists()
    assert "filter   up to date" in result.output


def test_a_run_takes_its_settings_from_one_file_and_params_shows_their_sources(charades_raw, tmp_path):
    config = tmp_path / "run.toml"
    config.write_text('[filter]\nmin_length = 20\ntau = 3.0\n[shard]\ncompression = "gzip"\n')
    result = CliRunner().invoke(cli.main, ["params", "--config", str(config), "--set", "filter.tau=2"],
                                catch_exceptions=False)
    assert result.exit_code == 0
    lines = result.output.splitlines()
    assert "filter.tau = 2.0    # --set" in lines and f"filter.min_length = 20    # {config}" in lines
    assert "filter.min_confidence = 0.1    # stages/filter.toml" in lines
    echoed = tmp_path / "echoed.toml"  # what params prints is itself a settings file
    echoed.write_text(result.output)
    again = CliRunner().invoke(cli.main, ["params", "filter", "--config", str(echoed)], catch_exceptions=False)
    assert [line.split("#")[0] for line in again.output.splitlines()] == \
        [line.split("#")[0] for line in lines if line.startswith("filter.")]
    work = tmp_path / "work"
    result = CliRunner().invoke(cli.main, ["run", "--dataset", "charades", "--raw", str(charades_raw), "--work",
                                           str(work), "--config", str(config), "--no-report"], catch_exceptions=False)
    assert result.exit_code == 0
    assert json.loads((work / "filter" / "_manifest.json").read_text())["parameters"]["min_length"] == 20
    config.write_text("[filter]\nmin_lenth = 20\n")
    result = CliRunner().invoke(cli.main, ["run", "--dataset", "charades", "--raw", str(charades_raw), "--work",
                                           str(work), "--config", str(config)], catch_exceptions=False)
    assert result.exit_code == 1 and result.output.startswith(
        f"Error: {config}: filter.min_lenth: unknown parameter; did you mean filter.min_length? (known: filter.tau, filter.min_confidence, "
        "filter.max_bad_joints, filter.min_length, ") and len(result.output.strip().splitlines()) == 1


def test_help_lists_the_commands_in_pipeline_order_and_in_full():
    output = CliRunner().invoke(cli.main, ["--help"], catch_exceptions=False).output
    listed = output[output.index("Prepare a dataset"):].splitlines()
    order = [line.split()[0] for line in listed if line[:2] == "  " and line[2:3] != " " and
             line.split()[0] in cli.main.commands]
    assert order[:7] == ["sample", "index", "extract", "filter", "shard", "report", "run"]
    assert order.index("inspect") < order.index("train") and not any(line.rstrip().endswith("...") for line in listed)
    flat = " ".join(output.split())
    for name, command in cli.main.commands.items():
        assert " ".join(command.help.split("\n")[0].split()) in flat, name  # the whole first line, not cut


def test_verbose_works_after_the_command_too(charades_work, tmp_path, caplog):
    import logging
    work = tmp_path / "work"
    shutil.copytree(charades_work, work, symlinks=True)
    caplog.handler.setLevel(logging.INFO)
    logging.getLogger().setLevel(logging.ERROR)  # as without -v: INFO records are not even made
    result = CliRunner().invoke(cli.main, ["filter", "--work", str(work), "--set", "filter.tau=2", "-v"],
                                catch_exceptions=False)
    assert result.exit_code == 0
    assert "filter: parameters changed: tau 1.0 -> 2.0" in caplog.text


@pytest.mark.parametrize("args, wrong", [(["sample", "--help"], "the number of cores"),
                                         (["evaluate", "--split", "val", "--checkpoint", "x", "--shards", "."], None)])
def test_defaults_in_help_are_true_and_choices_are_checked(args, wrong):
    result = CliRunner().invoke(cli.main, args, catch_exceptions=False)
    if wrong:
        assert wrong not in result.output and "[default: 1;" in " ".join(result.output.split())
    else:
        assert result.exit_code == 2 and "'val' is not one of 'train', 'test'" in result.output


def test_a_work_folder_made_for_another_dataset_is_refused(charades_raw, charades_work, tmp_path):
    work = tmp_path / "work"
    shutil.copytree(charades_work, work, symlinks=True)
    before = (work / "index" / "_manifest.json").read_bytes()
    result = CliRunner().invoke(cli.main, ["run", "--dataset", "charades-ego", "--raw", str(charades_raw), "--work",
                                           str(work)], catch_exceptions=False)
    assert result.exit_code == 1 and result.output.count("\n") == 1, result.output
    assert "holds the charades dataset, not charades-ego: give another --work" in result.output
    assert (work / "index" / "_manifest.json").read_bytes() == before


def test_ctrl_c_in_a_run_names_the_stage_and_exits_130(charades_raw, charades_work, tmp_path, monkeypatch):
    from prepare.pipeline import selection

    work = tmp_path / "work"
    shutil.copytree(charades_work, work, symlinks=True)

    def pressed(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(selection, "work", pressed)
    result = CliRunner().invoke(cli.main, ["run", "--dataset", "charades", "--raw", str(charades_raw), "--work",
                                           str(work), "--set", "filter.tau=2"], catch_exceptions=False)
    assert result.exit_code == 130 and "interrupted in filter; rerun to resume" in result.output, result.output
    assert "Aborted" not in result.output


def test_params_train_prints_the_trainer_settings_with_their_sources():
    result = CliRunner().invoke(cli.main, ["params", "train", "--set", "train.lr=2e-3", "--set", "d_model=96"],
                                catch_exceptions=False)
    assert result.exit_code == 0
    lines = result.output.splitlines()
    assert "train.lr = 0.002    # --set" in lines and "model.d_model = 96    # --set" in lines
    assert "model.timing = \"none\"    # stages/train.toml" in lines and all(l.startswith(("model.", "train.")) for l in lines)
    result = CliRunner().invoke(cli.main, ["params", "train", "--set", "train.lrr=1"], catch_exceptions=False)
    assert result.exit_code == 2 and "train.lrr: unknown setting; did you mean train.lr?" in result.output


def test_a_trainer_config_file_is_read_as_its_settings_and_set_wins_over_it(tmp_path):
    config = tmp_path / "small.toml"
    config.write_text('[model]\nd_model = 64\ntiming = "spans"\n[train]\nlr = 2e-3\n')
    result = CliRunner().invoke(cli.main, ["params", "train", "--config", str(config), "--set", "train.lr=1e-3"],
                                catch_exceptions=False)
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    assert f"model.d_model = 64    # {config}" in lines and f'model.timing = "spans"    # {config}' in lines
    assert "train.lr = 0.001    # --set" in lines and "model.heads = 4    # stages/train.toml" in lines
    config.write_text("[filter]\ntau = 1.5\n")
    result = CliRunner().invoke(cli.main, ["params", "train", "--config", str(config)], catch_exceptions=False)
    assert result.exit_code == 1 and f"{config}: [filter]: a trainer config holds only [model] and [train] tables" \
        in result.output
    config.write_text("[model]\nd_modle = 64\n")
    script = ("import sys\nfrom prepare import cli\ntry:\n    cli.main(['train', '--shards', sys.argv[1], '--out', sys.argv[2], "
              "'--config', sys.argv[3]])\nexcept SystemExit as exc:\n    print(exc.code, 'torch' in sys.modules)\n")
    done = subprocess.run([sys.executable, "-c", script, str(tmp_path), str(tmp_path / "run"), str(config)],
                          capture_output=True, text=True, check=True)
    assert done.stdout.split() == ["1", "False"] and done.stderr.startswith(  # a bad file: its name, and exit 1
        f"Error: {config}: model.d_modle: unknown setting; did you mean model.d_model?")


def test_a_bad_trainer_setting_is_refused_before_torch_loads(tmp_path):
    script = ("import sys\nfrom prepare import cli\ntry:\n    cli.main(['train', '--shards', sys.argv[1], '--out', sys.argv[2], "
              "'--set', 'model.dmodel=3'])\nexcept SystemExit as exc:\n    print(exc.code, 'torch' in sys.modules)\n")
    done = subprocess.run([sys.executable, "-c", script, str(tmp_path), str(tmp_path / "run")], capture_output=True,
                          text=True, check=True)
    assert done.stdout.split() == ["2", "False"]
    assert done.stderr.startswith("Error: --set model.dmodel: unknown setting; did you mean model.d_model?")


def test_a_rerun_with_nothing_to_do_imports_no_rotations_and_no_progress_bars(charades_work, tmp_path):
    work = tmp_path / "work"
    shutil.copytree(charades_work, work, symlinks=True)
    script = ("import sys\nfrom prepare import cli\ntry:\n    cli.main(['-q', 'run', '--work', sys.argv[1]])\n"
              "except SystemExit as exc:\n"
              "    print(exc.code, *sorted(m for m in ('scipy.spatial', 'tqdm') if m in sys.modules))\n")
    done = subprocess.run([sys.executable, "-c", script, str(work)], capture_output=True, text=True, check=True)
    assert done.stdout.split() == ["0"], done.stdout + done.stderr  # a quarter of a second less to start


def test_status_says_which_stages_would_run_and_why_and_changes_nothing(charades_work, tmp_path):
    work = tmp_path / "work"
    shutil.copytree(charades_work, work, symlinks=True)
    before = sorted((p.relative_to(work), p.stat().st_mtime_ns) for p in work.rglob("*"))

    def status(*args):
        result = CliRunner().invoke(cli.main, ["status", "--work", str(work), *args], catch_exceptions=False)
        assert result.exit_code == 0, result.output
        return result.output

    assert status().splitlines() == [f"{s:<8} up to date" for s in ("index", "extract", "filter", "shard", "report")]
    lines = status("--set", "filter.tau=1.5").splitlines()
    assert lines[:2] == ["index    up to date", "extract  up to date"]
    assert lines[2].startswith("filter   would run: parameters changed: ") and "tau 1.0 -> 1.5" in lines[2]
    assert lines[3:] == ["shard    would run: filter runs before it", "report   would run: filter runs before it"]
    assert sorted((p.relative_to(work), p.stat().st_mtime_ns) for p in work.rglob("*")) == before  # nothing written
    shard = next((work / "shards").glob("*.h5"))
    shard.unlink()
    found = json.loads(status("--json"))
    assert found["dataset"] == "charades" and [s["up_to_date"] for s in found["stages"]] == [True, True, True, False,
                                                                                            False]
    assert found["stages"][3]["why"] == f"its outputs changed since it wrote them: {shard.name} missing"


def test_verify_params_and_diff_speak_json(charades_work, tmp_path):
    work = tmp_path / "work"
    shutil.copytree(charades_work, work, symlinks=True)
    result = CliRunner().invoke(cli.main, ["verify", "--shards", str(work / "shards"), "--json"], catch_exceptions=False)
    assert result.exit_code == 0 and json.loads(result.output) == {"shards": str(work / "shards"), "ok": True,
                                                                   "problems": []}
    result = CliRunner().invoke(cli.main, ["params", "filter", "--set", "filter.tau=1.5", "--json"],
                                catch_exceptions=False)
    assert json.loads(result.output)["filter"]["tau"] == {"value": 1.5, "source": "--set"}
    result = CliRunner().invoke(cli.main, ["diff", str(charades_work), str(work), "--json"], catch_exceptions=False)
    assert result.exit_code == 0 and json.loads(result.output)["same"] is True
    result = CliRunner().invoke(cli.main, ["inspect", "--work", str(work), "--json"], catch_exceptions=False)
    totals = json.loads(result.output)
    assert totals["dataset"] == "charades" and totals["frames_in"] == totals["frames_kept"] + sum(
        totals["frames_dropped"].values())
    result = CliRunner().invoke(cli.main, ["inspect", "--work", str(work), "S0001", "--json"], catch_exceptions=False)
    video = json.loads(result.output)
    runs = {(r["start"], r["end"]): r["reason"] for r in video["runs"]}
    assert sum(end - start for start, end in runs) == video["frames"] - video["kept"]  # every dropped frame, once
    assert set(runs.values()) <= set(totals["frames_dropped"]) and video["segments"][0]["sequence"] == "S0001_0"
    next((work / "shards").glob("*.h5")).write_bytes(b"not a shard")
    result = CliRunner().invoke(cli.main, ["verify", "--shards", str(work / "shards"), "--json"], catch_exceptions=False)
    found = json.loads(result.output)
    assert result.exit_code == 1 and found["ok"] is False and found["problems"]


def test_shell_completion_works_as_the_readme_says():
    done = subprocess.run([str(Path(sys.executable).parent / "prepare")], env={**os.environ,
                          "_PREPARE_COMPLETE": "bash_source"}, capture_output=True, text=True)
    assert done.returncode == 0 and "complete -o nosort -F _prepare_completion prepare" in done.stdout
    done = subprocess.run([str(Path(sys.executable).parent / "prepare")], capture_output=True, text=True, env={
        **os.environ, "_PREPARE_COMPLETE": "bash_complete", "COMP_WORDS": "prepare sta", "COMP_CWORD": "1"})
    assert "plain,status" in done.stdout.splitlines()


def test_each_run_leaves_a_log_in_work_whatever_the_terminal_shows(charades_raw, tmp_path):
    work = tmp_path / "work"
    args = ["run", "--dataset", "charades", "--raw", str(charades_raw), "--work", str(work), "--no-report"]
    assert CliRunner().invoke(cli.main, ["-q", *args], catch_exceptions=False).exit_code == 0
    result = CliRunner().invoke(cli.main, [*args, "--set", "filter.tau=1.5"], catch_exceptions=False)
    assert result.exit_code == 0 and "parameters changed" not in result.output  # -v was not given
    first, second = sorted((work / "logs").glob("run-*.log"))
    text = first.read_text()
    assert "INFO index    done" in text and "INFO shard    done" in text and text.rstrip().endswith("INFO done")
    text = second.read_text()
    assert "INFO index    up to date" in text and "filter: parameters changed: " in text and "tau 1.0 -> 1.5" in text
    shutil.rmtree(work / "index")
    (work / "index").write_text("")  # a file where the index folder goes: the run stops
    result = CliRunner().invoke(cli.main, args, catch_exceptions=False)
    assert result.exit_code == 1
    last = sorted((work / "logs").glob("run-*.log"))[-1].read_text().rstrip().splitlines()[-1]
    assert " ERROR stopped: " in last


def test_a_video_id_a_spreadsheet_would_run_is_written_as_text(charades_raw, tmp_path):
    raw = tmp_path / "raw"
    shutil.copytree(charades_raw, raw, symlinks=True)
    annotations = raw / "Charades_v1_train.csv"
    lines = annotations.read_text().splitlines()
    lines.append("=1+2" + lines[1][lines[1].index(","):])  # an id with no video: rejected, and listed
    annotations.write_text("\n".join(lines) + "\n")
    result = CliRunner().invoke(cli.main, ["index", "--dataset", "charades", "--raw", str(raw), "--work",
                                           str(tmp_path / "w")], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    text = (tmp_path / "w" / "index" / "videos.csv").read_text()
    assert "\n'=1+2," in text and "\n=1+2," not in text
    from prepare.pipeline import index
    assert "=1+2" in {row["id"] for row in index.videos(tmp_path / "w")}  # read back as it was


def test_a_stopped_run_is_one_line_on_the_terminal_and_the_whole_story_in_its_log(charades_raw, tmp_path):
    work = tmp_path / "work"
    work.mkdir()
    (work / "index").write_text("")  # a file where the index folder goes: the run stops
    for quiet in (["-q"], []):
        done = subprocess.run([sys.executable, "-m", "prepare", *quiet, "run", "--dataset", "charades", "--raw",
                               str(charades_raw), "--work", str(work), "--no-report"], capture_output=True, text=True)
        errors = [line for line in done.stderr.splitlines() if not line.startswith(("index ", "extract "))]
        assert done.returncode == 1 and errors == [f"Error: {work / 'index' / '_manifest.json'}: Not a directory"], \
            done.stderr
    log = sorted((work / "logs").glob("run-*.log"))[-1].read_text()
    assert " ERROR stopped: NotADirectoryError: " in log


def test_inspect_warns_of_a_table_edited_by_hand_as_status_does(charades_work, tmp_path):
    work = tmp_path / "work"
    shutil.copytree(charades_work, work, symlinks=True)
    for args in (["inspect", "--work", str(work)], ["inspect", "--work", str(work), "S0001"]):
        assert "warning" not in CliRunner().invoke(cli.main, args, catch_exceptions=False).output
    with open(work / "filter" / "frames.csv", "a") as f:
        f.write("S0001,1,2,1,deviation,deviation,edited,1,1.0,0\n")
    status = CliRunner().invoke(cli.main, ["status", "--work", str(work)], catch_exceptions=False).output
    assert "filter   would run: its outputs changed since it wrote them: frames.csv changed" in status
    for args in (["inspect", "--work", str(work)], ["inspect", "--work", str(work), "S0001"]):
        shown = CliRunner().invoke(cli.main, args, catch_exceptions=False).output
        assert f"warning: {work / 'filter'}: its outputs changed since it wrote them: frames.csv changed" in shown
