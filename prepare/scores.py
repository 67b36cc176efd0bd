"""Motion scores of a sequence, and the rate check that compares them across a dataset.

A sequence whose joints move far faster or slower than the dataset's, at its stated frame rate, likely
has a wrong rate (a 30 fps video stored as 15, frames dropped or doubled). The check flags it with its
figures; a flag never drops data.
"""

from __future__ import annotations

import numpy as np

RATE_CHECK_LIMIT = 4.0  # robust z-scores (median and MAD of the log) beyond which a sequence is flagged


def motion(joints: np.ndarray, fps: float) -> tuple[float, float]:
    """The median joint speed (m/s) and acceleration (m/s²) of a sequence's joints (N, J, 3); NaN when too short."""
    joints = np.asarray(joints, np.float64)
    if len(joints) < 3:
        return float("nan"), float("nan")
    velocity = np.diff(joints, axis=0) * fps
    acceleration = np.diff(velocity, axis=0) * fps
    with np.errstate(invalid="ignore"):
        return (float(np.nanmedian(np.linalg.norm(velocity, axis=-1))),
                float(np.nanmedian(np.linalg.norm(acceleration, axis=-1))))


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
