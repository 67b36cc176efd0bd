"""The one exception type the library raises for bad input."""

from __future__ import annotations

import os


class PrepareError(Exception):
    """A domain error: bad or missing input. The message names the file and the problem."""

    def __init__(self, path: str | os.PathLike | None, problem: str):
        self.path = None if path is None else os.fspath(path)
        self.problem = problem
        super().__init__(problem if path is None else f"{self.path}: {problem}")
