"""`make prepare` end to end on the sample, twice: the second run does nothing and the shards are unchanged."""

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

pytestmark = pytest.mark.skipif(shutil.which("make") is None, reason="make is not installed")


def make(*args):
    return subprocess.run(["make", "--no-print-directory", "-C", str(ROOT), *args], capture_output=True, text=True)


def test_make_prepare_twice_is_a_no_op_with_identical_shards(tmp_path):
    work = tmp_path / "work"
    first = make("prepare", f"WORK={work}", "JOBS=2")
    assert first.returncode == 0, first.stderr
    shards = {p.name: p.read_bytes() for p in (work / "shards").iterdir()}
    second = make("prepare", f"WORK={work}", "JOBS=2")
    assert second.returncode == 0, second.stderr
    assert second.stderr.count("up to date") == 5 and " done " not in second.stderr
    assert {p.name: p.read_bytes() for p in (work / "shards").iterdir()} == shards
    assert subprocess.run([str(ROOT / ".venv" / "bin" / "prepare"), "verify", str(work / "shards")]).returncode == 0


def test_make_demo_ends_with_the_report(tmp_path):
    done = make("demo", f"WORK={tmp_path / 'work'}")
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().splitlines()[-1] == f"report: {tmp_path / 'work' / 'reports' / 'index.html'}"


def test_make_help_lists_the_targets():
    out = make("help").stdout
    for target in ("setup", "prepare", "demo", "train", "test", "bench", "bench-train"):
        assert f"  {target} " in out
