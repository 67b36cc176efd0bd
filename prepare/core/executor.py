"""Run per-item work on a local process pool or on Dask distributed, with progress.

Bad input never stops a dataset: a worker's ``PrepareError`` becomes a ``Failure``, which the stage
records as that video's rejection. Anything else (a bug, a full disk, no memory, a worker that died) is
not the input's fault: it stops the stage with a ``WorkError`` naming the item, so that nothing is cached
as rejected. Both backends keep this rule, and both give the results in the order of the items.

The process pool is the default: within ``backend(None, jobs)`` one pool of forked workers serves every
call with those ``jobs`` (a command's stages), outside it each call starts its own. Within
``backend(scheduler, ...)``, ``imap`` and ``run`` send the work to Dask distributed instead: ``"local"``
starts a ``LocalCluster`` of ``jobs`` worker processes on this machine, an address
(``tcp://HOST:8786``) uses a running cluster. Dask is imported only then.

Ctrl-C is the parent's to act on: the workers start deaf to SIGINT (``interrupts``, ``_worker_start``),
and a pass that stops (Ctrl-C, a bug, a dead worker) cancels the items not started and ends its workers
within a bound (``_stop``), so that the command's one line comes soon, and alone.
"""

from __future__ import annotations

import collections
import concurrent.futures
import contextlib
import ctypes
import functools
import logging
import math
import multiprocessing
import os
import signal
import socket
import sys
import time
import traceback
import uuid
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Callable, Iterable, TypeVar

from .interrupts import deaf, sigint_held
from .memory import keep_freed_memory
from .errors import PrepareError, WorkError

T = TypeVar("T")
PR_SET_PDEATHSIG = 1
INSTALL_DASK = "pip install 'prepare[dask]'"
CONNECT_TIMEOUT_S = 30  # reaching a running scheduler
WORKERS_WAIT = "PREPARE_DASK_WAIT_S"  # the setting: how long a stage waits for a Dask cluster without workers
WORKERS_TIMEOUT_S = 600  # its default: a cluster whose workers are still being started (a batch queue) may take minutes
POLL_S = 5  # how often a stage waiting on the cluster checks that it still has workers
TASKS_PER_WORKER = 8  # Dask tasks per worker thread: enough to balance the load, few enough to keep overhead low
STOP_S = 2.0  # a stopped pass's items under way get this long to finish before their workers are terminated


def workers_wait() -> float:
    """Seconds a stage waits for a Dask cluster that has no worker (``PREPARE_DASK_WAIT_S``, default
    ``WORKERS_TIMEOUT_S``) before it stops; a value that is not a positive number is one line."""
    text = os.environ.get(WORKERS_WAIT)
    if text is None:
        return WORKERS_TIMEOUT_S
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not (math.isfinite(value) and value > 0):
        raise PrepareError(None, f"{WORKERS_WAIT}={text!r}: must be a number of seconds above 0")
    return value


def _tracker_started() -> None:
    """Start multiprocessing's resource tracker, which spawned workers use, before Ctrl-C is held: starting
    it unblocks SIGINT in the thread that starts it, so that the workers spawned after it would see Ctrl-C."""
    from multiprocessing import resource_tracker
    resource_tracker.ensure_running()


def _worker_start() -> None:
    """In a worker, first: ignore Ctrl-C, which the parent alone acts on (by stopping its workers), and end
    when the parent process dies (Linux), instead of working on for nobody."""
    deaf()
    try:
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):
        pass  # not Linux: the pool's own shutdown is all there is
    if os.getppid() == 1:  # the parent died before the call took effect
        os._exit(1)


def default_jobs() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


class Failure:
    """What a worker raised: the item is recorded as rejected with this message."""

    def __init__(self, message: str):
        self.message = message

    def __repr__(self) -> str:
        return f"Failure({self.message!r})"


class _Broken:
    """What a worker raised that is not an input problem, carried back to the parent to be raised there."""

    def __init__(self, message: str, details: str):
        self.message, self.details = message, details


class _Unseen:
    """A Dask worker that does not see a shared folder as the parent does: no item of its batch was run."""

    def __init__(self, message: str):
        self.message = message


def _name(item) -> str:
    """How an item is named in an error: a video's id, a shard's file name."""
    if isinstance(item, dict):
        return str(item.get("id") or item.get("name") or "an item")
    if isinstance(item, tuple) and item:
        return _name(item[0])
    return str(item)


def _guarded(fn: Callable, item):
    """``fn(item)`` where the item is worked on (here, in a worker, on a cluster), its failure as a result."""
    keep_freed_memory()
    try:
        return fn(item)
    except PrepareError as exc:
        return Failure(str(exc))
    except Exception as exc:
        where = traceback.extract_tb(exc.__traceback__)[-1]
        first = (str(exc).strip().splitlines() or [""])[0]
        cause = f"{os.strerror(exc.errno).lower()}: " if isinstance(exc, OSError) and exc.errno else ""
        return _Broken(f"{_name(item)}: {cause}{type(exc).__name__}: {first} (at {os.path.basename(where.filename)}:"
                       f"{where.lineno})", traceback.format_exc())


def _checked(results, label: str):
    for result in results:
        if isinstance(result, _Broken):
            raise WorkError(f"{label} stopped at {result.message}", result.details)
        yield result


QUIET = "PREPARE_QUIET"  # set to 1 (`prepare -q`): no progress bars, in this process and its workers


def quiet() -> bool:
    return os.environ.get(QUIET) == "1"


def shown(show: bool | None = None) -> bool:
    """Whether a progress bar is drawn: on a terminal (or where ``show``), unless ``quiet()``."""
    return not quiet() and (sys.stderr.isatty() if show is None else show)


def progress(iterable, total: int, label: str, show: bool | None = None, unit: str = "video"):
    """A progress bar on a terminal (or where ``show``), nothing otherwise or when ``quiet()``."""
    from tqdm import tqdm

    return tqdm(iterable, total=total, desc=label, unit=unit, disable=not shown(show), leave=False, file=sys.stderr)


def _with_bar(iterable, total: int, label: str):
    """``iterable`` with the progress bar of its items where one is drawn; where none is (``prepare -q``, a batch
    job) tqdm is not even imported: that costs a command a few tens of milliseconds."""
    return progress(iterable, total, label) if shown() else iterable


def imap(fn: Callable[[T], object], items: Iterable[T], jobs: int = 1, label: str = "", start: str = "fork",
         here: bool = False, on: Backend | None = None):
    """Yield ``fn(item)`` for each item, in order, computed in ``jobs`` processes: those of the pool ``on``
    keeps (a ``backend``; without one, a pool for this call alone), or on the Dask cluster ``on`` reaches,
    unless ``here`` (work so small, such as reading file sizes, that a cluster would cost more than it saves).

    Workers are forked, or started afresh with ``start="spawn"`` (for work that uses torch's threads:
    ``fn`` and the items must then be picklable; on Dask they always must). A ``PrepareError`` becomes a
    ``Failure``; any other exception raises ``WorkError``. Results are yielded as they are ready, so a
    caller that writes them out as they come holds few at a time, however long the list.
    """
    items = list(items)
    if isinstance(on, _Dask) and not here and items:
        yield from _checked(_with_bar(on.imap(fn, items, label), len(items), label), label)
        return
    if jobs <= 1 or len(items) <= 1:
        yield from _checked((_guarded(fn, item) for item in _with_bar(items, len(items), label)), label)
        return
    kept = isinstance(on, _Pool) and on.jobs == jobs and start == "fork"
    if start != "fork":
        _tracker_started()
    pool = on.get() if kept else ProcessPoolExecutor(max_workers=min(jobs, len(items)),
                                                         mp_context=multiprocessing.get_context(start),
                                                         initializer=_worker_start)
    futures: collections.deque = collections.deque()
    stopped = False
    try:
        yield from _checked(_with_bar(_pooled(pool, fn, items, jobs, futures, on if kept else None), len(items),
                                      label), label)
    except BaseException as exc:  # Ctrl-C, a bug (WorkError), a worker that died; not a caller that reads no more
        stopped = not isinstance(exc, GeneratorExit)
        if isinstance(exc, BrokenProcessPool):  # a worker was killed (out of memory, a signal): not the input's fault
            raise WorkError(f"{label} stopped: a worker process died ({exc})", traceback.format_exc()) from None
        raise
    finally:  # a stopped stage does not wait for the rest, and no item of it runs on after it
        if stopped or futures:
            _stop(pool)
            if kept:
                on.forget(pool)  # the next stage gets fresh workers
        elif not kept:
            pool.shutdown(wait=True)


def _pooled(pool: ProcessPoolExecutor, fn: Callable, items: list, jobs: int, futures: collections.deque,
            kept: _Pool | None = None):
    """Each item's result, in order, from chunks of items sent to the pool (``futures``: those not yet read); the
    seconds the workers spent on them are added to ``kept.busy_s``.

    The first items go one by one; the slowest of the first ``jobs`` of them to end, whichever they are, sizes
    the chunks of the rest (``chunks``), sent while the workers still have single items to do. (A slow first
    item, such as the report's plots, does not hold the rest back: the other workers go on meanwhile.)
    """
    futures.extend(_submit(pool, fn, items[i:i + 1]) for i in range(min(len(items), 2 * jobs)))
    if len(futures) < len(items):
        ended = _first_ended(list(futures), jobs)
        if not any(isinstance(results[-1], _Broken) for results, _ in ended):  # a bug stops the stage: send no more
            slowest = max(seconds / len(results) for results, seconds in ended)
            futures.extend(_submit(pool, fn, items[a:b]) for a, b in chunks(len(futures), len(items), jobs, slowest))
    while futures:
        results, seconds = futures[0].result()
        futures.popleft()
        if kept is not None:
            kept.busy_s += seconds
        yield from results


def _first_ended(futures: list[concurrent.futures.Future], count: int) -> list[tuple[list, float]]:
    """The (results, seconds) of the first ``count`` of ``futures`` to end."""
    pending, ended = set(futures), []
    while len(ended) < count and pending:
        done, pending = concurrent.futures.wait(pending, return_when=concurrent.futures.FIRST_COMPLETED)
        ended += [future.result() for future in done]
    return ended


def _submit(pool: ProcessPoolExecutor, fn: Callable, items: list) -> concurrent.futures.Future:
    """``_chunk(fn, items)`` sent to the pool with Ctrl-C held: the workers the pool starts for it (on its first
    call) start deaf to SIGINT, and all of them are known to the pool, to be stopped with it."""
    with sigint_held():
        return pool.submit(_chunk, fn, items)


def _stop(pool: ProcessPoolExecutor) -> None:
    """Stop a pool within a bound, with Ctrl-C held: the items not started are cancelled, those under way get
    ``STOP_S`` to finish, then their workers are terminated; every worker is reaped, none is left behind."""
    manager, workers = pool._executor_manager_thread, list((pool._processes or {}).values())  # none of it is public
    with sigint_held():
        pool.shutdown(wait=False, cancel_futures=True)
        if manager is not None:
            manager.join(STOP_S)  # it reaps the workers once the items under way are done
        for worker in workers:
            if worker.exitcode is None:
                worker.terminate()  # the pool's thread then finds it broken, and reaps them
        if manager is not None:
            manager.join(STOP_S)
        for worker in workers:  # a pool whose thread never started (or could not end), alone
            worker.join(STOP_S)
            if worker.exitcode is None:
                worker.kill()
                worker.join()


CHUNK_ITEMS = 16  # the most items sent to a worker at once
CHUNK_SECONDS = 0.2  # about how long a chunk takes: each round trip to a worker costs it about a millisecond on a
# busy machine (0.05 s chunks made the bench's run 2 % slower at 2 jobs); a stopped stage still waits for little


def chunks(start: int, count: int, jobs: int, item_seconds: float) -> list[tuple[int, int]]:
    """[a, b) of the chunks that items ``start`` to ``count`` go to ``jobs`` workers in, in order, for items
    that take about ``item_seconds`` each.

    A chunk takes about ``CHUNK_SECONDS`` and is at most a quarter of an even share of the items still to
    send, so chunks shrink to single items towards the end ("guided" scheduling): a pass over many cheap
    items (a probe, a stat of a folder) costs few round trips to the workers and keeps them busy to the end,
    while costly items go one by one, and a stage that stops waits only for the chunks already started.
    """
    most = CHUNK_ITEMS if item_seconds * CHUNK_ITEMS <= CHUNK_SECONDS else max(1, int(CHUNK_SECONDS / item_seconds))
    out = []
    while start < count:
        size = min(most, -(-(count - start) // (4 * max(1, jobs))))
        out.append((start, start + size))
        start += size
    return out


def _chunk(fn: Callable, items: list) -> tuple[list, float]:
    """A chunk's results and the seconds they took; a bug ends the chunk there (it stops the stage)."""
    started, results = time.perf_counter(), []
    for item in items:
        results.append(_guarded(fn, item))
        if isinstance(results[-1], _Broken):
            break
    return results, time.perf_counter() - started


def run(fn: Callable[[T], object], items: Iterable[T], jobs: int = 1, label: str = "", start: str = "fork",
        here: bool = False, on: Backend | None = None) -> list:
    """``[fn(item) ...]`` in order, in ``jobs`` processes; bad input becomes a ``Failure`` (see ``imap``)."""
    return list(imap(fn, items, jobs, label, start, here, on))


def _one_torch_thread() -> None:
    """In a forked worker of a process that has used torch (a notebook that trained, then prepares): torch runs
    one thread. The parent's OpenMP threads are not copied into the child, and its first parallel region
    (smplx making a body model) would wait for them forever; the parallelism is the workers'."""
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(1)


os.register_at_fork(after_in_child=_one_torch_thread)


class _Pool:
    """The process pool of a ``backend(None, jobs)`` block: ``jobs`` workers, forked on first use, that serve
    every stage of the block (a pass over a stage's items then starts no process). ``busy_s``: the seconds its
    workers have spent on items, all of them together (what the bench weighs against the cores' time)."""

    def __init__(self, jobs: int):
        self.jobs, self.pool, self.busy_s = jobs, None, 0.0

    def get(self) -> ProcessPoolExecutor:
        if self.pool is None:
            self.pool = ProcessPoolExecutor(max_workers=self.jobs, mp_context=multiprocessing.get_context("fork"),
                                            initializer=_worker_start)
        return self.pool

    def forget(self, pool: ProcessPoolExecutor) -> None:
        """``pool`` was stopped: the next call forks fresh workers."""
        if self.pool is pool:
            self.pool = None

    def close(self) -> None:
        """Stop the workers (``_stop``: at once when idle, as at the end of a command)."""
        if self.pool is not None:
            pool, self.pool = self.pool, None
            _stop(pool)


@contextlib.contextmanager
def backend(scheduler: str | None, jobs: int = 1, shared: Iterable[str | os.PathLike] = ()):
    """Where the work of every ``imap`` and ``run`` given it (``on=``) goes while the block lasts: to Dask
    distributed, or with ``scheduler`` None to a process pool of ``jobs`` workers kept for the whole block
    (a call given no backend starts a pool of its own). The block yields the backend.

    ``scheduler`` is ``"local"``, for a ``LocalCluster`` of ``jobs`` single-threaded worker processes, or
    the address of a running cluster's scheduler. The cluster is started or reached on first use, and
    closed (a local one) or left (a running one) when the block ends. Every worker must see the
    ``shared`` folders at the same paths, as this process does (WORK and RAW): that is checked before the
    first task and again by every task, and a worker that does not is one ``PrepareError``.
    """
    cluster = _Pool(jobs) if scheduler is None else _Dask(scheduler, jobs, shared)
    try:
        yield cluster
    finally:
        cluster.close()


# --- Dask distributed ------------------------------------------------------------------------------------

def _dask():
    """The ``distributed`` module, or one line saying how to install it."""
    try:
        import distributed
    except ImportError:
        raise PrepareError(None, f"--scheduler needs Dask distributed, which is not installed: {INSTALL_DASK}") from None
    return distributed


def _identities(folders: Iterable[str | os.PathLike]) -> dict[str, int]:
    """{absolute path: inode} of the shared folders as this process sees them (the inode is the same on every
    machine that mounts the same file system)."""
    found = {}
    for folder in folders:
        path = os.path.abspath(folder)
        with contextlib.suppress(OSError):
            found[path] = os.stat(path).st_ino
    return found


def _unseen(shared: dict[str, int]) -> str | None:
    """In a worker: the first shared folder this process does not see as the parent does, in words; else None."""
    for path, inode in shared.items():
        try:
            found = os.stat(path).st_ino
        except OSError as exc:
            problem = f"{path}: {exc.strerror.lower()}"
        else:
            if found == inode:
                continue
            problem = f"{path}: another folder than the one the command sees"
        return (f"{problem} on the Dask worker on {socket.gethostname()}; WORK and RAW must be on a file system that "
                "every worker mounts at the same path")
    return None


def _batch(fn: Callable, shared: dict[str, int], items: list) -> list | _Unseen:
    """In a Dask worker: the items' results (``_chunk``), once the shared folders are seen to be there."""
    problem = _unseen(shared)
    return _Unseen(problem) if problem else _chunk(fn, items)[0]


class _Dask:
    """A Dask distributed client, made on first use: to a ``LocalCluster`` of ``jobs`` processes, or to a scheduler."""

    def __init__(self, scheduler: str, jobs: int, shared: Iterable[str | os.PathLike]):
        _dask()  # a missing Dask is said before any work starts
        self.scheduler, self.jobs, self.folders = scheduler, jobs, list(shared)
        self.client = self.cluster = None
        self.shared: dict[str, int] = {}
        self.workers: set[str] = set()

    def _connect(self):
        if self.client is not None:
            return self.client
        distributed = _dask()
        logging.getLogger("distributed").setLevel(logging.ERROR)  # its own comings and goings are not the user's
        try:
            if self.scheduler == "local":
                # One try per task: on one machine a task that killed its worker would kill the next one too.
                # Its processes start with Ctrl-C blocked, as a pool's workers do: the command stops them.
                _tracker_started()
                with sigint_held():
                    self.cluster = distributed.LocalCluster(n_workers=self.jobs, threads_per_worker=1, processes=True,
                                                            dashboard_address=":0", silence_logs=logging.ERROR,
                                                            scheduler_kwargs={"allowed_failures": 0})
                self.client = distributed.Client(self.cluster)
            else:
                self.client = distributed.Client(self.scheduler, timeout=CONNECT_TIMEOUT_S)
            self.client.wait_for_workers(1, timeout=workers_wait())
        except (OSError, TimeoutError, ValueError) as exc:
            self.close()
            raise PrepareError(None, f"cannot reach the Dask scheduler at {self.scheduler} ({exc})") from None
        self.shared = _identities(self.folders)
        self.workers = set(self.client.nthreads())  # every worker seen, to name those lost
        for problem in self.client.run(_unseen, self.shared).values():
            if problem:
                self.close()
                raise PrepareError(None, problem)
        return self.client

    def imap(self, fn: Callable, items: list, label: str):
        """Each item's ``_guarded(fn, item)``, in order, computed in batches on the cluster's workers."""
        client = self._connect()
        threads = max(1, sum(client.nthreads().values()))
        size = max(1, min(64, math.ceil(len(items) / (threads * TASKS_PER_WORKER))))
        batches = [items[i:i + size] for i in range(0, len(items), size)]
        token = uuid.uuid4().hex[:8]
        futures = client.map(functools.partial(_batch, fn, self.shared), batches, pure=False,
                             key=[f"{label or 'work'}-{token}-{i}" for i in range(len(batches))])
        done = 0
        try:
            for n, future in enumerate(futures):
                try:
                    results = self._result(client, future, f"{label} stopped", _name(batches[n][0]))
                except WorkError:
                    raise
                except Exception as exc:  # the tasks catch their own errors: this is the cluster's
                    first = (str(exc).strip().splitlines() or [""])[0]
                    why = "a Dask worker died running" if type(exc).__name__ == "KilledWorker" else "the Dask cluster lost"
                    raise WorkError(f"{label} stopped: {why} {_name(batches[n][0])} ({type(exc).__name__}: {first})",
                                    traceback.format_exc()) from None
                future.release()
                done = n + 1
                if isinstance(results, _Unseen):
                    raise PrepareError(None, results.message)
                yield from results
        finally:
            client.cancel(futures[done:])  # a stopped stage does not wait for the rest

    def _result(self, client, future, stopped: str, item: str):
        """The future's result; a cluster left without any worker for ``WORKERS_TIMEOUT_S`` stops the stage
        with the workers it lost named (a scheduler would otherwise hold the task for ever)."""
        alone = None
        while True:
            try:
                return future.result(timeout=POLL_S)
            except TimeoutError:
                workers = set(client.nthreads())
                self.workers |= workers
                if workers:
                    alone = None
                    continue
                alone = alone or time.monotonic()
                if time.monotonic() - alone >= (wait := workers_wait()):
                    raise WorkError(f"{stopped}: the Dask cluster has had no worker for {wait:g} s "
                                    f"(lost {', '.join(sorted(self.workers)) or 'every worker'}) while running {item}; "
                                    f"{WORKERS_WAIT}=SECONDS waits longer", "") from None

    def close(self) -> None:
        for part in (self.client, self.cluster):
            if part is not None:
                with contextlib.suppress(Exception):
                    part.close()
        self.client = self.cluster = None


Backend = _Pool | _Dask  # what ``backend`` yields


def one_machine(on: Backend | None) -> bool:
    """Whether every worker ``on`` gives work to runs on this machine (a process pool, or a ``LocalCluster``), so
    that what they write to one file goes through one page cache; a running cluster's may be other machines,
    whose shared file system need not keep their writes to one file apart."""
    return not isinstance(on, _Dask) or on.scheduler == "local"
