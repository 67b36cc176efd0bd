"""The canonical motion record every body-fit source is read into, and the conversions to it.

A ``MotionRecord`` is one person's body-model parameters over N frames of one recording: axis-angle
pose in the body model's own joint order (global orientation first), betas per frame, translation,
the frame ids it covers and the coordinate frame it is in. Where a source gives them, it also holds
BODY_25 joints and a weak-perspective camera in original-image pixels (VIBE's ``orig_cam``), so that
``camera.weak_perspective(record.joints, record.cam, W, H)`` projects it as the VIBE path does. A frame's
values may be non-finite (a fit that failed there): the readers keep them, and extract marks the frame
``bad_fit``, as it does for VIBE.

Coordinate frames (``FRAMES``):
  camera      x right, y down, z forward (OpenCV; the shards' frame): VIBE, PARE, PHALP, WHAM's camera output
  world-z-up  a gravity-aligned world with z up (AMASS)
  world-y-up  a gravity-aligned world with y up (WHAM's world output)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from fractions import Fraction

import numpy as np

from ..core.errors import PrepareError
from ..geometry.joints import NUM_BODY_25

FRAMES = ("camera", "world-z-up", "world-y-up")
GENDERS = ("neutral", "male", "female")
# Joints of each model's full pose (axis-angle values = 3 x joints): SMPL 24; SMPL-H 22 body + 2 x 15 hand;
# SMPL-X 22 body + jaw + 2 eyes + 2 x 15 hand.
MODEL_JOINTS = {"smpl": 24, "smplh": 52, "smplx": 55}
BODY_JOINTS = 22  # pelvis to wrists: the same joints, in the same order, in all three models


@dataclass
class MotionRecord:
    """One person's motion over N frames.

    pose: (N, 3 J) float32 axis-angle, J = MODEL_JOINTS[body_model], global orientation first.
    betas: (N, B) float32.  trans: (N, 3) float32 metres, or None where the source gives no translation.
    frame_ids: (N,) int64 frames of the source video (0-based decoded frames) or of the mocap sequence.
    fps: frames per second, a float or, where the exact rate is known, a ``fractions.Fraction``.
    frame: one of ``FRAMES``.  joints: (N, 25, 3) float32 BODY_25 metres in ``frame`` without ``trans``,
    or None.  cam: (N, 4) float32 weak-perspective (sx, sy, tx, ty) in original-image space, or None.
    track_id: the source's track (person) id, or None.  extra: further per-frame arrays a source gives
    (each reader lists its own), never needed to use the record.
    """

    body_model: str
    pose: np.ndarray
    betas: np.ndarray
    frame_ids: np.ndarray
    fps: float | Fraction
    frame: str
    trans: np.ndarray | None = None
    gender: str = "neutral"
    joints: np.ndarray | None = None
    cam: np.ndarray | None = None
    track_id: int | None = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self):
        n = len(self.frame_ids)
        if self.body_model not in MODEL_JOINTS:
            raise ValueError(f"body model {self.body_model!r} is not one of {', '.join(MODEL_JOINTS)}")
        if self.frame not in FRAMES:
            raise ValueError(f"frame {self.frame!r} is not one of {', '.join(FRAMES)}")
        if self.gender not in GENDERS:
            raise ValueError(f"gender {self.gender!r} is not one of {', '.join(GENDERS)}")
        expected = {"pose": (n, 3 * MODEL_JOINTS[self.body_model]), "trans": (n, 3), "joints": (n, NUM_BODY_25, 3),
                    "cam": (n, 4)}
        for name, shape in expected.items():
            value = getattr(self, name)
            if value is not None and value.shape != shape:
                raise ValueError(f"{name} has shape {value.shape}, expected {shape}")
        if self.betas.ndim != 2 or len(self.betas) != n:
            raise ValueError(f"betas has shape {self.betas.shape}, expected ({n}, B)")
        if not float(self.fps) > 0:
            raise ValueError(f"fps {self.fps} is not positive")

    def __len__(self) -> int:
        return len(self.frame_ids)

    @property
    def body_pose(self) -> np.ndarray:
        """(N, 66): the global orientation and the 21 body joints every model shares."""
        return self.pose[:, :3 * BODY_JOINTS]


def matrix_to_axis_angle(matrices: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> axis-angle (..., 3), float32 (angles in [0, pi]); NaN where a
    matrix holds values that are not finite."""
    from scipy.spatial.transform import Rotation  # imported when used: a quarter of a second off a command's start

    matrices = np.asarray(matrices, np.float64)
    flat = matrices.reshape(-1, 3, 3)
    finite = np.isfinite(flat).all(axis=(1, 2))
    out = np.full((len(flat), 3), np.nan)
    if finite.any():
        out[finite] = Rotation.from_matrix(flat[finite]).as_rotvec()
    return out.reshape(matrices.shape[:-2] + (3,)).astype(np.float32)


def axis_angle_to_matrix(axis_angle: np.ndarray) -> np.ndarray:
    """Axis-angle (..., 3) -> rotation matrices (..., 3, 3), float32."""
    from scipy.spatial.transform import Rotation

    axis_angle = np.asarray(axis_angle, np.float64)
    flat = Rotation.from_rotvec(axis_angle.reshape(-1, 3)).as_matrix()
    return flat.reshape(axis_angle.shape[:-1] + (3, 3)).astype(np.float32)


def rotation_error(matrices: np.ndarray) -> float:
    """How far (..., 3, 3) matrices are from rotations: the largest |R^T R - I| entry, or |det R - 1| (of the
    matrices whose values are all finite: the others are a frame's missing fit, not a wrong format)."""
    matrices = np.asarray(matrices, np.float64).reshape(-1, 3, 3)
    matrices = matrices[np.isfinite(matrices).all(axis=(1, 2))]
    if not len(matrices):
        return 0.0
    gram = np.einsum("nji,njk->nik", matrices, matrices) - np.eye(3)
    return float(max(np.abs(gram).max(), np.abs(np.linalg.det(matrices) - 1).max()))


def load_dict(path, max_bytes: int, of: str) -> dict:
    """A joblib or pickle file whose top level is a dict (of tracks, of frames), read through the
    restricted unpickler."""
    from . import pickles
    data = pickles.load(path, max_bytes)
    if not isinstance(data, dict):
        raise PrepareError(path, f"expected a dict of {of}, found {type(data).__name__}")
    return data


def entry(path, where: str, value, keys) -> dict:
    """One entry of such a dict: a dict holding ``keys`` (a key may be a tuple of names, any one will do)."""
    if not isinstance(value, dict):
        raise PrepareError(path, f"{where}a {type(value).__name__}, expected a dict")
    missing = [" or ".join(k) if isinstance(k, tuple) else k for k in keys
               if not any(name in value for name in (k if isinstance(k, tuple) else (k,)))]
    if missing:
        raise PrepareError(path, f"{where}lacks {', '.join(missing)}")
    return value


def key_text(key) -> str:
    """A track or frame key as messages show it: 3, 'frame_001.jpg' (numpy scalars as plain numbers)."""
    return repr(key.item() if isinstance(key, np.generic) else key)


def checked(path, where: str, name: str, value, shapes: tuple[tuple[int | None, ...], ...],
            dtype=np.float32, finite: bool = True) -> np.ndarray:
    """``value`` as a ``dtype`` array of one of ``shapes`` (None: any length), or a one-line PrepareError.

    ``where`` names the part of the file (``"track 3: "``, ``""``) the message points at. With ``finite``
    (ids, counts, rates: what the file's structure rests on) a value that is not finite is refused;
    without it (a frame's fit values) it is read as it is, and the frame's fit is unusable downstream.
    """
    try:
        array = np.asarray(value)
    except (ValueError, TypeError):
        array = np.asarray(None)  # ragged lists: no usable shape
    if not any(array.ndim == len(s) and all(e is None or e == d for e, d in zip(s, array.shape)) for s in shapes):
        wanted = " or ".join("(" + ", ".join("n" if e is None else str(e) for e in s) + ")" for s in shapes)
        raise PrepareError(path, f"{where}{name} has shape {array.shape}, expected {wanted}")
    if not (np.issubdtype(array.dtype, np.number) or array.dtype == bool):
        raise PrepareError(path, f"{where}{name} holds {array.dtype} values, expected numbers")
    if finite and not np.isfinite(array).all():
        raise PrepareError(path, f"{where}{name} holds {int((~np.isfinite(array)).sum())} non-finite values")
    if np.issubdtype(dtype, np.integer) and np.any(array != np.round(array)):
        raise PrepareError(path, f"{where}{name} holds values that are not whole numbers")
    return array.astype(dtype)


def from_vibe(track, fps: float | Fraction) -> MotionRecord:
    """The record of a ``fits.VibeTrack`` (SMPL, camera frame, weak perspective only: no translation)."""
    return MotionRecord(body_model="smpl", pose=track.pose, betas=track.betas, frame_ids=track.frame_ids, fps=fps,
                        frame="camera", joints=track.joints, cam=track.cam, track_id=track.track_id)


def subject(records: list[MotionRecord]) -> MotionRecord | None:
    """The subject: the record covering most frames (ties: the lowest track id)."""
    if not records:
        return None
    return max(records, key=lambda r: (len(np.unique(r.frame_ids)), -(r.track_id or 0)))
