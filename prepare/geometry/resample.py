"""Resampling a kept run of frames to another frame rate, exactly in time.

The run's source frame i is at time i / source (from the run's first frame), and its resampled frame k
at k / target, for every k whose time lies within the run (never past its last frame: nothing is
extrapolated). Rotations are interpolated by SLERP (scipy's ``Slerp``'s arithmetic) per joint, everything
else linearly. Rates are rationals (30000/1001), so 30 -> 60 -> 30 lands on the original frames.
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np


def positions(frames: int, source: Fraction, target: Fraction) -> np.ndarray:
    """(K,) where each resampled frame lies in the run, in source frames from its first (K >= 1 for a run of
    at least one frame)."""
    count = math.floor((frames - 1) * Fraction(target) / Fraction(source)) + 1 if frames else 0
    step = Fraction(source) / Fraction(target)
    return np.arange(count) * step.numerator / step.denominator


def linear(values: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Values (N, ...) interpolated linearly at positions ``at`` in [0, N - 1]."""
    values = np.asarray(values)
    if len(values) == 1:
        return np.repeat(values, len(at), axis=0)
    left = np.clip(np.floor(at).astype(np.int64), 0, len(values) - 2)
    weight = (at - left).reshape(-1, *([1] * (values.ndim - 1)))
    mixed = (1 - weight) * values[left].astype(np.float64) + weight * values[left + 1].astype(np.float64)
    return mixed.astype(values.dtype)


def rotations(pose: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Axis-angle poses (N, 3J) interpolated by SLERP, joint by joint, at positions ``at`` in [0, N - 1].

    scipy's ``Slerp`` takes one joint's rotations at a time; this is its arithmetic (each key frame's arc to
    the next, turned through by the fraction of the way) on every joint at once: the same values to the bit,
    at a third of the time of a ``Slerp`` per joint.
    """
    from scipy.spatial.transform import Rotation  # imported when used: it is slow to import

    pose = np.asarray(pose)
    if len(pose) <= 1:
        return np.repeat(pose, len(at), axis=0)
    at = np.asarray(at, np.float64)
    keys = Rotation.from_rotvec(pose.reshape(len(pose), -1, 3).astype(np.float64))  # (N, J)
    starts = keys[:-1]
    arcs = (starts.inv() * keys[1:]).as_rotvec()  # (N - 1, J, 3): each key's turn to the next
    ind = np.searchsorted(np.arange(len(pose)), at) - 1  # the key before each position (frame k: k - 1's arc, whole)
    ind[at == 0] = 0
    if len(at) and (ind.min() < 0 or ind.max() > len(pose) - 2):
        raise ValueError(f"resampling positions must lie within [0, {len(pose) - 1}]")
    alpha = at - ind  # the keys are a frame apart: Slerp's (t - t_i) / (t_i+1 - t_i), to the bit
    out = (starts[ind] * Rotation.from_rotvec(arcs[ind] * alpha[:, None, None])).as_rotvec()
    return out.reshape(len(at), -1).astype(pose.dtype)
