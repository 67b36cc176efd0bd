"""What the reason codes mean, and the dropped frames of frames.csv read as runs.

The one home of the words the report pages and ``prepare inspect`` use for a dropped frame: a short
definition per reason code (``quality.REASONS``), the part of the deviation rule that fired, and
the runs of consecutive frames dropped for the same reason.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable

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


def definitions(rule: FilterParams | None = None) -> dict[str, str]:
    """Each reason code's definition, with the rule's values filled in (the defaults when none is given)."""
    rule = rule or FilterParams()
    values = {"tau": f"{rule.tau:g}", "min_confidence": f"{rule.min_confidence:g}",
              "max_bad_joints": rule.max_bad_joints, "min_length": rule.min_length}
    return {code: DEFINITIONS[code].format(**values) for code in REASONS}


def label(reason: str, rule: str = "") -> str:
    """A run's reason in words: the code, and for deviation the part of the rule when it is known."""
    return f"{reason} ({RULE_PARTS[rule]})" if rule in RULE_PARTS else reason


@dataclass
class Run:
    """Consecutive frames of one video dropped for the same reason (and the same part of the rule).

    ``shown`` is the run's worst frame (largest median deviation; the middle frame when no frame has
    one) and ``detail`` what frames.csv says about it (the same for every frame unless ``varies``).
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
        return f"frame {self.start}" if self.length == 1 else f"frames {self.start}–{self.end - 1} ({self.length} frames)"

    @property
    def label(self) -> str:
        return label(self.reason, self.rule)


def _number(text: str | None) -> float:
    try:
        return float(text)
    except (TypeError, ValueError):
        return math.nan


def runs(rows: Iterable[dict]) -> Iterable[Run]:
    """The runs of frames.csv rows, in the file's order (one video's frames in increasing order).

    Columns are read by name: ``rule`` and ``detail`` may be absent (older work folders).
    """
    run, details = None, []
    for row in rows:
        frame, rule = int(row["frame"]), row.get("rule") or ""
        if run is None or (row["video"], row["reason"], rule, frame) != (run.video, run.reason, run.rule, run.end):
            if run is not None:
                yield _finish(run, details)
            run, details = Run(row["video"], row["reason"], rule, frame, frame), []
        run.end = frame + 1
        details.append(row.get("detail") or "")
        median = _number(row.get("median_deviation"))
        if math.isfinite(median) and not median <= run.worst:  # the first finite value, then any larger one
            run.shown, run.worst = frame, median
    if run is not None:
        yield _finish(run, details)


def _finish(run: Run, details: list[str]) -> Run:
    if run.shown < 0:  # no frame has a deviation: the middle frame
        run.shown = run.start + (run.length - 1) // 2
    run.detail = details[run.shown - run.start]
    run.varies = len(set(details)) > 1
    return run
