"""report: a static HTML report of what was kept and dropped, with plots, overlays and CSV tables.

Writes ``WORK/reports/index.html`` (the dataset), ``videos/<video>.html`` with a timeline and
overlays per video, and ``videos.csv``, ``frames.csv``, ``segments.csv`` for pandas.
"""

from __future__ import annotations

import functools
import os
import shutil
from collections import Counter
from pathlib import Path

import cv2
import h5py
import numpy as np

from .. import executor, manifest, overlay, quality, report, segments
from ..errors import PrepareError
from ..layout import safe_id
from ..formats import prox, video as videos
from ..quality import REASONS, FilterParams
from . import Step, index, read_csv

VERSION = 1


def _frame_images(raw: Path, row: dict, kind: str, frames: list[int]) -> dict[int, np.ndarray | None]:
    """The frames a person saw: from the mp4 (opened once), or PROX's (mirrored) colour images."""
    if kind == "prox":
        names = prox.list_frames(raw / row["video"])
        return {f: cv2.imread(os.fspath(raw / row["video"] / f"{names[f].stem}.jpg")) for f in frames}
    return videos.grab_frames(raw / row["video"], frames)


def video_report(work: Path, out: Path, raw: Path, kind: str, rule: quality.FilterParams, params: dict,
                 job: tuple[dict, dict, list[dict]]) -> dict:
    """The page, timeline and overlays of one video.

    The per-frame figures are recomputed from the extract file with the filter's own functions (cheap,
    vectorised): frames.csv holds only the dropped frames, and the timeline needs all of them.
    """
    row, video, kept_segments = job
    folder = out / "videos" / row["id"]
    folder.mkdir(parents=True, exist_ok=True)
    overlays, timeline_src = [], None
    if video["status"] == "ok":
        with h5py.File(work / "extract" / f"{row['id']}.h5", "r") as f:
            keypoints, projected = f["keypoints"][:], f["projected"][:]
            ppm, status = f["pixels_per_metre"][:], f["status"][:]
        verdict = quality.judge(projected, keypoints, ppm, rule)
        reason = quality.decide(status, verdict, rule.min_length)
        report.timeline(verdict.median_deviation, verdict.bad_joints, reason, rule.tau, rule.max_bad_joints,
                        folder / "timeline.png", f"{row['id']}: per-frame deviation")
        timeline_src = f"{row['id']}/timeline.png"
        median = np.nan_to_num(verdict.median_deviation, nan=-1)
        dropped = np.flatnonzero((reason >= 0) & np.isfinite(projected).all(axis=(1, 2)) & (keypoints[..., 2].max(1) > 0))
        worst = dropped[np.argsort(-median[dropped], kind="stable")][: params["worst_frames"]]
        chosen = [(int(f), f"frame {f}: {REASONS[reason[f]]}, median {median[f]:.2f} head sizes, "
                           f"{verdict.bad_joints[f]} bad joints") for f in sorted(worst)]
        for s in kept_segments[: params["segment_overlays"]]:
            f = (int(s["start"]) + int(s["end"])) // 2
            chosen.append((f, f"frame {f}: kept ({row['id']}_{s['segment']}), median {median[f]:.2f} head sizes"))
        try:
            images = _frame_images(raw, row, kind, [f for f, _ in chosen])
        except PrepareError as exc:  # an unreadable video still gets its overlays, on a blank frame
            images, missing = {}, exc.problem
        else:
            missing = "the frame does not decode"
        for f, text in chosen:
            image = images.get(f)
            if image is None:
                text += f" (no image: {missing})"
                image = np.full((int(row["height"]), int(row["width"]), 3), 40, np.uint8)
            drawn = overlay.draw(image, keypoints[f], projected[f], rule.min_confidence, rule.compared())
            cv2.imwrite(os.fspath(folder / f"frame-{f:06d}.png"), drawn)
            overlays.append((f"{row['id']}/frame-{f:06d}.png", text))
    page = report.video_page(video, kept_segments, overlays, timeline_src, rule.tau)
    (out / "videos" / f"{row['id']}.html").write_text(page, encoding="utf-8")
    return {"overlays": [src for src, _ in overlays]}


def _coverage(rows: list[dict], selection: list[dict], classes: dict) -> tuple[Counter, Counter]:
    before, after = Counter(), Counter()
    for row in rows:
        if not row["fps"]:
            continue
        actions, _ = segments.annotated_actions(row["actions"], float(row["fps"]), int(row["frames"]), classes)
        for a in actions:
            before[a.label] += a.end - a.start
    for s in selection:
        for a in segments.parse_actions(s["actions"]):
            after[a.label] += a.end - a.start
    return before, after


def work(step: Step) -> tuple[dict, dict]:
    ctx, out, params = step.ctx, step.out, step.params
    index_manifest = ctx.upstream("index")
    rule = FilterParams.from_params(ctx.upstream("filter")["parameters"])
    contents = manifest.read_json(ctx.folder("shard") / "manifest.json")
    rows = index.videos(ctx)
    classes = index.classes(ctx)
    filtered = {r["video"]: r for r in read_csv(ctx.folder("filter") / "videos.csv")}
    selection = read_csv(ctx.folder("filter") / "selection.csv")
    by_video: dict[str, list[dict]] = {}
    for s in selection:
        by_video.setdefault(s["video"], []).append(s)

    partial = step.scratch()
    (partial / "videos").mkdir()
    ranked = sorted(rows, key=lambda r: -(int(filtered[r["id"]]["frames"]) - int(filtered[r["id"]]["kept"])))
    pages = {r["id"] for r in [r for r in ranked if safe_id(r["id"])][: params["max_video_pages"]]}
    jobs = [(r, filtered[r["id"]], by_video.get(r["id"], [])) for r in rows if r["id"] in pages]
    pages_of = functools.partial(video_report, ctx.work, partial, Path(index_manifest["raw"]),
                                 index_manifest["layout"]["kind"], rule, params)
    results = executor.run(pages_of, jobs, ctx.jobs, "report")
    failed = [(job[0]["id"], r.message) for job, r in zip(jobs, results) if isinstance(r, executor.Failure)]
    if failed:
        raise PrepareError(partial, f"the report of video {failed[0][0]} failed: {failed[0][1]}")

    sequences = read_csv(ctx.folder("shard") / "sequences.csv")
    lengths = [int(s["length"]) for s in sequences]
    per_sequence = [len(segments.parse_actions(s["actions"])) for s in sequences]
    plots = []
    if sequences:
        report.histogram(lengths, partial / "sequence_lengths.png", "Sequence length", "frames")
        report.histogram(per_sequence, partial / "actions_per_sequence.png", "Actions per sequence", "actions",
                         bins=np.arange(max(per_sequence) + 2) - 0.5)
        plots += [("sequence_lengths.png", "sequence length histogram"),
                  ("actions_per_sequence.png", "actions per sequence histogram")]
    before, after = _coverage(rows, selection, classes)
    if before:
        report.coverage(before, after, classes, partial / "class_coverage.png")
        plots.append(("class_coverage.png", "frames per action class before and after filtering"))
    dropped_actions = read_csv(ctx.folder("filter") / "actions_dropped.csv")
    parameters = {s: ctx.upstream(s)["parameters"] for s in ("index", "extract", "filter", "shard")}
    page = report.index_page(contents["totals"], list(filtered.values()), dropped_actions, parameters,
                             contents["dataset"], plots, pages)
    (partial / "index.html").write_text(page, encoding="utf-8")
    for name in ("videos.csv", "frames.csv"):
        shutil.copyfile(ctx.folder("filter") / name, partial / name)
    shutil.copyfile(ctx.folder("shard") / "sequences.csv", partial / "segments.csv")
    manifest.replace_folder(partial, out)
    counts = {"pages": len(jobs), "overlays": sum(len(r["overlays"]) for r in results)}
    return counts, {"index": str(out / "index.html")}
