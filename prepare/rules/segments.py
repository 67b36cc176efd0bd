"""Split sequences at bad frames and remap action timestamps onto the kept pieces.

Frame f (0-based) is at time f / fps. An action [start, end] seconds covers the frames with
start <= f / fps < end, after clipping to the video. The arithmetic is exact: times are the decimals
the annotation wrote and fps the rational rate of the container (29.97 = 30000/1001), so an action
ending at 4.20 s at 30 fps ends before frame 126, not 127.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction

import numpy as np


def runs(good: np.ndarray) -> list[tuple[int, int]]:
    """Maximal runs [start, end) of True in a boolean array."""
    padded = np.concatenate([[False], np.asarray(good, bool), [False]])
    edges = np.flatnonzero(padded[1:] != padded[:-1])
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2])]


def exact(value: float) -> Fraction:
    """The decimal a float was written as (``repr`` round-trips): 4.2 -> 21/5."""
    return Fraction(repr(float(value)))


def exact_fps(fps: float) -> Fraction:
    """The rational frame rate behind a float one: 29.97002997 -> 30000/1001, 25.0 -> 25."""
    return Fraction(fps).limit_denominator(1001)


@dataclass(frozen=True)
class FrameRange:
    label: str
    start: int  # first frame
    end: int  # one past the last frame
    seconds: tuple[float, float] | None = None  # the annotation's own times, in the video, when known


def action_frames(start: float, end: float, fps: float, frames: int) -> tuple[int, int] | None:
    """Frames [a, b) of an action in a video of ``frames`` frames; None if start > end.

    Clipping to [0, video length] in seconds equals clipping the frame range to [0, frames).
    """
    s, e, rate = exact(start), exact(end), exact_fps(fps)
    if s > e:
        return None
    first = min(frames, max(0, math.ceil(s * rate)))
    last = min(frames, math.ceil(e * rate))
    return first, max(first, last)


def remap(actions: list[FrameRange], start: int, end: int) -> list[FrameRange]:
    """Actions of a kept segment [start, end): intersected, shifted by -start, empty ones dropped."""
    out = []
    for action in actions:
        a, b = max(action.start, start), min(action.end, end)
        if a < b:
            out.append(FrameRange(action.label, a - start, b - start, action.seconds))
    return sorted(out, key=lambda r: (r.start, r.label))


def annotated_actions(times: str, fps: float, frames: int, classes) -> tuple[list[FrameRange], list[tuple]]:
    """Frame ranges of a video's actions (``format_times`` text), and those dropped with their reason.

    Dropped: (label, start, end, reason), reason one of unknown_label, start_after_end, outside_video.
    """
    kept, dropped = [], []
    for label, start, end in parse_times(times):
        span = action_frames(start, end, fps, frames)
        reason = ("unknown_label" if label not in classes else "start_after_end" if span is None
                  else "outside_video" if span[0] >= span[1] else None)
        if reason:
            dropped.append((label, start, end, reason))
        else:
            kept.append(FrameRange(label, *span, (start, end)))
    return kept, dropped


# Actions as text in the CSV tables: "code start end;..." in seconds (as annotated) or in frames.
def format_times(actions) -> str:
    """(code, start s, end s) -> ``code start end;...``, each time as written (repr round-trips the decimal)."""
    return ";".join(f"{label} {start!r} {end!r}" for label, start, end in actions)


def format_seconds(actions: list[FrameRange]) -> str:
    """The annotated times of frame ranges (``format_times``), in the same order."""
    return format_times((a.label, *a.seconds) for a in actions)


def parse_times(text: str) -> list[tuple[str, float, float]]:
    return [(label, float(start), float(end)) for label, start, end in _parts(text)]


def format_actions(actions: list[FrameRange]) -> str:
    """``code start end;...`` (frames)."""
    return ";".join(f"{a.label} {a.start} {a.end}" for a in actions)


def parse_actions(text: str) -> list[FrameRange]:
    return [FrameRange(label, int(start), int(end)) for label, start, end in _parts(text)]


def _parts(text: str):
    return (part.split() for part in text.split(";") if part)


def resampled_actions(times: list[tuple[str, float, float]], start_time: Fraction, rate: Fraction,
                      frames: int) -> list[FrameRange]:
    """Actions (code, start s, end s in the video) on a sequence resampled to ``rate``: its frame k is at
    ``start_time + k / rate``, and an action covers the frames with start <= time < end, as in the remap."""
    out = []
    for label, start, end in times:
        first = min(frames, max(0, math.ceil((exact(start) - start_time) * rate)))
        last = min(frames, max(0, math.ceil((exact(end) - start_time) * rate)))
        if first < last:
            out.append(FrameRange(label, first, last, (start, end)))
    return sorted(out, key=lambda r: (r.start, r.label))
