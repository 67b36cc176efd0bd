"""The Dask backend: the same bytes as the process pool, and the same rule for errors (bad input is a
rejection, anything else stops the stage), a worker that cannot see WORK or RAW, and Dask kept optional."""

from __future__ import annotations

import io
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from prepare import cli
from prepare.core import executor
from prepare.core.errors import PrepareError, WorkError

pytest.importorskip("distributed")


def prepare(*args: str):
    return CliRunner().invoke(cli.main, list(args), catch_exceptions=False)


def outputs(work: Path) -> dict[str, bytes]:
    """What a user reads: the shards, the filter tables and the index (all deterministic for one RAW)."""
    found = {f"shards/{p.name}": p.read_bytes() for p in sorted((work / "shards").glob("*"))
             if p.suffix in (".h5", ".csv")}
    found |= {f"filter/{p.name}": p.read_bytes() for p in sorted((work / "filter").glob("*.csv"))}
    return found | {"index/videos.csv": (work / "index" / "videos.csv").read_bytes()}


def _judge(n: int) -> int:
    if n == 2:
        raise PrepareError(f"video-{n}.mp4", "unreadable")
    if n == 3:
        raise ValueError("a bug")
    return n * n


def _square_or_die(n: int) -> int:
    if n == 3:
        os._exit(1)  # as the kernel's OOM killer would end it
    return n * n


@pytest.fixture(scope="module")
def cluster():
    with executor.backend("local", 2) as running:
        yield running


def test_a_local_dask_cluster_writes_the_same_bytes_as_the_process_pool(charades_raw, charades_work, tmp_path):
    done = prepare("run", "--dataset", "charades", "--raw", str(charades_raw), "--work", str(tmp_path / "work"),
                   "--jobs", "2", "--scheduler", "local", "--no-report")
    assert done.exit_code == 0, done.output
    expected, found = outputs(charades_work), outputs(tmp_path / "work")
    assert sorted(found) == sorted(expected) and any(name.endswith(".h5") for name in found)
    assert [name for name in expected if found[name] != expected[name]] == []


def test_on_a_running_cluster_each_shard_is_written_whole_by_one_worker_in_the_same_bytes(charades_work, tmp_path,
                                                                                          monkeypatch):
    """A running cluster's workers may be other machines, whose shared file system need not keep their writes to
    one file apart: there no shard is laid out for every worker to fill, and the shards are the same bytes."""
    distributed = pytest.importorskip("distributed")
    from conftest import make_context
    from prepare.pipeline import run, shard

    work = tmp_path / "work"
    shutil.copytree(charades_work, work, symlinks=True)
    monkeypatch.setattr(shard, "_write_laid_out", lambda *args: pytest.fail("laid out for a running cluster"))
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, dashboard_address=":0", silence_logs=50) as running:
        with executor.backend(running.scheduler_address, 1, [work]) as cluster:
            assert not executor.one_machine(cluster)
            ctx = make_context(work, force=True)
            ctx.backend = cluster
            assert not run(ctx, "shard").skipped
    assert outputs(work) == outputs(charades_work)
    with executor.backend(None, 2) as pool, executor.backend("local", 2) as local:
        assert executor.one_machine(pool) and executor.one_machine(local) and executor.one_machine(None)


def test_on_dask_bad_input_is_a_rejection_and_a_bug_stops_the_stage(cluster):
    assert [r if isinstance(r, int) else r.message for r in executor.run(_judge, [0, 1, 2], 2, "t", on=cluster)] == \
        [0, 1, "video-2.mp4: unreadable"]
    with pytest.raises(WorkError, match=r"extract stopped at 3: ValueError: a bug \(at test_executor.py:"):
        executor.run(_judge, range(6), 2, "extract", on=cluster)


def test_on_dask_results_come_in_order_and_the_progress_bar_follows_them(cluster, monkeypatch):
    from tqdm import tqdm

    bar = io.StringIO()
    monkeypatch.setattr(executor, "shown", lambda show=None: True)  # as on a terminal
    monkeypatch.setattr(executor, "progress", lambda items, total, label: tqdm(items, total=total, desc=label,
                                                                              file=bar, mininterval=0))
    assert executor.run(abs, range(-40, 0), 1, "many", on=cluster) == list(range(40, 0, -1))
    assert "many: 100%" in bar.getvalue() and "40/40" in bar.getvalue()


def test_a_worker_that_does_not_see_a_shared_folder_is_one_error_before_any_work(tmp_path, monkeypatch):
    identities = executor._identities
    monkeypatch.setattr(executor, "_identities", lambda folders: {p: i + 1 for p, i in identities(folders).items()})
    with executor.backend("local", 1, [tmp_path]) as cluster:
        with pytest.raises(PrepareError, match=rf"^{tmp_path}: another folder than the one the command sees on the "
                                               "Dask worker on .*; WORK and RAW must be on a file system"):
            executor.run(_judge, range(3), 1, "extract", on=cluster)
    assert executor._unseen({str(tmp_path / "absent"): 1}).startswith(f"{tmp_path / 'absent'}: no such file")
    assert executor._unseen(identities([tmp_path])) is None
    # every task checks too (a worker may join the cluster later): it runs none of its items then
    unseen = executor._batch(_judge, {str(tmp_path / "absent"): 1}, [2, 3])
    assert isinstance(unseen, executor._Unseen) and "absent: no such file" in unseen.message


def test_a_dask_worker_that_dies_stops_the_stage(tmp_path):
    with executor.backend("local", 2) as cluster:
        # the item named is the first of the batch the dead worker held, which depends on the scheduling
        with pytest.raises(WorkError, match=r"extract stopped: a Dask worker died running [0-5] \(KilledWorker"):
            executor.run(_square_or_die, range(6), 2, "extract", on=cluster)


def test_jobs_with_a_running_cluster_is_refused_not_ignored(charades_raw, tmp_path):
    done = prepare("run", "--dataset", "charades", "--raw", str(charades_raw), "--work", str(tmp_path / "work"),
                   "--scheduler", "tcp://127.0.0.1:9", "--jobs", "4", "--no-report")
    assert done.exit_code == 2 and "--jobs 4: a running cluster (tcp://127.0.0.1:9) has its own workers" in done.output
    assert not (tmp_path / "work").exists()


def test_without_dask_the_scheduler_option_is_one_line_telling_how_to_install_it(charades_raw, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed now raises ImportError
    done = prepare("run", "--dataset", "charades", "--raw", str(charades_raw), "--work", str(tmp_path / "work"),
                   "--scheduler", "local", "--no-report")
    assert done.exit_code == 1
    assert done.output.strip().splitlines() == [
        "Error: --scheduler needs Dask distributed, which is not installed: pip install 'prepare[dask]'"]


def test_the_core_install_does_not_import_dask_without_the_scheduler_option(charades_raw, tmp_path):
    script = ("import sys\nfrom click.testing import CliRunner\nfrom prepare import cli\n"
              f"done = CliRunner().invoke(cli.main, ['index', '--dataset', 'charades', '--raw', {str(charades_raw)!r}, "
              f"'--work', {str(tmp_path / 'work')!r}, '--jobs', '1'], catch_exceptions=False)\n"
              "assert done.exit_code == 0, done.output\n"
              "print(sorted(m for m in sys.modules if m.split('.')[0] in ('dask', 'distributed')))\n")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "[]"


@pytest.mark.slow  # a fresh interpreter that imports torch
def test_workers_forked_after_torch_ran_threads_do_not_hang_in_torch():
    """A process that trained (torch's OpenMP threads running), then prepares AMASS (smplx in forked workers):
    a worker's first parallel torch op would wait forever for threads that were not forked with it."""
    script = ("import torch\nfrom prepare.core import executor\n"
              "torch.set_num_threads(2)\na = torch.randn(1500, 1500)\n(a @ a).sum()\n"
              "def work(n):\n    b = torch.randn(1500, 1500)\n    return n + int((b @ b).shape[0])\n"
              "print(executor.run(work, [0, 1, 2, 3], jobs=2))\n")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[1500, 1501, 1502, 1503]"


@pytest.mark.slow
def test_a_cluster_left_without_workers_stops_the_stage_naming_the_lost_one(monkeypatch):
    """A running scheduler whose only worker is killed would hold the task for ever: the stage stops after
    WORKERS_TIMEOUT_S without a worker, naming the worker it lost."""
    import signal
    import threading
    import time
    distributed = pytest.importorskip("distributed")
    monkeypatch.setenv(executor.WORKERS_WAIT, "1")  # the setting (the default is 600 s)
    monkeypatch.setattr(executor, "POLL_S", 0.2)
    with distributed.LocalCluster(n_workers=0, dashboard_address=":0", silence_logs=50) as scheduler:
        worker = subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", scheduler.scheduler_address,
                                   "--no-nanny", "--nthreads", "1", "--no-dashboard"],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            with distributed.Client(scheduler.scheduler_address) as client:
                client.wait_for_workers(1, timeout=120)
            with executor.backend(scheduler.scheduler_address, 1) as cluster:
                threading.Timer(2.0, os.kill, (worker.pid, signal.SIGKILL)).start()
                started = time.monotonic()
                with pytest.raises(WorkError, match=r"extract stopped: the Dask cluster has had no worker for 1 s "
                                                    r"\(lost tcp://[^)]+\) while running 60; PREPARE_DASK_WAIT_S="
                                                    r"SECONDS waits longer"):
                    executor.run(time.sleep, [60], 1, "extract", on=cluster)
                assert time.monotonic() - started < 30
        finally:
            worker.kill()
            worker.wait()


def test_the_wait_for_workers_is_a_setting(monkeypatch):
    monkeypatch.delenv(executor.WORKERS_WAIT, raising=False)
    assert executor.workers_wait() == 600
    monkeypatch.setenv(executor.WORKERS_WAIT, "1800")
    assert executor.workers_wait() == 1800
    for bad in ("0", "-5", "soon", "nan", "inf"):
        monkeypatch.setenv(executor.WORKERS_WAIT, bad)
        with pytest.raises(PrepareError, match=f"PREPARE_DASK_WAIT_S='{bad}': must be a number of seconds above 0"):
            executor.workers_wait()


FAULTS = """
import resource, sys
import numpy as np
from prepare.core import executor, memory
block = np.random.default_rng(0).normal(size=(900, 25, 3))  # a video's joints, as float64: 0.5 MB
def work(_):
    (block[2:] - 2 * block[1:-1] + block[:-2]) * 900.0  # three temporaries as large: the first video's
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(50):  # the next videos'
        (block[2:] - 2 * block[1:-1] + block[:-2]) * 900.0
    return (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / 50
print(work(0) if sys.argv[1] == "plain" else executor.run(work, [0])[0], memory._kept)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_per_video_work_reuses_freed_memory_instead_of_faulting_in_new_pages():
    """A 0.5 MB temporary made afresh faults in every page of it; work run through the executor reuses them."""
    def faults(how):
        done = subprocess.run([sys.executable, "-c", FAULTS, how], capture_output=True, text=True, check=True)
        count, kept = done.stdout.split()
        return float(count), kept == "True"

    plain, executed = faults("plain"), faults("executor")
    assert plain[0] > 100 and not plain[1]
    assert executed[0] < 2 and executed[1]
