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
    assert subprocess.run([str(ROOT / ".venv" / "bin" / "prepare"), "verify", "--shards", str(work / "shards")]).returncode == 0


def test_make_demo_ends_with_the_report(tmp_path):
    done = make("demo", f"WORK={tmp_path / 'work'}")
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().splitlines()[-1] == f"report: {tmp_path / 'work' / 'reports' / 'index.html'}"


def test_make_help_lists_the_targets():
    out = make("help").stdout
    for target in ("setup", "prepare", "demo", "train", "paper", "test", "bench", "bench-train"):
        assert f"  {target} " in out


def test_the_installed_wheel_runs_the_sample_outside_the_checkout(tmp_path):
    """``pip install .`` (not editable) carries the stage settings and layouts: a run needs no checkout."""
    python = ROOT / ".venv" / "bin" / "python"
    source = tmp_path / "source"  # a clean copy: no build folder left from an earlier wheel
    shutil.copytree(ROOT, source, ignore=shutil.ignore_patterns(".*", "build", "*.egg-info", "__pycache__"))
    built = subprocess.run([str(python), "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation",
                            "-w", str(tmp_path / "dist"), str(source)], capture_output=True, text=True)
    assert built.returncode == 0, built.stderr
    wheel = next((tmp_path / "dist").glob("prepare-*.whl"))
    venv = tmp_path / "venv"
    subprocess.run([str(python), "-m", "venv", "--without-pip", str(venv)], check=True)
    site = next((venv / "lib").glob("python3*/site-packages"))
    # The dependencies come from the checkout's environment; the package itself only from the wheel.
    deps = subprocess.run([str(python), "-c", "import numpy, os; print(os.path.dirname(os.path.dirname(numpy.__file__)))"],
                          capture_output=True, text=True, check=True).stdout.strip()
    (site / "deps.pth").write_text(deps + "\n")
    subprocess.run([str(python), "-m", "pip", "install", "--quiet", "--no-deps", "--target", str(site), str(wheel)],
                   check=True)
    run = dict(cwd=tmp_path, capture_output=True, text=True, env={"PATH": "/usr/bin:/bin", "HOME": str(tmp_path)})
    where = subprocess.run([str(venv / "bin" / "python"), "-c", "import prepare; print(prepare.__file__)"], **run)
    assert where.stdout.startswith(str(site)), where.stdout + where.stderr
    tool = [str(venv / "bin" / "python"), "-m", "prepare"]
    assert subprocess.run([*tool, "sample", "--dataset", "charades", "--out", "raw", "--videos", "3"], **run).returncode == 0
    done = subprocess.run([*tool, "run", "--dataset", "charades", "--raw", "raw", "--work", "work", "--jobs", "1"], **run)
    assert done.returncode == 0, done.stderr
    assert subprocess.run([*tool, "verify", "--shards", "work/shards"], **run).returncode == 0


def test_setup_with_a_new_torch_index_reinstalls_torch_from_it(tmp_path):
    """`make setup TORCH_INDEX=...` after `make demo` built .venv from PyPI must not say "Nothing to be done"."""
    venv = tmp_path / "venv"
    venv.mkdir()
    (venv / ".installed").touch()

    def dry(*args):
        return make("-n", f"VENV={venv}", "-o", f"{venv}/.installed", "setup", *args).stdout

    index = "https://download.pytorch.org/whl/cpu"
    assert f"--force-reinstall --no-deps -c constraints.txt --index-url {index} torch" in dry(f"TORCH_INDEX={index}")
    (venv / ".torch-index").write_text(index + "\n")
    assert "pip" not in dry(f"TORCH_INDEX={index}")  # installed from that index already
    assert "--index-url https://example.org/whl torch" in dry("TORCH_INDEX=https://example.org/whl")
    assert "pip" not in dry()  # no index asked for: torch stays as installed
