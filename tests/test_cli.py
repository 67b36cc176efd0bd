import json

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
    result = CliRunner().invoke(cli.main, [*path, "--help"])
    assert result.exit_code == 0
    assert command.help and len(command.help.split()) >= 5
    assert result.output.startswith("Usage: ") and " ".join(path) in result.output.splitlines()[0]
    assert " ".join(command.help.split("\n")[0].split()) in " ".join(result.output.split())  # the help is shown


def test_sample_index_and_run_through_the_cli(tmp_path):
    runner = CliRunner()
    raw, work = tmp_path / "raw", tmp_path / "work"
    assert runner.invoke(cli.main, ["sample", "--dataset", "charades", "--out", str(raw), "--videos", "3"]).exit_code == 0
    result = runner.invoke(cli.main, ["index", "--dataset", "charades", "--raw", str(raw), "--work", str(work)])
    assert result.exit_code == 0, result.output
    assert (work / "index" / "videos.csv").read_text().count("\n") == 4
    result = runner.invoke(cli.main, ["run", "--dataset", "charades", "--raw", str(raw), "--work", str(work),
                                      "--jobs", "1", "--set", "filter.min_length=20"])
    assert result.exit_code == 0, result.output
    assert json.loads((work / "filter" / "_manifest.json").read_text())["parameters"]["min_length"] == 20
    assert runner.invoke(cli.main, ["verify", str(work / "shards")]).exit_code == 0
    result = runner.invoke(cli.main, ["inspect", str(work)])
    assert result.exit_code == 0 and "frames in" in result.output
    result = runner.invoke(cli.main, ["inspect", str(work), "S0002"])
    assert result.exit_code == 0 and "S0002_1  frames 50-80 (30)" in result.output


def test_bad_usage_exits_2_and_domain_errors_exit_1(tmp_path):
    runner = CliRunner()
    result = runner.invoke(cli.main, ["filter", "--work", str(tmp_path), "--set", "filter.tua=2"])
    assert result.exit_code == 2 and "unknown parameter filter.tua" in result.output
    result = runner.invoke(cli.main, ["filter", "--work", str(tmp_path), "--set", "filter.tau=high"])
    assert result.exit_code == 2 and "filter.tau must be float" in result.output
    result = runner.invoke(cli.main, ["filter", "--work", str(tmp_path)])
    assert result.exit_code == 1 and "the extract stage has not completed" in result.output
    (tmp_path / "raw").mkdir()
    result = runner.invoke(cli.main, ["index", "--dataset", "charades", "--raw", str(tmp_path / "raw"),
                                      "--work", str(tmp_path / "w")])
    assert result.exit_code == 1 and "no annotation file found" in result.output
    result = runner.invoke(cli.main, ["verify", str(tmp_path)])
    assert result.exit_code == 1 and "manifest.json: not found" in result.output


def test_module_entry_point():
    import subprocess
    import sys
    done = subprocess.run([sys.executable, "-m", "prepare", "--help"], capture_output=True, text=True)
    assert done.returncode == 0 and "Turn action-recognition recordings" in done.stdout
