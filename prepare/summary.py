"""Summaries of a work folder, the whole dataset or one video's filtering story: as text, or as ``facts``
(plain data for `prepare inspect --json`; frame ranges there are start and end, end excluded, as in the tables)."""

from __future__ import annotations

import csv
import math
from pathlib import Path

from . import manifest, reasons
from .errors import PrepareError
from .pipeline import out_of_date, read_csv, selection
from .quality import REASONS, FilterParams
from .segments import parse_actions


def _need(path: Path):
    found = manifest.read_manifest(path)
    if found is None:
        raise PrepareError(path, "not complete; run `prepare run` first")
    return found


def _definitions(work: Path, codes: list[str]) -> list[str]:
    """The definitions of the reason codes shown, with the filter's values."""
    if not codes:
        return []
    found = manifest.read_manifest(work / "filter")
    text = reasons.definitions(FilterParams.from_params(found["parameters"]) if found else None)
    width = max(len(c) for c in codes)
    return ["reasons:", *(f"  {code:<{width}}  {text[code]}" for code in codes)]


def dataset(work: str | Path) -> str:
    work = Path(work)
    _need(work / "shards")
    contents = manifest.read_json(work / "shards" / "manifest.json")
    t = contents["totals"]
    share = (lambda n: f"{n:>9,d}  {100 * n / t['frames_in']:5.1f} %") if t["frames_in"] else (lambda n: f"{n:>9,d}")
    lines = [f"dataset {contents['dataset']}: {t['videos']} videos ({t['videos_rejected']} rejected), "
             f"{t['sequences']} sequences, {t['actions']} actions in {len(contents['shards'])} shards",
             f"  frames in  {t['frames_in']:>9,d}", f"  kept       {share(t['frames_kept'])}"]
    shown = [reason for reason in REASONS if t["frames_dropped"][reason]]
    lines += [f"  {reason:<13}{share(t['frames_dropped'][reason])}" for reason in shown]
    lines += _definitions(work, shown)
    if (stale := out_of_date(work)) is not None:
        lines.append(f"warning: {stale}")
    lines.append(f"shards: {work / 'shards'}")
    report = work / "reports" / "index.html"
    if report.exists():
        lines.append(f"report: {report}")
    return "\n".join(lines)


def dry_run(counts: dict, limits: dict) -> str:
    """What a filter setting would keep and drop (``selection.dry_run``), as a table."""
    total = counts["frames_in"]
    share = (lambda n: f"{n:>9,d}  {100 * n / total:5.1f} %") if total else (lambda n: f"{n:>9,d}")
    lines = [f"would keep {counts['segments']} segments of {counts['videos']} videos "
             f"({counts['videos_empty']} kept no frame); nothing was written",
             f"  frames in  {total:>9,d}", f"  kept       {share(counts['frames_kept'])}"]
    lines += [f"  {reason:<13}{share(n)}" for reason, n in counts["frames_dropped"].items() if n]
    lines += [f"  threshold {name}: {value:.4g}" for name, value in limits.items()]
    return "\n".join(lines)


def facts(work: str | Path, video_id: str | None = None) -> dict:
    """What ``dataset`` or ``video`` says, as plain data."""
    work = Path(work)
    if video_id is None:
        _need(work / "shards")
        contents = manifest.read_json(work / "shards" / "manifest.json")
        report = work / "reports" / "index.html"
        return {"dataset": contents["dataset"], "shards": len(contents["shards"]), **contents["totals"],
                "out_of_date": out_of_date(work), "shards_folder": str(work / "shards"),
                "report": str(report) if report.exists() else None}
    row = _video_row(work, video_id)
    return {"video": video_id, "split": row["split"], "status": row["status"], "message": row["message"],
            "frames": int(row["frames"]), "kept": int(row["kept"]),
            "frames_dropped": {reason: int(row[reason]) for reason in REASONS},
            "runs": [{"start": r.start, "end": r.end, "reason": r.reason, "rule": r.rule, "detail": r.detail,
                      "worst_frame": r.shown, "worst_deviation": r.worst if math.isfinite(r.worst) else None}
                     for r in _runs_of(work / "filter" / "frames.csv", video_id)],
            "segments": [{"sequence": f"{video_id}_{s['segment']}", "start": int(s["start"]), "end": int(s["end"]),
                          "actions": [{"label": a.label, "start": a.start, "end": a.end}
                                      for a in parse_actions(s["actions"])]}
                         for s in read_csv(work / "filter" / "selection.csv") if s["video"] == video_id],
            "actions_dropped": [r for r in read_csv(work / "filter" / "actions_dropped.csv") if r["video"] == video_id]}


def _video_row(work: Path, video_id: str) -> dict:
    """A video's row of filter/videos.csv."""
    _need(work / "filter")
    rows = [r for r in read_csv(work / "filter" / "videos.csv") if r["video"] == video_id]
    if not rows:
        raise PrepareError(work / "filter" / "videos.csv", f"no video {video_id!r}")
    return rows[0]


def _runs_of(path: Path, video_id: str) -> list[reasons.Run]:
    """frames.csv's runs of one video."""
    with open(path, newline="", encoding="utf-8") as f:
        return list(reasons.read_runs(r for r in csv.DictReader(f) if r["video"] == video_id))


def _deviation(value: float) -> str:
    return f"{value:6.2f}" if math.isfinite(value) else f"{'–':>6}"


def video(work: str | Path, video_id: str, frames: bool = False) -> str:
    """What happened to one video: its accounting, dropped runs, segments and dropped actions; ``frames``:
    also each dropped frame, judged again from its extract file."""
    work = Path(work)
    row = _video_row(work, video_id)
    status = "" if row["status"] == "ok" else f" - {reasons.STATUS_TEXT.get(row['status'], row['status'])}"
    lines = [f"video {video_id} ({row['split']}): {row['frames']} frames, {row['kept']} kept{status}"
             + (f": {row['message']}" if status and row["message"] else "")]
    shown = [reason for reason in REASONS if int(row[reason])]
    lines += [f"  {reason:<13}{int(row[reason]):>7,d}" for reason in shown]
    runs = _runs_of(work / "filter" / "frames.csv", video_id)
    lines.append(f"dropped runs ({len(runs)}):")
    lines += [f"  {r.frames}  {r.label}"
              + (f"  {'frame ' + str(r.shown) + ': ' if r.varies else ''}{r.detail}" if r.detail else "") for r in runs]
    segments = [r for r in read_csv(work / "filter" / "selection.csv") if r["video"] == video_id]
    lines.append(f"segments ({len(segments)}):")
    lines += [f"  {video_id}_{s['segment']}  {reasons.span(int(s['start']), int(s['end']))}  "
              + ("; ".join(f"{a.label} {reasons.span(a.start, a.end)}" for a in parse_actions(s["actions"])) or "-")
              for s in segments]
    worst = sorted((r for r in runs if math.isfinite(r.worst)), key=lambda r: -r.worst)[:5]
    if worst:
        lines.append("worst frames (median deviation in head sizes, the worst of each run):")
        lines += [f"  frame {r.shown:>6}  {r.reason:<13} median {r.worst:6.2f}" for r in worst]
    if frames:
        judged = selection.judged_frames(work, video_id)
        lines.append("dropped frames (bad joints, median deviation in head sizes, head size in pixels):"
                     if judged is not None else "dropped frames: the video was not judged (see its run above)")
        lines += [f"  frame {r['frame']:>6}  {reasons.label(r['reason'], r['rule']):<13}  bad joints {r['bad_joints']:>2}  "
                  f"median {_deviation(r['median_deviation'])}  head {r['scale']:.1f} px  {r['detail']}"
                  for r in judged or []]
    dropped = [r for r in read_csv(work / "filter" / "actions_dropped.csv") if r["video"] == video_id]
    lines += [f"action dropped: {r['label']} {r['start']}-{r['end']} s ({r['reason']})" for r in dropped]
    overlays = work / "reports" / "videos" / video_id
    if overlays.exists():
        lines.append(f"overlays: {overlays}")
    return "\n".join(lines + _definitions(work, shown))
