"""Summaries of a work folder, the whole dataset or one video's filtering story: as text, or as ``facts``
(plain data for `prepare inspect --json`; frame ranges there are start and end, end excluded, as in the tables)."""

from __future__ import annotations

import difflib
import math
from pathlib import Path

from ..core import manifest
from ..rules import reasons
from ..core.errors import PrepareError
from . import edited, out_of_date, selection, shard
from . import report as report_stage
from ..rules.quality import REASONS, FilterParams
from ..rules.segments import parse_actions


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
    contents = shard.contents(work)
    t = contents["totals"]
    share = (lambda n: f"{n:>9,d}  {100 * n / t['frames_in']:5.1f} %") if t["frames_in"] else (lambda n: f"{n:>9,d}")
    lines = _warnings(work)  # first: the numbers that follow are of outputs no longer up to date
    lines += [f"dataset {contents['dataset']}: {t['videos']} videos ({t['videos_rejected']} rejected), "
              f"{t['sequences']} sequences, {t['actions']} actions in {len(contents['shards'])} shards",
              f"  frames in  {t['frames_in']:>9,d}", f"  kept       {share(t['frames_kept'])}"]
    shown = [reason for reason in REASONS if t["frames_dropped"][reason]]
    lines += [f"  {reason:<13}{share(t['frames_dropped'][reason])}" for reason in shown]
    lines += _definitions(work, shown)
    lines.append(f"shards: {work / 'shards'}")
    page = report_stage.index_page(work)
    if page.exists():
        lines.append(f"report: {page}")
    return "\n".join(lines)


def _warnings(work: Path) -> list[str]:
    """What makes the numbers shown unlike those `prepare run` would make: a stage out of date, a table edited."""
    return [f"warning: {line}" for line in (out_of_date(work), edited(work)) if line is not None]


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
        contents = shard.contents(work)
        page = report_stage.index_page(work)
        return {"dataset": contents["dataset"], "shards": len(contents["shards"]), **contents["totals"],
                "out_of_date": out_of_date(work), "shards_folder": str(work / "shards"),
                "report": str(page) if page.exists() else None}
    account = _account(work, video_id)
    return {"video": video_id, "split": account.split, "status": account.status, "message": account.message,
            "frames": account.frames, "kept": account.kept, "frames_dropped": account.dropped,
            "runs": [{"start": r.start, "end": r.end, "reason": r.reason, "rule": r.rule, "detail": r.detail,
                      "worst_frame": r.shown, "worst_deviation": r.worst if math.isfinite(r.worst) else None}
                     for r in _runs_of(work, video_id)],
            "segments": [{"sequence": s.name, "start": s.start, "end": s.end,
                          "actions": [{"label": a.label, "start": a.start, "end": a.end}
                                      for a in parse_actions(s.actions)]}
                         for s in selection.kept_segments(work) if s.video == video_id],
            "actions_dropped": [r for r in selection.dropped_actions(work) if r["video"] == video_id]}


def _account(work: Path, video_id: str) -> selection.Account:
    """A video's accounting (the filter's videos.csv)."""
    _need(work / "filter")
    accounts = selection.accounts(work)
    found = accounts.get(video_id)
    if found is None:
        score = {v: difflib.SequenceMatcher(None, video_id, v).ratio() for v in accounts}
        close = sorted((v for v in accounts if score[v] >= 0.6), key=lambda v: (-score[v], v))[:3]
        raise PrepareError(selection.table(work, "videos"), f"no video {video_id!r}"
                           + (f"; did you mean {' or '.join(', '.join(close).rsplit(', ', 1))}?" if close else ""))
    return found


def _runs_of(work: Path, video_id: str) -> list[reasons.Run]:
    """The dropped runs of one video."""
    return [run for run in selection.dropped_runs(work) if run.video == video_id]


def _deviation(value: float) -> str:
    return f"{value:6.2f}" if math.isfinite(value) else f"{'–':>6}"


def video(work: str | Path, video_id: str, frames: bool = False) -> str:
    """What happened to one video: its accounting, dropped runs, segments and dropped actions; ``frames``:
    also each dropped frame, judged again from its extract file."""
    work = Path(work)
    account = _account(work, video_id)
    status = "" if account.status == "ok" else f" - {reasons.STATUS_TEXT.get(account.status, account.status)}"
    lines = _warnings(work)
    lines.append(f"video {video_id} ({account.split}): {account.frames} frames, {account.kept} kept{status}"
                 + (f": {account.message}" if status and account.message else ""))
    shown = [reason for reason in REASONS if account.dropped[reason]]
    lines += [f"  {reason:<13}{account.dropped[reason]:>7,d}" for reason in shown]
    runs = _runs_of(work, video_id)
    lines.append(f"dropped runs ({len(runs)}):")
    vary = "  (details vary: listed below)" if frames else "  (details vary: `--frames`)"
    lines += [f"  {r.frames}  {r.label}"
              + (f"  {'frame ' + str(r.shown) + ': ' if r.varies else ''}{r.detail}" if r.detail else "")
              + (vary if r.varies else "") for r in runs]
    segments = [s for s in selection.kept_segments(work) if s.video == video_id]
    lines.append(f"segments ({len(segments)}):")
    lines += [f"  {s.name}  {reasons.span(s.start, s.end)}  "
              + ("; ".join(f"{a.label} {reasons.span(a.start, a.end)}" for a in parse_actions(s.actions)) or "-")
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
    dropped = [r for r in selection.dropped_actions(work) if r["video"] == video_id]
    lines += [f"action dropped: {r['label']} {r['start']}-{r['end']} s ({r['reason']})" for r in dropped]
    overlays = report_stage.video_folder(work, video_id)
    if overlays.exists():
        lines.append(f"overlays: {overlays}")
    return "\n".join(lines + _definitions(work, shown))
