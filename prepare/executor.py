"""Run per-video work on a local process pool, with progress.

Bad input never stops a dataset: a worker's ``PrepareError`` becomes a ``Failure``, which the stage
records as that video's rejection. Anything else (a bug, a full disk, no memory) is not the input's
fault: it stops the stage with a ``WorkError`` naming the item, so that nothing is cached as rejected.
"""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import signal
import sys
import traceback
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Callable, Iterable, TypeVar

from .errors import PrepareError, WorkError

T = TypeVar("T")
PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    """In a worker: end when the parent process dies (Linux), instead of working on for nobody."""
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


def _name(item) -> str:
    """How an item is named in an error: a video's id, a shard's file name."""
    if isinstance(item, dict):
        return str(item.get("id") or item.get("name") or "an item")
    if isinstance(item, tuple) and item:
        return _name(item[0])
    return str(item)


def _guarded(fn: Callable, item):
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


def progress(iterable, total: int, label: str, show: bool | None = None):
    """A progress bar on a terminal, nothing otherwise."""
    from tqdm import tqdm

    disable = not sys.stderr.isatty() if show is None else not show
    return tqdm(iterable, total=total, desc=label, unit="video", disable=disable, leave=False)


def imap(fn: Callable[[T], object], items: Iterable[T], jobs: int = 1, label: str = "", start: str = "fork"):
    """Yield ``fn(item)`` for each item, in order, computed in ``jobs`` processes.

    Workers are forked, or started afresh with ``start="spawn"`` (for work that uses torch's threads:
    ``fn`` and the items must then be picklable). A ``PrepareError`` becomes a ``Failure``; any other
    exception raises ``WorkError``. Results are yielded as they are ready, so a caller that
    writes them out as they come holds one at a time, however long the list.
    """
    items = list(items)
    if jobs <= 1 or len(items) <= 1:
        yield from _checked((_guarded(fn, item) for item in progress(items, len(items), label)), label)
        return
    context = multiprocessing.get_context(start)
    pool = ProcessPoolExecutor(max_workers=min(jobs, len(items)), mp_context=context, initializer=_die_with_parent)
    try:
        # Small chunks keep the load balanced; chunks of a few items save IPC on long lists of small tasks.
        chunk = max(1, min(16, len(items) // (jobs * 32)))
        yield from _checked(progress(pool.map(_guarded, [fn] * len(items), items, chunksize=chunk), len(items),
                                     label), label)
    except BrokenProcessPool as exc:  # a worker was killed (out of memory, a signal): not the input's fault
        raise WorkError(f"{label} stopped: a worker process died ({exc})", traceback.format_exc()) from None
    finally:
        pool.shutdown(wait=True, cancel_futures=True)  # a stopped stage does not wait for the rest


def run(fn: Callable[[T], object], items: Iterable[T], jobs: int = 1, label: str = "", start: str = "fork") -> list:
    """``[fn(item) ...]`` in order, in ``jobs`` processes; bad input becomes a ``Failure`` (see ``imap``)."""
    return list(imap(fn, items, jobs, label, start))
