"""The quality filter: per-joint deviation in head sizes, the bad-frame rule and reason codes.

d_j = |pi(P_j) - k_j| / s, with s = pixels per metre at the head x ``head_size_m``. Joint j is bad
when d_j > tau or its keypoint confidence is below ``min_confidence``; a frame is bad when more than
``max_bad_joints`` of the compared joints are bad. All functions are vectorised over frames.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core import params as settings
from ..geometry.joints import BODY_25
from ..geometry.vectors import lengths
from .segments import runs

# Reason codes (contract): exactly one per dropped frame.
REASONS = ("no_keypoints", "no_fit", "bad_fit", "deviation", "implausible", "short_segment", "video_rejected")
# Per-frame status written by extract: the problems known before any threshold is applied.
OK, NO_KEYPOINTS, NO_FIT, BAD_FIT = 0, 1, 2, 3
STATUS_REASON = {NO_KEYPOINTS: "no_keypoints", NO_FIT: "no_fit", BAD_FIT: "bad_fit"}


@dataclass(frozen=True)
class FilterParams:
    tau: float = 1.0
    min_confidence: float = 0.1
    max_bad_joints: int = 10
    min_length: int = 30
    head_size_m: float = 0.2
    excluded_joints: tuple[str, ...] = ("Neck", "RHip", "LHip")

    @classmethod
    def from_params(cls, params: dict) -> FilterParams:
        """The rule from the filter stage's resolved parameters (checked by ``params``; the thresholds on
        the motion scores, ``max_<score>``, are ``scores.Limits``)."""
        values = {k: v for k, v in params.items() if k in cls.__dataclass_fields__}
        return cls(**{**values, "excluded_joints": tuple(values["excluded_joints"])})

    def compared(self) -> np.ndarray:
        """Indices of the BODY_25 joints compared."""
        return np.array([j for j, name in enumerate(BODY_25) if name not in self.excluded_joints])


def deviation(projected: np.ndarray, keypoints: np.ndarray, pixels_per_metre: np.ndarray,
              head_size_m: float) -> np.ndarray:
    """(F, J) deviation in head sizes of projected joints (F, J, 2) from keypoints (F, J, >=2)."""
    scale = pixels_per_metre * head_size_m
    distance = lengths(projected - keypoints[..., :2])
    with np.errstate(divide="ignore", invalid="ignore"):
        return distance / scale[:, None]


# Which part of the rule made a frame bad (``FrameVerdict.part``): the deviation alone, low confidence alone,
# or both (each alone too many, or neither alone but together).
PARTS = ("", "deviation", "confidence", "both")


@dataclass
class FrameVerdict:
    """Per-frame figures (F,): bad joints, of them those whose keypoint is not confident (``unsure``; the
    rest lie beyond tau), the median deviation of confident joints, and bad."""

    bad_joints: np.ndarray
    unsure: np.ndarray
    median_deviation: np.ndarray
    bad: np.ndarray
    max_bad_joints: int

    def part(self) -> np.ndarray:
        """(F,) index into PARTS: 0 for a frame the rule keeps."""
        far, unsure = self.bad_joints - self.unsure, self.unsure
        limit = self.max_bad_joints
        part = np.where(far > limit, np.where(unsure > limit, 3, 1), np.where(unsure > limit, 2, 3))
        return np.where(self.bad, part, 0).astype(np.int8)


def judge(projected: np.ndarray, keypoints: np.ndarray, pixels_per_metre: np.ndarray,
          params: FilterParams) -> FrameVerdict:
    """Apply the bad-frame rule to every frame."""
    joints = params.compared()
    d = deviation(projected[:, joints], keypoints[:, joints], pixels_per_metre, params.head_size_m)
    confident = keypoints[:, joints, 2] >= params.min_confidence
    bad_joint = ~confident | ~(d <= params.tau)  # NaN deviations count as bad
    bad_joints = bad_joint.sum(axis=1)
    unsure = (~confident).sum(axis=1)
    median = median_of_rows(np.where(confident & np.isfinite(d), d, np.nan))
    return FrameVerdict(bad_joints, unsure, median, bad_joints > params.max_bad_joints, params.max_bad_joints)


def median_of_rows(values: np.ndarray) -> np.ndarray:
    """(F,) the median of each row of (F, J) values that are not NaN (NaN where none is): ``np.nanmedian(values,
    axis=1)`` to the bit (the middle value, or half the sum of the two middle ones), at a sixth of its cost."""
    if not values.size:
        return np.full(len(values), np.nan, values.dtype)
    ordered = np.sort(values, axis=1)  # NaN last
    count = (~np.isnan(values)).sum(axis=1)
    high = count // 2
    low = np.where(count % 2 == 1, high, high - 1)
    rows, last = np.arange(len(values)), values.shape[1] - 1
    with np.errstate(invalid="ignore"):
        median = (ordered[rows, low.clip(0, last)] + ordered[rows, high.clip(0, last)]) / values.dtype.type(2)
    median[count == 0] = np.nan
    return median


def decide(status: np.ndarray, verdict: FrameVerdict, min_length: int, implausible: np.ndarray | None = None) -> np.ndarray:
    """(F,) reason index into REASONS per frame, or -1 for a kept frame.

    Problems known before any threshold (extract's status) come first, then the rule's verdict, then
    motion beyond the thresholds on its scores (``implausible``, (F,) bool), then good runs shorter
    than ``min_length`` frames.
    """
    reason = np.full(len(status), -1, np.int8)
    for code, name in STATUS_REASON.items():
        reason[status == code] = REASONS.index(name)
    reason[(reason < 0) & verdict.bad] = REASONS.index("deviation")
    if implausible is not None:
        reason[(reason < 0) & implausible] = REASONS.index("implausible")
    for a, b in runs(reason < 0):
        if b - a < min_length:
            reason[a:b] = REASONS.index("short_segment")
    return reason


def best_person(projected: np.ndarray, people: np.ndarray, count: np.ndarray, pixels_per_metre: np.ndarray,
                min_confidence: float) -> np.ndarray:
    """(F,) index of the person whose keypoints (F, P, J, 3) best match the projection (F, J, 2).

    The score is the mean deviation over joints confident in that person, with people who share
    no confident joint with the fit ranked last. Frames without a usable projection get person 0.
    """
    d = lengths(people[..., :2] - projected[:, None]) / pixels_per_metre[:, None, None]
    confident = people[..., 2] >= min_confidence
    with np.errstate(invalid="ignore", divide="ignore"):
        score = np.where(confident, d, 0).sum(-1) / confident.sum(-1)
    present = np.arange(people.shape[1])[None] < count[:, None]
    score = np.where(present & np.isfinite(score), score, np.inf)
    return np.argmin(score, axis=1)


settings.register({"filter.excluded_joints": settings.names_from(BODY_25)})
