"""Run per-video work on a local process pool, with progress, never stopping at one failure."""

from __future__ import annotations

import multiprocessing
import os
import sys
import traceback
from concurrent.futures import ProcessPoolExecutor
from typing import Callable, Iterable, TypeVar

from .errors import PrepareError

T = TypeVar("T")


def default_jobs() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


class Failure:
    """What a worker raised: the item is recorded as rejected with this message."""

    def __init__(self, message: str):
        self.message = message

    def __repr__(self) -> str:
        return f"Failure({self.message!r})"


def _guarded(fn: Callable, item):
    try:
        return fn(item)
    except PrepareError as exc:
        return Failure(str(exc))
    except Exception as exc:  # one bad video never stops a dataset run; say what broke
        where = traceback.extract_tb(exc.__traceback__)[-1]
        return Failure(f"{type(exc).__name__}: {exc} (at {os.path.basename(where.filename)}:{where.lineno})")


def progress(iterable, total: int, label: str, show: bool | None = None):
    """A progress bar on a terminal, nothing otherwise."""
    from tqdm import tqdm

    disable = not sys.stderr.isatty() if show is None else not show
    return tqdm(iterable, total=total, desc=label, unit="video", disable=disable, leave=False)


def imap(fn: Callable[[T], object], items: Iterable[T], jobs: int = 1, label: str = ""):
    """Yield ``fn(item)`` for each item, in order, computed in ``jobs`` processes.

    An exception becomes a ``Failure``. Results are yielded as they are ready, so a caller that
    writes them out as they come holds one at a time, however long the list.
    """
    items = list(items)
    if jobs <= 1 or len(items) <= 1:
        yield from (_guarded(fn, item) for item in progress(items, len(items), label))
        return
    context = multiprocessing.get_context("fork")
    with ProcessPoolExecutor(max_workers=min(jobs, len(items)), mp_context=context) as pool:
        # Small chunks keep the load balanced; chunks of a few items save IPC on long lists of small tasks.
        chunk = max(1, min(16, len(items) // (jobs * 32)))
        yield from progress(pool.map(_guarded, [fn] * len(items), items, chunksize=chunk), len(items), label)


def run(fn: Callable[[T], object], items: Iterable[T], jobs: int = 1, label: str = "") -> list:
    """``[fn(item) ...]`` in order, in ``jobs`` processes; an exception becomes a ``Failure``."""
    return list(imap(fn, items, jobs, label))
