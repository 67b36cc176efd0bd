"""PROX recordings: frame names with time stamps, calibration, cam2world and our action labels.

Frame names: ``s001_frame_00001__00.00.00.029`` (1-based frame number, elapsed time HH.MM.SS.mmm).
Recording names: ``<Scene>_<subject>_<seq>``. ``calibration/Color.json`` holds ``f``, ``c``, ``k``
(OpenCV distortion k1 k2 p1 p2 k3) and ``camera_mtx``. Colour frames are mirrored relative to the
fits: PROXD bodies project into the flipped image.
"""

from __future__ import annotations

import csv
import json
import os
import re
from dataclasses import dataclass

import cv2
import numpy as np

from ..core.errors import PrepareError
from . import read_json
from .charades import Action
from .video import VideoInfo

_FRAME = re.compile(r"^s(\d+)_frame_(\d+)__(\d+)\.(\d+)\.(\d+)\.(\d+)$")
_RECORDING = re.compile(r"^(.+)_(\d+)_(\d+)$")
NOMINAL_FPS = 30.0


@dataclass(frozen=True)
class FrameName:
    stem: str
    sensor: int
    number: int  # 1-based
    time: float  # seconds since the recording started


def parse_frame_name(stem: str) -> FrameName:
    match = _FRAME.match(stem)
    if not match:
        raise PrepareError(None, f"{stem!r} is not a PROX frame name (s001_frame_00001__00.00.00.029)")
    sensor, number, h, m, s, ms = match.groups()
    return FrameName(stem, int(sensor), int(number), int(h) * 3600 + int(m) * 60 + int(s) + int(ms) / 10 ** len(ms))


def format_frame_name(number: int, time: float, sensor: int = 1) -> str:
    ms = int(round(time * 1000))
    h, rest = divmod(ms, 3_600_000)
    m, rest = divmod(rest, 60_000)
    s, ms = divmod(rest, 1000)
    return f"s{sensor:03d}_frame_{number:05d}__{h:02d}.{m:02d}.{s:02d}.{ms:03d}"


def parse_recording_name(name: str) -> tuple[str, str, str]:
    """``N3OpenArea_00157_01`` -> (scene, subject, sequence)."""
    match = _RECORDING.match(name)
    if not match:
        raise PrepareError(None, f"{name!r} is not a PROX recording name (<Scene>_<subject>_<seq>)")
    return match[1], match[2], match[3]


def list_frames(color_dir: str | os.PathLike) -> list[FrameName]:
    """The colour frames of a recording, sorted by frame number (not by string)."""
    frames = []
    for name in os.listdir(color_dir):
        stem, ext = os.path.splitext(name)
        if ext.lower() in (".jpg", ".jpeg", ".png"):
            frames.append(parse_frame_name(stem))
    return sorted(frames, key=lambda f: f.number)


def probe(color_dir: str | os.PathLike) -> VideoInfo:
    """A recording's rate (from the time stamps), frame count and image size."""
    frames = list_frames(color_dir) if os.path.isdir(color_dir) else []
    if not frames:
        raise PrepareError(color_dir, "no colour frames")
    span = frames[-1].time - frames[0].time
    fps = (len(frames) - 1) / span if len(frames) > 1 and span > 0 else NOMINAL_FPS
    first = os.path.join(color_dir, f"{frames[0].stem}.jpg")
    image = cv2.imread(first)
    if image is None:
        raise PrepareError(first, "unreadable colour frame")
    return VideoInfo(fps, len(frames), image.shape[1], image.shape[0])


@dataclass
class Calibration:
    """Pinhole intrinsics of the colour camera: camera_matrix (3, 3), dist (5,) OpenCV order."""

    camera_matrix: np.ndarray
    dist: np.ndarray

    @property
    def focal(self) -> float:
        return float((self.camera_matrix[0, 0] + self.camera_matrix[1, 1]) / 2)


def read_calibration(path: str | os.PathLike) -> Calibration:
    data = read_json(path)
    try:
        f = np.asarray(data["f"], float)
        c = np.asarray(data["c"], float)
        k = np.asarray(data.get("k", [0] * 5), float)
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise PrepareError(path, f"calibration lacks {exc}" if isinstance(exc, KeyError)
                           else f"not a calibration ({type(exc).__name__}: {exc})") from None
    if f.shape != (2,) or c.shape != (2,) or k.size not in (4, 5, 8):
        raise PrepareError(path, "expected f [fx, fy], c [cx, cy] and k with 5 distortion coefficients")
    if not (np.isfinite(f).all() and np.isfinite(c).all() and np.isfinite(k).all()) or (f <= 0).any():
        raise PrepareError(path, "the calibration holds values that are not finite, or a focal length <= 0")
    matrix = np.array([[f[0], 0, c[0]], [0, f[1], c[1]], [0, 0, 1]])
    return Calibration(matrix, np.pad(k, (0, max(0, 5 - k.size)))[: max(5, k.size)])


def write_calibration(path: str | os.PathLike, calibration: Calibration) -> None:
    m = calibration.camera_matrix
    data = {"c": [m[0, 2], m[1, 2]], "f": [m[0, 0], m[1, 1]], "k": list(map(float, calibration.dist)),
            "camera_mtx": m.tolist(), "view_mtx": np.eye(3, 4).tolist(), "R": [0.0] * 3, "T": [0.0] * 3}
    with open(path, "w", encoding="utf-8") as f:
        json.dump(data, f, indent=2)


def read_cam2world(path: str | os.PathLike) -> np.ndarray:
    try:
        matrix = np.asarray(read_json(path), float)
    except (TypeError, ValueError) as exc:
        raise PrepareError(path, f"expected a 4x4 matrix of numbers ({exc})") from None
    if matrix.shape != (4, 4):
        raise PrepareError(path, f"expected a 4x4 matrix, found shape {matrix.shape}")
    return matrix


def read_actions(path: str | os.PathLike) -> dict[str, list[Action]]:
    """Read ``actions.csv`` (recording,label,start,end; seconds from the first frame)."""
    actions: dict[str, list[Action]] = {}
    try:
        with open(path, newline="", encoding="utf-8") as f:
            for number, row in enumerate(csv.DictReader(f), 2):
                try:
                    action = Action(row["label"], float(row["start"]), float(row["end"]))
                except (KeyError, TypeError, ValueError):
                    raise PrepareError(path, f"line {number}: expected recording,label,start,end") from None
                actions.setdefault(row["recording"], []).append(action)
    except FileNotFoundError:
        raise PrepareError(path, "file not found") from None
    return actions
