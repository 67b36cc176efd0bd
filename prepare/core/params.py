"""Settings: the stage files (``stages/<stage>.toml``) and the trainer's (``stages/train.toml``).

One path serves both: ``--set name=value`` is a TOML literal (bare words are strings), coerced to the
type of the file's default and checked against the rule for that name in ``RULES``, before any work
is done. A bad value raises ``SettingError``, one line naming the setting, the value and what is
allowed; the command line turns it into a usage error (exit 2).
"""

from __future__ import annotations

import difflib
import json
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from importlib import resources
from typing import Callable

from .errors import PrepareError
from .layout import read_toml

STAGE_FILES = resources.files("prepare._stages")
TRAINER = "train"  # stages/train.toml: tables [model] and [train], set as model.key or train.key


class SettingError(ValueError):
    """A setting that does not exist, or a value it does not allow."""


@dataclass(frozen=True)
class Rule:
    allowed: str  # what a user is told is allowed
    test: Callable[[object], bool]


def at_least(low: int | float) -> Rule:
    return Rule(f"a number >= {low}", lambda v: v >= low)


def between(low: float, high: float) -> Rule:
    return Rule(f"a number from {low} to {high}", lambda v: low <= v <= high)


def one_of(*choices: str) -> Rule:
    return Rule(f"one of {', '.join(choices)}", lambda v: v in choices)


def names_from(choices: tuple[str, ...]) -> Rule:
    return Rule(f"names from {', '.join(choices)}", lambda v: v in choices)  # for each item of a list


POSITIVE = Rule("a number > 0", lambda v: v > 0)
PROBABILITY = Rule("a number >= 0 and < 1", lambda v: 0 <= v < 1)

# Checks beyond the type, by "table.name". A number must be finite wherever it appears. A setting whose values
# another package knows (joint names, motion scores, compressions) is checked by the rule it registers.
RULES: dict[str, Rule] = {
    "index.max_length_mismatch_s": POSITIVE,
    "extract.match_min_confidence": between(0, 1),
    "extract.max_people": at_least(1),
    "extract.max_fit_mb": POSITIVE,
    "extract.max_keypoint_file_mb": POSITIVE,
    "extract.min_depth_m": POSITIVE,
    "extract.max_depth_m": POSITIVE,
    "filter.tau": POSITIVE,
    "filter.min_confidence": between(0, 1),
    "filter.max_bad_joints": at_least(0),
    "filter.min_length": at_least(1),
    "filter.head_size_m": POSITIVE,
    "report.overlays": at_least(0),
    "report.segment_overlays": at_least(0),
    "report.max_video_pages": at_least(0),
    "shard.shard_size_mb": POSITIVE,
    "shard.fps": Rule("0 (each video's own rate) or a rate from 1 to 1000", lambda v: v == 0 or 1 <= v <= 1000),
    "shard.smooth": one_of("none", "savgol"),
    "shard.translation": one_of("camera", "none"),
    "shard.smooth_window": at_least(3),
    "shard.smooth_order": at_least(1),
    "model.model": one_of("rtvae", "rtvae-single", "actor-multi", "actor"),
    "model.d_model": at_least(1),
    "model.heads": at_least(1),
    "model.layers": at_least(1),
    "model.ff": at_least(1),
    "model.dropout": PROBABILITY,
    "model.timing": one_of("none", "spans"),
    "model.prior": one_of("class", "standard"),
    "model.latent_stats": one_of("last", "average"),
    "model.latent_per": one_of("action", "frame", "sequence"),
    "model.durations": one_of("learned", "even"),
    "model.sub_latent": at_least(0),
    "model.max_actions": at_least(1),
    "model.min_frames": at_least(1),
    "model.num_frames": at_least(1),
    "model.kl_weight": at_least(0),
    "paper.seeds": at_least(2),
    "paper.ablation_seeds": at_least(2),
    "paper.holdout": between(0.01, 0.5),
    "paper.sweep_lr": POSITIVE,
    "paper.sweep_kl_weight": at_least(0),
    "paper.sweep_repetitions": at_least(2),
    "paper.steps": at_least(1),
    "paper.recognizer_steps": at_least(1),
    "paper.recognizer_frames": at_least(2),
    "paper.repetitions": at_least(1),
    "paper.windows": at_least(2),
    "paper.references": at_least(0),
    "paper.semantic_repetitions": at_least(1),
    "paper.curve_windows": at_least(2),
    "paper.min_segment": at_least(1),
    "paper.jobs": at_least(1),
    "paper.lengths": at_least(2),
    "paper.ablation_length": at_least(2),
    "paper.curve_lengths": at_least(2),
    "paper.curve_length": at_least(2),
    "paper.curve_actions": at_least(1),
    "paper.subset_classes": at_least(1),
    "train.steps": at_least(1),
    "train.batch_size": at_least(1),
    "train.lr": POSITIVE,
    "train.weight_decay": at_least(0),
    "train.grad_clip": POSITIVE,
    "train.seed": at_least(0),
    "train.log_every": at_least(1),
    "train.checkpoint_every": at_least(1),
    "train.validate_every": at_least(0),
    "train.span_dropout": between(0, 1),
    "train.warmup": at_least(0),
    "train.schedule": one_of("cosine", "constant"),
    "train.min_lr": between(0, 1),
    "train.kl_warmup": at_least(0),
    "train.top_classes": at_least(0),
    "train.threads": at_least(0),
    "train.holdout": between(0, 0.5),
}


def register(rules: dict[str, Rule]) -> None:
    """Add the checks of settings whose vocabulary the calling package owns (``RULES``); the package that
    runs the stages imports every such package, so that no stage setting goes unchecked."""
    RULES.update(rules)


def parse_value(text: str) -> object:
    """A TOML literal (1.5, true, [1, 2], "x"); anything else is the bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except (tomllib.TOMLDecodeError, RecursionError):  # nested too deeply: not a value either
        return text.strip()


LARGEST = 2 ** 63 - 1  # the largest integer a setting takes (numpy's int64)
KINDS = {bool: "true or false", int: "an integer", float: "a number", str: "a word"}


def _kind(value) -> str:
    if isinstance(value, list):
        return f"a list of {KINDS[_element(value)].split(' ', 1)[1]}s, comma-separated"
    return KINDS[type(value)]


def _element(default: list) -> type:
    return type(default[0]) if default else str


def _as(expected: type, value):
    """``value`` as ``expected`` where that loses nothing (3 -> 3.0, "60" -> 60 in a list); else unchanged."""
    if expected is float and type(value) is int:
        return float(value)
    if expected is str and type(value) in (int, float):  # a number for a setting that also takes words
        return repr(value)
    if expected in (int, float) and isinstance(value, str):
        parsed = parse_value(value)
        return _as(expected, parsed) if type(parsed) in (int, float) else value
    return value


def coerce(name: str, value, default) -> object:
    """``value`` as the type of ``default``, checked against ``RULES[name]``; else a SettingError.

    A list takes a TOML list or comma-separated words; its items have the type of the default's items.
    """
    huge = [v for v in (value if isinstance(value, list) else [value]) if type(v) is int and abs(v) > LARGEST]
    if huge:  # before any conversion: a float of it overflows, and no setting means a number this large
        raise SettingError(f"{name}: an integer of {len(str(abs(huge[0])))} digits is too large "
                           f"(at most {LARGEST}, 2**63 - 1)")
    shown = f"{name}={value!r}" if not isinstance(value, str) else f"{name}={value}"
    expected = type(default)
    if expected is list:
        if isinstance(value, str):
            value = [v.strip() for v in value.split(",") if v.strip()]
        elif type(value) in (int, float):  # one item
            value = [value]
        if isinstance(value, list):
            value = [_as(_element(default), v) for v in value]
        items = value if isinstance(value, list) else []
        if type(value) is not list or any(type(v) is not _element(default) for v in items):
            raise SettingError(f"{shown}: must be {_kind(default)}")
    else:
        value = _as(expected, value) if expected in (float, str) else value
        if type(value) is not expected:
            raise SettingError(f"{shown}: must be {_kind(default)}")
        items = [value]
    rule = RULES.get(name)
    if any(isinstance(v, float) and not math.isfinite(v) for v in items):
        raise SettingError(f"{shown}: must be a finite number" + (f", {rule.allowed}" if rule else ""))
    if rule is not None and not all(rule.test(v) for v in items):  # a list's rule holds for each item
        raise SettingError(f"{shown}: must be {rule.allowed}")
    return value


def split(text: str) -> tuple[str, str]:
    """``filter.tau=1.5`` -> ("filter.tau", "1.5")."""
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise SettingError(f"{text!r}: expected NAME=VALUE")
    return key.strip(), value


def _read(stage: str) -> dict:
    return read_toml(STAGE_FILES / f"{stage}.toml", "the stage's settings file is missing from the installation")


def _checked(table: str, values: dict, path) -> dict:
    """A file's own values go through the same checks as --set: a bad edit fails before any work."""
    try:
        return {k: v if k == "version" else coerce(f"{table}.{k}", v, v) for k, v in values.items()}
    except SettingError as exc:
        raise PrepareError(path, f"bad value {exc}") from None


def load(stages: tuple[str, ...], overrides: tuple[str, ...] | list[str] = (), config=None,
         work: Path | None = None) -> dict[str, dict]:
    """Resolved parameters of the named stages: their files, then the settings ``work`` keeps (``KEPT``), then a
    run's ``config`` file (TOML, one table per stage), then ``stage.key=value`` overrides."""
    return resolve(stages, overrides, config, work)[0]


KEPT = "params.toml"  # in a WORK folder: the settings it was last built with, where they differ from the stage files


def defaults(stages: tuple[str, ...]) -> dict[str, dict]:
    """The stage files' values."""
    return {stage: _checked(stage, _read(stage), STAGE_FILES / f"{stage}.toml") for stage in stages}


def resolve(stages: tuple[str, ...], overrides: tuple[str, ...] | list[str] = (), config=None,
            work: Path | None = None) -> tuple[dict[str, dict], dict[str, dict]]:
    """``load``'s parameters, and where each value came from: the stage file, WORK's kept settings, the config
    file or --set."""
    params = defaults(stages)
    sources = {stage: {k: f"stages/{stage}.toml" for k in params[stage]} for stage in stages}
    kept = Path(work) / KEPT if work is not None else None
    layers = [(read_toml(kept, ""), kept, str(kept))] if kept is not None and kept.is_file() else []
    if config is not None:  # a settings file, or tables given whole (a recipe's)
        layers.append((config, None, "the recipe") if isinstance(config, dict) else
                      (read_toml(Path(config), "run settings file not found"), config, str(config)))
    for tables, path, origin in layers:
        for stage, table in tables.items():
            if not isinstance(table, dict):
                raise PrepareError(path, f"{stage} = ...: expected a table per stage, e.g. [filter] tau = 1.5")
            for name, value in table.items():
                try:
                    _put(params, stage, name, value, stages)
                except SettingError as exc:
                    raise PrepareError(path, str(exc)) from None
                sources[stage][name] = origin
    for text in overrides:
        key, value = split(text)
        stage, _, name = key.partition(".")
        _put(params, stage, name, parse_value(value), stages)
        sources[stage][name] = "--set"
    extract = params.get("extract", {})
    if extract.get("min_depth_m", 0) >= extract.get("max_depth_m", math.inf):
        raise SettingError(f"extract.min_depth_m={extract['min_depth_m']}: must be below extract.max_depth_m "
                           f"({extract['max_depth_m']})")
    shard = params.get("shard", {})
    if shard.get("smooth", "none") != "none" and shard["smooth_order"] >= shard["smooth_window"]:
        raise SettingError(f"shard.smooth_order={shard['smooth_order']}: must be smaller than shard.smooth_window "
                           f"({shard['smooth_window']})")
    return params, sources


def keep(work: Path, params: dict[str, dict]) -> list[str]:
    """Write ``work``'s kept settings: each of ``params`` that differs from its stage file. Returns one line per
    setting that this changes (``filter.tau 1.0 -> 0.5``); the file is rewritten only then."""
    from .manifest import write_text

    base = defaults(tuple(params))
    path = Path(work) / KEPT
    before = read_toml(path, "") if path.is_file() else {}
    after = {stage: {k: v for k, v in values.items() if k != "version" and v != base[stage][k]}
             for stage, values in params.items()}
    changed = [f"{stage}.{k} {toml_value(before.get(stage, {}).get(k, base[stage][k]))} -> {toml_value(values[k])}"
               for stage, values in params.items() for k in values
               if k != "version" and before.get(stage, {}).get(k, base[stage][k]) != values[k]]
    if changed:
        lines = ["# The settings this WORK was last built with, where they differ from stages/*.toml. `prepare run`",
                 "# and the stage commands start from them; --set or --config changes them (delete this file to go",
                 "# back to the stage files)."]
        for stage, values in after.items():
            if values:
                lines += ["", f"[{stage}]", *(f"{k} = {toml_value(v)}" for k, v in values.items())]
        write_text(path, "\n".join(lines) + "\n")
    return changed


def trainer_config(path: Path | None) -> list[str]:
    """A trainer config file (TOML: ``[model]`` and ``[train]`` tables, as stages/train.toml) as the ``--set``
    overrides it stands for, in its order, each checked (a bad one is an error naming the file); none without a
    file."""
    if path is None:
        return []
    data = read_toml(Path(path), "trainer config not found")
    strange = [t for t, entries in data.items() if t not in ("model", "train") or not isinstance(entries, dict)]
    if strange:
        raise PrepareError(path, f"[{strange[0]}]: a trainer config holds only [model] and [train] tables")
    found = [f"{table}.{key}={toml_value(value)}" for table, entries in data.items() for key, value in entries.items()
             if key != "version"]
    try:  # a bad value in the file: the file's error (exit 1), not a --set (exit 2)
        load_trainer(found)
    except SettingError as exc:
        raise PrepareError(path, str(exc)) from None
    return found


def toml_value(value) -> str:
    """A value as it is written in a settings file and after --set."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)  # a TOML basic string, escapes and all
    if isinstance(value, list):
        return "[" + ", ".join(map(toml_value, value)) + "]"
    return repr(value)


def _did_you_mean(name: str, known) -> str:
    """``; did you mean X?`` for the known name closest to a mistyped one, or nothing when none is close."""
    close = difflib.get_close_matches(name, list(known), n=1, cutoff=0.75)
    return f"; did you mean {close[0]}?" if close else ""


def _put(params: dict, stage: str, name: str, value, stages) -> None:
    key = f"{stage}.{name}"
    if stage not in params:
        raise SettingError(f"{key}: unknown stage {stage!r}{_did_you_mean(stage, stages)} (stages: {', '.join(stages)})")
    if name not in params[stage] or name == "version":
        known = [f"{stage}.{k}" for k in params[stage] if k != "version"]
        raise SettingError(f"{key}: unknown parameter{_did_you_mean(key, known)} (known: {', '.join(known) or 'none'})")
    params[stage][name] = coerce(key, value, params[stage][name])


def load_trainer(overrides: tuple[str, ...] | list[str] = (), values: dict | None = None,
                 run: dict | None = None) -> dict[str, dict]:
    """The trainer's tables {"model": ..., "train": ...}: stages/train.toml, then ``section.key=value``
    overrides (``model.d_model=64``, ``train.lr=1e-3``; a bare ``key=value`` names the one table with it).

    ``run`` holds a run's own tables (to resume it): they take the place of the file's values, checked
    the same way; a setting the run predates keeps the file's value, one the file no longer has is
    ignored. ``values`` are settings given by the caller (already typed, e.g. ``--steps``), checked like
    overrides; they are applied last, so an explicit option wins over a ``--set`` of the same setting.
    """
    data = _read(TRAINER)
    tables = {t: _checked(t, data[t], STAGE_FILES / f"{TRAINER}.toml") for t in ("model", "train")}
    where = {name: table for table, entries in tables.items() for name in entries}

    def put(name: str, value) -> None:
        table, _, bare = name.rpartition(".")
        table = table or where.get(bare)
        if table not in tables or bare not in tables[table]:
            known = [f"{t}.{k}" for t, entries in tables.items() for k in entries]
            guess = _did_you_mean(name if "." in name else f"{where.get(bare, 'train')}.{name}", known) or \
                _did_you_mean(name, [k.partition(".")[2] for k in known])
            raise SettingError(f"{name}: unknown setting{guess} (known: {', '.join(known)})")
        tables[table][bare] = coerce(f"{table}.{bare}", value, tables[table][bare])

    for table, entries in (run or {}).items():
        for bare, value in entries.items():
            if bare in tables.get(table, {}):
                put(f"{table}.{bare}", value)
    for text in overrides:
        name, value = split(text)
        put(name, parse_value(value))
    for name, value in (values or {}).items():
        put(name, value)
    return tables
