"""WHAM demo output (``wham_output.pkl``, joblib): one dict per track, camera and world frames.

``{track_id: {pose (n, 72), trans (n, 3), pose_world (n, 72), trans_world (n, 3), betas (n, 10),
verts (n, 6890, 3), frame_ids (n,)}}`` (a ``collections.defaultdict`` of dicts). ``pose`` and ``trans``
are SMPL axis-angle and the smplx ``transl`` in the camera frame (x right, y down, z forward) of the
pinhole camera WHAM assumes (``intrinsics``). ``pose_world`` differs in its global orientation, in a
gravity-aligned world with y up; ``trans_world`` places WHAM's hip centre there (not the smplx
``transl``: turning it into one needs the body model). The record is the camera-frame motion, which is
what the 2D check projects; the world-frame arrays ride along in ``extra``. Fit values that are not finite
are kept (extract marks those frames ``bad_fit``). docs/formats.md gives the sources.
"""

from __future__ import annotations

import os
from fractions import Fraction

import numpy as np

from . import pickles
from .record import MotionRecord, checked, entry, key_text, load_dict

KEYS = ("pose", "trans", "betas", "frame_ids")
WORLD_KEYS = ("pose_world", "trans_world")  # kept in ``extra`` when present


def intrinsics(width: float, height: float) -> np.ndarray:
    """The 3x3 camera matrix WHAM's demo assumes: focal length = the image diagonal, centre principal point."""
    focal = (width * width + height * height) ** 0.5
    return np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1]])


def read(path: str | os.PathLike, fps: float | Fraction, max_bytes: int = pickles.MAX_BYTES) -> list[MotionRecord]:
    """One record per track, in the camera frame (``fps``: the video's rate)."""
    return [_track(path, track_id, track, fps) for track_id, track in load_dict(path, max_bytes, "tracks").items()]


def _track(path, track_id, track, fps) -> MotionRecord:
    where = f"track {key_text(track_id)}: "
    entry(path, where, track, KEYS)
    frame_ids = checked(path, where, "frame_ids", track["frame_ids"], ((None,),), np.int64)
    n = len(frame_ids)
    shapes = {"pose": (n, 72), "trans": (n, 3), "betas": (n, 10), "pose_world": (n, 72), "trans_world": (n, 3)}
    arrays = {k: checked(path, where, k, track[k], (shapes[k],), finite=False) for k in KEYS[:3] + WORLD_KEYS
              if k in track}
    return MotionRecord(
        body_model="smpl", pose=arrays["pose"], betas=arrays["betas"], trans=arrays["trans"], frame_ids=frame_ids,
        fps=fps, frame="camera", track_id=int(checked(path, "", "track id", track_id, ((),), np.int64)),
        extra={k: arrays[k] for k in WORLD_KEYS if k in arrays})
