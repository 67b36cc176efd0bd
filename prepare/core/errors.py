"""The library's errors: bad input (``PrepareError``), and work that broke for another reason (``WorkError``)."""

from __future__ import annotations

import errno
import os

# The OS errors that are the input's own: a file missing, unreadable to this user or not a file. Any other
# (an I/O error, too many open files, no memory) is the machine's, and never a rejection.
INPUT_ERRNOS = frozenset({errno.ENOENT, errno.EACCES, errno.EPERM, errno.EISDIR, errno.ENOTDIR, errno.ELOOP,
                          errno.ENXIO, errno.ENAMETOOLONG})


def is_input_error(exc: OSError) -> bool:
    """Whether an OSError reading an input is the input's fault (errno None: a decoder's, e.g. a bad gzip)."""
    return exc.errno is None or exc.errno in INPUT_ERRNOS


class PrepareError(Exception):
    """A domain error: bad or missing input. The message names the file and the problem."""

    def __init__(self, path: str | os.PathLike | None, problem: str):
        self.path = None if path is None else os.fspath(path)
        self.problem = problem
        super().__init__(problem if path is None else f"{self.path}: {problem}")


class WorkError(Exception):
    """Per-item work that failed for a reason other than its input (a bug, a full disk, no memory).

    It stops the stage, which writes no manifest, so the next run redoes the work; it is never
    recorded as a rejected video. ``details`` is the worker's traceback.
    """

    def __init__(self, message: str, details: str = ""):
        super().__init__(message)
        self.details = details
