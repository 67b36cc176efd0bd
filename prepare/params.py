"""Stage parameters: ``stages/<stage>.toml``, overridden by ``--set stage.key=value``."""

from __future__ import annotations

import tomllib
from pathlib import Path

from .errors import PrepareError
from .layout import STAGES

STAGE_NAMES = ("index", "extract", "filter", "shard", "report")


def parse_override(text: str) -> tuple[str, str, object]:
    """``filter.tau=1.5`` -> ("filter", "tau", 1.5); values are TOML literals, bare words are strings."""
    key, sep, value = text.partition("=")
    stage, dot, name = key.strip().partition(".")
    if not sep or not dot or not name:
        raise ValueError(f"expected stage.key=value, got {text!r}")
    return stage, name.strip(), parse_value(value)


def parse_value(value: str) -> object:
    """A TOML literal (1.5, true, [1, 2], "x"); anything else is the bare string."""
    try:
        return tomllib.loads(f"v = {value}")["v"]
    except tomllib.TOMLDecodeError:
        return value.strip()


def load(overrides: tuple[str, ...] | list[str] = (), directory: Path = STAGES) -> dict[str, dict]:
    """Resolved parameters of every stage."""
    params: dict[str, dict] = {}
    for stage in STAGE_NAMES:
        path = directory / f"{stage}.toml"
        try:
            with open(path, "rb") as f:
                params[stage] = tomllib.load(f)
        except FileNotFoundError:
            params[stage] = {"version": 1}
        except tomllib.TOMLDecodeError as exc:
            raise PrepareError(path, f"not valid TOML ({exc})") from None
    for text in overrides:
        stage, name, value = parse_override(text)
        if stage not in params:
            raise ValueError(f"unknown stage {stage!r} in --set {text} (stages: {', '.join(STAGE_NAMES)})")
        if name not in params[stage] or name == "version":
            known = ", ".join(k for k in params[stage] if k != "version") or "none"
            raise ValueError(f"unknown parameter {stage}.{name} (known: {known})")
        expected = type(params[stage][name])
        if expected is float and isinstance(value, int):
            value = float(value)
        if expected is list and isinstance(value, str):
            value = [v for v in value.split(",") if v]
        if not isinstance(value, expected):
            raise ValueError(f"{stage}.{name} must be {expected.__name__}, got {value!r}")
        params[stage][name] = value
    return params
