"""Faults of the machine, not of the input: a full disk, a read-only WORK, a file this user may not read, two
runs at once. Each is one line and a non-zero exit, caches nothing, and the next run gives the same outputs.

The disk tests mount a small tmpfs, which needs root; elsewhere they are skipped with the reason.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import uuid
from pathlib import Path

import pytest
from click.testing import CliRunner

from prepare import cli
from prepare.formats import charades
from prepare.pipeline import shard


def _can_mount() -> str | None:
    """Why a tmpfs cannot be mounted here, or None."""
    if os.geteuid() != 0:
        return "mounting a small tmpfs needs root"
    probe = Path(f"/tmp/prepare-mount-probe-{uuid.uuid4().hex}")
    probe.mkdir()
    try:
        done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(probe)], capture_output=True)
        if done.returncode:
            return f"cannot mount a tmpfs here ({done.stderr.decode().strip()})"
        subprocess.run(["umount", str(probe)], check=True)
        return None
    except FileNotFoundError:
        return "no mount command"
    finally:
        probe.rmdir()


NO_MOUNT = _can_mount()
needs_mount = pytest.mark.skipif(NO_MOUNT is not None, reason=str(NO_MOUNT))


@contextlib.contextmanager
def tmpfs(path: Path, size: str):
    path.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], check=True)
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=True)


def prepare(*args: str):
    return CliRunner().invoke(cli.main, list(args), catch_exceptions=False)


def outputs(work: Path) -> dict[str, bytes]:
    """What a user reads: the shards and the filter tables."""
    found = {f"shards/{p.name}": p.read_bytes() for p in sorted((work / "shards").glob("*"))
             if p.suffix in (".h5", ".csv")}
    return found | {f"filter/{p.name}": p.read_bytes() for p in sorted((work / "filter").glob("*.csv"))}


def one_line_error(result) -> str:
    lines = result.output.strip().splitlines()
    assert result.exit_code == 1 and "Traceback" not in result.output, result.output
    return lines[-1]


@needs_mount
@pytest.mark.parametrize("free_kb", [600, 2200, 3000])
def test_a_full_disk_stops_the_run_in_one_line_and_the_next_run_finishes_it(free_kb, charades_raw, charades_work,
                                                                            tmp_path):
    with tmpfs(tmp_path / "disk", "24m") as disk:
        filler = disk / "filler"
        with open(filler, "wb") as f:  # leave free_kb: the run stops in a different stage for each
            f.write(b"\0" * (os.statvfs(disk).f_bavail * os.statvfs(disk).f_frsize - free_kb * 1024))
        work = disk / "work"
        args = ("run", "--dataset", "charades", "--raw", str(charades_raw), "--work", str(work), "--jobs", "1")
        line = one_line_error(prepare(*args))
        assert line.startswith("Error: ") and "no space left on device" in line.lower()
        filler.unlink()
        result = prepare(*args)
        assert result.exit_code == 0, result.output
        assert outputs(work) == outputs(charades_work)  # nothing cached from the failed run: no frame lost
        assert shard.verify(work / "shards") == []
        assert not list(work.glob(".*.partial")) and not list(work.rglob(".*.partial"))


@needs_mount
def test_a_read_only_work_folder_is_one_line_and_its_outputs_stay_good(charades_raw, charades_work, tmp_path):
    with tmpfs(tmp_path / "disk", "32m") as disk:
        work = disk / "work"
        args = ("run", "--dataset", "charades", "--raw", str(charades_raw), "--work", str(work), "--no-report")
        assert prepare(*args).exit_code == 0
        subprocess.run(["mount", "-o", "remount,ro", str(disk)], check=True)
        line = one_line_error(prepare(*args, "--force"))
        assert "Read-only file system" in line and str(work) in line
        assert prepare("verify", "--shards", str(work / "shards")).exit_code == 0 and outputs(work) == outputs(charades_work)
        assert prepare("inspect", "--work", str(work)).exit_code == 0  # reading needs no write


def test_an_annotation_file_this_user_may_not_read_is_one_line(charades_raw, tmp_path, monkeypatch):
    def denied(path, *args, **kwargs):
        raise PermissionError(13, "Permission denied", str(path))  # as a non-root user meets a 0600 file

    monkeypatch.setattr(charades, "open", denied, raising=False)
    line = one_line_error(prepare("index", "--dataset", "charades", "--raw", str(charades_raw),
                                  "--work", str(tmp_path / "work")))
    assert line == f"Error: {charades_raw / 'Charades_v1_train.csv'}: Permission denied"
    assert not (tmp_path / "work" / "index" / "_manifest.json").exists()


def test_two_runs_at_once_on_one_work_folder(charades_raw, charades_work, tmp_path):
    """Started together, one run works and the other is refused in one line; the outputs are those of one run."""
    refused = 0
    for attempt in range(3):  # the second may start after the first has finished: then both succeed
        work = tmp_path / f"work{attempt}"
        command = [sys.executable, "-m", "prepare", "run", "--dataset", "charades", "--raw", str(charades_raw),
                   "--work", str(work), "--jobs", "1"]
        runs = [subprocess.Popen(command, stderr=subprocess.PIPE, text=True) for _ in range(2)]
        done = [(r.wait(timeout=300), r.stderr.read()) for r in runs]
        for code, err in done:
            assert code == 0 or (code == 1 and "another prepare command is working in this folder" in err
                                 and "Traceback" not in err), err
        refused += sum(code == 1 for code, _ in done)
        assert sum(code == 0 for code, _ in done) >= 1
        assert outputs(work) == outputs(charades_work) and shard.verify(work / "shards") == []
        if refused:
            break
    assert refused, "the two runs never overlapped"


def test_a_command_refused_by_the_lock_writes_nothing(charades_raw, charades_work, tmp_path):
    import fcntl
    import shutil

    work = tmp_path / "work"
    shutil.copytree(charades_work, work, symlinks=True)
    kept = work / "params.toml"
    before = kept.read_bytes() if kept.exists() else None
    fd = os.open(work / ".lock", os.O_RDWR | os.O_CREAT, 0o644)  # another command holds WORK
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        result = CliRunner().invoke(cli.main, ["run", "--dataset", "charades", "--raw", str(charades_raw), "--work",
                                               str(work), "--set", "filter.tau=0.5", "--no-report"],
                                    catch_exceptions=False)
    finally:
        os.close(fd)
    assert result.exit_code == 1 and "another prepare command is working in this folder" in result.output
    assert (kept.read_bytes() if kept.exists() else None) == before  # the refused setting is not kept
