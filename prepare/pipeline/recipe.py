"""Recipes: what others need to rebuild a prepared dataset exactly, without a byte of the licensed data.

A recipe (``prepare recipe WORK --out recipe.json``, schema ``manifests/schemas/recipe.schema.json``) holds
the dataset and its raw layout, the resolved parameters of every stage, the project and shard schema
versions, each video's accounting (its dropped frames as runs with their reason), every kept sequence with
its source frame span and its actions (frames of the sequence, and the annotation's seconds), each shard's sha256, and a
fingerprint of every raw input that the outputs depend on. No pixel, keypoint or body parameter goes in.

Input fingerprints: annotation and class files by size and sha256; per video, its keypoint folder and its
fits (a file or a folder) as the count of files, a digest of their names and a 32-bit BLAKE2 digest of each
file's content (in name order: a changed file is named on a rebuild, and 10,000 videos of a few hundred
frames make a few tens of MB); the video by its size (only its rate and length are read).
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
from pathlib import Path
from typing import Callable

from .. import __version__
from ..core import executor, manifest
from ..rules import reasons, segments
from ..core.errors import PrepareError
from ..core.layout import DATASETS, MANIFESTS, relative, safe_id
from . import BY_NAME, STAGES, out_of_date, selection, shard
from . import index as index_stage

SCHEMA = "prepare.recipe"
SCHEMA_VERSION = 1
SHORT = 4  # bytes of each file's digest
CAPS = ("extract.max_fit_mb", "extract.max_keypoint_file_mb")  # what one hostile input file may make the tool read


def _file(path: Path) -> dict | None:
    if not path.is_file():
        return None
    return {"bytes": path.stat().st_size, "sha256": manifest.sha256_file(path)}


def _files(folder: Path) -> list[str]:
    """The regular files under a folder, as sorted relative paths (symbolic links are not followed)."""
    found = []
    for root, dirs, names in os.walk(folder):
        dirs.sort()
        found += [os.path.relpath(os.path.join(root, n), folder) for n in names
                  if os.path.isfile(os.path.join(root, n)) and not os.path.islink(os.path.join(root, n))]
    return sorted(found)


def _short(path: str) -> str:
    h = hashlib.blake2b(digest_size=SHORT)
    with open(path, "rb") as f:
        while block := f.read(1 << 20):
            h.update(block)
    return h.hexdigest()


def _input(path: Path, content: bool = True) -> dict | None:
    """A raw input's fingerprint: a file's size and sha256 (or its size alone), a folder's files, names
    and short digests (or its files and names alone)."""
    if path.is_dir():
        names = _files(path)
        found = {"files": len(names), "names": hashlib.sha256("\n".join(names).encode()).hexdigest()[:16]}
        return {**found, "digests": "".join(_short(os.path.join(path, n)) for n in names)} if content else found
    if not path.is_file():
        return None
    return _file(path) if content else {"bytes": path.stat().st_size}


INPUTS = ("video", "keypoints", "fits")


def _inside(path: str) -> bool:
    """A path relative to RAW that stays inside it (recipes are read from others)."""
    return bool(path) and not Path(path).is_absolute() and ".." not in Path(path).parts


def _video_inputs(raw: Path, row: dict) -> dict:
    """A video's inputs, where index found them (paths relative to RAW); of the video itself only what the
    pipeline reads: its size or its frames' names."""
    paths = {kind: row[kind] for kind in INPUTS if _inside(row[kind])}
    return {"paths": paths, **{kind: _input(raw / rel, content=kind != "video") for kind, rel in paths.items()}}


def build(work: str | os.PathLike, jobs: int = 1, inputs: bool = True) -> dict:
    """The recipe of a complete WORK folder (its raw inputs fingerprinted unless ``inputs`` is False)."""
    work = Path(work)
    if (stale := out_of_date(work, until="shard")) is not None:
        raise PrepareError(None, stale)
    found = {}
    for stage in STAGES[:4]:
        found[stage.name] = manifest.read_manifest(work / stage.folder)
        if found[stage.name] is None:
            raise PrepareError(work / stage.folder, f"the {stage.name} stage has not completed; run `prepare run` first")
    index = found["index"]
    raw = Path(index["raw"])
    videos = index_stage.videos(work)
    accounting = selection.accounts(work)
    dropped: dict[str, list[reasons.Run]] = {}
    for run in selection.dropped_runs(work):
        dropped.setdefault(run.video, []).append(run)
    shard_set = shard.contents(work)
    split = {s.name: s.split for s in selection.kept_segments(work)}
    recipe = {
        "schema": SCHEMA, "schema_version": SCHEMA_VERSION, "prepare_version": __version__,
        "shard_schema_version": shard_set["schema_version"], "dataset": index["dataset"], "layout": index["layout"],
        "parameters": {s.name: found[s.name]["parameters"] for s in STAGES[:4]},
        "videos": [{"id": r["id"], "split": r["split"], "status": accounting[r["id"]].status,
                    "frames": accounting[r["id"]].frames, "kept": accounting[r["id"]].kept,
                    "message": accounting[r["id"]].message,
                    "dropped": [[run.start, run.end, run.reason, run.rule] for run in dropped.get(r["id"], [])]}
                   for r in videos],
        "sequences": [{"name": s["name"], "video": s["video"], "split": split[s["name"]],
                       "source_start": int(s["source_start"]), "source_end": int(s["source_end"]),
                       "actions": [[a.label, a.start, a.end, start, end] for a, (_, start, end) in
                                   zip(segments.parse_actions(s["actions"]), segments.parse_times(s["seconds"]))]}
                      for s in shard.sequences(work)],
        "shards": [{k: written[k] for k in ("file", "split", "sha256", "sequences", "frames")}
                   for written in shard_set["shards"]],
        "totals": shard_set["totals"],
    }
    if inputs:
        recipe["inputs"] = fingerprint(raw, index["layout"], videos, jobs)
    return recipe


def fingerprint(raw: Path, layout: dict, videos: list[dict], jobs: int = 1) -> dict:
    """The fingerprints of the raw inputs the outputs depend on."""
    names = [*layout.get("annotations", {}).values(), layout["classes"], layout.get("actions") or "",
             layout.get("calibration") or ""]
    files = {name: _file(raw / name) for name in names if name and (raw / name).is_file()}
    per_video = executor.run(functools.partial(_video_inputs, raw), videos, jobs, "fingerprint")
    return {"files": files, "videos": {row["id"]: found for row, found in zip(videos, per_video)}}


def check(recipe: dict, raw: str | os.PathLike, jobs: int = 1) -> list[str]:
    """Where the raw inputs differ from the recipe's fingerprints, one line each (video and file named, relative
    to RAW)."""
    raw = Path(raw)
    expected = recipe["inputs"]
    problems = [f"{_shown(raw / name)}: {_differs(want, _file(raw / name))}" for name, want in expected["files"].items()
                if _file(raw / name) != want]
    rows = [{"id": v, **dict.fromkeys(INPUTS, ""), **want.get("paths", {})} for v, want in expected["videos"].items()]
    found = executor.run(functools.partial(_video_inputs, raw), rows, jobs, "fingerprint")
    for row, now in zip(rows, found):
        want = expected["videos"][row["id"]]
        for kind in INPUTS:
            if want.get(kind) != now.get(kind):
                problems.append(f"{_shown(row['id'])}: {_where(raw / row[kind], want.get(kind), now.get(kind))}")
    return [relative(p, raw) for p in problems]


def _shown(name) -> str:
    """A file name or id as a message shows it: as it is, or quoted with its escapes where it holds a newline
    or another character that is not printable (a message stays one line)."""
    text = str(name)
    return text if text.isprintable() else repr(text)


def _differs(want, now) -> str:
    if now is None:
        return "missing"
    if want is None:
        return "present now, absent when the recipe was written"
    return "content differs" if want.get("bytes") == now.get("bytes") else \
        f"{now.get('bytes')} bytes, the recipe's had {want.get('bytes')}"


def _where(path: Path, want, now) -> str:
    """Which file of an input differs: for a folder, the first file whose digest changed."""
    shown = _shown(path)
    if not (isinstance(want, dict) and isinstance(now, dict) and "files" in want and "files" in now):
        return f"{shown}: {_differs(want, now)}"
    if want.get("names") != now.get("names") or want.get("files") != now.get("files"):
        return f"{shown}: other files ({now.get('files')} now, {want.get('files')} in the recipe)"
    if not isinstance(want.get("digests"), str) or not isinstance(now.get("digests"), str):
        return f"{shown}: the same files, but the recipe gives no digest of their content to compare"
    names = _files(path)
    width = 2 * SHORT
    changed = [n for i, n in enumerate(names) if want["digests"][i * width:(i + 1) * width] !=
               now["digests"][i * width:(i + 1) * width]]
    if not changed:  # the names and each file's digest agree: what differs is the recipe's own table
        return f"{shown}: the recipe's fingerprint of it does not read as one ({_differs(want, now)})"
    more = f" and {len(changed) - 1} more" if len(changed) > 1 else ""
    return f"{_shown(path / changed[0])}: content differs{more}"


def parameters(recipe: dict) -> dict[str, dict]:
    """A recipe's stage settings as a config table set (without the stage files' versions)."""
    return {stage: {k: v for k, v in values.items() if k != "version"} for stage, values in recipe["parameters"].items()
            if stage in BY_NAME}


def raised_by_work(work: str | os.PathLike, params: dict[str, dict], overrides=()) -> str | None:
    """One line when WORK's kept settings (``params.toml``) hold a size cap (``CAPS``) above this install's
    default, as the resolved ``params`` use it, unless the command line's --set ``overrides`` set it (then it
    is the user's own); or None. Such a file may come with a WORK folder from someone else, as a recipe does."""
    given = {override.split("=", 1)[0].strip() for override in overrides}
    from ..core.params import KEPT, read_toml
    from . import parameters as defaults
    path = Path(work) / KEPT
    kept = read_toml(path, "") if path.is_file() else {}
    found = defaults()
    for key in CAPS:
        stage, name = key.split(".")
        value = kept.get(stage, {}).get(name) if isinstance(kept.get(stage), dict) else None
        if key not in given and value is not None and value == params[stage][name] and value > found[stage][name]:
            return (f"{path} raises {key} to {value}, above this install's {found[stage][name]}: a hostile input file "
                    f"may make the tool read that much (delete the line to go back)")
    return None


def raised_cap(recipe: dict, overrides=()) -> str | None:
    """A size cap (``CAPS``) the recipe sets above this install's default, unless the command line's --set
    ``overrides`` set it too, as one line; or None. A recipe from someone else may lower a cap, never lift it."""
    from . import parameters as defaults
    given = {override.split("=", 1)[0].strip() for override in overrides}
    found = defaults()
    for key in CAPS:
        stage, name = key.split(".")
        value = recipe["parameters"].get(stage, {}).get(name)
        if key not in given and isinstance(value, (int, float)) and value > found[stage][name]:
            return (f"parameters.{key} is {value}, above this install's {found[stage][name]}: a recipe may lower a "
                    f"size cap, not raise it (give --set {key}={value} to raise it yourself)")
    return None


def read(path: str | os.PathLike) -> dict:
    """A recipe file, checked before any of it is used: recipes come from others, so every name it gives
    must be a known dataset, a path inside RAW or a plain video id, and every table must be of its type."""
    try:
        recipe = manifest.read_json(path)
    except RecursionError:
        raise PrepareError(path, "not a recipe: nested too deeply") from None
    if not isinstance(recipe, dict) or recipe.get("schema") != SCHEMA:
        raise PrepareError(path, f"not a {SCHEMA} file")
    if recipe.get("schema_version") != SCHEMA_VERSION:
        raise PrepareError(path, f"recipe schema version {recipe.get('schema_version')}; this version reads "
                                 f"{SCHEMA_VERSION}")
    problem = _problem(recipe) or _unlike_schema(recipe)
    if problem:
        raise PrepareError(path, f"not a usable recipe: {problem}")
    return recipe


@functools.cache
def _validator():
    import jsonschema  # imported when a recipe is read: a fraction of a second off every other command
    return jsonschema.Draft202012Validator(json.loads(MANIFESTS.joinpath("schemas", "recipe.schema.json").read_text()))


def _unlike_schema(recipe: dict) -> str | None:
    """Where a recipe departs from its schema (``manifests/schemas/recipe.schema.json``), in one line, or None."""
    error = next(iter(_validator().iter_errors(recipe)), None)
    if error is None:
        return None
    where = ".".join(map(str, error.absolute_path)) or "the recipe"
    return f"{where}: {error.message[:160]}"


def _problem(recipe: dict) -> str | None:
    """What makes a recipe unusable, or None."""
    if recipe.get("dataset") not in DATASETS:
        return f"dataset {str(recipe.get('dataset'))[:80]!r} is not one of {', '.join(DATASETS)}"
    tables = {"parameters": dict, "inputs": dict, "shards": list}
    for key, kind in tables.items():
        if not isinstance(recipe.get(key), kind):
            return f"{key} must be a {'table' if kind is dict else 'list'}"
    if not all(isinstance(v, dict) for v in recipe["parameters"].values()):
        return "parameters must hold a table per stage"
    inputs = recipe["inputs"]
    if not isinstance(inputs.get("files"), dict) or not isinstance(inputs.get("videos"), dict):
        return "inputs must hold the tables files and videos"
    outside = [name for name in inputs["files"] if not (isinstance(name, str) and _inside(name))]
    if outside:
        return f"inputs.files names {str(outside[0])[:80]!r}, which is not a path inside RAW"
    for video, want in inputs["videos"].items():
        if not safe_id(video) or not isinstance(want, dict) or not isinstance(want.get("paths", {}), dict):
            return f"inputs.videos holds {str(video)[:80]!r}, which is not a plain video id with a table of inputs"
        bad = [p for p in want.get("paths", {}).values() if not (isinstance(p, str) and _inside(p))]
        if bad:
            return f"inputs.videos.{video} names {str(bad[0])[:80]!r}, which is not a path inside RAW"
    return None


def rebuild(path: str | os.PathLike, raw: str | os.PathLike, context: Callable, run: Callable,
            dataset: str | None = None, overrides=(), jobs: int = 1, say: Callable[[str], None] = print) -> list:
    """Rebuild the dataset that the recipe at ``path`` describes, from ``raw``: the recipe read and checked (a size
    cap it raises is refused unless the command line's --set ``overrides`` raise it too), RAW checked against its
    fingerprints (each input that differs said, and nothing run), the stages run with its settings
    (``context(settings)`` makes the run's context, ``run(ctx, dataset)`` runs the stages and returns their results),
    then the shards compared with its sha256s. Returns the stages' results."""
    recipe = read(path)
    raised = raised_cap(recipe, overrides)
    if raised:
        raise PrepareError(path, raised)
    if dataset not in (None, recipe["dataset"]):
        raise PrepareError(path, f"a recipe of the {recipe['dataset']} dataset, not {dataset}: leave --dataset out")
    differs = check(recipe, raw, jobs)
    if differs:
        for line in differs:
            say(line)
        raise PrepareError(None, f"RAW differs from the recipe in {len(differs)} inputs (above); nothing was run")
    try:
        ctx = context(parameters(recipe))
    except PrepareError as exc:  # a bad value among the recipe's settings: name the recipe
        if exc.path is not None:
            raise
        raise PrepareError(path, f"parameters: {exc.problem}") from None
    results = run(ctx, recipe["dataset"])
    if results[-1].stage in ("shard", "report"):
        differs = compare_shards(recipe, ctx.work)
        for line in differs:
            say(line)
        if differs:
            raise PrepareError(None, f"{len(differs)} shards differ from the recipe's (above)")
        say(f"the shards are byte-identical to the recipe's ({len(recipe['shards'])} shards)")
    return results


def compare_shards(recipe: dict, work: str | os.PathLike) -> list[str]:
    """Shards of a rebuild whose bytes differ from the recipe's, one line each."""
    built = {s["file"]: s["sha256"] for s in shard.contents(work)["shards"]}
    wanted = {s["file"]: s["sha256"] for s in recipe["shards"]}
    return [f"{name}: {'missing' if name not in built else 'not in the recipe' if name not in wanted else 'bytes differ'}"
            for name in sorted(set(built) | set(wanted)) if built.get(name) != wanted.get(name)]


def differences(a: dict, b: dict) -> list[dict]:
    """Where two builds (recipes, or recipes of WORK folders) differ, as fields: first the dataset, when they are
    of two, then parameters, videos, frames kept per reason, sequences, actions and shard bytes; none when they
    are the same. Each has its ``kind``, what it names (``name``, ``video``, ``reason``, ``start`` and ``end``
    of a sequence's source frames, end excluded, ``file``), and either ``only_in`` ("first" or "second") or the
    ``first`` and ``second`` values."""
    found = []
    if a["dataset"] != b["dataset"]:
        la, lb = ({k: v for k, v in (x.get("layout") or {}).items() if k != "name"} for x in (a, b))
        found.append({"kind": "dataset", "first": a["dataset"], "second": b["dataset"], "same_layout": la == lb})
    for stage in sorted(set(a["parameters"]) | set(b["parameters"])):
        pa, pb = a["parameters"].get(stage, {}), b["parameters"].get(stage, {})
        found += [{"kind": "parameter", "name": f"{stage}.{k}", "first": pa.get(k), "second": pb.get(k)}
                  for k in sorted(set(pa) | set(pb)) if pa.get(k) != pb.get(k)]
    va, vb = {v["id"]: v for v in a["videos"]}, {v["id"]: v for v in b["videos"]}
    found += [{"kind": "video", "video": v, "only_in": "first"} for v in sorted(set(va) - set(vb))]
    found += [{"kind": "video", "video": v, "only_in": "second"} for v in sorted(set(vb) - set(va))]
    found += [{"kind": "video", "video": v, "first": {"status": va[v]["status"], "kept": va[v]["kept"]},
               "second": {"status": vb[v]["status"], "kept": vb[v]["kept"]}} for v in sorted(set(va) & set(vb))
              if (va[v]["status"], va[v]["kept"]) != (vb[v]["status"], vb[v]["kept"])]
    ta, tb = a["totals"], b["totals"]
    if ta["frames_kept"] != tb["frames_kept"]:
        found.append({"kind": "frames_kept", "first": ta["frames_kept"], "second": tb["frames_kept"]})
    found += [{"kind": "frames_dropped", "reason": r, "first": ta["frames_dropped"].get(r, 0),
               "second": tb["frames_dropped"].get(r, 0)}
              for r in sorted(set(ta["frames_dropped"]) | set(tb["frames_dropped"]))
              if ta["frames_dropped"].get(r, 0) != tb["frames_dropped"].get(r, 0)]
    sa = {(s["video"], s["source_start"], s["source_end"]): s for s in a["sequences"]}
    sb = {(s["video"], s["source_start"], s["source_end"]): s for s in b["sequences"]}

    def sequence(key, **more) -> dict:
        return {"kind": "sequence", "video": key[0], "start": key[1], "end": key[2], **more}

    found += [sequence(k, only_in="first") for k in sorted(set(sa) - set(sb))]
    found += [sequence(k, only_in="second") for k in sorted(set(sb) - set(sa))]
    found += [sequence(k, first=sa[k]["actions"], second=sb[k]["actions"]) for k in sorted(set(sa) & set(sb))
              if sa[k]["actions"] != sb[k]["actions"]]
    ha, hb = {s["file"]: s["sha256"] for s in a["shards"]}, {s["file"]: s["sha256"] for s in b["shards"]}
    found += [{"kind": "shard", "file": f, "first": ha[f], "second": hb[f]} if f in ha and f in hb else
              {"kind": "shard", "file": f, "only_in": "first" if f in ha else "second"}
              for f in sorted(set(ha) | set(hb)) if ha.get(f) != hb.get(f)]
    return found


def described(found: dict) -> str:
    """One difference (``differences``) in one line."""
    kind, only = found["kind"], found.get("only_in")
    if kind == "dataset":
        why = "the same layout under two names" if found["same_layout"] else "different datasets"
        return f"dataset: {found['first']} -> {found['second']} ({why})"
    if kind == "parameter":
        return f"parameter {found['name']}: {found['first']!r} -> {found['second']!r}"
    if kind == "video":
        if only:
            return f"video {found['video']}: only in the {only}"
        x, y = found["first"], found["second"]
        return f"video {found['video']}: {x['status']}, {x['kept']} kept -> {y['status']}, {y['kept']} kept"
    if kind == "frames_kept":
        return f"frames kept: {found['first']} -> {found['second']}"
    if kind == "frames_dropped":
        return f"frames dropped as {found['reason']}: {found['first']} -> {found['second']}"
    if kind == "sequence":
        return f"sequence {found['video']} {reasons.span(found['start'], found['end'])}: " + \
            (f"only in the {only}" if only else "actions differ")
    return f"shard {found['file']}: " + (f"only in the {only}" if only else "bytes differ")


def diff(a: dict, b: dict) -> list[str]:
    """Where two builds differ (``differences``), one line each, none when they are the same."""
    return [described(found) for found in differences(a, b)]


def load(path: str | os.PathLike) -> dict:
    """A recipe file, or the recipe of a WORK folder (without its inputs' fingerprints), for ``diff``."""
    return build(path, inputs=False) if Path(path).is_dir() else read(path)

