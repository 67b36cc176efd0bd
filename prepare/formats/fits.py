"""SMPL-family fits: VIBE-style per-video pickles and PROXD per-frame SMPL-X pickles.

VIBE (``vibe_output.pkl``, joblib): ``{track_id: {pose (n, 72), betas (n, 10), joints3d (n, 49, 3),
orig_cam (n, 4), frame_ids (n,), bboxes (n, 4), ...}}``. Joints are metres in the camera's
orientation (x right, y down), root-relative; ``orig_cam`` is the weak-perspective camera
(sx, sy, tx, ty) in original-image space; the first 25 of the 49 joints are BODY_25.

PROXD (``results/<frame>/000.pkl``): one SMPL-X fit per frame, arrays of shape (1, k).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from ..core.errors import PrepareError
from ..geometry.joints import BODY_POSE_SIZE, NUM_BODY_25, POSE_SIZE
from . import pickles

VIBE_KEYS = ("pose", "betas", "joints3d", "orig_cam", "frame_ids")
PROXD_KEYS = ("global_orient", "body_pose", "transl", "betas")
PROXD_OPTIONAL = {"left_hand_pose": 12, "right_hand_pose": 12, "jaw_pose": 3, "leye_pose": 3, "reye_pose": 3,
                  "expression": 10}
PROXD_SIZES = {"global_orient": 3, "body_pose": BODY_POSE_SIZE["smplx"], "transl": 3, "betas": 10, **PROXD_OPTIONAL}


@dataclass
class VibeTrack:
    """One track of a VIBE-style fit (n = frames the track covers).

    frame_ids: (n,) int64, 0-based video frames.  pose: (n, 72) axis-angle, SMPL order.
    betas: (n, 10).  joints: (n, 25, 3) BODY_25 metres, camera orientation, root-relative.
    cam: (n, 4) weak-perspective (sx, sy, tx, ty) in original-image space.
    """

    track_id: int
    frame_ids: np.ndarray
    pose: np.ndarray
    betas: np.ndarray
    joints: np.ndarray
    cam: np.ndarray


def read_vibe(path: str | os.PathLike, max_bytes: int = pickles.MAX_BYTES) -> list[VibeTrack]:
    """Read every track of a VIBE-style ``vibe_output.pkl``, checking keys and shapes."""
    data = pickles.load(path, max_bytes)
    if not isinstance(data, dict):
        raise PrepareError(path, f"expected a dict of tracks, found {type(data).__name__}")
    tracks = []
    for track_id, track in data.items():
        if isinstance(track_id, bool) or not isinstance(track_id, (int, np.integer)):
            raise PrepareError(path, f"track id {str(track_id)[:40]!r} is a {type(track_id).__name__}, expected an integer")
        if not isinstance(track, dict):
            raise PrepareError(path, f"track {track_id!r} is a {type(track).__name__}, expected a dict")
        missing = [k for k in VIBE_KEYS if k not in track]
        if missing:
            raise PrepareError(path, f"track {track_id!r} lacks {', '.join(missing)}")
        arrays = {k: np.asarray(track[k]) for k in VIBE_KEYS}
        for key, values in arrays.items():
            if values.dtype.kind not in "iuf":
                raise PrepareError(path, f"track {track_id!r}: {key} holds {values.dtype.name} values, expected numbers")
        ids = arrays["frame_ids"]
        if ids.ndim != 1 or not np.array_equal(ids, np.round(ids)):  # whole numbers, even when stored as floats
            raise PrepareError(path, f"track {track_id!r}: frame_ids has shape {ids.shape}, expected (n,) whole numbers")
        n = len(arrays["frame_ids"])
        expected = {"pose": (n, POSE_SIZE["smpl"]), "betas": (n, 10), "orig_cam": (n, 4)}
        for key, shape in expected.items():
            if arrays[key].shape != shape:
                raise PrepareError(path, f"track {track_id!r}: {key} has shape {arrays[key].shape}, expected {shape}")
        joints = arrays["joints3d"]
        if joints.ndim != 3 or joints.shape[0] != n or joints.shape[1] < NUM_BODY_25 or joints.shape[2] != 3:
            raise PrepareError(path, f"track {track_id!r}: joints3d has shape {joints.shape}, expected ({n}, 49, 3)")
        tracks.append(VibeTrack(
            track_id=int(track_id), frame_ids=arrays["frame_ids"].astype(np.int64),
            pose=_float32(arrays["pose"]), betas=_float32(arrays["betas"]),
            joints=_float32(joints[:, :NUM_BODY_25]), cam=_float32(arrays["orig_cam"])))
    return tracks


def _float32(values: np.ndarray) -> np.ndarray:
    """``values`` as float32, without a warning: a value past float32's range becomes infinite, which makes
    its frame's fit unusable (``bad_fit``), as a NaN does."""
    with np.errstate(over="ignore"):
        return values.astype(np.float32)


def read_proxd(path: str | os.PathLike, max_bytes: int = pickles.MAX_BYTES) -> dict[str, np.ndarray]:
    """Read one PROXD frame fit into flat float32 vectors keyed like smplx's SMPL-X inputs."""
    data = pickles.load(path, max_bytes)
    if not isinstance(data, dict):
        raise PrepareError(path, f"expected a dict, found {type(data).__name__}")
    if "betas" not in data and "beta" in data:  # some qualitative files
        data["betas"] = data["beta"]
    missing = [k for k in PROXD_KEYS if k not in data]
    if missing:
        raise PrepareError(path, f"lacks {', '.join(missing)}")
    out = {}
    for key, size in PROXD_SIZES.items():
        if key not in data:
            out[key] = np.zeros(size, np.float32)
            continue
        value = np.asarray(data[key], np.float32).ravel()
        if value.size < size:
            raise PrepareError(path, f"{key} has {value.size} values, expected {size}")
        out[key] = value[:size]
    return out
