"""Cutting a sequence into clips whose lengths a text-to-motion loader takes, preferring action boundaries.

A clip is a half-open run [start, stop) of a sequence's frames; its length counts feature rows, one fewer
than its frames (a row is the step from one frame to the next), as HumanML3D's ``new_joint_vecs`` do. Every
frame belongs to one clip, or to the one run too short to be a clip (``Cuts.short``): nothing is dropped
unaccounted. A sequence whose rows fit is one clip; a longer one is cut at the latest action boundary that
leaves both sides long enough, else as long as the remainder allows.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

LEAST_ROWS = 40  # 2 s at 20 fps: HumanML3D's loaders skip shorter motions
MOST_ROWS = 196  # MoMask and MDM cap at 196 rows (HumanML3D's own loader at 199)


@dataclass(frozen=True)
class Cuts:
    clips: tuple[tuple[int, int], ...]  # [start, stop) frames
    short: tuple[int, int] | None  # a sequence too short for one clip, whole


def cut(frames: int, boundaries: Iterable[int] = (), least: int = LEAST_ROWS, most: int = MOST_ROWS) -> Cuts:
    """The clips of a sequence of ``frames`` frames, with ``least`` to ``most`` rows each, cut where an
    action starts or ends (``boundaries``, frames) when one lies in range."""
    if least < 1 or most < 2 * least + 1:  # else a sequence just over ``most`` could not be cut in two
        raise ValueError(f"clip rows must satisfy 1 <= least and 2 least + 1 <= most (got {least}, {most})")
    lo, hi = least + 1, most + 1  # in frames
    if frames < lo:
        return Cuts((), (0, frames) if frames else None)
    marks = sorted({int(b) for b in boundaries if 0 < b < frames})
    clips, start = [], 0
    while frames - start > hi:
        # the remainder must stay one clip or more: at least lo frames
        latest = min(start + hi, frames - lo)
        fitting = [b for b in marks if start + lo <= b <= latest]
        stop = fitting[-1] if fitting else latest
        clips.append((start, stop))
        start = stop
    clips.append((start, frames))
    return Cuts(tuple(clips), None)
