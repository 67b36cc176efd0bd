"""filter: the bad-frame rule, good runs, the minimum length and each kept segment's actions.

Writes a selection, not copies, so retuning tau never reruns extract:
    selection.csv        kept segments: video, segment, split, start, end (source frames, end exclusive),
                         length, fps, actions ("code start end;..." frames relative to the segment) and
                         seconds (the same actions' annotated times in the video, in the same order)
    frames.csv           one row per dropped frame: video, frame, reason, rule (for ``deviation``: which part of
                         the rule, quality.PARTS), bad_joints, median_deviation, scale, detail (why, in words)
    videos.csv           per video: status (ok, empty: read but no frame kept, video_rejected), frames, kept
                         and dropped by reason (they add up to frames)
    actions_dropped.csv  annotated actions that reach no frame: start_after_end, outside_video, unknown_label
"""

from __future__ import annotations

import contextlib
import csv
import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import numpy as np

from .. import executor, manifest, quality, segments
from ..quality import REASONS, FilterParams
from . import Step, extract, index, plural

VERSION = 2
SELECTION_COLUMNS = ["video", "segment", "split", "start", "end", "length", "fps", "actions", "seconds"]
FRAME_COLUMNS = ["video", "frame", "reason", "rule", "bad_joints", "median_deviation", "scale", "detail"]
VIDEO_COLUMNS = ["video", "split", "status", "frames", "kept", *REASONS, "message"]
ACTION_COLUMNS = ["video", "label", "start", "end", "reason"]


@dataclass
class VideoRows:
    """One video's rows in the four tables: videos.csv (its accounting), selection, frames, actions_dropped."""

    status: str
    frames: int
    kept: int
    dropped: list[int]  # frames per reason, in REASONS order
    video: list
    selection: list[list]
    frame_rows: Iterable[list]
    actions: list[tuple]


def filter_video(extract_dir: Path, params: FilterParams, classes: dict, row: dict) -> dict:
    with extract.read(extract_dir, row["id"], row.get("sha256")) as f:
        keypoints, projected = f["keypoints"][:], f["projected"][:]
        ppm, status, why = f["pixels_per_metre"][:], f["status"][:], extract.read_why(f)
        fps, frames = float(f.attrs["fps"]), int(f.attrs["frames"])
    verdict = quality.judge(projected, keypoints, ppm, params)
    reason = quality.decide(status, verdict, params.min_length)
    part = np.where(reason == REASONS.index("deviation"), verdict.part(), 0)
    actions, dropped_actions = segments.annotated_actions(row["actions"], fps, frames, classes)
    kept = [(k, a, b, segments.remap(actions, a, b)) for k, (a, b) in enumerate(segments.runs(reason < 0))]
    dropped = np.flatnonzero(reason >= 0)
    return {"fps": fps, "frames": frames, "segments": kept, "dropped": dropped, "reason": reason[dropped],
            "part": part[dropped], "bad_joints": verdict.bad_joints[dropped],
            "median": verdict.median_deviation[dropped], "scale": ppm[dropped] * params.head_size_m,
            "detail": _details(reason, why, verdict, params)[dropped],
            "actions_dropped": [(row["id"], *action) for action in dropped_actions],
            "counts": np.bincount(reason[dropped], minlength=len(REASONS)).tolist()}


def _details(reason: np.ndarray, why: np.ndarray, verdict: quality.FrameVerdict, params: FilterParams) -> np.ndarray:
    """(F,) why each frame is dropped, in words: extract's reason, the rule's counts or the run's length."""
    detail = why.copy()
    compared = len(params.compared())
    for f in np.flatnonzero(reason == REASONS.index("deviation")):
        bad, unsure = int(verdict.bad_joints[f]), int(verdict.unsure[f])
        detail[f] = (f"{bad} of {compared} joints bad (more than {params.max_bad_joints}): {bad - unsure} beyond "
                     f"tau {params.tau:g} head sizes, {unsure} below min_confidence {params.min_confidence:g}")
    for a, b in segments.runs(reason == REASONS.index("short_segment")):
        detail[a:b] = f"a good run of {b - a} frames, shorter than min_length {params.min_length}"
    return detail


def _number(value: float) -> str:
    return "" if not np.isfinite(value) else f"{value:.4g}"


def _video_rows(row: dict, result, message: str) -> VideoRows:
    """One video's rows from its result (None or a Failure: the video is rejected, every frame with it)."""
    if result is None or isinstance(result, executor.Failure):
        message = result.message if isinstance(result, executor.Failure) else message
        frames = int(row["frames"] or 0)
        counts = [0] * len(REASONS)
        counts[REASONS.index("video_rejected")] = frames
        dropped = ([row["id"], f, "video_rejected", "", "", "", "", message] for f in range(frames))
        video = [row["id"], row["split"], "video_rejected", frames, 0, *counts, message]
        return VideoRows("video_rejected", frames, 0, counts, video, [], dropped, [])
    frames, counts = result["frames"], result["counts"]
    selection = [[row["id"], k, row["split"], a, b, b - a, repr(result["fps"]), segments.format_actions(acts),
                  segments.format_seconds(acts)] for k, a, b, acts in result["segments"]]
    dropped = ([row["id"], int(f), REASONS[r], quality.PARTS[p], int(n), _number(m), _number(s), d]
               for f, r, p, n, m, s, d in zip(result["dropped"], result["reason"], result["part"],
                                              result["bad_joints"], result["median"], result["scale"],
                                              result["detail"]))
    kept = frames - sum(counts)
    status = "ok" if kept else "empty"
    video = [row["id"], row["split"], status, frames, kept, *counts, message]
    return VideoRows(status, frames, kept, counts, video, selection, dropped, result["actions_dropped"])


def work(step: Step) -> tuple[dict, dict]:
    ctx, upstream, out = step.ctx, step.upstream, step.out
    rule = FilterParams.from_params(step.params)
    rows = index.videos(ctx)
    classes = index.classes(ctx)
    extracted = upstream["videos"]
    todo = [{**r, "sha256": extracted[r["id"]].get("sha256")} for r in rows
            if extracted.get(r["id"], {}).get("status") == "ok"]
    todo_ids = {r["id"] for r in todo}
    results = executor.imap(functools.partial(filter_video, ctx.folder("extract"), rule, classes), todo,
                            ctx.jobs, "filter")
    totals = dict.fromkeys(REASONS, 0)
    frames_in = kept = segments_kept = actions_dropped = rejected = empty = 0
    tables = {"selection": SELECTION_COLUMNS, "frames": FRAME_COLUMNS, "videos": VIDEO_COLUMNS,
              "actions_dropped": ACTION_COLUMNS}
    with contextlib.ExitStack() as stack:  # written as results arrive: one video in memory at a time
        writers = {}
        for name, header in tables.items():
            tmp = stack.enter_context(manifest.atomic_path(out / f"{name}.csv"))
            writers[name] = csv.writer(stack.enter_context(open(tmp, "w", newline="", encoding="utf-8")),
                                       lineterminator="\n")
            writers[name].writerow(header)
        for row in rows:
            result = next(results) if row["id"] in todo_ids else None
            message = row["message"] or extracted.get(row["id"], {}).get("message", "")
            video = _video_rows(row, result, message)
            writers["videos"].writerow(video.video)
            writers["selection"].writerows(video.selection)
            writers["frames"].writerows(video.frame_rows)
            writers["actions_dropped"].writerows(video.actions)
            rejected += video.status == "video_rejected"
            empty += video.status == "empty"
            frames_in += video.frames
            kept += video.kept
            segments_kept += len(video.selection)
            actions_dropped += len(video.actions)
            for name, n in zip(REASONS, video.dropped):
                totals[name] += n
    counts = {"videos": len(rows), "videos_rejected": rejected, "videos_empty": empty, "frames_in": frames_in,
              "frames_kept": kept,
              "frames_dropped": totals, "segments": segments_kept, "actions_dropped": actions_dropped}
    return counts, {}


HINTS = {"no_keypoints": "are the OpenPose files where the layout expects them?",
         "no_fit": "are the fit files where the layout expects them?",
         "bad_fit": "the fits hold values that are not finite",
         "deviation": "is filter.tau or filter.min_confidence too strict for this data?",
         "short_segment": "is filter.min_length longer than the good runs?",
         "video_rejected": "see each video's message in index/videos.csv"}


def notes(ctx, found: dict) -> list[str]:
    """A warning when nothing was kept, with the likely cause; where to read why each frame was dropped."""
    counts = found["counts"]
    said = []
    if counts["frames_in"] and not counts["frames_kept"]:
        reason, frames = max(counts["frames_dropped"].items(), key=lambda item: item[1])
        said.append(f"warning: no frame kept; most ({frames} of {counts['frames_in']}) were dropped as {reason}: "
                    f"{HINTS[reason]}")
    if counts.get("videos_empty"):
        said.append(f"{plural(counts['videos_empty'], 'video')} kept no frame (status empty in "
                    f"{ctx.folder('filter') / 'videos.csv'})")
    if counts["frames_in"] > counts["frames_kept"]:
        said.append(f"why each frame was dropped: {ctx.folder('filter') / 'frames.csv'} (reason, rule, detail)")
    return said
