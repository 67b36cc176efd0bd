"""PHALP / 4D-Humans ``track.py`` output: one joblib file per video, keyed by frame, people per frame.

``{frame_name: {"time": t, "tid": [...], "tracked_time": [...], "smpl": [...], "camera": [...],
"camera_bbox": [...], "center": [...], "scale": [...], "size": [...], "3d_joints": [...], ...}}``: every
per-person entry is a list with one item per tracked person, in the order of ``tid``. ``time`` is the
frame's 0-based position in the tracked frame list. ``smpl`` holds ``global_orient`` (1, 3, 3),
``body_pose`` (23, 3, 3) rotation matrices and ``betas`` (10,), in the camera's orientation (x right,
y down). ``camera_bbox`` is the network's weak-perspective camera (s, tx, ty) for the square crop
around ``center`` (original-image pixels) whose side is ``scale`` × max(W, H) pixels: PHALP stores
``scale`` as one float, the padded box's longer side over the image's longer side (its deep_sort
``Detection`` overwrites it before the track history keeps it). ``camera`` is the same body's translation
(tx, ty, tz) in a virtual pinhole camera of focal length 5000 px on the padded square image resized to
256 px; ``2d_joints`` its projection, normalised by the padded square's side. ``size`` is [height, width]
of the image. ``3d_joints`` (45, 3) begin with BODY_25.

Fit values that are not finite, and a crop camera whose scale is not positive, are kept as read: the
frame's fit is unusable (extract marks it ``bad_fit``). A person whose ``tracked_time`` is not 0 was not
detected in that frame: its entries repeat the track's last detection, so they are skipped.
docs/formats.md gives the sources.
"""

from __future__ import annotations

import os
from fractions import Fraction

import numpy as np

from ..core.errors import PrepareError
from ..geometry.joints import NUM_BODY_25
from . import pickles
from .record import MotionRecord, checked, entry, key_text, load_dict, matrix_to_axis_angle, rotation_error

FRAME_KEYS = ("time", "tid", "tracked_time", "smpl", "camera", "camera_bbox", "center", "scale", "size", "3d_joints")
PERSON_KEYS = FRAME_KEYS[1:]
SMPL_KEYS = ("global_orient", "body_pose", "betas")
ROTATION_TOLERANCE = 1e-3


def orig_cam(camera_bbox: np.ndarray, center: np.ndarray, crop: np.ndarray, width, height) -> np.ndarray:
    """(n, 4) weak-perspective (sx, sy, tx, ty) in original-image space from PHALP's crop camera.

    camera_bbox (n, 3) = (s, tx, ty) for a square crop of side ``crop`` (n,) pixels centred on ``center``
    (n, 2): u = cx + crop/2 s (X + tx). ``width``, ``height``: (n,) or scalars, the image's size.
    ``crop_side`` gives ``crop`` from PHALP's stored ``scale``.
    """
    s, tx, ty = camera_bbox[:, 0], camera_bbox[:, 1], camera_bbox[:, 2]
    sx, sy = s * crop / width, s * crop / height
    return np.stack([sx, sy, tx + (center[:, 0] - width / 2) / (sx * width / 2),
                     ty + (center[:, 1] - height / 2) / (sy * height / 2)], axis=1)


def crop_side(scale, width, height):
    """The crop's side in pixels from PHALP's normalised ``scale``: scale × max(W, H)."""
    return scale * np.maximum(width, height)


def read(path: str | os.PathLike, fps: float | Fraction, max_bytes: int = pickles.MAX_BYTES) -> list[MotionRecord]:
    """One record per track of a ``track.py`` result, its frames in time order (``fps``: the video's rate)."""
    tracks: dict[int, dict[int, dict]] = {}
    for name, frame in load_dict(path, max_bytes, "frames").items():
        where = f"frame {key_text(name)}: "
        entry(path, where, frame, FRAME_KEYS)
        people = len(frame["tid"])
        uneven = [k for k in PERSON_KEYS if not isinstance(frame[k], (list, tuple)) or len(frame[k]) != people]
        if uneven:
            raise PrepareError(path, f"{where}{', '.join(uneven)} must be lists of {people} entries, one per tid")
        time = int(checked(path, where, "time", frame["time"], ((),), np.int64))
        for i in range(people):
            if checked(path, where, "tracked_time", frame["tracked_time"][i], ((),), np.int64) != 0:
                continue  # not detected in this frame: the track's last detection, repeated
            track_id = int(checked(path, where, "tid", frame["tid"][i], ((),), np.int64))
            person = _person(path, f"{where}track {track_id}: ", frame, i)
            if time in tracks.setdefault(track_id, {}):
                raise PrepareError(path, f"{where}track {track_id} appears twice at time {time}")
            tracks[track_id][time] = person
    return [_record(track_id, people, fps) for track_id, people in sorted(tracks.items())]


def _person(path, where: str, frame: dict, i: int) -> dict[str, np.ndarray]:
    smpl = frame["smpl"][i]
    if not isinstance(smpl, dict):
        raise PrepareError(path, f"{where}smpl is a {type(smpl).__name__}, expected a dict")
    missing = [k for k in SMPL_KEYS if k not in smpl]
    if missing:
        raise PrepareError(path, f"{where}smpl lacks {', '.join(missing)}")
    orient = checked(path, where, "smpl global_orient", smpl["global_orient"], ((1, 3, 3), (3, 3)), finite=False)
    body = checked(path, where, "smpl body_pose", smpl["body_pose"], ((23, 3, 3),), finite=False)
    for name, matrices in (("global_orient", orient), ("body_pose", body)):
        if rotation_error(matrices) > ROTATION_TOLERANCE:
            raise PrepareError(path, f"{where}smpl {name} holds matrices that are not rotations")
    camera_bbox = checked(path, where, "camera_bbox", frame["camera_bbox"][i], ((3,),), np.float64, finite=False)
    joints = checked(path, where, "3d_joints", frame["3d_joints"][i], ((None, 3),), finite=False)
    if len(joints) < NUM_BODY_25:
        raise PrepareError(path, f"{where}3d_joints has {len(joints)} joints, expected 45 (BODY_25 first)")
    height, width = checked(path, where, "size", frame["size"][i], ((2,),), np.float64)
    if not (height > 0 and width > 0):
        raise PrepareError(path, f"{where}size {[height, width]} is not a positive [height, width]")
    return {
        "rotations": np.concatenate([orient.reshape(1, 3, 3), body]),
        "betas": checked(path, where, "smpl betas", smpl["betas"], ((10,),), finite=False),
        "camera": checked(path, where, "camera", frame["camera"][i], ((3,),), finite=False),
        "camera_bbox": camera_bbox,
        "center": checked(path, where, "center", frame["center"][i], ((2,),), np.float64, finite=False),
        "scale": checked(path, where, "scale", frame["scale"][i], ((),), np.float64, finite=False),
        "size": np.array([width, height]),
        "joints": joints[:NUM_BODY_25],
    }


def _record(track_id: int, people: dict[int, dict], fps) -> MotionRecord:
    times = sorted(people)
    rows = {k: np.stack([people[t][k] for t in times]) for k in people[times[0]]}
    width, height = rows["size"][:, 0], rows["size"][:, 1]
    cam = orig_cam(rows["camera_bbox"], rows["center"], crop_side(rows["scale"], width, height), width, height)
    return MotionRecord(
        body_model="smpl", pose=matrix_to_axis_angle(rows["rotations"]).reshape(len(times), -1),
        betas=rows["betas"], trans=rows["camera"], frame_ids=np.array(times, np.int64), fps=fps, frame="camera",
        joints=rows["joints"], cam=cam.astype(np.float32), track_id=track_id)
