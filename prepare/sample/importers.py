"""Sample files of the body-fit formats the importers read, written the way each project's own code
writes them (keys, shapes, dtypes, containers, compression), from known motion records.

``example(source)`` makes the known records: PHALP, PARE and WHAM tracks in the camera frame, AMASS
sequences (SMPL-H, SMPL-X) in its z-up world. ``write_phalp``, ``write_pare``, ``write_wham``,
``write_amass`` and ``write_babel`` write them; reading a file back gives the records again (to float
precision). What each writer mimics is in docs/formats.md.
"""

from __future__ import annotations

import json
import os
import uuid
from collections import defaultdict
from pathlib import Path

import joblib
import numpy as np

from ..geometry import camera
from ..formats.amass import Action, BabelSequence
from ..formats.record import MODEL_JOINTS, MotionRecord, axis_angle_to_matrix

SOURCES = ("phalp", "pare", "wham", "amass-smplh", "amass-smplx")
SIZE = (640, 360)  # the sample videos' width, height
FPS = 30.0
PHALP_FOCAL, PHALP_RES = 5000.0, 256  # PHALP's EXTRA.FOCAL_LENGTH and render.res
PHALP_ASPECT = 192 / 256  # 4D-Humans pads each box to this width / height
SMPL_VERTICES = 6890


# --- the known records -----------------------------------------------------------------------------

def example(source: str, seed: int = 0) -> list[MotionRecord]:
    """The known records of ``source`` (one of ``SOURCES``): two tracks, or one AMASS sequence."""
    rng = np.random.default_rng([seed, SOURCES.index(source)])
    if source.startswith("amass"):
        model = source.split("-")[1]
        n = 40
        pose = _pose(rng, n, MODEL_JOINTS[model], root=(1.5, 0.1, 0.2))
        trans = np.cumsum(rng.normal(0, 0.01, (n, 3)), axis=0) + [0.3, -0.2, 0.9]
        betas = np.tile(rng.normal(0, 1, 16), (n, 1))
        return [MotionRecord(body_model=model, pose=pose, betas=betas.astype(np.float32),
                             trans=trans.astype(np.float32), frame_ids=np.arange(n, dtype=np.int64), fps=120.0,
                             frame="world-z-up", gender="male")]
    records = []
    # Track 1 is missed in frames 5 and 6 (PHALP keeps it as a ghost there); track 4 starts later.
    for track_id, frame_ids in ((1, np.r_[0:5, 7:12]), (4, np.arange(2, 10))):
        n = len(frame_ids)
        pose = _pose(rng, n, 24, root=(2.8, 0.1, 0.1))
        fields = {"body_model": "smpl", "pose": pose, "frame_ids": frame_ids.astype(np.int64), "fps": FPS,
                  "frame": "camera", "track_id": track_id,
                  "betas": (rng.normal(0, 0.5, (1, 10)) + rng.normal(0, 0.01, (n, 10))).astype(np.float32)}
        if source == "wham":
            fields["trans"] = (np.array([0.4 * track_id - 1, 0.2, 4.0]) + rng.normal(0, 0.02, (n, 3))).astype(np.float32)
            world_root = _pose(rng, n, 1, root=(0.1, 1.0, 0.0))
            fields["extra"] = {"pose_world": np.concatenate([world_root, pose[:, 3:]], axis=1),
                               "trans_world": np.cumsum(rng.normal(0, 0.02, (n, 3)), axis=0).astype(np.float32)}
        else:
            fields["joints"], fields["cam"] = _joints(rng, n), _weak_camera(rng, n, track_id)
        record = MotionRecord(**fields)
        if source == "phalp":  # the translation PHALP derives from its crop camera
            record.trans = phalp_cameras(record, *SIZE)[1]
        records.append(record)
    return records


def _pose(rng, n: int, joints: int, root) -> np.ndarray:
    """(n, 3 joints) axis-angle: a root orientation near ``root`` and joints swinging smoothly (angles < 1.2)."""
    t = np.arange(n)[:, None]
    body = 0.4 * rng.uniform(-1, 1, (1, 3 * joints)) + 0.3 * np.sin(t / 5 + rng.uniform(0, 6, (1, 3 * joints)))
    body[:, :3] = np.asarray(root) + 0.05 * np.sin(t / 7)
    return body.astype(np.float32)


def _joints(rng, n: int) -> np.ndarray:
    """(n, 25, 3) BODY_25-like joints: a body ~1.7 m tall, y down, swaying."""
    base = np.c_[rng.uniform(-0.25, 0.25, 25), np.linspace(-0.75, 0.9, 25), rng.uniform(-0.1, 0.1, 25)]
    sway = 0.03 * np.sin(np.arange(n) / 4)[:, None, None]
    return (base[None] + sway).astype(np.float32)


def _weak_camera(rng, n: int, track_id: int) -> np.ndarray:
    """(n, 4) weak-perspective cameras of a person ~200 px tall, drifting across a ``SIZE`` frame."""
    width, height = SIZE
    sx = 0.35 + 0.01 * np.sin(np.arange(n) / 3)
    tx = -0.8 + 0.5 * track_id + 0.01 * np.arange(n) + rng.normal(0, 0.005, n)
    ty = rng.normal(0.0, 0.02, n)
    return np.stack([sx, sx * width / height, tx, ty], axis=1).astype(np.float32)


# --- PHALP / 4D-Humans track.py ---------------------------------------------------------------------

def phalp_boxes(record: MotionRecord, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """A padded detection box per frame, as 4D-Humans makes them: centre (n, 2) and [w, h] (n, 2) pixels."""
    uv = camera.weak_perspective(record.joints.astype(np.float64), record.cam.astype(np.float64), width, height)
    centre = (uv.min(axis=1) + uv.max(axis=1)) / 2
    box_h = 1.2 * np.maximum((uv.max(axis=1) - uv.min(axis=1)).max(axis=1), 1.0)
    return centre, np.stack([PHALP_ASPECT * box_h, box_h], axis=1)


def phalp_cameras(record: MotionRecord, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """PHALP's ``camera_bbox`` (s, tx, ty) and ``camera`` (tx, ty, tz), (n, 3) each, for the record's cameras.

    ``camera_bbox`` is the crop camera whose original-image weak perspective is ``record.cam``; ``camera``
    is what PHALP's HMAR.get_3d_parameters makes of it (a pinhole of focal PHALP_FOCAL on the padded
    square image resized to PHALP_RES pixels).
    """
    centre, scale = phalp_boxes(record, width, height)
    crop = scale.max(axis=1)
    sx, sy, tx, ty = (record.cam[:, i].astype(np.float64) for i in range(4))
    s = sx * width / crop
    bbox_cam = np.stack([s, tx - (centre[:, 0] - width / 2) / (sx * width / 2),
                         ty - (centre[:, 1] - height / 2) / (sy * height / 2)], axis=1)
    side = max(width, height)
    ratio = PHALP_RES / side
    offset = np.array([(side - width) // 2, (side - height) // 2])
    tz = 2 * PHALP_FOCAL / (s * crop * ratio + 1e-9)
    txy = bbox_cam[:, 1:] + ((centre + offset) * ratio - PHALP_RES / 2) * tz[:, None] / PHALP_FOCAL
    return bbox_cam.astype(np.float32), np.c_[txy, tz].astype(np.float32)


def phalp_pixels(points: np.ndarray, translation: np.ndarray, width: int, height: int) -> np.ndarray:
    """Original-image pixels (..., 2) of camera-frame ``points`` (n, J, 3) moved by PHALP's ``camera`` (n, 3)."""
    side = max(width, height)
    offset = np.array([(side - width) // 2, (side - height) // 2])
    moved = points + translation[:, None, :]
    render = PHALP_FOCAL * moved[..., :2] / moved[..., 2:] + PHALP_RES / 2
    return render * side / PHALP_RES - offset


def write_phalp(path: str | os.PathLike, records: list[MotionRecord], width: int = SIZE[0], height: int = SIZE[1],
                video: str = "video") -> Path:
    """``track.py``'s results pickle (joblib, compress=3): every frame up to the last one tracked, keyed by
    its extracted image; a track missed inside its span appears there as a ghost (``tracked_time`` > 0)."""
    frames = int(max(r.frame_ids.max() for r in records)) + 1
    detections = {(r.track_id, int(f)): (r, i) for r in records for i, f in enumerate(r.frame_ids)}
    cameras = {r.track_id: phalp_cameras(r, width, height) for r in records}
    boxes = {r.track_id: phalp_boxes(r, width, height) for r in records}
    results = {}
    for t in range(frames):
        name = f"outputs/_DEMO/{video}/img/{t + 1:06d}.jpg"
        frame = results.setdefault(name, {"time": t, "shot": 0, "frame_path": name})
        for key in PHALP_LIST_KEYS:
            frame[key] = []
        for record in records:
            seen = [f for f in record.frame_ids if f <= t]
            if not seen:
                continue  # after its last detection a track lingers as a ghost (PHALP's max_age)
            last = int(max(seen))
            i = detections[(record.track_id, last)][1]
            bbox_cam, cam_t = (c[i] for c in cameras[record.track_id])
            centre, scale = (b[i] for b in boxes[record.track_id])
            person = _phalp_person(record, i, bbox_cam, cam_t, centre, scale, name, (width, height))
            frame["tid"].append(record.track_id)
            frame["bbox"].append(person["bbox"])
            frame["tracked_time"].append(t - last)
            for key in PHALP_HISTORY_KEYS:
                frame[key].append(person[key])
            if t == last:
                frame["tracked_ids"].append(record.track_id)
                frame["tracked_bbox"].append(person["bbox"])
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    joblib.dump(results, path, compress=3)
    return path


# PHALP.track(): eval keys, then the history keys (appe, loca, pose with rendering on, then extra keys 1
# and 2); the rendering-only keys (uv, prediction_*) are deleted before the dump.
PHALP_HISTORY_KEYS = ("appe", "loca", "pose", "center", "scale", "size", "img_path", "img_name", "class_name", "conf",
                      "annotations", "smpl", "camera", "camera_bbox", "3d_joints", "2d_joints", "mask", "extra_data")
PHALP_LIST_KEYS = ("tracked_ids", "tracked_bbox", "tid", "bbox", "tracked_time") + PHALP_HISTORY_KEYS


def _phalp_person(record, i, bbox_cam, cam_t, centre, scale, name, size: tuple[int, int]) -> dict:
    """One detection's history entry in an image of ``size`` (width, height); ``scale`` is the padded box's
    [w, h] pixels, stored as PHALP's deep_sort ``Detection`` leaves it: one float, the longer side over the
    image's longer side."""
    width, height = size
    rotations = axis_angle_to_matrix(record.pose[i].reshape(24, 3))
    joints = np.zeros((45, 3), np.float32)  # 25 BODY_25, 19 extra regressed joints, the origin
    joints[:25] = record.joints[i]
    joints[25:44] = record.joints[i, 8]  # the extra joints: the pelvis, standing in for J19
    side = max(width, height)
    joints_2d = (phalp_pixels(joints[None].astype(np.float64), cam_t[None].astype(np.float64), width, height)[0]
                 + [(side - width) // 2, (side - height) // 2]) / side
    smpl = {"global_orient": rotations[:1], "body_pose": rotations[1:], "betas": record.betas[i]}
    box_w, box_h = scale
    return {
        "bbox": np.array([centre[0] - box_w / 2, centre[1] - box_h / 2, box_w, box_h], np.float32),
        "appe": np.zeros(4096, np.float32),
        "loca": np.concatenate([joints_2d.ravel(), cam_t, cam_t, cam_t]).astype(np.float32),
        "pose": np.concatenate([rotations.ravel(), record.betas[i], cam_t * [1, 1, 1 / 200]]).astype(np.float32),
        "center": centre.astype(np.float64), "scale": float(max(scale)) / side, "size": [height, width],
        "img_path": name, "img_name": name.split("/")[-1], "class_name": 0, "conf": np.float32(0.98),
        "annotations": [], "smpl": smpl, "camera": record.trans[i].astype(np.float32),
        "camera_bbox": bbox_cam.astype(np.float32), "3d_joints": joints,
        "2d_joints": joints_2d.ravel().astype(np.float32),
        "mask": {"size": [height, width], "counts": b"PPYo0"}, "extra_data": 0,
    }


# --- PARE demo -------------------------------------------------------------------------------------

def write_pare(path: str | os.PathLike, records: list[MotionRecord], width: int = SIZE[0], height: int = SIZE[1],
               rotations: bool = True) -> Path:
    """``pare_output.pkl`` as PARE's video demo writes it (joblib, no compression): ``pose`` holds the
    network's (n, 24, 3, 3) rotation matrices, or with ``rotations=False`` the README's (n, 72) axis-angle."""
    results = {}
    for record in records:
        n = len(record)
        uv = camera.weak_perspective(record.joints, record.cam, width, height)
        h = 1.1 * (uv.max(axis=1) - uv.min(axis=1)).max(axis=1)
        bboxes = np.c_[(uv.min(axis=1) + uv.max(axis=1)) / 2, h, h].astype(np.float32)  # (cx, cy, w, h), square
        sx, tx, ty = (record.cam[:, i].astype(np.float64) for i in (0, 2, 3))
        sy = record.cam[:, 1].astype(np.float64)
        pred_cam = np.c_[sx * width / h, tx - (bboxes[:, 0] - width / 2) / (width / 2) / sx,
                         ty - (bboxes[:, 1] - height / 2) / (height / 2) / sy]
        joints = np.repeat(record.joints[:, 8:9], 49, axis=1)  # 25 BODY_25, then 24 others (here the pelvis)
        joints[:, :25] = record.joints
        pose = axis_angle_to_matrix(record.pose.reshape(n, 24, 3)) if rotations else record.pose
        results[record.track_id] = {
            "pred_cam": pred_cam.astype(np.float32), "orig_cam": record.cam.astype(np.float32),
            "verts": np.zeros((n, SMPL_VERTICES, 3), np.float32), "pose": pose.astype(np.float32),
            "betas": record.betas.astype(np.float32), "joints3d": joints.astype(np.float32), "joints2d": None,
            "smpl_joints2d": camera.weak_perspective(joints, record.cam, width, height).astype(np.float32),
            "bboxes": bboxes, "frame_ids": record.frame_ids.astype(np.int64)}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    joblib.dump(results, path)
    return path


# --- WHAM demo -------------------------------------------------------------------------------------

def write_wham(path: str | os.PathLike, records: list[MotionRecord], container=defaultdict) -> Path:
    """``wham_output.pkl`` as WHAM's demo writes it: joblib, no compression, a ``defaultdict(dict)`` keyed by
    numpy int64 track ids (``container=dict`` writes a plain dict)."""
    results = container(dict) if container is defaultdict else container()
    for record in records:
        n = len(record)
        results[np.int64(record.track_id)] = {
            "pose": record.pose.astype(np.float32), "trans": record.trans.astype(np.float32),
            "pose_world": record.extra["pose_world"].astype(np.float32),
            "trans_world": record.extra["trans_world"].astype(np.float32), "betas": record.betas.astype(np.float32),
            "verts": np.zeros((n, SMPL_VERTICES, 3), np.float32), "frame_ids": record.frame_ids.astype(np.int64)}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    joblib.dump(results, path)
    return path


# --- AMASS and BABEL -------------------------------------------------------------------------------

def write_amass(path: str | os.PathLike, record: MotionRecord) -> Path:
    """An AMASS ``.npz`` (``np.savez``, float64): SMPL+H G's keys for an SMPL-H record, SMPL-X G's for SMPL-X."""
    n = len(record)
    common = {"trans": record.trans.astype(np.float64), "poses": record.pose.astype(np.float64),
              "betas": record.betas[0].astype(np.float64)}
    if record.body_model == "smplh":
        arrays = {"poses": common["poses"], "gender": np.array(record.gender),
                  "mocap_framerate": np.array(float(record.fps)), "betas": common["betas"],
                  "dmpls": np.zeros((n, 8)), "trans": common["trans"]}
    else:
        pose = common["poses"]
        labels = np.array(["C7", "CLAV", "LFHD", "RFHD"])
        arrays = {"gender": np.array(record.gender), "surface_model_type": np.array("smplx"),
                  "mocap_frame_rate": np.array(float(record.fps)), "mocap_time_length": np.array(n / float(record.fps)),
                  "markers_latent": np.zeros((len(labels), 3)), "latent_labels": labels,
                  "markers_latent_vids": np.array({str(k): i for i, k in enumerate(labels)}, dtype=object),
                  **common, "num_betas": np.array(len(common["betas"])), "root_orient": pose[:, :3],
                  "pose_body": pose[:, 3:66], "pose_hand": pose[:, 75:], "pose_jaw": pose[:, 66:69],
                  "pose_eye": pose[:, 69:75]}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        np.savez(f, **arrays)
    return path


def babel_sequence(sid: int, feat_p: str, duration: float, actions: list[tuple[str, str, float, float]]) -> BabelSequence:
    """A BABEL sequence from (proc_label, act_cat, start_t, end_t) actions, in their order."""
    return BabelSequence(str(sid), feat_p, duration, tuple(Action(s, e, label, (cat,)) for label, cat, s, e in actions))


def write_babel(path: str | os.PathLike, sequences: list[BabelSequence], timed: bool = True) -> Path:
    """A BABEL dense label file (``{babel_sid: annotation}``, the release's keys): the actions as
    ``frame_ann`` labels, or with ``timed=False`` as sequence-level ``seq_ann`` labels and a null ``frame_ann``."""
    def ident(*parts) -> str:
        return str(uuid.uuid5(uuid.NAMESPACE_URL, "/".join(map(str, parts))))

    data = {}
    for seq in sequences:
        labels = [{"act_cat": list(a.categories), "proc_label": a.label, "raw_label": a.label,
                   "seg_id": ident(seq.sid, i)} | ({"start_t": a.start, "end_t": a.end} if timed else {})
                  for i, a in enumerate(seq.actions[::-1])]  # BABEL's segments are not in time order
        summary = {"act_cat": list(seq.actions[0].categories), "proc_label": seq.actions[0].label,
                   "raw_label": seq.actions[0].label, "seg_id": ident(seq.sid, "seq")}
        data[seq.sid] = {
            "babel_sid": int(seq.sid), "dur": seq.duration, "feat_p": seq.feat_p,
            "frame_ann": {"anntr_id": ident(seq.sid, "a"), "babel_lid": ident(seq.sid, "f"), "labels": labels,
                          "mul_act": True} if timed else None,
            "seq_ann": {"anntr_id": ident(seq.sid, "b"), "babel_lid": ident(seq.sid, "s"),
                        "labels": [summary] if timed else labels, "mul_act": True},
            "url": f"https://babel-renders.s3.eu-central-1.amazonaws.com/{int(seq.sid):06d}.mp4"}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2), encoding="utf-8")
    return path
