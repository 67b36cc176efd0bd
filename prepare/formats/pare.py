"""PARE demo output (``pare_output.pkl``, joblib): one dict per track, VIBE's layout.

``{track_id: {pose, betas (n, 10), orig_cam (n, 4), joints3d (n, 49, 3), frame_ids (n,), pred_cam (n, 3),
verts (n, 6890, 3), smpl_joints2d (n, 49, 2), joints2d, bboxes (n, 4)}}``. The README gives ``pose`` as
(n, 72) axis-angle; the video demo stores the network's ``pred_pose`` there, (n, 24, 3, 3) rotation
matrices. Both are read, and a track keyed ``pred_pose`` (``pred_shape`` for betas) as well. Camera
frame (x right, y down), weak perspective only: no translation. The first 25 of the 49 joints are
BODY_25. Fit values that are not finite are kept (extract marks those frames ``bad_fit``). docs/formats.md
gives the sources.
"""

from __future__ import annotations

import os
from fractions import Fraction

import numpy as np

from ..core.errors import PrepareError
from ..geometry.joints import NUM_BODY_25
from . import pickles
from .record import MotionRecord, checked, entry, key_text, load_dict, matrix_to_axis_angle, rotation_error

ALIASES = {"pose": ("pose", "pred_pose"), "betas": ("betas", "pred_shape"), "orig_cam": ("orig_cam",),
           "joints3d": ("joints3d",), "frame_ids": ("frame_ids",)}
ROTATION_TOLERANCE = 1e-3


def read(path: str | os.PathLike, fps: float | Fraction, max_bytes: int = pickles.MAX_BYTES) -> list[MotionRecord]:
    """One record per track (``fps``: the video's rate)."""
    return [_track(path, track_id, track, fps) for track_id, track in load_dict(path, max_bytes, "tracks").items()]


def _track(path, track_id, track, fps) -> MotionRecord:
    where = f"track {key_text(track_id)}: "
    entry(path, where, track, ALIASES.values())
    found = {key: next(name for name in names if name in track) for key, names in ALIASES.items()}
    frame_ids = checked(path, where, "frame_ids", track["frame_ids"], ((None,),), np.int64)
    n = len(frame_ids)
    pose = checked(path, where, found["pose"], track[found["pose"]], ((n, 72), (n, 24, 3, 3)), finite=False)
    if pose.ndim == 4:
        if rotation_error(pose) > ROTATION_TOLERANCE:
            raise PrepareError(path, f"{where}{found['pose']} holds matrices that are not rotations")
        pose = matrix_to_axis_angle(pose).reshape(n, 72)
    joints = checked(path, where, "joints3d", track["joints3d"], ((n, None, 3),), finite=False)
    if joints.shape[1] < NUM_BODY_25:
        raise PrepareError(path, f"{where}joints3d has {joints.shape[1]} joints, expected 49 (BODY_25 first)")
    return MotionRecord(
        body_model="smpl", pose=pose, betas=checked(path, where, found["betas"], track[found["betas"]], ((n, 10),), finite=False),
        frame_ids=frame_ids, fps=fps, frame="camera", joints=joints[:, :NUM_BODY_25],
        cam=checked(path, where, "orig_cam", track["orig_cam"], ((n, 4),), finite=False),
        track_id=int(checked(path, "", "track id", track_id, ((),), np.int64)))
