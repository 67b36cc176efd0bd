"""filter: the bad-frame rule, good runs, the minimum length and each kept segment's actions.

Writes a selection, not copies, so retuning tau never reruns extract:
    selection.csv        kept segments: video, segment, split, start, end (source frames, end exclusive),
                         length, fps, actions ("code start end;..." frames relative to the segment)
    frames.csv           one row per dropped frame: video, frame, reason, bad_joints, median_deviation, scale
    videos.csv           per video: frames, kept and dropped by reason (they add up to frames)
    actions_dropped.csv  annotated actions that reach no frame: start_after_end, outside_video, unknown_label
"""

from __future__ import annotations

import contextlib
import csv
import functools
from pathlib import Path

import h5py
import numpy as np

from .. import executor, manifest, quality, segments
from ..quality import REASONS, FilterParams
from . import Context, StageResult, index

VERSION = 1
SELECTION_COLUMNS = ["video", "segment", "split", "start", "end", "length", "fps", "actions"]
FRAME_COLUMNS = ["video", "frame", "reason", "bad_joints", "median_deviation", "scale"]
VIDEO_COLUMNS = ["video", "split", "status", "frames", "kept", *REASONS, "message"]
ACTION_COLUMNS = ["video", "label", "start", "end", "reason"]


def filter_params(params: dict) -> FilterParams:
    values = {k: v for k, v in params.items() if k != "version"}
    values["excluded_joints"] = tuple(values.get("excluded_joints", ()))
    return FilterParams(**values)


def annotated_actions(row: dict, fps: float, frames: int, classes: dict) -> tuple[list, list]:
    """Frame ranges of a video's actions, and the ones dropped with their reason."""
    kept, dropped = [], []
    for part in filter(None, row["actions"].split(";")):
        label, start, end = part.split()
        start, end = float(start), float(end)
        span = segments.action_frames(start, end, fps, frames)
        reason = ("unknown_label" if label not in classes else "start_after_end" if span is None
                  else "outside_video" if span[0] >= span[1] else None)
        if reason:
            dropped.append((row["id"], label, start, end, reason))
        else:
            kept.append(segments.FrameRange(label, *span))
    return kept, dropped


def decide(status: np.ndarray, verdict: quality.FrameVerdict, min_length: int) -> np.ndarray:
    """(F,) reason index into REASONS per frame, or -1 for a kept frame."""
    reason = np.full(len(status), -1, np.int8)
    for code, name in quality.STATUS_REASON.items():
        reason[status == code] = REASONS.index(name)
    reason[(reason < 0) & verdict.bad] = REASONS.index("deviation")
    for a, b in segments.runs(reason < 0):
        if b - a < min_length:
            reason[a:b] = REASONS.index("short_segment")
    return reason


def filter_video(extract_dir: Path, params: FilterParams, classes: dict, row: dict) -> dict:
    with h5py.File(extract_dir / f"{row['id']}.h5", "r") as f:
        keypoints, projected = f["keypoints"][:], f["projected"][:]
        ppm, status = f["pixels_per_metre"][:], f["status"][:]
        fps, frames = float(f.attrs["fps"]), int(f.attrs["frames"])
    verdict = quality.judge(projected, keypoints, ppm, params)
    reason = decide(status, verdict, params.min_length)
    actions, dropped_actions = annotated_actions(row, fps, frames, classes)
    kept = [(k, a, b, segments.format_actions(segments.remap(actions, a, b)))
            for k, (a, b) in enumerate(segments.runs(reason < 0))]
    dropped = np.flatnonzero(reason >= 0)
    return {"fps": fps, "frames": frames, "segments": kept, "dropped": dropped, "reason": reason[dropped],
            "bad_joints": verdict.bad_joints[dropped], "median": verdict.median_deviation[dropped],
            "scale": ppm[dropped] * params.head_size_m, "actions_dropped": dropped_actions,
            "counts": np.bincount(reason[dropped], minlength=len(REASONS)).tolist()}


def _number(value: float) -> str:
    return "" if not np.isfinite(value) else f"{value:.4g}"


def _video_rows(row: dict, result, message: str):
    """(videos.csv row, selection rows, frames rows, dropped actions) of one video's result."""
    if result is None or isinstance(result, executor.Failure):
        message = result.message if isinstance(result, executor.Failure) else message
        frames = int(row["frames"] or 0)
        counts = [0] * len(REASONS)
        counts[REASONS.index("video_rejected")] = frames
        dropped = ([row["id"], f, "video_rejected", "", "", ""] for f in range(frames))
        return [row["id"], row["split"], "video_rejected", frames, 0, *counts, message], [], dropped, []
    frames, counts = result["frames"], result["counts"]
    selection = [[row["id"], k, row["split"], a, b, b - a, repr(result["fps"]), acts]
                 for k, a, b, acts in result["segments"]]
    dropped = ([row["id"], int(f), REASONS[r], int(n), _number(m), _number(s)] for f, r, n, m, s in
               zip(result["dropped"], result["reason"], result["bad_joints"], result["median"], result["scale"]))
    video = [row["id"], row["split"], "ok", frames, frames - sum(counts), *counts, message]
    return video, selection, dropped, result["actions_dropped"]


def run(ctx: Context) -> StageResult:
    upstream = ctx.upstream("extract")
    params = ctx.params["filter"]
    rule = filter_params(params)
    rule.compared()  # unknown joint names fail here, before any work
    out = ctx.folder("filter")
    fingerprint = manifest.digest("filter", VERSION, params, upstream["fingerprint"])
    if not ctx.force and manifest.is_current(out, fingerprint):
        return StageResult("filter", True, manifest.read_manifest(out))
    manifest.invalidate(out)
    rows = index.videos(ctx)
    classes = index.classes(ctx)
    extracted = upstream["videos"]
    todo = [r for r in rows if extracted.get(r["id"], {}).get("status") == "ok"]
    todo_ids = {r["id"] for r in todo}
    results = executor.imap(functools.partial(filter_video, ctx.folder("extract"), rule, classes), todo,
                            ctx.jobs, "filter")

    totals = dict.fromkeys(REASONS, 0)
    frames_in = kept = segments_kept = actions_dropped = rejected = 0
    names = ("selection", "frames", "videos", "actions_dropped")
    columns = (SELECTION_COLUMNS, FRAME_COLUMNS, VIDEO_COLUMNS, ACTION_COLUMNS)
    with contextlib.ExitStack() as stack:  # written as results arrive: one video in memory at a time
        writers = {}
        for name, header in zip(names, columns):
            tmp = stack.enter_context(manifest.atomic_path(out / f"{name}.csv"))
            writers[name] = csv.writer(stack.enter_context(open(tmp, "w", newline="", encoding="utf-8")),
                                       lineterminator="\n")
            writers[name].writerow(header)
        for row in rows:
            result = next(results) if row["id"] in todo_ids else None
            message = row["message"] or extracted.get(row["id"], {}).get("message", "")
            video, selection, dropped, actions = _video_rows(row, result, message)
            writers["videos"].writerow(video)
            writers["selection"].writerows(selection)
            writers["frames"].writerows(dropped)
            writers["actions_dropped"].writerows(actions)
            rejected += video[2] != "ok"
            frames_in += video[3]
            kept += video[4]
            segments_kept += len(selection)
            actions_dropped += len(actions)
            for name, n in zip(REASONS, video[5:5 + len(REASONS)]):
                totals[name] += n
    counts = {"videos": len(rows), "videos_rejected": rejected, "frames_in": frames_in, "frames_kept": kept,
              "frames_dropped": totals, "segments": segments_kept, "actions_dropped": actions_dropped}
    found = manifest.write_manifest(out, "filter", VERSION, fingerprint, params, counts)
    return StageResult("filter", False, found)
