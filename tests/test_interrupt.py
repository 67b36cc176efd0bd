"""Ctrl-C at any moment of `prepare run`: one line, exit status 130, no traceback, no worker left behind, and
WORK as resumable as after any other stop (the next run completes it, with the same shards).

The command runs as a real process in a session of its own, and SIGINT goes to its whole process group, as
a terminal's Ctrl-C does: the pool's workers get it too. The moments are taken from an uninterrupted run's
own timeline (its first second, and around each stage's start, where the stage's first work goes to the
pool), so that they follow the speed of the machine.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

BOUND_S = 15  # the most a command may take to end after Ctrl-C
# How a shell reports SIGINT, 130: an exit with that status, or an end by the signal (CPython ends so, whatever
# the program's exit status, once a KeyboardInterrupt went through an exec of a string, as scipy's import does)
SIGINT_STATUS = (130, -signal.SIGINT)
NOT_SHOWN = ("Traceback", "KeyboardInterrupt", "ForkProcess", "InvalidStateError", "Aborted")
STAGE_LINE = re.compile(r"^(\w+)\s+done \((\d+\.\d+) s\)")


def command(raw: Path, work: Path, *more: str) -> list[str]:
    return [sys.executable, "-m", "prepare", "run", "--dataset", "charades", "--raw", str(raw), "--work", str(work),
            "--jobs", "2", *more]


def start(args: list[str], cwd: Path) -> subprocess.Popen:
    """The command in a session (and process group) of its own, its output merged, as text."""
    return subprocess.Popen(args, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True, env={**os.environ, "OMP_NUM_THREADS": "1"})


def completed(args: list[str], cwd: Path) -> str:
    """The output of the command, run to its end, which must be a success."""
    child = start(args, cwd)
    output, _ = child.communicate()
    assert child.returncode == 0, output
    return output


def unguarded_start() -> float:
    """Seconds from the start of a process to the moment the command holds Ctrl-C: Python's own start and the
    modules imported before ``prepare.cli`` holds it (``prepare.core.interrupts``), when no program can catch
    it (no moment of the command); the slowest of three, as a busy machine may take longer."""
    took = []
    for _ in range(3):
        began = time.monotonic()
        subprocess.run([sys.executable, "-c", "import prepare.core.interrupts"], check=True)
        took.append(time.monotonic() - began)
    return max(took)


def timeline(args: list[str], cwd: Path) -> tuple[float, dict[str, float]]:
    """An uninterrupted run: its duration and when each stage started, in seconds from the command's start
    (a stage's line comes when it ends and says how long it took)."""
    began = time.monotonic()
    child = start(args, cwd)
    starts, lines = {}, []
    for line in child.stdout:
        lines.append(line)
        if found := STAGE_LINE.match(line):
            starts[found[1]] = time.monotonic() - began - float(found[2])
    assert child.wait() == 0, "".join(lines)
    return time.monotonic() - began, starts


def left_in(group: int) -> list[str]:
    """The processes still running in a process group (zombies aside), each as `pid name`."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            text = stat.read_text()
        except OSError:
            continue
        name, fields = text[text.index("(") + 1:text.rindex(")")], text[text.rindex(")") + 2:].split()
        if int(fields[2]) == group and fields[0] != "Z":
            found.append(f"{stat.parent.name} {name}")
    return found


def interrupted(args: list[str], cwd: Path, at: float) -> str | None:
    """Run the command, press Ctrl-C ``at`` seconds after its start; what was wrong with how it ended, None
    when all was right, or "finished" when it ended before the press."""
    began = time.monotonic()
    child = start(args, cwd)
    time.sleep(max(0.0, at - (time.monotonic() - began)))
    if child.poll() is not None:
        child.communicate()
        return "finished"
    os.killpg(child.pid, signal.SIGINT)
    pressed = time.monotonic()
    try:
        output, _ = child.communicate(timeout=BOUND_S)
    except subprocess.TimeoutExpired:
        os.killpg(child.pid, signal.SIGKILL)
        output, _ = child.communicate()
        return f"still running {BOUND_S} s after Ctrl-C:\n{output}"
    took = time.monotonic() - pressed
    for _ in range(50):  # the workers end with the command (or within moments of it)
        if not (stray := left_in(child.pid)):
            break
        time.sleep(0.1)
    said = [line for line in output.splitlines() if "interrupted" in line]
    problems = [*([f"exit status {child.returncode}"] if child.returncode not in SIGINT_STATUS else []),
                *([f"{len(said)} lines about the interruption"] if len(said) != 1 else []),
                *[f"{word!r} in the output" for word in NOT_SHOWN if word in output],
                *([f"processes left behind: {', '.join(stray)}"] if stray else [])]
    return f"{'; '.join(problems)} ({took:.1f} s after Ctrl-C):\n{output}" if problems else None


def shards(work: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted((work / "shards").glob("*.h5"))}


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads the process table from /proc")
def test_ctrl_c_at_any_moment_of_a_run_is_one_line_and_exit_130_and_the_rerun_completes(charades_raw, tmp_path):
    expected, work = tmp_path / "expected", tmp_path / "work"
    completed(command(charades_raw, expected), tmp_path)
    # Each press lands on the WORK the earlier ones left; --force redoes every stage, so that the moments
    # fall where they did in this uninterrupted run
    took, starts = timeline(command(charades_raw, expected, "--force"), tmp_path)
    assert set(starts) == {"index", "extract", "filter", "shard", "report"}, starts
    early = 2 * unguarded_start()  # the first second: loading, reading the options, opening WORK
    moments = sorted({round(t, 3) for t in [*(early + d for d in (0, 0.1, 0.25, 0.45, 0.7)),
                                            *(s + d for s in starts.values() for d in (-0.03, 0.01, 0.04))]
                      if 0 < t < 0.95 * took})
    outcomes = {at: interrupted(command(charades_raw, work, "--force"), tmp_path, at) for at in moments}
    wrong = {at: how for at, how in outcomes.items() if how not in (None, "finished")}
    assert not wrong, "\n\n".join(f"Ctrl-C at {at:.2f} s of {took:.2f} s: {how}" for at, how in wrong.items())
    assert sum(how is None for how in outcomes.values()) >= 15, outcomes
    completed(command(charades_raw, work), tmp_path)  # the rerun after all that
    assert shards(work) == shards(expected) and shards(work)
