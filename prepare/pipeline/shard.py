"""shard: the kept segments as HDF5 shards (schema v2), with ``manifest.json`` and ``sequences.csv``.

With ``shard.fps`` set, every segment is resampled to that rate (``prepare.geometry.resample``) and its actions'
frames are derived again from their annotated seconds, by the remap's rule; 0 keeps each video's rate.

Segments go to shards in a fixed order (split, video, segment), about ``shard_size_mb`` each. Uncompressed
shards (the default) are laid out with their tables first, then every worker fills them a video at a time,
however few the shards. A compressed shard, or any shard on a running Dask cluster (whose workers may be other
machines), is written whole by one worker. The bytes are the same either way. The shards are written into a
temporary folder which, once complete, becomes the generation that the link ``WORK/shards`` points to
(``manifest.publish``): a reader that resolves the folder once never mixes two generations.
"""

from __future__ import annotations

import functools
import itertools
import math
import os
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Callable

import numpy as np

from ..core import executor, manifest
from ..rules import quality, scores, segments
from ..geometry import resample, smooth
from ..outputs import shards
from ..core.errors import PrepareError
from ..geometry.joints import POSE_SIZE
from ..rules.quality import REASONS, FilterParams
from . import BY_NAME, Step, extract_file, index, outputs_changed, plural, read_csv, selection, write_csv

VERSION = 3
PLACEMENT_S = 1.0  # a translation derived from weak cameras is smoothed over about this long (order 2)
SEQUENCE_COLUMNS = ["name", "video", "shard", "start", "length", "source_start", "source_end", "fps", "actions",
                    "seconds", "speed_m_s", "acceleration_m_s2", "rate_check"]
# speed, acceleration: the median of the joints' at the sequence's rate; rate_check: why its motion
# contradicts its rate (against the whole dataset: prepare.rules.scores), or empty.


def _frame_bytes(pose_size: int) -> int:
    return 4 * (pose_size + 3 + 75 + 75) + 8


def plan_shards(kept: list[selection.Segment], shard_size_mb: float,
                pose_size: int) -> list[tuple[str, list[selection.Segment]]]:
    """Group segments into shards: [(file name, segments)] in a deterministic order.

    Each split gets as few shards as keep them under about ``shard_size_mb``, of about equal size,
    so that they can be written in parallel in about equal time.
    """
    groups: list[tuple[str, list[selection.Segment]]] = []
    ordered = sorted(kept, key=lambda r: (r.split, r.video, r.segment))
    for split, rows in itertools.groupby(ordered, key=lambda r: r.split):
        rows = list(rows)
        sizes = [r.length * _frame_bytes(pose_size) for r in rows]
        count = max(1, math.ceil(sum(sizes) / (shard_size_mb * 1e6)))
        target, done, shards = sum(sizes) / count, 0.0, []
        for row, size in zip(rows, sizes):
            if not shards or (done >= len(shards) * target and len(shards) < count):
                shards.append((f"{split}-{len(shards):05d}.h5", []))
            shards[-1][1].append(row)
            done += size
        groups += shards
    return groups


def target_rate(fps: float) -> Fraction | None:
    """``shard.fps`` as a rational rate; None (0) keeps each video's own rate."""
    return segments.exact_fps(fps) if fps else None


def frames_out(row: selection.Segment, target: Fraction | None) -> int:
    """How many frames a kept segment has in the shards."""
    at = _positions(row, target)
    return row.length if at is None else len(at)


def _positions(row: selection.Segment, target: Fraction | None) -> np.ndarray | None:
    """Where a segment's frames in the shards lie in its source frames; None when it keeps its own rate."""
    return None if target is None or target == row.rate else resample.positions(row.length, row.rate, target)


def segment_actions(row: selection.Segment, target: Fraction | None) -> list[segments.FrameRange]:
    """A kept segment's actions in its frames in the shards, with their annotated seconds."""
    actions = [segments.FrameRange(x.label, x.start, x.end, (t[1], t[2])) for x, t in
               zip(segments.parse_actions(row.actions), segments.parse_times(row.seconds))]
    at = _positions(row, target)
    if at is None:
        return actions
    start = Fraction(row.start) / row.rate
    return segments.resampled_actions([(x.label, *x.seconds) for x in actions], start, target, len(at))


@dataclass(frozen=True)
class Writing:
    """How every shard of a run is written."""

    extract_dir: Path
    out: Path
    classes: list
    dataset: str
    compression: str
    pose_size: int
    body_model: str
    target: Fraction | None  # shard.fps as a rate; None keeps each video's
    smoothing: tuple[int, int] | None  # Savitzky–Golay (window, order), or none
    rule: FilterParams  # to measure the reprojection error before and after smoothing
    translation: str  # shard.translation: "camera" places weak-perspective fits where their cameras see them
    depth: tuple[float, float]  # extract.min_depth_m, max_depth_m: where a weak camera may place the body


def _smoothed(f, row: selection.Segment, data: dict, how: Writing) -> tuple[dict, dict]:
    """A segment's fit smoothed in time, and what that did: its jerk and reprojection error before and after."""
    a, fps = row.start, row.fps
    pose, transl, joints = smooth.savgol(data["pose"], data["transl"], data["joints"], *how.smoothing)
    ppm = f["pixels_per_metre"][a:a + len(joints)]

    def effect(p, j, projected):
        jerk = scores.frame_scores(j, p, data["betas"], fps, np.ones(len(j), bool))["jerk"]
        deviation = quality.judge(projected, data["keypoints"], ppm, how.rule).median_deviation
        return float(np.nanmean(jerk)) if np.isfinite(jerk).any() else np.nan, \
            float(np.nanmedian(deviation)) if np.isfinite(deviation).any() else np.nan

    before = effect(data["pose"], data["joints"], f["projected"][a:a + len(joints)])
    after = effect(pose, joints, extract_file.reproject(f, joints, a))
    return {**data, "pose": pose, "transl": transl, "joints": joints}, \
        {"frames": len(joints), "jerk": before[0], "jerk_smoothed": after[0], "reprojection": before[1],
         "reprojection_smoothed": after[1]}


def placed(f, row: selection.Segment, data: dict, depth: tuple[float, float]) -> dict:
    """A weak-perspective segment where its cameras place it (``extract_file.placement``), smoothed over about
    ``PLACEMENT_S`` (a depth from a fit's scale jitters with it), its depth kept within the plausible ``depth``
    range (min, max metres) that extract judged each frame by (smoothing overshoots where the depth jumps):
    added to its translation and its joints."""
    transl = extract_file.placement(f, row.start, len(data["joints"]))
    if transl is None:
        return data
    window = 2 * int(row.fps * PLACEMENT_S / 2) + 1
    transl = smooth.savgol_series(transl, window, 2)
    transl[:, 2] = np.clip(transl[:, 2], *depth)
    transl = transl.astype(np.float32)
    return {**data, "transl": data["transl"] + transl, "joints": data["joints"] + transl[:, None]}


def _sequence(f, row: selection.Segment, how: Writing) -> tuple[shards.Sequence, dict | None]:
    """One kept segment of an open extract file, smoothed when asked, at its own rate or resampled to the
    target; and what smoothing did to it."""
    a, b = row.start, row.end
    target = how.target
    data = {k: f[k][a:b] for k in ("pose", "transl", "joints", "keypoints", "betas")}
    effect = None
    if how.smoothing is not None:
        data, effect = _smoothed(f, row, data, how)
    if how.translation == "camera":
        data = placed(f, row, data, how.depth)
    motion = {name: f[f"score_{name}"][a:b] for name in scores.SCORES}
    at = _positions(row, target)
    if at is not None:
        data = {"pose": resample.rotations(data["pose"], at), "betas": data["betas"],
                **{k: resample.linear(data[k], at) for k in ("transl", "joints", "keypoints")}}
        motion = {name: resample.linear(values, at) for name, values in motion.items()}
    entry = _entry(row, target)
    return shards.Sequence(
        name=entry.name, video=entry.video, fps=entry.fps, betas=data["betas"].mean(axis=0),
        pose=data["pose"], transl=data["transl"], joints=data["joints"], keypoints=data["keypoints"],
        source_frame=np.arange(a, b, dtype=np.int64) if at is None else a + np.rint(at).astype(np.int64),
        actions=list(entry.actions), rate=entry.rate, source_rate=entry.source_rate,
        action_seconds=list(entry.action_seconds), scores=motion), effect


def _entry(row: selection.Segment, target: Fraction | None) -> shards.Entry:
    """What a kept segment's row of its shard's tables holds, known before its frames are read."""
    actions = segment_actions(row, target)
    rate = row.rate if _positions(row, target) is None else target
    return shards.Entry(row.name, row.video, frames_out(row, target), float(rate), str(rate), str(row.rate),
                        tuple((x.label, x.start, x.end) for x in actions), tuple(x.seconds for x in actions))


def _figures(sequence: shards.Sequence, effect: dict | None) -> dict:
    """What the stage keeps of a sequence written: its frames, its motion (the rate check), a sample of its
    scores (the manifest's percentiles) and what smoothing did to it."""
    return {"length": len(sequence), "motion": scores.motion(sequence.joints, sequence.fps),
            "sample": {k: v[::SAMPLE_EVERY].copy() for k, v in sequence.scores.items()}, "effect": effect}


def _shard_info(name: str, rows: list[selection.Segment], sha256: str, path: Path, figures: list[dict]) -> dict:
    """What the manifest and the stage's summary need of a shard written, from its sequences' figures."""
    return {"file": name, "split": rows[0].split, "sha256": sha256, "bytes": path.stat().st_size,
            "sequences": len(rows), "frames": sum(f["length"] for f in figures),
            "motion": [f["motion"] for f in figures],
            "sample": {k: np.concatenate([f["sample"][k] for f in figures]) for k in scores.SCORES} if figures else {},
            "effects": [f["effect"] for f in figures if f["effect"]]}


def write_shard(how: Writing, job: tuple[str, list[selection.Segment], dict]) -> dict:
    """Write one planned shard in one process (a compressed shard), reading each segment's rows from its
    video's extract file (checked against its entry in extract's manifest: ``job`` holds those of its videos)."""
    name, rows, extracted = job
    path = how.out / name
    figures = []
    with shards.ShardWriter(path, sum(frames_out(r, how.target) for r in rows), how.pose_size, how.classes,
                            dataset=how.dataset, split=rows[0].split, body_model=how.body_model,
                            compression=how.compression) as writer:
        for video, pieces in itertools.groupby(rows, key=lambda r: r.video):
            with extract_file.read(how.extract_dir, video, extracted.get(video)) as f:
                for row in pieces:
                    sequence, effect = _sequence(f, row, how)
                    writer.add(sequence)
                    figures.append(_figures(sequence, effect))
    return _shard_info(name, rows, writer.sha256, path, figures)


def fill_video(how: Writing, job: tuple[str, dict | None, list[tuple[shards.Slot, selection.Segment]]]) -> list[dict]:
    """Write one video's kept segments into their slots of the laid-out shards (an uncompressed shard is
    filled by every worker at once, a video each), reading its extract file once (checked against ``job``'s
    entry of extract's manifest); each sequence's figures."""
    video, recorded, places = job
    figures = []
    with extract_file.read(how.extract_dir, video, recorded) as f:
        for slot, row in places:
            sequence, effect = _sequence(f, row, how)
            slot.fill(sequence)
            figures.append(_figures(sequence, effect))
    return figures


def lay_out_shard(how: Writing, planned: tuple[str, list[selection.Segment]]) -> list[shards.Slot]:
    """A planned uncompressed shard laid out with its tables; its slots. In a worker, as the rest of the HDF5
    work: the parent, which acts on Ctrl-C, never runs h5py's clean-up, where Python drops a KeyboardInterrupt."""
    name, rows = planned
    return shards.lay_out(how.out / name, [_entry(r, how.target) for r in rows], how.pose_size, how.classes,
                          dataset=how.dataset, split=rows[0].split, body_model=how.body_model)


def _write_laid_out(ctx, how: Writing, planned: list[tuple[str, list[selection.Segment]]], extracted: dict,
                    table: Path) -> tuple[list, tuple[int, int] | None]:
    """The uncompressed shards: each laid out with its tables, then filled by the workers a video at a time
    (whatever the number of shards, every worker has work), then hashed, while a worker writes the sequences'
    ``table`` (``sequence_table``: what it needs is known once the shards are filled); the shards' summaries
    and the table's (None: a failure)."""
    slots = ctx.run(functools.partial(lay_out_shard, how), planned, "shard tables")
    failed = next((s for s in slots if isinstance(s, executor.Failure)), None)
    if failed:
        return [failed], None
    places = [(slot, row) for laid, (_, rows) in zip(slots, planned) for slot, row in zip(laid, rows)]
    jobs = [(video, extracted.get(video), list(group)) for video, group in
            itertools.groupby(places, key=lambda place: place[1].video)]
    filled = ctx.run(functools.partial(fill_video, how), jobs, "shard")
    failed = next((f for f in filled if isinstance(f, executor.Failure)), None)
    if failed:
        return [failed], None
    figures = iter([f for video in filled for f in video])  # in the shards' order, as the places
    written = [_shard_info(name, rows, "", how.out / name, [next(figures) for _ in rows]) for name, rows in planned]
    biggest = sorted(range(len(planned)), key=lambda i: -written[i]["bytes"])  # the longest first, the table last
    tasks = [(planned[i][0], functools.partial(manifest.sha256_file, how.out / planned[i][0])) for i in biggest]
    done = ctx.run(_done, [*tasks, (table.name, functools.partial(sequence_table, table, planned, _motion(written),
                                                                   how.target))], "shard checksums")
    failed = next((d for d in done if isinstance(d, executor.Failure)), None)
    if failed:
        return [failed], None
    for i, sha256 in zip(biggest, done):
        written[i]["sha256"] = sha256
    return written, done[-1]


def _motion(written: list[dict]) -> list[tuple[float, float]]:
    """Every sequence's (speed, acceleration), in the shards' order, from the shards' summaries."""
    return [m for info in written for m in info["motion"]]


def _done(task: tuple[str, Callable]):
    """A task of a pass whose items are different work: (what it makes, named in an error; the work)."""
    return task[1]()


def sequence_table(path: Path, planned: list[tuple[str, list[selection.Segment]]], motion: list[tuple[float, float]],
                   target: Fraction | None) -> tuple[int, int]:
    """Write ``sequences.csv`` (``SEQUENCE_COLUMNS``): every sequence in the shards' order, its ``motion`` figures
    (speed, acceleration) checked against the whole dataset's (``scores.rate_check``); (its actions, the sequences
    flagged)."""
    checks = scores.rate_check([m[0] for m in motion], [m[1] for m in motion])
    rows, actions = [], 0
    for file, group in planned:
        start = 0
        for row in group:
            length, acts = frames_out(row, target), segment_actions(row, target)
            speed, acceleration = motion[len(rows)]
            rows.append([row.name, row.video, file, start, length, row.start, row.end, str(target or row.rate),
                         segments.format_actions(acts), segments.format_seconds(acts), f"{speed:.4g}",
                         f"{acceleration:.4g}", checks[len(rows)]])
            start += length
            actions += len(acts)
    write_csv(path, SEQUENCE_COLUMNS, rows)
    return actions, sum(bool(c) for c in checks)


def work(step: Step) -> tuple[dict, dict]:
    ctx, upstream, out, params, fingerprint = step.ctx, step.upstream, step.out, step.params, step.fingerprint
    index_manifest = ctx.upstream("index")
    dataset = index_manifest["dataset"]
    classes = list(index.classes(ctx.work).items())
    kept = selection.kept_segments(ctx.work)
    body_model = index_manifest["layout"]["body_model"]
    pose_size = POSE_SIZE[body_model]
    planned = plan_shards(kept, params["shard_size_mb"], pose_size)

    partial = step.scratch()
    target = target_rate(params["fps"])
    made_with = {s: ctx.upstream(s)["parameters"] for s in ("index", "extract", "filter")}  # as the inputs were made
    how = Writing(ctx.folder("extract"), partial, classes, dataset, params["compression"], pose_size, body_model,
                  target, None if params["smooth"] == "none" else (params["smooth_window"], params["smooth_order"]),
                  FilterParams.from_params(made_with["filter"]), params["translation"],
                  (made_with["extract"]["min_depth_m"], made_with["extract"]["max_depth_m"]))
    extracted = ctx.upstream("extract")["videos"]
    table = partial / "sequences.csv"
    if how.compression == "none" and executor.one_machine(ctx.backend):
        written, tabled = _write_laid_out(ctx, how, planned, extracted, table)
    else:
        jobs = [(name, rows, {r.video: extracted.get(r.video) for r in rows}) for name, rows in planned]
        written, tabled = ctx.run(functools.partial(write_shard, how), jobs, "shard"), None
    failed = [w for w in written if isinstance(w, executor.Failure)]
    if failed:
        message = failed[0].message.replace(os.path.join(partial, ""), os.path.join(out, ""))  # not the scratch's
        raise PrepareError(out, f"writing a shard failed: {message}")
    actions, flagged = tabled or sequence_table(table, planned, _motion(written), target)

    sequences = sum(len(info.pop("motion")) for info in written)
    samples = [info.pop("sample") for info in written]
    effects = [e for info in written for e in info.pop("effects")]
    counts = upstream["counts"]
    totals = {"videos": counts["videos"], "videos_rejected": counts["videos_rejected"],
              "videos_empty": counts["videos_empty"],
              "frames_in": counts["frames_in"], "frames_kept": counts["frames_kept"],
              "frames_dropped": counts["frames_dropped"], "sequences": sequences,
              "frames_written": sum(w["frames"] for w in written), "actions": actions}
    contents = {"schema": shards.SCHEMA, "schema_version": shards.SCHEMA_VERSION, "dataset": dataset,
                "body_model": body_model, "compression": params["compression"],
                "shards": written, "totals": totals, "classes": [{"code": c, "name": n} for c, n in classes],
                "scores": _percentiles(samples), "smoothing": _smoothing(params, effects),
                "parameters": {**made_with, "shard": params},
                "fingerprint": fingerprint}
    manifest.write_json(partial / shards.MANIFEST, contents)
    manifest.publish(partial, out)
    return {"shards": len(written), "sequences": sequences, "frames": totals["frames_written"],
            "rate_flags": flagged}, {}


SAMPLE_EVERY = 8  # the score percentiles in the manifest are of every 8th frame of each sequence


def _smoothing(params: dict, effects: list[dict]) -> dict | None:
    """What smoothing did, over the kept frames: mean jerk (m/s³) and median reprojection error (head sizes),
    before and after (frame-weighted over sequences)."""
    if params["smooth"] == "none":
        return None
    out = {"method": params["smooth"], "window": params["smooth_window"], "order": params["smooth_order"]}
    for key in ("jerk", "jerk_smoothed", "reprojection", "reprojection_smoothed"):
        pairs = [(e[key], e["frames"]) for e in effects if np.isfinite(e[key])]
        out[key] = round(sum(v * n for v, n in pairs) / sum(n for _, n in pairs), 4) if pairs else None
    return out


def _percentiles(samples: list[dict]) -> dict:
    """The kept frames' motion scores: their 50th, 95th and 99th percentiles and largest value."""
    out = {}
    for name in scores.SCORES:
        values = np.concatenate([s[name] for s in samples if s] or [np.zeros(0)])
        values = values[np.isfinite(values)]
        out[name] = ({f"p{q}": round(float(np.percentile(values, q)), 4) for q in (50, 95, 99)}
                     | {"max": round(float(values.max()), 4)}) if len(values) else {}
    return out


def sequences(work: Path) -> list[dict[str, str]]:
    """sequences.csv's rows (``SEQUENCE_COLUMNS``): every sequence written, in the shards' order."""
    return read_csv(Path(work) / "shards" / "sequences.csv")


def contents(work: Path) -> dict:
    """WORK's shard manifest, of the generation WORK/shards points to now."""
    return manifest.read_json(Path(work) / "shards" / shards.MANIFEST)


def notes(ctx, found: dict) -> list[str]:
    flagged = found["counts"].get("rate_flags", 0)
    return [f"{plural(flagged, 'sequence')} move unlike the rest at their frame rate (a wrong rate?): the rate_check column "
            f"of {ctx.folder('shard') / 'sequences.csv'} says why; nothing was dropped for it"] if flagged else []


def verify(folder: str | Path) -> list[str]:
    """Problems found re-hashing the shards against ``manifest.json`` and checking schema and accounting, one line
    each, naming the file as ``folder`` does (``WORK/shards/...``, not the generation it links to) and, in a WORK,
    the command that writes a damaged shard again."""
    given = Path(folder)
    folder = given.resolve()  # one generation throughout

    def shown(text) -> str:  # a path in the generation as a path in the folder given
        return str(text).replace(os.path.join(folder, ""), os.path.join(given, ""))

    try:
        contents = manifest.read_json(folder / shards.MANIFEST)
    except FileNotFoundError:
        return [f"{given / shards.MANIFEST}: not found"]
    problems = [f"{given / shards.MANIFEST}: names the shard {str(s.get('file'))[:80]!r}: not a plain file name in "
                f"its folder" for s in contents["shards"] if not shards.plain_shard_name(s.get("file"))]
    if problems:
        return problems
    fix = _repair(given, contents)
    listed = {shard["file"] for shard in contents["shards"]}
    problems += [f"{given / path.name}: a shard the manifest does not list" for path in sorted(folder.glob("*.h5"))
                 if path.name not in listed]
    frames = sequences = 0
    for shard in contents["shards"]:
        path, name = folder / shard["file"], given / shard["file"]
        if not path.exists():
            problems.append(f"{name}: listed in the manifest but missing{fix}")
            continue
        if manifest.sha256_file(path) != shard["sha256"]:
            problems.append(f"{name}: sha256 differs from the manifest (the file changed or is damaged){fix}")
            continue
        try:
            with shards.ShardReader(path) as reader:
                n = int(reader.lengths.sum())
                if len(reader) != shard["sequences"] or n != shard["frames"]:
                    problems.append(f"{name}: holds {len(reader)} sequences / {n} frames, "
                                    f"manifest says {shard['sequences']} / {shard['frames']}{fix}")
                for field, rows in reader.frame_rows().items():
                    if rows != n:
                        problems.append(f"{name}: frames/{field} has {rows} rows, expected {n}{fix}")
                problems += [f"{name}: {table} has {bad} rows that are not finite{fix}" for table, bad in
                             reader.not_finite().items()]
                if n and (reader.starts != np.concatenate([[0], np.cumsum(reader.lengths)[:-1]])).any():
                    problems.append(f"{name}: sequences/start does not tile /frames{fix}")
        except PrepareError as exc:
            problems.append(shown(exc) + fix)
            continue
        frames += shard["frames"]
        sequences += shard["sequences"]
    totals = contents["totals"]
    dropped = sum(totals["frames_dropped"].get(r, 0) for r in REASONS)
    if totals["frames_kept"] + dropped != totals["frames_in"]:
        problems.append(f"{given / shards.MANIFEST}: kept {totals['frames_kept']} + dropped {dropped} "
                        f"!= frames in {totals['frames_in']}")
    written = totals.get("frames_written", totals["frames_kept"])  # they differ when resampled (shard.fps)
    if not problems and (frames != written or sequences != totals["sequences"]):
        problems.append(f"{given / shards.MANIFEST}: shards hold {frames} frames / {sequences} sequences, "
                        f"totals say {written} / {totals['sequences']}")
    return problems


def _repair(folder: Path, contents: dict) -> str:
    """What writes a shard of ``folder`` again, when it is a WORK's shards: `prepare run`, which redoes the shard
    stage when its outputs changed since it wrote them, else `prepare shard --force` (a file damaged in place
    that kept its size and modification time); nothing outside a WORK."""
    work, mine = folder.parent, BY_NAME["shard"].folder
    found = manifest.read_manifest(work / mine)
    if folder.name != mine or found is None or found.get("fingerprint") != contents.get("fingerprint") \
            or manifest.read_manifest(work / BY_NAME["index"].folder) is None:
        return ""
    if outputs_changed(work, "shard", found["fingerprint"], work / mine):
        return f"; `prepare run --work {work}` writes it again"
    return f"; `prepare shard --work {work} --force` writes it again"
