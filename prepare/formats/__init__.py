"""Readers for the external formats: the only code that knows raw file layouts."""

from __future__ import annotations

import json
import os

from ..core.errors import PrepareError, is_input_error


def read_json(path: str | os.PathLike):
    """An external JSON file (BABEL labels, PROX calibrations); a missing, unreadable, malformed or too
    deeply nested one is one line naming it."""
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except FileNotFoundError:
        raise PrepareError(path, "file not found") from None
    except OSError as exc:
        if not is_input_error(exc):
            raise  # the machine's problem: the stage stops
        raise PrepareError(path, f"cannot read ({exc.strerror})") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise PrepareError(path, f"not readable JSON ({exc})") from None
    except RecursionError:
        raise PrepareError(path, "not readable JSON: nested too deeply") from None
