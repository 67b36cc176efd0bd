"""One adapter per layout kind (``layout.KINDS``): a video's inputs, read with the readers beside it, as one
``Inputs`` record: its OpenPose keypoints (none for mocap) and its body fit frame by frame (``Fitted``),
with the fit's BODY_25 joints projected into the image the way its source projects them.

- ``charades``: Charades-layout videos, their fits in the layout's ``fits_format``: weak perspective (VIBE,
  PHALP, PARE: the record's joints and camera) or camera-frame SMPL (WHAM: joints through the SMPL model,
  projected with WHAM's pinhole camera).
- ``prox``: PROX recordings, PROXD's SMPL-X fits through the model, the recording's calibrated camera.
- ``amass``: AMASS sequences (no video, no keypoints), turned into the camera frame.

Matching the keypoints to the fit and judging each frame is the extract stage's (``pipeline/extract.py``).
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from ..core.errors import PrepareError
from ..geometry import camera
from ..geometry.joints import NUM_BODY_25, POSE_SIZE
from . import amass as amass_files, fits, openpose, pare, phalp, prox as prox_files, record, wham

HEAD = [0, 15, 16, 17, 18]  # nose, eyes, ears: where the pinhole scale is taken


@dataclass(frozen=True)
class Fitted:
    """A video's body fit frame by frame, as an adapter hands it to the stage: SMPL-family parameters, BODY_25
    joints in the camera frame, their projection into the image and its pixels per metre; per frame whether
    a fit is there (``has_fit``) and sound (``usable``), and why not (``why``); how it was projected."""

    pose: np.ndarray
    betas: np.ndarray
    transl: np.ndarray
    joints: np.ndarray
    projected: np.ndarray
    pixels_per_metre: np.ndarray
    has_fit: np.ndarray
    usable: np.ndarray
    why: np.ndarray
    body_model: str
    projection: dict
    camera: np.ndarray | None = None  # weak perspective: (F, 4) sx, sy, tx, ty

    def datasets(self) -> dict[str, np.ndarray]:
        """The fit's datasets of the extract file."""
        found = {"pose": self.pose, "betas": self.betas, "joints": self.joints, "transl": self.transl}
        return found if self.camera is None else {**found, "camera": self.camera}


@dataclass(frozen=True)
class Inputs:
    """What an adapter hands the extract stage for one video: its keypoints (None: mocap, nothing to match),
    its fit, and the problems of its input files (each naming the file)."""

    people: openpose.VideoKeypoints | None
    fitted: Fitted
    problems: list[str]


def _finite(*arrays: np.ndarray) -> np.ndarray:
    return np.logical_and.reduce([np.isfinite(a.reshape(len(a), -1)).all(axis=1) for a in arrays])


def placeable(cam: np.ndarray, width: int, height: int, depth: tuple[float, float]) -> np.ndarray:
    """(F,) whether weak cameras (F, 4) place the body at a plausible depth, within ``depth`` (min, max
    metres): a degenerate camera (a scale near 0, negative, huge or not a number) does not."""
    placed = camera.weak_depth(cam, width, height)
    return (placed >= depth[0]) & (placed <= depth[1])


def _bytes(megabytes: float) -> int:
    return int(megabytes * (1 << 20))


def _fit_why(has_fit: np.ndarray, missing, checks: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Usable fit frames (F,) and why each other frame has no usable fit: ``missing`` (text, or (F,) texts)
    where there is no fit, else the failed ``checks`` ({what is wrong: (F,) bool, True where sound})."""
    sound = np.logical_and.reduce(list(checks.values())) if checks else np.ones(len(has_fit), bool)
    why = np.full(len(has_fit), "", object)
    why[~has_fit] = missing if isinstance(missing, str) else missing[~has_fit]
    for f in np.flatnonzero(has_fit & ~sound):
        why[f] = "bad fit: " + ", ".join(what for what, ok in checks.items() if not ok[f])
    return has_fit & sound, why


def _vibe(path: Path, fps: float, max_bytes: int) -> list[record.MotionRecord]:
    return [record.from_vibe(track, fps) for track in fits.read_vibe(path, max_bytes)]


FIT_READERS = {"vibe": _vibe, "phalp": phalp.read, "pare": pare.read, "wham": wham.read}  # layout fits_format


def _subject(fit_path: Path, fits_format: str, fps: float, max_bytes: int) -> record.MotionRecord | None:
    """The subject's record in a fit file of ``fits_format`` (the person covering most frames), or None."""
    return record.subject(FIT_READERS[fits_format](fit_path, fps, max_bytes))


def charades(raw: Path, row: dict, params: dict, layout: dict, model: Callable) -> Inputs:
    """A Charades-layout video, its fits in the layout's ``fits_format`` (``model(kind)``: the body model,
    loaded when a fit needs it)."""
    fits_format = layout.get("fits_format", "vibe")
    frames, width, height = int(row["frames"]), int(row["width"]), int(row["height"])
    kp_dir, fit_path = raw / row["keypoints"], raw / row["fits"]
    people = (openpose.read_video(kp_dir, frames, params["max_people"], _bytes(params["max_keypoint_file_mb"]))
              if kp_dir.is_dir()
              else openpose.VideoKeypoints.empty(frames))
    people = openpose.to_pixels(people, width, height, params["match_min_confidence"], kp_dir)
    joints = np.full((frames, NUM_BODY_25, 3), np.nan, np.float32)
    cam = np.full((frames, 4), np.nan, np.float32)
    pose = np.zeros((frames, POSE_SIZE["smpl"]), np.float32)
    betas = np.zeros((frames, 10), np.float32)
    transl = np.zeros((frames, 3), np.float32)
    has_fit = np.zeros(frames, bool)
    problems = [*people.problems.values(), *people.unread]
    missing = f"no fit file {row['fits']}"
    subject = None
    if fit_path.exists():
        subject = _subject(fit_path, fits_format, float(row["fps"]), _bytes(params["max_fit_mb"]))
        missing = f"{row['fits']} holds no track" if subject is None else "the fit's subject track misses this frame"
    if subject is not None:
        inside = (subject.frame_ids >= 0) & (subject.frame_ids < frames)
        if not inside.all():
            problems.append(f"{fit_path}: {int((~inside).sum())} fitted frames lie outside the video; ignored")
        ids = subject.frame_ids[inside]
        pose[ids], betas[ids] = subject.pose[inside], subject.betas[inside]
        if fits_format == "wham":
            transl[ids] = subject.trans[inside]
        else:  # weak perspective: shard places the body from the cameras (PHALP's translation is for its own camera)
            joints[ids], cam[ids] = subject.joints[inside], subject.cam[inside]
        has_fit[ids] = True
    if fits_format == "wham":
        fitted = _pinhole_smpl(functools.partial(model, "smpl"), {"pose": pose, "betas": betas, "transl": transl},
                               has_fit, missing, (width, height))
        return Inputs(people, fitted, problems)
    near, far = params["min_depth_m"], params["max_depth_m"]
    usable, fit_why = _fit_why(has_fit, missing, {
        "joints not finite": _finite(joints), "camera not finite": _finite(cam), "pose not finite": _finite(pose),
        "betas not finite": _finite(betas), "camera scale not positive": np.nan_to_num(cam[:, 0]) > 0,
        f"camera places the body outside {near:g}-{far:g} m (extract.min_depth_m, max_depth_m)":
            placeable(cam, width, height, (near, far))})
    fitted = Fitted(pose, betas, transl, joints, camera.weak_perspective(joints, cam, width, height).astype(np.float32),
                    camera.weak_pixels_per_metre(cam, width).astype(np.float32), has_fit, usable, fit_why, "smpl",
                    {"kind": "weak"}, camera=cam)
    return Inputs(people, fitted, problems)


def _pinhole_smpl(model, smpl: dict[str, np.ndarray], has_fit: np.ndarray, missing: str,
                  size: tuple[int, int]) -> Fitted:
    """Camera-frame SMPL fits (WHAM; ``smpl``: pose, betas, transl): BODY_25 joints through the SMPL model
    (``model()`` loads it), projected with the pinhole camera WHAM assumes (``wham.intrinsics``)."""
    pose, betas, transl = smpl["pose"], smpl["betas"], smpl["transl"]
    frames = len(has_fit)
    finite = {"pose not finite": _finite(pose), "betas not finite": _finite(betas),
              "translation not finite": _finite(transl)}
    usable = has_fit & np.logical_and.reduce(list(finite.values()))
    joints = np.full((frames, NUM_BODY_25, 3), np.nan, np.float32)
    if usable.any():
        joints[usable] = model().joints({"global_orient": pose[usable, :3], "body_pose": pose[usable, 3:],
                                         "betas": betas[usable], "transl": transl[usable]})
    matrix = wham.intrinsics(*size)
    depth = np.full(frames, np.nan, np.float32)
    depth[usable] = joints[usable][:, HEAD, 2].mean(axis=1)
    usable, fit_why = _fit_why(has_fit, missing, {**finite, "head not in front of the camera": ~usable | (depth > 0)})
    return Fitted(pose, betas, transl, joints, camera.pinhole(joints, matrix).astype(np.float32),
                  camera.pinhole_pixels_per_metre(depth, float(matrix[0, 0])).astype(np.float32), has_fit, usable,
                  fit_why, "smpl", {"kind": "pinhole", "camera_matrix": matrix.tolist(), "dist": [0.0] * 5,
                                    "mirror_width": 0})


# AMASS's world (z up, y away from the camera) in the shards' camera frame (x right, y down, z forward).
WORLD_TO_CAMERA = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])


def amass(raw: Path, row: dict, params: dict, layout: dict, model: Callable) -> Inputs:
    """An AMASS sequence (no video, no keypoints): stored as SMPL, the 22 body joints every model shares
    (SMPL's two hand joints at rest) and the first 10 betas, turned into the camera frame; BODY_25 joints
    through the SMPL model. The 2D check does not apply (``projection`` kind "none")."""
    motion = amass_files.read_amass(raw / row["fits"], _bytes(params["max_fit_mb"]))
    frames = len(motion)
    pose = np.zeros((frames, POSE_SIZE["smpl"]), np.float32)
    pose[:, :3 * record.BODY_JOINTS] = motion.body_pose
    betas = np.zeros((frames, 10), np.float32)
    betas[:, :min(10, motion.betas.shape[1])] = motion.betas[:, :10]
    finite = {"pose not finite": _finite(pose), "betas not finite": _finite(betas),
              "translation not finite": _finite(motion.trans)}
    usable = np.logical_and.reduce(list(finite.values()))
    joints = np.full((frames, NUM_BODY_25, 3), np.nan, np.float32)
    transl = np.zeros((frames, 3), np.float32)
    if usable.any():
        body = model("smpl", motion.gender)
        world = body.joints({"global_orient": pose[usable, :3], "body_pose": pose[usable, 3:],
                              "betas": betas[usable], "transl": motion.trans[usable]})
        joints[usable] = world @ WORLD_TO_CAMERA.T
        # The root turns about the rest pelvis: the translation that places the turned body where it was.
        pelvis = body.rest_pelvis(betas[usable])
        transl[usable] = (motion.trans[usable] + pelvis) @ WORLD_TO_CAMERA.T - pelvis
        from scipy.spatial.transform import Rotation  # imported when used, as in record.py

        turned = Rotation.from_matrix(WORLD_TO_CAMERA) * Rotation.from_rotvec(pose[usable, :3].astype(np.float64))
        pose[usable, :3] = turned.as_rotvec()
    usable, fit_why = _fit_why(np.ones(frames, bool), "", finite)
    fitted = Fitted(pose, betas, transl, joints, np.full((frames, NUM_BODY_25, 2), np.nan, np.float32),
                    np.full(frames, np.nan, np.float32), np.ones(frames, bool), usable, fit_why, "smpl",
                    {"kind": "none"})
    return Inputs(None, fitted, [])


def prox(raw: Path, row: dict, params: dict, layout: dict, model: Callable) -> Inputs:
    color = raw / row["video"]
    names = prox_files.list_frames(color)
    frames, width = len(names), int(row["width"])
    kp_dir, fit_dir = raw / row["keypoints"], raw / row["fits"]
    present = set(os.listdir(kp_dir)) if kp_dir.is_dir() else set()
    files = {i: f"{n.stem}{openpose.SUFFIX}" for i, n in enumerate(names) if f"{n.stem}{openpose.SUFFIX}" in present}
    people = openpose.read_frames(kp_dir, files, frames, params["max_people"], _bytes(params["max_keypoint_file_mb"]))
    people = openpose.to_pixels(people, width, int(row["height"]), params["match_min_confidence"], kp_dir)
    problems = [*people.problems.values(), *people.unread]

    inputs = {k: np.zeros((frames, n), np.float32) for k, n in fits.PROXD_SIZES.items()}
    has_fit = np.zeros(frames, bool)
    missing = np.full(frames, "", object)
    for i, name in enumerate(names):
        path = fit_dir / name.stem / "000.pkl"
        if not path.exists():
            missing[i] = f"no fit file {Path(row['fits']) / name.stem / '000.pkl'}"
            continue
        try:
            fit = fits.read_proxd(path, _bytes(params["max_fit_mb"]))
        except PrepareError as exc:
            problems.append(str(exc))
            missing[i] = str(exc)
            continue
        for k in inputs:
            inputs[k][i] = fit[k]
        has_fit[i] = True
    finite = {f"{k} not finite": _finite(v) for k, v in inputs.items()}
    usable = has_fit & np.logical_and.reduce(list(finite.values()))
    joints = np.full((frames, NUM_BODY_25, 3), np.nan, np.float32)
    if usable.any():
        joints[usable] = model("smplx").joints({k: v[usable] for k, v in inputs.items()})
    calibration = prox_files.read_calibration(raw / layout["calibration"])
    projected = camera.pinhole(joints, calibration.camera_matrix, calibration.dist)
    if not layout["keypoints_mirrored"]:
        projected = camera.mirror(projected, width)  # fits live in the flipped image; keypoints in the raw one
    depth = np.full(frames, np.nan, np.float32)
    depth[usable] = joints[usable][:, HEAD, 2].mean(axis=1)
    usable, fit_why = _fit_why(has_fit, missing, {**finite, "head not in front of the camera": ~usable | (depth > 0)})
    ppm = camera.pinhole_pixels_per_metre(depth, calibration.focal).astype(np.float32)
    pose = np.concatenate([inputs["global_orient"], inputs["body_pose"]], axis=1)
    projection = {"kind": "pinhole", "camera_matrix": calibration.camera_matrix.tolist(),
                  "dist": calibration.dist.tolist(), "mirror_width": 0 if layout["keypoints_mirrored"] else width}
    fitted = Fitted(pose, inputs["betas"], inputs["transl"], joints, projected.astype(np.float32), ppm, has_fit,
                    usable, fit_why, "smplx", projection)
    return Inputs(people, fitted, problems)


ADAPTERS = {"charades": charades, "prox": prox, "amass": amass}  # by layout kind
