"""report: a static HTML report of what was kept and dropped, and why, with overlays and CSV tables.

Writes ``WORK/reports/index.html`` (the dataset), ``videos/<video>.html`` with a timeline, the dropped
runs and their overlays per video; the index links to the stages' own tables (``filter/videos.csv``,
``filter/frames.csv``, ``shards/sequences.csv``) rather than copying them.
Everything but the header's date and command line is a function of the inputs and parameters. The
folder is written whole, then made the generation that the link ``WORK/reports`` points to.
"""

from __future__ import annotations

import datetime
import functools
import os
import shlex
import sys
from collections import Counter
from pathlib import Path

import cv2
import numpy as np

from .. import __version__
from ..core import executor, manifest
from ..outputs import overlay, pages
from ..rules import quality, reasons, scores, segments
from ..core.errors import PrepareError
from ..core.layout import relative, safe_id, within
from ..formats import prox, video as videos
from ..rules.quality import REASONS, FilterParams
from . import Step, extract_file, index, selection, shard

VERSION = 3  # 3: the index links to the stages' tables; frames.csv holds runs


def _frame_images(raw: Path, row: dict, kind: str, frames: list[int]) -> dict[int, np.ndarray | None]:
    """The frames a person saw: from the mp4 (opened once), or PROX's (mirrored) colour images."""
    if kind == "prox":
        names = prox.list_frames(raw / row["video"])
        return {f: cv2.imread(os.fspath(raw / row["video"] / f"{names[f].stem}.jpg")) for f in frames}
    return videos.grab_frames(raw / row["video"], frames)


def _run_caption(run: reasons.Run, verdict: quality.FrameVerdict, fitted: bool, seen: bool, joints: int) -> str:
    median = verdict.median_deviation[run.shown]
    about = [f"median {median:.2f} head sizes"] if np.isfinite(median) else []
    if run.detail:
        about.append(run.detail)
    elif np.isfinite(median):
        about.append(f"{verdict.bad_joints[run.shown]} of {joints} joints bad")
    text = (f"{run.frames} dropped: {run.label}. Frame {run.shown}"
            + (f": {'; '.join(about)}." if about else "."))
    if not fitted:
        text += " Keypoints only: no fit for this frame."
    elif not seen:
        text += " The projected fit only: no keypoints in this frame."
    return text


def _draw(folder: Path, raw: Path, kind: str, row: dict, rule: FilterParams, keypoints: np.ndarray,
          projected: np.ndarray, chosen: list[tuple[int, str]]) -> list[dict]:
    """The overlays of the chosen (frame, caption) pairs, written beside the page."""
    try:
        images = _frame_images(raw, row, kind, [f for f, _ in chosen])
    except PrepareError as exc:  # an unreadable video still gets its overlays, on a blank frame
        images, missing = {}, exc.problem
    else:
        missing = "the frame does not decode"
    figures = []
    for f, text in chosen:
        image = images.get(f)
        if image is None:
            text += f" (No image: {missing}.)"
            image = np.full((int(row["height"]), int(row["width"]), 3), 40, np.uint8)
        drawn = overlay.draw(image, keypoints[f], projected[f], rule.min_confidence, rule.compared())
        cv2.imwrite(os.fspath(folder / f"frame-{f:06d}.png"), drawn)
        figures.append({"anchor": f"frame-{f:06d}", "src": f"{row['id']}/frame-{f:06d}.png",
                        "caption": text})
    return figures


def video_report(work: Path, out: Path, raw: Path, kind: str, rule: FilterParams, params: dict,
                 shared: dict, job: tuple) -> dict:
    """The page and overlays of one video: its timeline, its dropped runs (one overlay each, up to a cap).

    The per-frame figures are recomputed from the extract file with the filter's own functions (cheap,
    vectorised): frames.csv holds only the runs of dropped frames, and the timeline needs every frame.
    """
    row, video, kept_segments, runs, nav = job
    folder = out / "videos" / row["id"]
    folder.mkdir(parents=True, exist_ok=True)
    readable = video.status != "video_rejected" and within(work / "extract", f"{row['id']}.h5").exists()
    cap = params["overlays"]
    shown = pages.pick_runs(runs, cap) if readable else []
    figures, timeline, no_fit = [], None, False
    if readable:
        with extract_file.read(work / "extract", row["id"], row.get("extracted")) as f:
            keypoints, projected, ppm = f["keypoints"][:], f["projected"][:], f["pixels_per_metre"][:]
        verdict = quality.judge(projected, keypoints, ppm, rule)
        joints = len(rule.compared())
        fitted = np.isfinite(projected).all(axis=2).any(axis=1)
        seen = (keypoints[..., 2] >= rule.min_confidence).any(axis=1)
        no_fit = not fitted.any()
        if not no_fit:
            timeline = pages.timeline(verdict.median_deviation, verdict.bad_joints, runs, rule.tau,
                                       rule.max_bad_joints, joints)
        chosen = [(r.shown, _run_caption(r, verdict, fitted[r.shown], seen[r.shown], joints)) for r in shown]
        for s in kept_segments[: params["segment_overlays"]]:
            f = (s.start + s.end) // 2
            chosen.append((f, f"frame {f}: kept ({s.name}), "
                              f"median {verdict.median_deviation[f]:.2f} head sizes."))
        if int(row["width"]):  # mocap has no image to draw on
            figures = [{**figure, "caption": relative(figure["caption"], raw, work)}
                       for figure in _draw(folder, raw, kind, row, rule, keypoints, projected, chosen)]
    overlaid = {id(r) for r in shown}
    run_rows = [{"start": r.start, "last": r.end - 1, "length": r.length, "reason": r.reason, "rule": r.rule,
                 "shown": r.shown, "detail": relative(r.detail, raw, work), "varies": r.varies,
                 "anchor": f"frame-{r.shown:06d}" if id(r) in overlaid else None,
                 "left_out": "left out (see below)" if readable else "none: the video was not read"} for r in runs]
    left_out = ""
    if readable and len(shown) < len(runs):
        left_out = (f"{len(runs) - len(shown)} of the {len(runs)} dropped runs have no overlay on this page: it shows "
                    f"at most {cap} (report.overlays), the longest run of each reason first.")
    present = dict.fromkeys((r.reason, r.rule) for r in sorted(runs, key=lambda r: REASONS.index(r.reason)))
    legend = [(pages.COLOURS["kept"], "kept")] + [(pages.colour(r, p), reasons.label(r, p)) for r, p in present]
    counts = [{"code": r, "frames": video.dropped[r], "definition": shared["definitions"][r],
               "next": nav["next_with"].get(r)} for r in REASONS if video.dropped[r]]
    segments_rows = [{"name": s.name, "start": s.start, "end": s.end - 1, "length": s.length,
                      "actions": pages.actions_text(s.actions, shared["classes"])} for s in kept_segments]
    page = pages.video_page(
        head=shared["head"], video=row["id"], split=video.split, frames=video.frames, kept=video.kept,
        ok=video.status == "ok", status_text=reasons.STATUS_TEXT.get(video.status, video.status),
        message=relative(video.message, raw, work), nav=nav, counts=counts, readable=readable,
        timeline=timeline, no_fit=no_fit, legend=legend, runs=run_rows, figures=figures, left_out=left_out,
        segments=segments_rows, definitions=shared["definitions"], tau=f"{rule.tau:g}",
        min_confidence=f"{rule.min_confidence:g}")
    (out / "videos" / f"{row['id']}.html").write_text(page, encoding="utf-8")
    return {"overlays": [f["src"] for f in figures]}


def _runs_by_video(work: Path) -> tuple[dict[str, list[reasons.Run]], Counter]:
    """The filter's dropped runs read once, per video, and the deviation frames per part of the rule."""
    by_video: dict[str, list[reasons.Run]] = {}
    parts = Counter()
    for run in selection.dropped_runs(work):
        by_video.setdefault(run.video, []).append(run)
        if run.reason == "deviation" and run.rule:
            parts[run.rule] += run.length
    return by_video, parts


def _command() -> str:
    program = Path(sys.argv[0]).name if sys.argv and sys.argv[0] else "python"
    return shlex.join(["prepare" if program == "__main__.py" else program, *sys.argv[1:]])


def _header(step: Step) -> dict:
    """What the pages say about how they were made (the date and command line change from run to run)."""
    date = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    return {"date": date, "command": _command(), "version": __version__, "fingerprint": step.fingerprint}


def _coverage(rows: list[dict], kept: list[selection.Segment], classes: dict) -> tuple[Counter, Counter]:
    before, after = Counter(), Counter()
    for row in rows:
        if not row["fps"]:
            continue
        actions, _ = segments.annotated_actions(row["actions"], float(row["fps"]), int(row["frames"]), classes)
        for a in actions:
            before[a.label] += a.end - a.start
    for s in kept:
        for a in segments.parse_actions(s.actions):
            after[a.label] += a.end - a.start
    return before, after


def work(step: Step) -> tuple[dict, dict]:
    ctx, out, params = step.ctx, step.out, step.params
    index_manifest = ctx.upstream("index")
    raw = Path(index_manifest["raw"])
    rule = FilterParams.from_params(ctx.upstream("filter")["parameters"])
    definitions = reasons.definitions(rule)
    contents = shard.contents(ctx.work)
    extracted = ctx.upstream("extract")["videos"]
    rows = [{**r, "extracted": extracted.get(r["id"])} for r in index.videos(ctx.work)]
    classes = index.classes(ctx.work)
    filtered = selection.accounts(ctx.work)
    kept = selection.kept_segments(ctx.work)
    by_video: dict[str, list[selection.Segment]] = {}
    for s in kept:
        by_video.setdefault(s.video, []).append(s)
    runs, parts = _runs_by_video(ctx.work)

    partial = step.scratch()
    (partial / "videos").mkdir()
    ranked = sorted((r for r in rows if safe_id(r["id"])), key=lambda r: -filtered[r["id"]].lost)
    paged = {r["id"] for r in ranked[: params["max_video_pages"]]}  # the videos that get a page
    order = [r["id"] for r in rows if r["id"] in paged]
    nav = pages.neighbours(order, {v: {c for c in REASONS if filtered[v].dropped[c]} for v in order})
    head = _header(step)
    shared = {"head": head, "definitions": definitions, "classes": classes}
    jobs = [(r, filtered[r["id"]], by_video.get(r["id"], []), runs.get(r["id"], []), nav[r["id"]])
            for r in rows if r["id"] in paged]
    pages_of = functools.partial(video_report, ctx.work, partial, raw, index_manifest["layout"]["kind"], rule,
                                 params, shared)
    sequences = shard.sequences(ctx.work)
    plots_of = functools.partial(_summary_plots, partial, sequences, _coverage(rows, kept, classes), classes)
    # The summary plots are drawn by a worker too, first, beside the video pages.
    plots, *results = ctx.run(functools.partial(_report_item, pages_of, plots_of),
                              [{"name": "the summary plots"}, *jobs], "report")
    failed = [(f"video {job[0]['id']}", r.message) for job, r in zip(jobs, results) if isinstance(r, executor.Failure)]
    if isinstance(plots, executor.Failure):
        failed.insert(0, ("the summary plots", plots.message))
    if failed:
        raise PrepareError(partial, f"the report of {failed[0][0]} failed: {failed[0][1]}")
    values = _index_values(contents, filtered, parts, paged, shared, plots, ctx, params)
    page = pages.index_page(**values, rate_flags=[s for s in sequences if s.get("rate_check")],
                             smoothing=contents.get("smoothing"),
                             scores=[(name, scores.UNITS[name], contents.get("scores", {}).get(name, {}))
                                     for name in scores.SCORES])
    (partial / "index.html").write_text(page, encoding="utf-8")
    manifest.publish(partial, out)
    counts = {"pages": len(jobs), "overlays": sum(len(r["overlays"]) for r in results)}
    return counts, {"index": str(out / "index.html")}


def index_page(work: Path) -> Path:
    """Where WORK's report index lies (it may not have been written)."""
    return Path(work) / "reports" / "index.html"


def video_folder(work: Path, video: str) -> Path:
    """Where the report keeps a video's overlays."""
    return Path(work) / "reports" / "videos" / video


def _report_item(pages_of, plots_of, item):
    """A video's page (``item``: its job), or the summary plots (``item``: a dict naming them)."""
    return pages_of(item) if isinstance(item, tuple) else plots_of()


def _summary_plots(out: Path, sequences: list[dict], coverage: tuple[Counter, Counter],
                   classes: dict) -> list[tuple[str, str]]:
    """The index page's plots, drawn into ``out``: [(file, what it shows)]."""
    plots = []
    if sequences:
        lengths = [int(s["length"]) for s in sequences]
        per_sequence = [len(segments.parse_actions(s["actions"])) for s in sequences]
        pages.histogram(lengths, out / "sequence_lengths.png", "Sequence length", "frames")
        pages.histogram(per_sequence, out / "actions_per_sequence.png", "Actions per sequence", "actions",
                         bins=np.arange(max(per_sequence) + 2) - 0.5)
        plots += [("sequence_lengths.png", "sequence length histogram"),
                  ("actions_per_sequence.png", "actions per sequence histogram")]
    before, after = coverage
    if before:
        pages.coverage(before, after, classes, out / "class_coverage.png")
        plots.append(("class_coverage.png", "frames per action class before and after filtering"))
    return plots


def _index_values(contents: dict, filtered: dict[str, selection.Account], parts: Counter, paged: set[str], shared: dict,
                  plots: list, ctx, own: dict) -> dict:
    """What the index template shows, from the shard manifest and the filter's tables (``shared``: the page
    head, the reasons' definitions and the class names, as the video pages have them)."""
    head, definitions, classes = shared["head"], shared["definitions"], shared["classes"]
    raw = Path(ctx.upstream("index")["raw"])
    t = contents["totals"]
    share = (lambda n: f"{100 * n / t['frames_in']:.1f} %") if t["frames_in"] else (lambda n: "")
    summary = [("videos", "videos", t["videos"], ""), ("videos rejected", "videos_rejected", t["videos_rejected"], ""),
               ("videos that kept no frame", "videos_empty", t.get("videos_empty", 0), ""),
               ("frames in", "frames_in", t["frames_in"], ""),
               ("frames kept", "frames_kept", t["frames_kept"], share(t["frames_kept"])),
               ("sequences", "sequences", t["sequences"], ""), ("actions in sequences", "actions", t["actions"], "")]
    dropped = [{"code": r, "definition": definitions[r], "frames": t["frames_dropped"][r],
                "share": share(t["frames_dropped"][r]),
                "parts": [{"rule": p, "text": reasons.RULE_DEFINITIONS[p], "frames": parts[p], "share": share(parts[p])}
                          for p in reasons.RULE_PARTS if r == "deviation" and parts]} for r in REASONS]
    videos = [{"video": v.video, "page": f"videos/{v.video}.html" if v.video in paged else None,
               "split": v.split, "status": v.status, "ok": v.status == "ok", "frames": v.frames, "kept": v.kept,
               "dropped": v.lost, "counts": v.dropped, "reasons": [r for r in REASONS if v.dropped[r]]}
              for v in filtered.values()]
    not_ok = [{"video": v.video, "status_text": reasons.STATUS_TEXT.get(v.status, v.status),
               "message": relative(v.message, raw, ctx.work) or reasons.dropped_for(v.dropped)}
              for v in filtered.values() if v.status != "ok"]
    dropped_actions = [{**a, "label": pages.named(a["label"], classes)} for a in selection.dropped_actions(ctx.work)]
    stages = {**{s: ctx.upstream(s)["parameters"] for s in ("index", "extract", "filter", "shard")}, "report": own}
    parameters = {s: [(k, pages.value_text(v)) for k, v in values.items()] for s, values in stages.items()}
    return {"head": head, "dataset": contents["dataset"], "summary": summary, "dropped": dropped, "plots": plots,
            "videos": videos, "pages": len(paged), "splits": sorted({v["split"] for v in videos}), "not_ok": not_ok,
            "dropped_actions": dropped_actions, "parameters": parameters, "definitions": definitions}
