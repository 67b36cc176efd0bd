"""Plain-text summaries of a work folder: the whole dataset, or one video's filtering story."""

from __future__ import annotations

from pathlib import Path

from . import manifest
from .errors import PrepareError
from .pipeline import read_csv
from .quality import REASONS


def _need(path: Path):
    found = manifest.read_manifest(path)
    if found is None:
        raise PrepareError(path, "not complete; run `prepare run` first")
    return found


def dataset(work: str | Path) -> str:
    work = Path(work)
    _need(work / "shards")
    contents = manifest.read_json(work / "shards" / "manifest.json")
    t = contents["totals"]
    share = (lambda n: f"{n:>9,d}  {100 * n / t['frames_in']:5.1f} %") if t["frames_in"] else (lambda n: f"{n:>9,d}")
    lines = [f"dataset {contents['dataset']}: {t['videos']} videos ({t['videos_rejected']} rejected), "
             f"{t['sequences']} sequences, {t['actions']} actions in {len(contents['shards'])} shards",
             f"  frames in  {t['frames_in']:>9,d}", f"  kept       {share(t['frames_kept'])}"]
    lines += [f"  {reason:<13}{share(t['frames_dropped'][reason])}" for reason in REASONS if t["frames_dropped"][reason]]
    lines.append(f"shards: {work / 'shards'}")
    report = work / "reports" / "index.html"
    if report.exists():
        lines.append(f"report: {report}")
    return "\n".join(lines)


def video(work: str | Path, video_id: str) -> str:
    work = Path(work)
    _need(work / "filter")
    rows = [r for r in read_csv(work / "filter" / "videos.csv") if r["video"] == video_id]
    if not rows:
        raise PrepareError(work / "filter" / "videos.csv", f"no video {video_id!r}")
    row = rows[0]
    lines = [f"video {video_id} ({row['split']}): {row['frames']} frames, {row['kept']} kept"
             + (f" - rejected: {row['message']}" if row["status"] != "ok" else "")]
    lines += [f"  {reason:<13}{int(row[reason]):>7,d}" for reason in REASONS if int(row[reason])]
    segments = [r for r in read_csv(work / "filter" / "selection.csv") if r["video"] == video_id]
    lines.append(f"segments ({len(segments)}):")
    lines += [f"  {video_id}_{s['segment']}  frames {s['start']}-{s['end']} ({s['length']})  {s['actions'] or '-'}"
              for s in segments]
    frames = [r for r in read_csv(work / "filter" / "frames.csv") if r["video"] == video_id and r["median_deviation"]]
    worst = sorted(frames, key=lambda r: -float(r["median_deviation"]))[:5]
    if worst:
        lines.append("worst frames (median deviation in head sizes):")
        lines += [f"  frame {r['frame']:>6}  {r['reason']:<13} median {float(r['median_deviation']):6.2f}  "
                  f"bad joints {r['bad_joints']:>2}  head {float(r['scale']):.1f} px" for r in worst]
    dropped = [r for r in read_csv(work / "filter" / "actions_dropped.csv") if r["video"] == video_id]
    lines += [f"action dropped: {r['label']} {r['start']}-{r['end']} s ({r['reason']})" for r in dropped]
    overlays = work / "reports" / "videos" / video_id
    if overlays.exists():
        lines.append(f"overlays: {overlays}")
    return "\n".join(lines)
