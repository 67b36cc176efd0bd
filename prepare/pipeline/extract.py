"""extract: per video, the subject's fit, its joints, the camera and projection, and the matching keypoints.

Writes ``WORK/extract/<video>.h5`` per video (uncompressed; read back by filter and shard):
    keypoints (F, 25, 3) f4   the OpenPose person that best matches the projection (x, y, confidence)
    projected (F, 25, 2) f4   the fit's BODY_25 joints projected into the image (pixels; NaN without a fit)
    pixels_per_metre (F,) f4  at the head: sx W / 2 (weak perspective) or f / Z (pinhole)
    camera (F, 4) f4          weak perspective (sx, sy, tx, ty) per frame (Charades with VIBE, PHALP or PARE fits;
                              for PROX and WHAM the ``projection`` attribute holds a pinhole camera instead: matrix,
                              distortion, mirroring; for AMASS its kind is "none": nothing is projected)
    status (F,) u1            quality.OK, NO_KEYPOINTS, NO_FIT or BAD_FIT
    score_<name> (F,) f4      the fit's motion scores (prepare.scores.SCORES; NaN without a usable fit)
    why_start (R,) i8, why (R,) str   why each frame has its status, in runs: frames why_start[r] up to the
                              next run's start share why[r] ("" for OK frames; paths relative to RAW)
    pose (F, P) f4, transl (F, 3) f4, joints (F, 25, 3) f4, betas (F, 10) f4   the fit
attrs: video, fps, frames, width, height, body_model, fingerprint, problems (JSON list), content (the
sha256 of the datasets: an interrupted run's file is reused only when its content is still what was written),
keypoints_note (only where the OpenPose files were normalised, ``--keypoint_scale`` 3 or 4, and ``keypoints``
holds them rescaled to pixels; the manifest's ``message`` for the video, as filter's videos.csv shows it).
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
from scipy.spatial.transform import Rotation

from ..geometry import camera
from ..core import executor, manifest
from ..rules import quality, scores
from ..core.errors import PrepareError, WorkError
from ..formats import amass, fits, openpose, pare, phalp, prox, record, wham
from ..geometry.joints import NUM_BODY_25, POSE_SIZE
from ..core.layout import relative, within
from . import Plan, Step, index, plural

log = logging.getLogger(__name__)

VERSION = 2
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


def _finite(*arrays: np.ndarray) -> np.ndarray:
    return np.logical_and.reduce([np.isfinite(a.reshape(len(a), -1)).all(axis=1) for a in arrays])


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


def _body_model(raw: Path, layout: dict, body_models: str | None, kind: str, gender: str = "neutral"):
    """The layout's body model: the option, else $PREPARE_BODY_MODELS, else the layout's ``body_models``; a
    gendered model where that file is there, else the neutral one."""
    from ..geometry.body import FILES, load_model, model_dir
    directory = model_dir(body_models, raw / layout["body_models"] if layout["body_models"] else None)
    if not (directory / FILES[kind].format(gender=gender.upper())).exists():
        gender = "neutral"
    return load_model(directory, kind, gender)


def _charades(raw: Path, row: dict, params: dict, layout: dict, body_models: str | None) -> dict:
    """A Charades-layout video, its fits in the layout's ``fits_format``: weak perspective (VIBE, PHALP,
    PARE: the record's joints and camera) or camera-frame SMPL (WHAM: joints through the SMPL model,
    projected with WHAM's pinhole camera)."""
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
        model = functools.partial(_body_model, raw, layout, body_models, "smpl")
        fitted = _pinhole_smpl(model, {"pose": pose, "betas": betas, "transl": transl}, has_fit, missing,
                               (width, height))
        return _assemble(raw, row, people, fitted, params, problems)
    usable, fit_why = _fit_why(has_fit, missing, {
        "joints not finite": _finite(joints), "camera not finite": _finite(cam), "pose not finite": _finite(pose),
        "betas not finite": _finite(betas), "camera scale not positive": np.nan_to_num(cam[:, 0]) > 0})
    fitted = Fitted(pose, betas, transl, joints, camera.weak_perspective(joints, cam, width, height).astype(np.float32),
                    camera.weak_pixels_per_metre(cam, width).astype(np.float32), has_fit, usable, fit_why, "smpl",
                    {"kind": "weak"}, camera=cam)
    return _assemble(raw, row, people, fitted, params, problems)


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


def _amass(raw: Path, row: dict, params: dict, layout: dict, body_models: str | None) -> dict:
    """An AMASS sequence (no video, no keypoints): stored as SMPL, the 22 body joints every model shares
    (SMPL's two hand joints at rest) and the first 10 betas, turned into the camera frame; BODY_25 joints
    through the SMPL model. The 2D check does not apply (``projection`` kind "none")."""
    motion = amass.read_amass(raw / row["fits"], _bytes(params["max_fit_mb"]))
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
        model = _body_model(raw, layout, body_models, "smpl", motion.gender)
        world = model.joints({"global_orient": pose[usable, :3], "body_pose": pose[usable, 3:],
                              "betas": betas[usable], "transl": motion.trans[usable]})
        joints[usable] = world @ WORLD_TO_CAMERA.T
        # The root turns about the rest pelvis: the translation that places the turned body where it was.
        pelvis = model.rest_pelvis(betas[usable])
        transl[usable] = (motion.trans[usable] + pelvis) @ WORLD_TO_CAMERA.T - pelvis
        turned = Rotation.from_matrix(WORLD_TO_CAMERA) * Rotation.from_rotvec(pose[usable, :3].astype(np.float64))
        pose[usable, :3] = turned.as_rotvec()
    usable, fit_why = _fit_why(np.ones(frames, bool), "", finite)
    status = np.where(usable, quality.OK, quality.BAD_FIT).astype(np.uint8)
    starts, texts = _why_runs(raw, fit_why)
    return {"keypoints": np.zeros((frames, NUM_BODY_25, 3), np.float32),
            "projected": np.full((frames, NUM_BODY_25, 2), np.nan, np.float32),
            "pixels_per_metre": np.full(frames, np.nan, np.float32), "status": status,
            "person": np.zeros(frames, np.int16), "why_start": starts, "why": texts, "problems": [],
            "pose": pose, "betas": betas, "joints": joints, "transl": transl, "body_model": "smpl",
            "projection": {"kind": "none"}}


def _prox(raw: Path, row: dict, params: dict, layout: dict, body_models: str | None) -> dict:
    color = raw / row["video"]
    names = prox.list_frames(color)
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
        model = _body_model(raw, layout, body_models, "smplx")
        joints[usable] = model.joints({k: v[usable] for k, v in inputs.items()})
    calibration = prox.read_calibration(raw / layout["calibration"])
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
    return _assemble(raw, row, people, fitted, params, problems)


def _assemble(raw: Path, row: dict, people: openpose.VideoKeypoints, fitted: Fitted, params: dict,
              problems: list[str]) -> dict:
    """A video's extract datasets: its keypoints matched to the fit, each frame's status and why."""
    keypoints_missing = ("no keypoint file for this frame" if (raw / row["keypoints"]).is_dir()
                         else f"no keypoint folder {row['keypoints']}")
    frames = len(fitted.has_fit)
    person = quality.best_person(fitted.projected, people.people, people.count, fitted.pixels_per_metre,
                                 params["match_min_confidence"])
    keypoints = people.people[np.arange(frames), person]
    status = np.full(frames, quality.OK, np.uint8)
    status[people.count == 0] = quality.NO_KEYPOINTS
    status[fitted.has_fit & ~fitted.usable] = quality.BAD_FIT
    status[~fitted.has_fit] = quality.NO_FIT
    why = np.where(people.present, "OpenPose found no person in this frame", keypoints_missing).astype(object)
    for frame, problem in people.problems.items():
        why[frame] = problem
    why = np.where(status == quality.NO_KEYPOINTS, why, fitted.why)
    why[status == quality.OK] = ""
    starts, texts = _why_runs(raw, why)
    return {"keypoints": keypoints, "projected": fitted.projected, "pixels_per_metre": fitted.pixels_per_metre,
            "status": status, "person": person.astype(np.int16), "why_start": starts, "why": texts,
            "problems": problems, "note": people.note, "body_model": fitted.body_model,
            "projection": fitted.projection, **fitted.datasets()}


def _why_runs(raw, why: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(F,) why texts as runs: each run's first frame and its text (paths relative to RAW)."""
    starts = np.flatnonzero(np.r_[True, why[1:] != why[:-1]]) if len(why) else np.zeros(0, np.int64)
    return starts.astype(np.int64), np.array([relative(str(w), raw) for w in why[starts]], dtype=object)


def reproject(f: h5py.File, joints: np.ndarray, start: int) -> np.ndarray:
    """Joints (n, 25, 3) of frames ``start``.. of an extract file projected as extract projected its fit's."""
    projection = json.loads(f.attrs["projection"])
    if projection["kind"] == "none":  # mocap: nothing to project into
        return np.full(joints.shape[:-1] + (2,), np.nan, np.float32)
    if projection["kind"] == "weak":
        cam = f["camera"][start:start + len(joints)]
        return camera.weak_perspective(joints, cam, int(f.attrs["width"]), int(f.attrs["height"])).astype(np.float32)
    uv = camera.pinhole(joints, np.array(projection["camera_matrix"]), np.array(projection["dist"]))
    return (camera.mirror(uv, projection["mirror_width"]) if projection["mirror_width"] else uv).astype(np.float32)


def placement(f: h5py.File, start: int, frames: int) -> np.ndarray | None:
    """(frames, 3) metres: where the weak-perspective cameras of frames ``start``.. place the body in the camera
    frame (``camera.weak_perspective_translation``, the focal length the image diagonal); None for the other
    projections, whose fits carry their own translation."""
    if json.loads(f.attrs["projection"])["kind"] != "weak":
        return None
    width, height = int(f.attrs["width"]), int(f.attrs["height"])
    return camera.weak_perspective_translation(f["camera"][start:start + frames], width,
                                               camera.diagonal_focal(width, height))


def read_why(f: h5py.File) -> np.ndarray:
    """(F,) why each frame of an extract file has its status ("" for OK frames)."""
    starts, texts = f["why_start"][:], f["why"].asstr()[:]
    return np.repeat(np.array(texts, dtype=object), np.diff(np.r_[starts, int(f.attrs["frames"])]))


def _content(data: dict) -> str:
    """The sha256 of an extract file's datasets, in name order."""
    h = hashlib.sha256()
    for name in sorted(data):
        value = data[name]
        h.update(name.encode())
        h.update("\0".join(value).encode() if value.dtype == object else np.ascontiguousarray(value).tobytes())
    return h.hexdigest()


def _reusable(target: Path, fingerprint: str) -> dict | None:
    """The summary of a file an earlier, interrupted run wrote with this fingerprint, if its content is sound."""
    try:
        with h5py.File(target, "r") as f:
            if f.attrs.get("fingerprint") != fingerprint:
                return None
            data = {k: f[k].asstr()[:].astype(object) if f[k].dtype.kind == "O" else f[k][:] for k in f}
            if f.attrs.get("content") == _content(data):
                return _summary(f.attrs, data["status"], target)
    except (OSError, KeyError):
        pass  # unreadable or incomplete leftovers are redone
    return None


def extract_video(raw: Path, kind: str, layout: dict, params: dict, out: Path, body_models, reuse: bool,
                  row: dict) -> dict:
    """Extract one video into ``out/<id>.h5`` unless ``reuse`` and a sound file with the same fingerprint is there
    (the fingerprint sees the inputs' sizes and mtimes: ``--force`` reads them all again)."""
    target = within(out, f"{row['id']}.h5")
    fingerprint = manifest.digest(VERSION, params, row["fingerprint"])[:20]
    if reuse and target.exists() and (done := _reusable(target, fingerprint)) is not None:
        return done
    data = {"prox": _prox, "amass": _amass, "charades": _charades}[kind](raw, row, params, layout, body_models)
    usable = ~np.isin(data["status"], (quality.NO_FIT, quality.BAD_FIT))
    motion = scores.frame_scores(data["joints"], data["pose"], data["betas"], float(row["fps"]), usable)
    data.update({f"score_{name}": values for name, values in motion.items()})
    problems = [relative(p, raw) for p in data.pop("problems")]
    for problem in problems:
        log.warning("%s", problem)
    note = data.pop("note", "")
    body_model = data.pop("body_model")
    projection = data.pop("projection")
    written = manifest.HDF5File(target, track_order=False)
    with written as f:
        for key, value in data.items():
            dtype = h5py.string_dtype() if value.dtype == object else None
            f.create_dataset(key, data=value, dtype=dtype, track_times=False)
        attrs = dict(video=row["id"], fps=float(row["fps"]), frames=int(row["frames"]), width=int(row["width"]),
                     height=int(row["height"]), body_model=body_model, fingerprint=fingerprint,
                     problems=json.dumps(problems), content=_content(data),
                     projection=json.dumps(projection))
        if note:  # only where there is one: the files of pixel keypoints are as before
            attrs["keypoints_note"] = note
        f.attrs.update(attrs)
    return _summary(attrs, data["status"], target, written.sha256)


def _summary(attrs, status: np.ndarray, path: Path, sha256: str | None = None) -> dict:
    """What the manifest records of a video's extract file: its counts, and its identity (``read`` checks it)."""
    counts = np.bincount(status, minlength=4)
    note = {"message": str(attrs["keypoints_note"])} if "keypoints_note" in attrs else {}  # filter's videos.csv
    return {**note, "frames": int(attrs["frames"]), "problems": len(json.loads(attrs["problems"])),
            **{quality.STATUS_REASON[s]: int(counts[s]) for s in quality.STATUS_REASON},
            "sha256": sha256 or manifest.sha256_file(path), "stamp": manifest.file_stamp(path)}


def read(extract_dir: Path, video: str, recorded: dict | None) -> h5py.File:
    """A video's extract file, opened for reading once it is the one extract wrote: ``recorded`` is its entry
    in extract's manifest (None, or no checksum: not checked). A file with the recorded size and mtime is
    taken to be it; any other must have the recorded checksum.

    A file that is missing or differs is not the input's fault: it is removed with the extract stage's
    manifest, so that the next run makes it again, and the stage reading it stops (``WorkError``).
    """
    path = within(extract_dir, f"{video}.h5")
    recorded = recorded or {}
    stamp = recorded.get("stamp")  # absent from manifests written before it was recorded
    if not recorded.get("sha256") or (stamp is not None and manifest.file_stamp(path) == stamp):
        return h5py.File(path, "r")
    found = manifest.sha256_file(path) if path.exists() else None
    if found != recorded["sha256"]:
        path.unlink(missing_ok=True)
        manifest.invalidate(extract_dir)
        raise WorkError(f"{path}: {'missing' if found is None else 'changed since extract wrote it'}; it is "
                        "removed and the next run makes it again")
    return h5py.File(path, "r")


def _needs_body_model(layout: dict) -> bool:
    """Whether the layout's fits become joints through a body model (PROXD, AMASS, WHAM)."""
    return layout["kind"] in ("prox", "amass") or layout.get("fits_format") == "wham"


def plan(step: Step) -> Plan:
    layout = step.upstream["layout"]
    body_stamp = None
    if _needs_body_model(layout):
        from ..geometry.body import ENV
        body_stamp = [step.ctx.body_models or os.environ.get(ENV)]
    return Plan([body_stamp], functools.partial(_extract_all, step))


def require_body_model(raw: Path, layout: dict, body_models: str | None) -> None:
    """Before any video: the layout's body model must be there (else every video would be rejected for it),
    or this is one line naming the file and how to give the folder."""
    from ..geometry.body import ENV, FILES, model_dir
    kind = layout["body_model"]
    try:
        directory = model_dir(body_models, raw / layout["body_models"] if layout["body_models"] else None)
    except PrepareError:
        directory = None
    path = directory / FILES[kind].format(gender="NEUTRAL") if directory is not None else None
    if path is None or not path.is_file():
        raise PrepareError(path, f"the {kind.upper()} model file is needed for these fits and was not found: pass "
                                 f"--body-models DIR or set {ENV} (DIR/{FILES[kind].format(gender='NEUTRAL')})")


def _extract_all(step: Step) -> tuple[dict, dict]:
    ctx, layout, raw = step.ctx, step.upstream["layout"], Path(step.upstream["raw"])
    if _needs_body_model(layout):
        require_body_model(raw, layout, ctx.body_models)
    step.out.mkdir(parents=True, exist_ok=True)
    rows = [r for r in index.videos(ctx.work) if r["status"] == "ok"]
    run = functools.partial(extract_video, raw, layout["kind"], layout, step.params, step.out,
                            ctx.body_models, not ctx.force)
    videos = {}
    for row, result in zip(rows, ctx.run(run, rows, "extract")):
        if isinstance(result, executor.Failure):
            videos[row["id"]] = {"status": "video_rejected", "message": relative(result.message, raw)}
        else:
            videos[row["id"]] = {"status": "ok", **result}
    ok = [v for v in videos.values() if v["status"] == "ok"]
    counts = {"videos": len(rows), "videos_rejected": len(rows) - len(ok), "frames": sum(v["frames"] for v in ok),
              **{reason: sum(v[reason] for v in ok) for reason in quality.STATUS_REASON.values()},
              "problems": sum(v["problems"] for v in ok)}
    return counts, {"videos": videos}


def notes(ctx, found: dict) -> list[str]:
    counts = found["counts"]
    where = "the filter's frames.csv"  # its notes say where that is
    said = [f"{plural(counts['videos_rejected'], 'video')} rejected, each with its reason in the extract manifest and in "
            f"{where} (detail)"] if counts["videos_rejected"] else []
    if counts.get("problems"):
        said.append(f"{plural(counts['problems'], 'input file')} could not be used; the detail column of {where} names "
                    "them with their problem (`prepare inspect VIDEO --frames`: each frame's)")
    return said
