"""Plain-text summaries of a work folder: the whole dataset, or one video's filtering story."""

from __future__ import annotations

import csv
from pathlib import Path

from . import manifest, reasons
from .errors import PrepareError
from .pipeline import out_of_date, read_csv
from .quality import REASONS, FilterParams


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


def _frames_of(path: Path, video_id: str) -> list[dict]:
    """frames.csv's rows of one video (the file lists a video's frames together)."""
    with open(path, newline="", encoding="utf-8") as f:
        return [r for r in csv.DictReader(f) if r["video"] == video_id]


def video(work: str | Path, video_id: str) -> str:
    work = Path(work)
    _need(work / "filter")
    rows = [r for r in read_csv(work / "filter" / "videos.csv") if r["video"] == video_id]
    if not rows:
        raise PrepareError(work / "filter" / "videos.csv", f"no video {video_id!r}")
    row = rows[0]
    status = "" if row["status"] == "ok" else f" - {reasons.STATUS_TEXT.get(row['status'], row['status'])}"
    lines = [f"video {video_id} ({row['split']}): {row['frames']} frames, {row['kept']} kept{status}"
             + (f": {row['message']}" if status and row["message"] else "")]
    shown = [reason for reason in REASONS if int(row[reason])]
    lines += [f"  {reason:<13}{int(row[reason]):>7,d}" for reason in shown]
    frames = _frames_of(work / "filter" / "frames.csv", video_id)
    runs = list(reasons.runs(frames))
    lines.append(f"dropped runs ({len(runs)}):")
    lines += [f"  {r.frames}  {r.label}"
              + (f"  {'frame ' + str(r.shown) + ': ' if r.varies else ''}{r.detail}" if r.detail else "") for r in runs]
    segments = [r for r in read_csv(work / "filter" / "selection.csv") if r["video"] == video_id]
    lines.append(f"segments ({len(segments)}):")
    lines += [f"  {video_id}_{s['segment']}  frames {s['start']}-{s['end']} ({s['length']})  {s['actions'] or '-'}"
              for s in segments]
    worst = sorted((r for r in frames if r["median_deviation"]), key=lambda r: -float(r["median_deviation"]))[:5]
    if worst:
        lines.append("worst frames (median deviation in head sizes):")
        lines += [f"  frame {r['frame']:>6}  {r['reason']:<13} median {float(r['median_deviation']):6.2f}  "
                  f"bad joints {r['bad_joints']:>2}  head {float(r['scale']):.1f} px" for r in worst]
    dropped = [r for r in read_csv(work / "filter" / "actions_dropped.csv") if r["video"] == video_id]
    lines += [f"action dropped: {r['label']} {r['start']}-{r['end']} s ({r['reason']})" for r in dropped]
    overlays = work / "reports" / "videos" / video_id
    if overlays.exists():
        lines.append(f"overlays: {overlays}")
    return "\n".join(lines + _definitions(work, shown))
