"""The library's errors: bad input (``PrepareError``), and work that broke for another reason (``WorkError``)."""

from __future__ import annotations

import os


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
