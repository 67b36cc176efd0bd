"""filter: the bad-frame rule, good runs, the minimum length and each kept segment's actions.

Writes a selection, not copies, so retuning tau never reruns extract:
    selection.csv        kept segments: video, segment, split, start, end (source frames, end exclusive),
                         length, fps, actions ("code start end;..." frames relative to the segment) and
                         seconds (the same actions' annotated times in the video, in the same order)
    frames.csv           one row per run of frames dropped for the same reason (reasons.RUN_COLUMNS): video,
                         start, end (end exclusive), frames, reason, rule (for ``deviation``: which part of the
                         rule, quality.PARTS), detail (why, in words), shown (the frame the detail is of: the
                         run's worst), its median_deviation, varies (1: the frames' details differ); a rejected
                         video is one row. ``prepare inspect --frames`` gives one video's frames one by one
    videos.csv           per video: status (ok, empty: read but no frame kept, video_rejected), frames, kept
                         and dropped by reason (they add up to frames)
    actions_dropped.csv  annotated actions that reach no frame: start_after_end, outside_video, unknown_label
"""

from __future__ import annotations

import contextlib
import functools
import io
import json
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Iterable

import numpy as np

from ..core import executor, manifest
from ..rules import quality, reasons, scores, segments
from ..rules.quality import REASONS, FilterParams
from . import Step, extract_file, index, plural, read_csv

VERSION = 3  # 3: frames.csv holds runs, not frames
SELECTION_COLUMNS = ["video", "segment", "split", "start", "end", "length", "fps", "actions", "seconds"]
VIDEO_COLUMNS = ["video", "split", "status", "frames", "kept", *REASONS, "message"]
ACTION_COLUMNS = ["video", "label", "start", "end", "reason"]


@dataclass(frozen=True)
class Segment:
    """A kept segment: one row of selection.csv (``SELECTION_COLUMNS``)."""

    video: str
    segment: int
    split: str
    start: int  # source frames, end exclusive
    end: int
    length: int
    fps: float  # the video's rate as written
    actions: str  # "code start end;..." frames relative to the segment (``segments.parse_actions``)
    seconds: str  # the same actions' annotated times in the video

    @classmethod
    def from_row(cls, row: dict[str, str]) -> "Segment":
        return cls(row["video"], int(row["segment"]), row["split"], int(row["start"]), int(row["end"]),
                   int(row["length"]), float(row["fps"]), row["actions"], row["seconds"])

    @property
    def rate(self) -> Fraction:
        """The rate as the exact fraction it stands for (29.97: 30000/1001)."""
        return segments.exact_fps(self.fps)

    @property
    def name(self) -> str:
        """The sequence's name in the shards: ``<video>_<segment>``."""
        return f"{self.video}_{self.segment}"


@dataclass(frozen=True)
class Account:
    """A video's accounting: one row of videos.csv (``VIDEO_COLUMNS``); ``dropped`` by reason adds up to
    ``frames`` - ``kept``."""

    video: str
    split: str
    status: str  # ok, empty (read but no frame kept), video_rejected
    frames: int
    kept: int
    dropped: dict[str, int]  # frames per reason, every one of REASONS
    message: str

    @classmethod
    def from_row(cls, row: dict[str, str]) -> "Account":
        return cls(row["video"], row["split"], row["status"], int(row["frames"]), int(row["kept"]),
                   {r: int(row[r]) for r in REASONS}, row["message"])

    @property
    def lost(self) -> int:
        """Frames dropped, for any reason."""
        return self.frames - self.kept


def table(work: Path, name: str) -> Path:
    """Where the filter's table ``name`` (selection, frames, videos, actions_dropped) lies in WORK."""
    return Path(work) / "filter" / f"{name}.csv"


def kept_segments(work: Path) -> list[Segment]:
    """selection.csv: every kept segment, in the file's order."""
    return [Segment.from_row(row) for row in read_csv(table(work, "selection"))]


def accounts(work: Path) -> dict[str, Account]:
    """videos.csv: each video's accounting, by video id."""
    return {row["video"]: Account.from_row(row) for row in read_csv(table(work, "videos"))}


def dropped_runs(work: Path) -> Iterable[reasons.Run]:
    """frames.csv: the runs of dropped frames, a video's together (read as they are iterated)."""
    with open(table(work, "frames"), newline="", encoding="utf-8") as f:
        yield from reasons.read_runs(manifest.csv_rows(f))


def dropped_actions(work: Path) -> list[dict[str, str]]:
    """actions_dropped.csv's rows (``ACTION_COLUMNS``)."""
    return read_csv(table(work, "actions_dropped"))


@dataclass
class VideoRows:
    """One video's rows in the four tables: videos.csv (its accounting), selection, frames, actions_dropped."""

    status: str
    frames: int
    kept: int
    dropped: list[int]  # frames per reason, in REASONS order
    video: list
    selection: list[list]
    frame_rows: str  # frames.csv's rows of the video (its runs), as CSV text (made where the video was judged)
    actions: list[tuple]


@dataclass(frozen=True)
class Extracted:
    """What the filter reads of a video's extract file (as ``extract_file`` describes it): its keypoints and
    their projection, the scale, each frame's status and why, and the motion scores the thresholds are on."""

    keypoints: np.ndarray
    projected: np.ndarray
    pixels_per_metre: np.ndarray
    status: np.ndarray
    why: np.ndarray
    fps: float
    frames: int
    motion: dict[str, np.ndarray]
    projects: bool  # False for mocap: nothing to compare

    @classmethod
    def of(cls, datasets, attrs, limits: scores.Limits) -> "Extracted":
        """From an extract file's datasets and attributes (an open ``extract_file.ExtractFile``, or those extract
        is writing), with the scores that ``limits`` sets thresholds on."""
        frames = int(attrs["frames"])
        return cls(datasets["keypoints"], datasets["projected"], datasets["pixels_per_metre"], datasets["status"],
                   extract_file.why_per_frame(datasets["why_start"], datasets["why"], frames), float(attrs["fps"]),
                   frames, {name: datasets[f"score_{name}"] for name in limits.values},
                   json.loads(attrs["projection"])["kind"] != "none")


def filter_video(extract_dir: Path, params: FilterParams, limits: scores.Limits, classes: dict, row: dict) -> dict:
    """One video judged from its extract file (``filter_frames``)."""
    with extract_file.read(extract_dir, row["id"], row.get("extracted")) as f:
        found = Extracted.of(f, f.attrs, limits)
    return filter_frames(found, params, limits, classes, row)


def filter_frames(found: Extracted, params: FilterParams, limits: scores.Limits, classes: dict, row: dict) -> dict:
    """One video's frames judged by the rule and the thresholds, its good runs kept with their actions."""
    keypoints, projected, ppm, status, why = found.keypoints, found.projected, found.pixels_per_metre, \
        found.status, found.why
    fps, frames, motion = found.fps, found.frames, found.motion
    verdict = quality.judge(projected, keypoints, ppm, params) if found.projects else _unjudged(frames, params)
    beyond = limits.beyond(motion)
    implausible = np.logical_or.reduce(list(beyond.values())) if beyond else None
    reason = quality.decide(status, verdict, params.min_length, implausible)
    rule = np.array(quality.PARTS, dtype=object)[np.where(reason == REASONS.index("deviation"), verdict.part(), 0)]
    for f in np.flatnonzero(reason == REASONS.index("implausible")):
        rule[f] = "+".join(name for name, over in beyond.items() if over[f])
    actions, dropped_actions = segments.annotated_actions(row["actions"], fps, frames, classes)
    kept = [(k, a, b, segments.remap(actions, a, b)) for k, (a, b) in enumerate(segments.runs(reason < 0))]
    dropped = np.flatnonzero(reason >= 0)
    return {"fps": fps, "frames": frames, "segments": kept, "dropped": dropped, "reason": reason[dropped],
            "rule": rule[dropped], "bad_joints": verdict.bad_joints[dropped],
            "median": verdict.median_deviation[dropped], "scale": ppm[dropped] * params.head_size_m,
            "detail": _details(reason, why, verdict, params, limits, motion)[dropped],
            "actions_dropped": [(row["id"], *action) for action in dropped_actions],
            "counts": np.bincount(reason[dropped], minlength=len(REASONS)).tolist()}


def _unjudged(frames: int, params: FilterParams) -> quality.FrameVerdict:
    """The verdict on frames with nothing to compare (mocap: no image, no keypoints): none is bad."""
    zeros = np.zeros(frames, np.int64)
    return quality.FrameVerdict(zeros, zeros, np.full(frames, np.nan), np.zeros(frames, bool), params.max_bad_joints)


def _details(reason: np.ndarray, why: np.ndarray, verdict: quality.FrameVerdict, params: FilterParams,
             limits: scores.Limits, motion: dict) -> np.ndarray:
    """(F,) why each frame is dropped, in words: extract's reason, the rule's counts, the scores beyond
    their thresholds or the run's length."""
    detail = why.copy()
    for f in np.flatnonzero(reason == REASONS.index("implausible")):
        detail[f] = limits.detail(motion, f)
    compared = len(params.compared())
    for f in np.flatnonzero(reason == REASONS.index("deviation")):
        bad, unsure = int(verdict.bad_joints[f]), int(verdict.unsure[f])
        detail[f] = (f"{bad} of {compared} joints bad (more than {params.max_bad_joints}): {bad - unsure} beyond "
                     f"tau {params.tau:g} head sizes, {unsure} below min_confidence {params.min_confidence:g}")
    for a, b in segments.runs(reason == REASONS.index("short_segment")):
        detail[a:b] = f"a good run of {b - a} frames, shorter than min_length {params.min_length}"
    return detail


def _csv(rows: Iterable[list]) -> str:
    text = io.StringIO()
    manifest.csv_writer(text).writerows(rows)
    return text.getvalue()


def judge_video(extract_dir: Path, judging: "Judging", row: dict) -> VideoRows:
    """One video's rows, judged from its extract file (``filter_video`` in a worker: the rows are made where the
    video is judged)."""
    found = filter_video(extract_dir, judging.rule, judging.limits, judging.classes, row)
    return _video_rows(row, found, row["message"])


@dataclass(frozen=True)
class Judging:
    """How the filter judges every video of a run: its rule, its thresholds resolved, the dataset's classes.

    In `prepare run` extract's worker, which holds a video's data, judges it with this as soon as it is
    extracted (the fused path: ``ahead``); the filter takes those rows when it would judge the same way
    and the extract file is the one they were judged from, instead of reading every file again.
    """

    rule: FilterParams
    limits: scores.Limits
    classes: dict

    def rows(self, found: Extracted, row: dict, message: str) -> VideoRows:
        """A video's rows, judged from its extract data (``row``: its index row; ``message``: its videos.csv's)."""
        return _video_rows(row, filter_frames(found, self.rule, self.limits, self.classes, row), message)


HANDOFF = "filter"  # the key of the rows extract hands the filter in ``Context.handoff``


def ahead(ctx) -> Judging | None:
    """The filter's judging as it is known before extract runs, when this run hands extract's rows on
    (``ctx.handoff``) and no threshold is a dataset percentile (those need every video's scores first)."""
    if ctx.handoff is None:
        return None
    params = ctx.params["filter"]
    settings = scores.Limits.settings(params)
    if any(text.startswith("p") for text in settings.values()):
        return None
    return Judging(FilterParams.from_params(params), scores.Limits.resolve(settings, lambda: {}),  # no percentile
                   index.classes(ctx.work))


def _handed(ctx, judging: Judging, extracted: dict) -> dict[str, VideoRows]:
    """The rows extract judged this run, by video, where they are what the filter would make now: judged
    the same way, from the extract file its manifest names (an interrupted run's reused files were not)."""
    found = ctx.handoff.pop(HANDOFF, None) if ctx.handoff is not None else None
    if not found or found["judging"] != judging:
        return {}
    return {video: rows for video, (sha256, rows) in found["videos"].items()
            if extracted.get(video, {}).get("sha256") == sha256}


def _video_rows(row: dict, result, message: str) -> VideoRows:
    """One video's rows from its result (None or a Failure: the video is rejected, every frame with it)."""
    if result is None or isinstance(result, executor.Failure):
        message = result.message if isinstance(result, executor.Failure) else message
        frames = int(row["frames"] or 0)
        counts = [0] * len(REASONS)
        counts[REASONS.index("video_rejected")] = frames
        dropped = [reasons.Run(row["id"], "video_rejected", "", 0, frames, 0, detail=message).row()] if frames else []
        video = [row["id"], row["split"], "video_rejected", frames, 0, *counts, message]
        return VideoRows("video_rejected", frames, 0, counts, video, [], _csv(dropped), [])
    frames, counts = result["frames"], result["counts"]
    selection = [[row["id"], k, row["split"], a, b, b - a, repr(result["fps"]), segments.format_actions(acts),
                  segments.format_seconds(acts)] for k, a, b, acts in result["segments"]]
    dropped = (run.row() for run in reasons.runs_of(row["id"], result["dropped"], [REASONS[r] for r in result["reason"]],
                                                    result["rule"], result["detail"], result["median"]))
    kept = frames - sum(counts)
    status = "ok" if kept else "empty"
    video = [row["id"], row["split"], status, frames, kept, *counts, message]
    return VideoRows(status, frames, kept, counts, video, selection, _csv(dropped), result["actions_dropped"])


def _videos(ctx, params: dict):
    """Each video's rows, in the index's order, judged by the filter's ``params`` (one video in memory at a
    time); first the thresholds on the motion scores, resolved (percentiles over the dataset's frames)."""
    rule = FilterParams.from_params(params)
    rows = index.videos(ctx.work)
    classes = index.classes(ctx.work)
    extracted = ctx.upstream("extract")["videos"]
    message = {r["id"]: r["message"] or extracted.get(r["id"], {}).get("message", "") for r in rows}
    todo = [{**r, "extracted": extracted[r["id"]], "message": message[r["id"]]}
            for r in rows if extracted.get(r["id"], {}).get("status") == "ok"]
    todo_ids = {r["id"] for r in todo}
    limits = scores.Limits.resolve(scores.Limits.settings(params), lambda: _samples(ctx.folder("extract"), todo))
    yield limits
    judging = Judging(rule, limits, classes)
    handed = _handed(ctx, judging, extracted)
    results = ctx.imap(functools.partial(judge_video, ctx.folder("extract"), judging),
                       [r for r in todo if r["id"] not in handed], "filter")
    for row in rows:
        result = handed.pop(row["id"], None) or (next(results) if row["id"] in todo_ids else None)
        if isinstance(result, VideoRows):
            yield result
        else:  # not judged, or rejected while it was (a Failure)
            yield _video_rows(row, result, message[row["id"]])


def _samples(extract_dir: Path, todo: list[dict]) -> dict[str, np.ndarray]:
    """Every usable frame's motion scores, over the dataset (for thresholds given as percentiles)."""
    found = {name: [] for name in scores.SCORES}
    for row in todo:
        with extract_file.read(extract_dir, row["id"], row["extracted"]) as f:
            for name in scores.SCORES:
                found[name].append(f[f"score_{name}"][:])
    return {name: np.concatenate(parts) if parts else np.zeros(0) for name, parts in found.items()}


class Totals:
    """The counts of a filter run, summed video by video."""

    def __init__(self):
        self.dropped = dict.fromkeys(REASONS, 0)
        self.videos = self.rejected = self.empty = self.frames_in = self.kept = self.segments = self.actions = 0

    def add(self, video: VideoRows) -> None:
        self.videos += 1
        self.rejected += video.status == "video_rejected"
        self.empty += video.status == "empty"
        self.frames_in += video.frames
        self.kept += video.kept
        self.segments += len(video.selection)
        self.actions += len(video.actions)
        for name, n in zip(REASONS, video.dropped):
            self.dropped[name] += n

    def counts(self) -> dict:
        return {"videos": self.videos, "videos_rejected": self.rejected, "videos_empty": self.empty,
                "frames_in": self.frames_in, "frames_kept": self.kept, "frames_dropped": self.dropped,
                "segments": self.segments, "actions_dropped": self.actions}


def work(step: Step) -> tuple[dict, dict]:
    videos = _videos(step.ctx, step.params)
    limits = next(videos)
    totals = Totals()
    tables = {"selection": SELECTION_COLUMNS, "frames": reasons.RUN_COLUMNS, "videos": VIDEO_COLUMNS,
              "actions_dropped": ACTION_COLUMNS}
    with contextlib.ExitStack() as stack:  # written as results arrive: one video in memory at a time
        files, writers = {}, {}
        for name, header in tables.items():
            tmp = stack.enter_context(manifest.atomic_path(step.out / f"{name}.csv"))
            files[name] = stack.enter_context(open(tmp, "w", newline="", encoding="utf-8"))
            writers[name] = manifest.csv_writer(files[name])
            writers[name].writerow(header)
        for video in videos:
            writers["videos"].writerow(video.video)
            writers["selection"].writerows(video.selection)
            files["frames"].write(video.frame_rows)
            writers["actions_dropped"].writerows(video.actions)
            totals.add(video)
    return totals.counts(), {"limits": limits.values}


def dry_run(ctx, params: dict) -> tuple[dict, dict]:
    """What the filter would keep and drop with ``params`` (counts, and the thresholds resolved), writing nothing."""
    videos = _videos(ctx, params)
    limits = next(videos)
    totals = Totals()
    for video in videos:
        totals.add(video)
    return totals.counts(), limits.values


FRAME_VIEW = ["frame", "reason", "rule", "bad_joints", "median_deviation", "scale", "detail"]


def judged_frames(work: Path, video_id: str) -> list[dict] | None:
    """One video's dropped frames one by one (FRAME_VIEW; scale: the head size in pixels), judged again from
    its extract file with the filter's recorded settings and thresholds; None for a video that was not judged
    (rejected before the filter: frames.csv's one row says why)."""
    work = Path(work)
    found = manifest.read_manifest(work / "filter")
    extracted = (manifest.read_manifest(work / "extract") or {}).get("videos", {})
    if found is None or extracted.get(video_id, {}).get("status") != "ok":
        return None
    row = next(r for r in index.videos(work) if r["id"] == video_id)
    classes = index.classes(work)
    settings = {name: text for name, text in scores.Limits.settings(found["parameters"]).items() if text != ""}
    result = filter_video(work / "extract", FilterParams.from_params(found["parameters"]),
                          scores.Limits(found["limits"], settings), classes, {**row, "extracted": extracted[video_id]})
    return [dict(zip(FRAME_VIEW, (int(f), REASONS[r], p, int(n), float(m), float(s), d)))
            for f, r, p, n, m, s, d in zip(result["dropped"], result["reason"], result["rule"], result["bad_joints"],
                                           result["median"], result["scale"], result["detail"])]


HINTS = {"no_keypoints": "are the OpenPose files where the layout expects them?",
         "no_fit": "are the fit files where the layout expects them?",
         "bad_fit": "the fits hold values that are not finite, a camera scale or head depth that is not positive",
         "deviation": "is filter.tau or filter.min_confidence too strict for this data?",
         "implausible": "are the thresholds on the motion scores (filter.max_jerk and the like) too strict?",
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
                    f"{table(ctx.work, 'videos')})")
    if counts["frames_in"] > counts["frames_kept"]:
        said.append(f"why each frame was dropped: {table(ctx.work, 'frames')} (a row per run: reason, rule, "
                    "detail; `prepare inspect VIDEO --frames` lists a video's frames)")
    return said
