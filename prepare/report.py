"""Filtered-frame reports: plots (matplotlib, Agg) and static HTML pages that open from disk.

The pages are plain HTML with inline CSS: no scripts, no server, no network. Every figure on them is
a PNG beside the HTML.
"""

from __future__ import annotations

import html
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .quality import REASONS  # noqa: E402

COLOURS = {"kept": "#b7e4b0", "no_keypoints": "#9e9e9e", "no_fit": "#8e6cc9", "bad_fit": "#333333",
           "deviation": "#e45756", "short_segment": "#f2a541", "video_rejected": "#5b5b5b"}
STYLE = """
body { font: 14px/1.45 system-ui, sans-serif; margin: 24px auto; max-width: 1100px; color: #222; padding: 0 16px; }
h1 { font-size: 22px; } h2 { font-size: 18px; margin-top: 28px; border-bottom: 1px solid #ddd; }
table { border-collapse: collapse; margin: 8px 0; } td, th { padding: 3px 10px; border-bottom: 1px solid #eee; }
th { text-align: left; background: #f6f6f6; } td.n { text-align: right; font-variant-numeric: tabular-nums; }
.swatch { display: inline-block; width: 11px; height: 11px; border-radius: 2px; margin-right: 5px; }
figure { display: inline-block; margin: 6px; } figcaption { font-size: 12px; color: #555; max-width: 480px; }
img.frame { width: 480px; image-rendering: pixelated; border: 1px solid #ccc; }
img.plot { max-width: 100%; } .muted { color: #777; } code { background: #f3f3f3; padding: 0 3px; }
"""


def _page(title: str, body: str) -> str:
    return (f"<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>{html.escape(title)}</title>"
            f"<style>{STYLE}</style></head><body>\n{body}\n</body></html>\n")


def _table(header: list[str], rows: list[list], numeric: set[int] = frozenset(), ids: dict | None = None) -> str:
    head = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
    lines = []
    for r, row in enumerate(rows):
        cells = []
        for c, value in enumerate(row):
            cell_id = f' id="{ids[(r, c)]}"' if ids and (r, c) in ids else ""
            css = ' class="n"' if c in numeric else ""
            text = f"{value:,}" if isinstance(value, (int, np.integer)) else str(value)
            cells.append(f"<td{css}{cell_id}>{text}</td>")
        lines.append("<tr>" + "".join(cells) + "</tr>")
    return f"<table><tr>{head}</tr>\n" + "\n".join(lines) + "</table>"


def _swatch(reason: str) -> str:
    return f'<span class="swatch" style="background:{COLOURS[reason]}"></span>{reason}'


def _save(fig, path: Path) -> None:
    fig.savefig(path, dpi=90, metadata={"Software": None})
    plt.close(fig)


def histogram(values, path: Path, title: str, xlabel: str, bins=20) -> None:
    fig, ax = plt.subplots(figsize=(5, 2.6), layout="constrained")
    ax.hist(values, bins=bins, color="#4c78a8", edgecolor="white")
    ax.set(title=title, xlabel=xlabel, ylabel="sequences")
    _save(fig, path)


def coverage(before: dict[str, int], after: dict[str, int], names: dict[str, str], path: Path, top: int = 30) -> None:
    """Frames per class annotated in the input, and kept in the shards (the classes with most frames)."""
    codes = sorted(before, key=lambda c: -before[c])[:top]
    fig, ax = plt.subplots(figsize=(7, 0.28 * len(codes) + 1.2), layout="constrained")
    y = np.arange(len(codes))
    ax.barh(y, [before[c] for c in codes], color="#c9d6e8", label="annotated")
    ax.barh(y, [after.get(c, 0) for c in codes], height=0.5, color="#4c78a8", label="kept")
    ax.set_yticks(y, [f"{c} {names.get(c, '')[:34]}" for c in codes], fontsize=8)
    ax.invert_yaxis()
    ax.set(xlabel="frames", title="Frames per action class")
    ax.legend(loc="lower right", fontsize=8)
    _save(fig, path)


def timeline(median: np.ndarray, bad_joints: np.ndarray, reason: np.ndarray, tau: float, max_bad: int,
             path: Path, title: str) -> None:
    """Per-frame deviation and bad-joint count, with tau drawn and kept/dropped bands by reason."""
    frames = np.arange(len(median))
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(10, 3.6), sharex=True, gridspec_kw={"height_ratios": [3, 2]},
                                      layout="constrained")
    labels = ["kept", *REASONS]
    bands = _bands(reason)
    for value, a, b in bands:
        colour = COLOURS[labels[value + 1]]
        for ax in (top, bottom):
            ax.axvspan(a - 0.5, b - 0.5, color=colour, alpha=0.45 if value >= 0 else 0.3, lw=0)
    ceiling = max(3 * tau, float(np.nanmax(median, initial=0)) if np.isfinite(median).any() else 0)
    top.plot(frames, np.clip(median, 0, ceiling), color="#1f3b73", lw=1)
    top.axhline(tau, color="#e45756", ls="--", lw=1)
    top.text(len(median), tau, f" τ = {tau:g}", va="center", fontsize=8, color="#e45756")
    top.set(ylabel="median deviation\n(head sizes)", title=title)
    bottom.plot(frames, bad_joints, color="#444", lw=1, drawstyle="steps-mid")
    bottom.axhline(max_bad, color="#e45756", ls="--", lw=1)
    bottom.set(ylabel="bad joints", xlabel="frame")
    bottom.set_xlim(-0.5, len(median) - 0.5)
    present = sorted({labels[v + 1] for v, _, _ in bands}, key=labels.index)
    handles = [plt.Rectangle((0, 0), 1, 1, color=COLOURS[n], alpha=0.6) for n in present]
    top.legend(handles, present, fontsize=7, loc="upper left", ncol=len(present), framealpha=0.8)
    _save(fig, path)


def _bands(reason: np.ndarray):
    """(value, start, end) runs of equal values."""
    if not len(reason):
        return []
    edges = np.flatnonzero(np.diff(reason)) + 1
    starts = np.concatenate([[0], edges])
    ends = np.concatenate([edges, [len(reason)]])
    return [(int(reason[a]), int(a), int(b)) for a, b in zip(starts, ends)]


def index_page(totals: dict, videos: list[dict], dropped_actions: list[dict], parameters: dict,
               dataset: str, plots: list[tuple[str, str]], pages: set[str]) -> str:
    t = totals
    share = (lambda n: f"{100 * n / t['frames_in']:.1f} %") if t["frames_in"] else (lambda n: "")
    ids = {(0, 1): "videos", (1, 1): "videos_rejected", (2, 1): "frames_in", (3, 1): "frames_kept",
           (4, 1): "sequences", (5, 1): "actions"}
    summary = _table(["", "count", ""], [
        ["videos", t["videos"], ""], ["videos rejected", t["videos_rejected"], ""],
        ["frames in", t["frames_in"], ""], ["frames kept", t["frames_kept"], share(t["frames_kept"])],
        ["sequences", t["sequences"], ""], ["actions in sequences", t["actions"], ""]], {1, 2}, ids)
    dropped = _table(["reason", "frames", ""], [[_swatch(r), t["frames_dropped"][r], share(t["frames_dropped"][r])]
                                                 for r in REASONS],
                     {1, 2}, {(i, 1): f"dropped_{r}" for i, r in enumerate(REASONS)})
    figures = "".join(f'<figure><img class="plot" src="{src}" alt="{html.escape(alt)}"></figure>' for src, alt in plots)
    rows = []
    for v in videos:
        name = html.escape(v["video"])
        link = f'<a href="videos/{name}.html">{name}</a>' if v["video"] in pages else name
        rows.append([link, v["split"], v["status"], int(v["frames"]), int(v["kept"]),
                     *(int(v[r]) for r in REASONS)])
    video_table = _table(["video", "split", "status", "frames", "kept", *REASONS], rows, set(range(3, 5 + len(REASONS))))
    rejected = [v for v in videos if v["status"] != "ok"]
    rejected_html = _table(["video", "message"], [[html.escape(v["video"]), html.escape(v["message"])] for v in rejected]) \
        if rejected else '<p class="muted">none</p>'
    actions_html = _table(["video", "label", "start s", "end s", "reason"],
                          [[html.escape(a["video"]), a["label"], a["start"], a["end"], a["reason"]]
                           for a in dropped_actions]) if dropped_actions else '<p class="muted">none</p>'
    params = "".join(f"<h3>{stage}</h3>" + _table(["parameter", "value"], [[k, html.escape(str(v))]
                                                                            for k, v in values.items()])
                     for stage, values in parameters.items())
    body = (f"<h1>Filtered-frame report: {html.escape(dataset)}</h1>"
            f"<h2>Summary</h2>{summary}<h2>Dropped frames by reason</h2>{dropped}"
            f"<h2>Sequences and actions</h2>{figures}"
            f"<h2>Videos</h2>{video_table}"
            f"<h2>Rejected videos</h2>{rejected_html}"
            f"<h2>Annotated actions that reach no frame</h2>{actions_html}"
            f"<h2>Parameters</h2>{params}"
            f'<p class="muted">Tables for pandas: <a href="videos.csv">videos.csv</a>, '
            f'<a href="frames.csv">frames.csv</a>, <a href="segments.csv">segments.csv</a>.</p>')
    return _page(f"{dataset} report", body)


def video_page(video: dict, segments_rows: list[dict], overlays: list[tuple[str, str]], timeline_src: str | None,
               tau: float) -> str:
    name = html.escape(video["video"])
    counts = _table(["", "frames"], [["kept", int(video["kept"])]] +
                    [[_swatch(r), int(video[r])] for r in REASONS if int(video[r])], {1})
    seg = _table(["sequence", "source frames", "length", "actions (frames in the sequence)"],
                 [[f"{name}_{s['segment']}", f"{s['start']}–{s['end']}", int(s["length"]),
                   html.escape(s["actions"].replace(";", "; ")) or "—"] for s in segments_rows], {2}) \
        if segments_rows else '<p class="muted">no segment kept</p>'
    plot = f'<img class="plot" src="{timeline_src}" alt="per-frame deviation of {name}">' if timeline_src else ""
    figures = "".join(f'<figure><img class="frame" src="{src}" alt="{html.escape(text)}">'
                      f"<figcaption>{html.escape(text)}</figcaption></figure>" for src, text in overlays)
    legend = ('<p class="muted"><span class="swatch" style="background:#3cdc50"></span>OpenPose keypoints '
              '<span class="swatch" style="background:#ff50c8"></span>projected fit, white lines join each pair. '
              f'A joint is bad when they are more than τ = {tau:g} head sizes apart.</p>')
    message = f"<p>Rejected: {html.escape(video['message'])}</p>" if video["status"] != "ok" else ""
    body = (f'<p><a href="../index.html">← report</a></p><h1>{name} <span class="muted">({video["split"]}, '
            f'{int(video["frames"]):,} frames)</span></h1>{message}{counts}{plot}'
            f"<h2>Kept segments</h2>{seg}<h2>Frames</h2>{legend}{figures}")
    return _page(f"{video['video']} report", body)
