"""Motion scores: how plausible each frame of a fit is, and the rate check that compares sequences.

Per frame (``frame_scores``), from the fit's joints as extract placed them (PROX: translated; VIBE:
around the body) at the video's rate:
    acceleration  m/s²  mean over joints of the central second difference
    jerk          m/s³  mean over joints of the third difference
    foot_skate    m/s   the fastest horizontal speed of a foot joint in contact with the ground (a foot
                        joint within ``CONTACT_M`` of the video's ground level: the lowest the feet go,
                        on the camera's vertical axis, its 95th percentile)
    joint_limits  count body joints rotated further from their rest pose than ``JOINT_LIMITS_DEG`` (a
                        bound on the angle, not a per-axis range of motion)
    shape         robust z-score of the frame's betas' distance from the video's median betas
NaN where a frame or its neighbours have no usable fit. Thresholds on them (``Limits``) drop frames as
``implausible``; a threshold may be a dataset percentile ("p99").

A sequence whose joints move far faster or slower than the dataset's, at its stated frame rate, likely
has a wrong rate (a 30 fps video stored as 15, frames dropped or doubled). The rate check flags it with
its figures; a flag never drops data.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np
import numpy.ma  # noqa: F401  a process's first np.median imports it (12 ms): here, before workers are forked

from ..core import params as settings
from ..geometry.joints import BODY_25, SMPL_JOINTS
from ..geometry.vectors import lengths

SCORES = ("acceleration", "jerk", "foot_skate", "joint_limits", "shape")
UNITS = {"acceleration": "m/s²", "jerk": "m/s³", "foot_skate": "m/s", "joint_limits": "joints", "shape": "z"}
FEET = tuple(BODY_25.index(n) for n in ("LAnkle", "RAnkle", "LHeel", "RHeel", "LBigToe", "RBigToe"))
CONTACT_M = 0.05
# The largest plausible rotation of each SMPL body joint from its rest pose, in degrees.
JOINT_LIMITS_DEG = {"left_hip": 130, "right_hip": 130, "spine1": 70, "left_knee": 160, "right_knee": 160,
                    "spine2": 50, "left_ankle": 70, "right_ankle": 70, "spine3": 50, "left_foot": 60,
                    "right_foot": 60, "neck": 80, "left_collar": 50, "right_collar": 50, "head": 80,
                    "left_shoulder": 170, "right_shoulder": 170, "left_elbow": 160, "right_elbow": 160,
                    "left_wrist": 100, "right_wrist": 100, "left_hand": 70, "right_hand": 70}


def _windowed(usable: np.ndarray, offsets: range) -> np.ndarray:
    """(F,) mask: every frame t + k for k in offsets exists and is usable."""
    ok = np.zeros(len(usable), bool)
    lo, hi = -min(offsets), max(offsets)
    if len(usable) > lo + hi:
        ok[lo:len(usable) - hi] = np.logical_and.reduce([usable[lo + k:len(usable) - hi + k] for k in offsets])
    return ok


def frame_scores(joints: np.ndarray, pose: np.ndarray, betas: np.ndarray, fps: float,
                 usable: np.ndarray) -> dict[str, np.ndarray]:
    """Per frame (F,) float32 scores of a fit (joints (F, 25, 3), pose (F, P), betas (F, B))."""
    frames = len(usable)
    place = np.asarray(joints, np.float64)
    out = {name: np.full(frames, np.nan) for name in SCORES}
    if frames >= 3:
        ok = _windowed(usable, range(-1, 2))
        second = (place[2:] - 2 * place[1:-1] + place[:-2]) * fps ** 2
        out["acceleration"][1:-1] = np.where(ok[1:-1], lengths(second).mean(axis=1), np.nan)
        horizontal = lengths((place[2:] - place[:-2])[:, FEET][..., [0, 2]]) * fps / 2
        feet = place[usable][:, FEET, 1]  # y down: the ground is where the feet go lowest, i.e. largest y
        if len(feet):
            ground = np.percentile(feet, 95)
            contact = place[1:-1, FEET, 1] >= ground - CONTACT_M
            skate = np.where(contact, horizontal, 0).max(axis=1)
            out["foot_skate"][1:-1] = np.where(ok[1:-1], skate, np.nan)
    if frames >= 4:
        ok = _windowed(usable, range(-1, 3))
        third = (place[3:] - 3 * place[2:-1] + 3 * place[1:-2] - place[:-3]) * fps ** 3
        out["jerk"][1:-2] = np.where(ok[1:-2], lengths(third).mean(axis=1), np.nan)
    body = np.asarray(pose, np.float64)[:, 3:].reshape(frames, -1, 3)
    limits = np.radians([JOINT_LIMITS_DEG[name] for name in SMPL_JOINTS[1:1 + body.shape[1]]])
    angles = lengths(body) if body.size else np.zeros((frames, 0))
    out["joint_limits"] = np.where(usable, (angles > limits).sum(axis=1), np.nan)
    if usable.any():
        b = np.asarray(betas, np.float64)
        distance = np.linalg.norm(b - np.median(b[usable], axis=0), axis=1)
        centre = np.median(distance[usable])
        spread = 1.4826 * np.median(np.abs(distance[usable] - centre)) or 1e-9
        out["shape"] = np.where(usable, (distance - centre) / spread, np.nan)
    return {k: v.astype(np.float32) for k, v in out.items()}


_PERCENTILE = re.compile(r"p(\d{1,2}(\.\d+)?|100)")


def is_threshold(text: str) -> bool:
    """"" (off), a number >= 0, or a dataset percentile "p0".."p100"."""
    if text == "" or _PERCENTILE.fullmatch(text):
        return True
    try:
        return float(text) >= 0
    except ValueError:
        return False


@dataclass(frozen=True)
class Limits:
    """Thresholds on the scores, resolved to numbers: a frame beyond any is ``implausible``."""

    values: dict  # score name -> float, for the thresholds that are set
    given: dict  # score name -> the setting as written ("p99", "600")

    @classmethod
    def resolve(cls, settings: dict[str, str], samples) -> "Limits":
        """Settings {score: "" | "12.5" | "p99"}; ``samples()`` gives {score: all usable frames' values}
        and is asked only when a threshold is a percentile."""
        found, data = {}, None
        settings = {name: text for name, text in settings.items() if text != ""}
        for name, text in settings.items():
            if text.startswith("p"):
                data = data if data is not None else samples()
                values = data[name][np.isfinite(data[name])]
                found[name] = float(np.percentile(values, float(text[1:]))) if len(values) else np.inf
            else:
                found[name] = float(text)
        return cls(found, settings)

    def detail(self, scores: dict[str, np.ndarray], frame: int) -> str:
        """Which thresholds a frame is beyond, in words."""
        return "; ".join(f"{name} {scores[name][frame]:.4g} {UNITS[name]} beyond {limit:.4g}"
                         + (f" ({self.given[name]})" if self.given[name].startswith("p") else "")
                         for name, limit in self.values.items() if scores[name][frame] > limit)

    @staticmethod
    def settings(params: dict) -> dict[str, str]:
        """The thresholds among a filter stage's parameters: ``max_<score>``."""
        return {name: params.get(f"max_{name}", "") for name in SCORES}

    def beyond(self, scores: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """{score: (F,) bool} for the thresholds set: frames beyond each (NaN is never beyond)."""
        with np.errstate(invalid="ignore"):
            return {name: np.nan_to_num(scores[name], nan=-np.inf) > limit for name, limit in self.values.items()}

RATE_CHECK_LIMIT = 4.0  # robust z-scores (median and MAD of the log) beyond which a sequence is flagged


def motion(joints: np.ndarray, fps: float) -> tuple[float, float]:
    """The median joint speed (m/s) and acceleration (m/s²) of a sequence's joints (N, J, 3); NaN when too short."""
    joints = np.asarray(joints, np.float64)
    if len(joints) < 3:
        return float("nan"), float("nan")
    velocity = np.diff(joints, axis=0)
    velocity *= fps
    acceleration = np.diff(velocity, axis=0)
    acceleration *= fps
    return _median_norm(velocity), _median_norm(acceleration)


def _median_norm(vectors: np.ndarray) -> float:
    """The median length of (..., 3) vectors, over those that are known (NaN where none is)."""
    with np.errstate(invalid="ignore", over="ignore"):
        found = lengths(vectors)
    known = found[~np.isnan(found)]
    return float(np.median(known)) if len(known) else float("nan")


def rate_check(speeds: list[float], accelerations: list[float], limit: float = RATE_CHECK_LIMIT) -> list[str]:
    """Per sequence, "" or why its motion contradicts its rate: its figures against the dataset's median."""
    notes = [""] * len(speeds)
    for name, values, unit in (("speed", speeds, "m/s"), ("acceleration", accelerations, "m/s²")):
        logs = np.log(np.where(np.asarray(values, np.float64) > 0, values, np.nan))
        finite = logs[np.isfinite(logs)]
        if len(finite) < 5:
            continue  # too few sequences to know the dataset's spread
        median = float(np.median(finite))
        spread = 1.4826 * float(np.median(np.abs(finite - median))) or 1e-9
        for i, value in enumerate(logs):
            if np.isfinite(value) and abs(value - median) / spread > limit:
                text = (f"median joint {name} {values[i]:.3g} {unit}, {np.exp(value - median):.2g}x the dataset's "
                        f"{np.exp(median):.3g}")
                notes[i] = f"{notes[i]}; {text}" if notes[i] else text
    return notes


THRESHOLD = settings.Rule('"" (off), a number >= 0, or a dataset percentile such as p99', is_threshold)
settings.register({f"filter.max_{name}": THRESHOLD for name in SCORES})
