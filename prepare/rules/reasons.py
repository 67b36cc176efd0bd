"""What the reason codes mean, and the runs of dropped frames that filter/frames.csv holds.

The one home of the words the report pages and ``prepare inspect`` use for a dropped frame: a short
definition per reason code (``quality.REASONS``), the part of the deviation rule that fired, and
the runs of consecutive frames dropped for the same reason: frames.csv's rows (``Run.row`` and
``Run.from_row``), one per run, so that the table grows with the runs and not with the frames.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable

import numpy as np

from .quality import REASONS, FilterParams

DEFINITIONS = {
    "no_keypoints": "OpenPose found no person in the frame, or its keypoint file is missing or unreadable.",
    "no_fit": "The body fit has no pose for the frame (no fit file, or no fitted track covers the frame).",
    "bad_fit": "The fit's values for the frame are unusable (not finite, or the head is not in front of the camera).",
    "deviation": "More than {max_bad_joints} of the compared joints are bad: projected farther than "
                 "τ = {tau} head sizes from their keypoints, or keypoints less confident than {min_confidence}.",
    "implausible": "The fit's motion is beyond a threshold set on its scores (filter.max_jerk and the like: "
                   "jerk, acceleration, foot skating, joint limits, shape); the rule column names which.",
    "short_segment": "A good run shorter than {min_length} frames between dropped frames.",
    "video_rejected": "The whole video could not be used (unreadable video or annotations); every frame is dropped.",
}

# The part of the deviation rule that fired for a frame: frames.csv's ``rule`` column.
RULE_PARTS = {"deviation": "deviation above τ", "confidence": "low confidence", "both": "deviation above τ and low confidence"}
RULE_DEFINITIONS = {
    "deviation": "Too many joints projected farther than τ from their keypoints, counting those alone.",
    "confidence": "Too many keypoints less confident than min_confidence, counting those alone.",
    "both": "Each kind alone is too many, or only the two kinds together are.",
}

# What videos.csv's status says, for a video that is not ok.
STATUS_TEXT = {"ok": "ok", "video_rejected": "rejected: the video could not be used",
               "empty": "empty: read, but no frame was kept"}


def dropped_for(counts: dict[str, int]) -> str:
    """Why a video kept no frame, from its frames per reason: "all 180 frames dropped: 120 no_fit, 60 deviation"."""
    found = sorted(((int(n), code) for code, n in counts.items() if int(n)), key=lambda x: (-x[0], x[1]))
    return f"all {sum(n for n, _ in found):,} frames dropped: " + ", ".join(f"{n:,} {code}" for n, code in found)


def definitions(rule: FilterParams | None = None) -> dict[str, str]:
    """Each reason code's definition, with the rule's values filled in (the defaults when none is given)."""
    rule = rule or FilterParams()
    values = {"tau": f"{rule.tau:g}", "min_confidence": f"{rule.min_confidence:g}",
              "max_bad_joints": rule.max_bad_joints, "min_length": rule.min_length}
    return {code: DEFINITIONS[code].format(**values) for code in REASONS}


def span(start: int, end: int) -> str:
    """Frames [start, end) as a person reads them wherever the tool shows frames in words: first–last, both
    included, and how many ("frames 122–164 (43 frames)", "frame 70"). Tables give start and end, end excluded."""
    return f"frame {start}" if end - start == 1 else f"frames {start}–{end - 1} ({end - start} frames)"


def label(reason: str, rule: str = "") -> str:
    """A run's reason in words: the code, and for deviation the part of the rule when it is known."""
    return f"{reason} ({RULE_PARTS[rule]})" if rule in RULE_PARTS else reason


# frames.csv: one row per run of dropped frames, [start, end) as every table gives frames.
RUN_COLUMNS = ["video", "start", "end", "frames", "reason", "rule", "detail", "shown", "median_deviation", "varies"]


@dataclass
class Run:
    """Consecutive frames [start, end) of one video dropped for the same reason (and the same part of the rule).

    ``shown`` is the run's worst frame (largest median deviation ``worst``, in head sizes; the middle frame
    when no frame has one) and ``detail`` why that frame was dropped (the same for every frame unless ``varies``).
    """

    video: str
    reason: str
    rule: str
    start: int
    end: int  # exclusive
    shown: int = -1
    worst: float = math.nan
    detail: str = ""
    varies: bool = False  # whether the run's frames have different details

    @property
    def length(self) -> int:
        return self.end - self.start

    @property
    def frames(self) -> str:
        """The run's frames in words: "frames 122–164 (43 frames)", or "frame 70"."""
        return span(self.start, self.end)

    @property
    def label(self) -> str:
        return label(self.reason, self.rule)

    def row(self) -> list:
        """Its frames.csv row (RUN_COLUMNS)."""
        return [self.video, self.start, self.end, self.length, self.reason, self.rule, self.detail, self.shown,
                "" if not math.isfinite(self.worst) else f"{self.worst:.4g}", int(self.varies)]

    @classmethod
    def from_row(cls, row: dict) -> "Run":
        """A frames.csv row read back (csv.DictReader's strings)."""
        return cls(row["video"], row["reason"], row["rule"], int(row["start"]), int(row["end"]), int(row["shown"]),
                   float(row["median_deviation"]) if row["median_deviation"] else math.nan, row["detail"],
                   row["varies"] == "1")


def runs_of(video: str, frames: np.ndarray, reason: Iterable[str], rule: Iterable[str], detail: Iterable[str],
            median: np.ndarray) -> list[Run]:
    """The runs of a video's dropped ``frames`` (increasing) with their reason, rule, detail and median
    deviation (nan where none): a new run wherever a frame is not the next one or its reason or rule changes."""
    frames = np.asarray(frames, dtype=np.int64)
    if not len(frames):
        return []
    reason, rule, detail = (np.asarray(list(v), dtype=object) for v in (reason, rule, detail))
    median = np.asarray(median, dtype=float)
    cut = np.flatnonzero((np.diff(frames) != 1) | (reason[1:] != reason[:-1]) | (rule[1:] != rule[:-1])) + 1
    found = []
    for a, b in zip([0, *cut], [*cut, len(frames)]):
        deviation = median[a:b]
        finite = np.isfinite(deviation)
        pick = a + (int(np.argmax(np.where(finite, deviation, -np.inf))) if finite.any() else (b - a - 1) // 2)
        found.append(Run(video, str(reason[a]), str(rule[a] or ""), int(frames[a]), int(frames[b - 1]) + 1,
                         int(frames[pick]), float(median[pick]), str(detail[pick]),
                         bool((detail[a:b] != detail[a]).any())))
    return found


def read_runs(rows: Iterable[dict]) -> Iterable[Run]:
    """frames.csv's runs, in the file's order (a video's runs together, by frame)."""
    return (Run.from_row(row) for row in rows)
