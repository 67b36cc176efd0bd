"""Motion in camera coordinates (shards, generated motion) -> files other tools open.

Shards and generated motion are in camera coordinates: x right, y down, z forward (away from the
camera), metres; ``pose`` is axis-angle, global orientation first; ``transl`` is the body model's
translation. Every export below converts explicitly, through ``upright`` (the one place the
coordinates change):

* **Upright** (BVH, joint positions, meshes, previews): the camera's axes turned 180 degrees about x,
  so x right, y up, z towards the camera. The SMPL body faces +z in its own frame, so a person facing
  (or walking towards) the camera faces (walks along) +Z, with its left side on +X. The sequence is
  then moved so that its lowest foot point over all frames lies on the ground plane y = 0 and the
  first frame's pelvis stands over the origin (x = z = 0). The root orientation is turned with the
  positions.
* **AMASS** (Z-up): the upright axes turned 90 degrees about x: x right, y away from the camera, z up
  (a person facing the camera faces -Y); the lowest foot on z = 0, the first pelvis over the origin.

Joints come from the body model when its files are present, else from the SMPL rest skeleton of
``joints.SMPL_REST`` by forward kinematics (approximate bone lengths, pelvis at the model's origin).
"""

from __future__ import annotations

import json
import os
import zipfile
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ..core.errors import PrepareError
from ..geometry.joints import BODY_25_FEET, BODY_POSE_SIZE, SMPL_FEET, SMPL_JOINTS, SMPL_PARENTS, SMPL_REST
from ..core.manifest import atomic_path
from .shards import CONVENTIONS

CAMERA_TO_UPRIGHT = Rotation.from_euler("x", 180, degrees=True)
UPRIGHT_TO_Z_UP = Rotation.from_euler("x", 90, degrees=True)
UPRIGHT = ("upright: x right, y up, z towards the camera (a body facing the camera faces +z), metres; lowest foot "
           "on y=0, first pelvis over x=z=0")
Z_UP = ("AMASS Z-up: x right, y away from the camera, z up (a body facing the camera faces -y), metres; lowest "
        "foot on z=0, first pelvis over x=y=0")
CAMERA = f"{CONVENTIONS['coordinates']}, metres"  # the shards' own

AMASS_POSE_SIZE = 156  # SMPL-H: 52 joints x 3 (22 body joints, then 2 x 15 finger joints)
AMASS_BETAS = 16
# Output formats by file name (the longest matching ending wins).
SUFFIXES = {".amass.npz": "amass", ".npz": "npz", ".bvh": "bvh", ".npy": "joints", ".zip": "mesh"}
PREVIEWS = (".mp4", ".gif")

Say = Callable[[str], None]


def _quiet(_: str) -> None:
    pass


# --- the coordinate change -----------------------------------------------------------------------

@dataclass
class Upright:
    """A motion in upright (or Z-up) coordinates: ``points`` moved as ``apply`` moves any other point."""

    rotation: Rotation
    shift: np.ndarray  # (3,) added after the rotation
    pose: np.ndarray  # (N, P): the global orientation turned, the body joints' rotations as they were
    transl: np.ndarray  # (N, 3): the body model's translation for the turned and shifted body
    points: np.ndarray  # (N, J, 3)

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Camera-coordinate points (..., 3) in the same upright coordinates."""
        return (np.asarray(points, np.float64) @ self.rotation.as_matrix().T + self.shift).astype(np.float32)


def upright(pose: np.ndarray, transl: np.ndarray, points: np.ndarray, feet: Iterable[int],
            rest_pelvis=(0.0, 0.0, 0.0), z_up: bool = False) -> Upright:
    """Camera coordinates -> upright Y-up (``z_up``: AMASS Z-up), grounded on the lowest foot point.

    ``points`` (N, J, 3): the body's points in camera coordinates (joints, or vertices), of which
    ``feet`` index the ones that touch the ground. ``rest_pelvis``: the body model's pelvis at rest (zero
    pose and translation); the model rotates about it, so the translation of the turned body is
    R (rest_pelvis + transl) - rest_pelvis. The first frame's pelvis is moved over the origin.
    """
    rotation = UPRIGHT_TO_Z_UP * CAMERA_TO_UPRIGHT if z_up else CAMERA_TO_UPRIGHT
    up = 2 if z_up else 1
    rest_pelvis = np.asarray(rest_pelvis, np.float64)
    pelvis = rotation.apply(np.asarray(transl, np.float64) + rest_pelvis)
    turned = np.asarray(points, np.float64) @ rotation.as_matrix().T
    shift = np.zeros(3)
    if len(turned):
        shift = -pelvis[0]
        shift[up] = -turned[:, list(feet), up].min()
    pose = np.array(pose, np.float32)
    if len(pose):
        pose[:, :3] = (rotation * Rotation.from_rotvec(pose[:, :3])).as_rotvec()
    return Upright(rotation, shift, pose, (pelvis + shift - rest_pelvis).astype(np.float32),
                   (turned + shift).astype(np.float32))


# --- joints ----------------------------------------------------------------------------------------

def rest_kinematics(pose: np.ndarray, pelvis: np.ndarray, rest=SMPL_REST) -> np.ndarray:
    """SMPL joints (N, P/3, 3) of axis-angle ``pose`` (N, P) on a rest skeleton (J, 3) [default: ``SMPL_REST``;
    a body model's own: ``BodyModel.rest_joints``], the pelvis at ``pelvis`` (N, 3). The rest skeleton is in
    the SMPL frame (y up), so the joints come out in the frame the global orientation maps into."""
    count = pose.shape[1] // 3
    rest = np.asarray(rest, np.float64)[:count]
    frames = len(pose)
    local = Rotation.from_rotvec(np.asarray(pose, np.float64).reshape(-1, 3))
    matrices = local.as_matrix().reshape(frames, count, 3, 3)
    world = np.empty_like(matrices)
    joints = np.empty((frames, count, 3))
    for j in range(count):
        parent = SMPL_PARENTS[j]
        if parent < 0:
            world[:, j] = matrices[:, j]
            joints[:, j] = pelvis
        else:
            world[:, j] = world[:, parent] @ matrices[:, j]
            joints[:, j] = joints[:, parent] + world[:, parent] @ (rest[j] - rest[parent])
    return joints.astype(np.float32)


def load_body(motion: dict, models) -> tuple[object | None, str]:
    """The motion's body model, or None and why not (one line)."""
    from ..geometry.body import load_model, model_dir
    try:
        return load_model(model_dir(models), motion["body_model"]), ""
    except PrepareError as exc:
        return None, str(exc)


def model_params(motion: dict) -> dict:
    pose, body_model = motion["pose"], motion["body_model"]
    params = {"global_orient": pose[:, :3], "body_pose": pose[:, 3:3 + BODY_POSE_SIZE[body_model]],
              "transl": motion["transl"]}
    if "betas" in motion:
        params["betas"] = np.broadcast_to(motion["betas"], (len(pose), len(motion["betas"])))
    return params


def rest_pelvis(model, motion: dict) -> np.ndarray:
    """The body model's pelvis at zero pose and translation (for the motion's shape)."""
    betas = np.asarray(motion["betas"], np.float32)[None] if "betas" in motion else np.zeros((1, 10), np.float32)
    return model.rest_pelvis(betas)[0].astype(np.float64)


@dataclass
class Body:
    """A motion's joints in camera coordinates, with where they came from."""

    smpl: np.ndarray  # (N, P/3, 3): SMPL joints (24 for SMPL, 22 body joints for SMPL-X)
    ground: np.ndarray  # (N, J, 3): the points that define the ground
    feet: tuple[int, ...]  # indices into ground
    rest_pelvis: np.ndarray
    source: str  # "the SMPLX body model", or "the SMPL rest skeleton ..."
    model: object | None = None
    missing: str = ""  # why there is no body model


def body_of(motion: dict, models=None) -> Body:
    """The motion's joints: through the body model when its files are present, else the rest skeleton."""
    model, why = load_body(motion, models)
    count = motion["pose"].shape[1] // 3
    if model is None:
        joints = rest_kinematics(motion["pose"], motion["transl"])
        return Body(joints, joints, SMPL_FEET, np.zeros(3), "the SMPL rest skeleton (approximate bone lengths)",
                    missing=why)
    from ..geometry.body import TO_BODY_25
    everything = model.all_joints(model_params(motion))
    return Body(everything[:, :count], everything[:, list(TO_BODY_25[motion["body_model"]])], BODY_25_FEET,
                rest_pelvis(model, motion), f"the {motion['body_model'].upper()} body model", model)


# --- writers -----------------------------------------------------------------------------------------

def format_for(path: Path, fmt: str | None) -> str:
    """The output format: ``fmt`` when given, else from the file name's ending."""
    if fmt:
        return fmt
    name = path.name.lower()
    for suffix, found in sorted(SUFFIXES.items(), key=lambda item: -len(item[0])):
        if name.endswith(suffix):
            return found
    raise PrepareError(path, f"unknown output suffix {path.suffix or '(none)'!r}: use "
                             f"{', '.join(SUFFIXES)}, or --format mesh with a folder")


def _actions(motion: dict) -> dict:
    """The npz keys of the actions: codes, names and [start, end) frames."""
    codes = np.asarray(motion["actions"])
    frames = len(motion["pose"])
    ends = np.asarray(motion.get("ends", even_ends(len(codes), frames)), np.int64)
    return {"actions": codes, "action_names": np.asarray(motion.get("names", codes)),
            "action_start": np.concatenate([[0], ends[:-1]]).astype(np.int64), "action_end": ends,
            "action_timing": np.array(motion.get("timing", "even"))}


def even_ends(count: int, frames: int) -> list[int]:
    """The end frames of ``count`` actions that split ``frames`` evenly (frame t belongs to t*count//frames)."""
    return [-(-(i + 1) * frames // count) for i in range(count)]


def write_npz(path: Path, motion: dict, models=None, say: Say = _quiet) -> None:
    """The motion as generated, in camera coordinates (the shards' convention): pose, transl, fps, the
    actions with their frames and, with a body model, BODY_25 joints (N, 25, 3)."""
    arrays = {"pose": motion["pose"], "transl": motion["transl"], "fps": np.float32(motion["fps"]),
              **_actions(motion), "coordinates": np.array(CAMERA), "body_model": np.array(motion["body_model"])}
    model, why = load_body(motion, models)
    if model is None:
        say(f"note: {path}: BODY_25 joints left out for want of a body model ({why})")
    else:
        arrays["joints"] = model.joints(model_params(motion)).astype(np.float32)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez(f, **arrays)


def write_amass(path: Path, motion: dict, models=None, say: Say = _quiet) -> None:
    """An AMASS-style npz in Z-up coordinates: ``poses`` (N, 156) SMPL-H style (the 22 body joints of the
    motion, zero finger rotations; SMPL's two hand joints have no SMPL-H counterpart and are dropped),
    ``trans`` (N, 3), ``betas`` (16, zeros: the mean shape), ``gender``, ``mocap_framerate``, the actions,
    and ``coordinates``, ``source_model``."""
    body = body_of(motion, models)
    moved = upright(motion["pose"], motion["transl"], body.ground, body.feet, body.rest_pelvis, z_up=True)
    poses = np.zeros((len(moved.pose), AMASS_POSE_SIZE), np.float32)
    poses[:, :66] = moved.pose[:, :66]
    if body.model is None:
        say(f"note: {path}: trans is the pelvis position, for want of a body model to place its rest pelvis "
            f"({body.missing})")
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez(f, poses=poses, trans=moved.transl, betas=np.zeros(AMASS_BETAS, np.float32),
                 gender=np.array("neutral"), mocap_framerate=np.float64(motion["fps"]), **_actions(motion),
                 coordinates=np.array(Z_UP), source_model=np.array(motion["body_model"]))


def write_joints(path: Path, motion: dict, models=None, say: Say = _quiet) -> str:
    """SMPL joint positions (N, 24 for SMPL or 22 for SMPL-X, 3), upright, metres, as .npy (the
    HumanML3D / ACTOR layout; their first 22 are the body joints). Returns where they came from."""
    body = body_of(motion, models)
    moved = upright(motion["pose"], motion["transl"], body.ground, body.feet, body.rest_pelvis)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.save(f, moved.apply(body.smpl))
    say(f"note: {path}: joints from {body.source}" + (f", for want of a body model ({body.missing})"
                                                        if body.model is None else ""))
    return body.source


def write_bvh(path: Path, motion: dict) -> None:
    """A BVH file, upright (Y-up, centimetres): the SMPL joint tree of the pose's joints on the
    ``SMPL_REST`` skeleton, ZYX Euler channels (intrinsic: R = Rz Ry Rx), the root translated; each
    frame's values in the order the hierarchy lists the joints."""
    pose = motion["pose"]
    count = pose.shape[1] // 3
    joints = rest_kinematics(pose, motion["transl"])  # the rest skeleton's pelvis is at transl
    moved = upright(pose, motion["transl"], joints, [j for j in SMPL_FEET if j < count])
    rest = np.array(SMPL_REST)[:count] * 100  # centimetres
    children = {j: [c for c in range(count) if SMPL_PARENTS[c] == j] for j in range(count)}
    lines, order = ["HIERARCHY"], []  # order: the joints as the hierarchy lists them, as the frames' values go

    def joint(j: int, depth: int) -> None:
        order.append(j)
        pad = "  " * depth
        offset = rest[j] - (rest[SMPL_PARENTS[j]] if j else 0)
        lines.append(f"{pad}{'ROOT' if j == 0 else 'JOINT'} {SMPL_JOINTS[j]}")
        lines.append(f"{pad}{{")
        lines.append(f"{pad}  OFFSET {offset[0]:.4f} {offset[1]:.4f} {offset[2]:.4f}")
        channels = "6 Xposition Yposition Zposition Zrotation Yrotation Xrotation" if j == 0 else \
            "3 Zrotation Yrotation Xrotation"
        lines.append(f"{pad}  CHANNELS {channels}")
        for c in children[j]:
            joint(c, depth + 1)
        if not children[j]:
            lines.extend([f"{pad}  End Site", f"{pad}  {{", f"{pad}    OFFSET 0.0000 5.0000 0.0000", f"{pad}  }}"])
        lines.append(f"{pad}}}")

    joint(0, 0)
    euler = Rotation.from_rotvec(moved.pose.reshape(-1, 3)).as_euler("ZYX", degrees=True).reshape(len(pose), count, 3)
    lines += ["MOTION", f"Frames: {len(pose)}", f"Frame Time: {1 / float(motion['fps']):.6f}"]
    root = moved.transl * 100
    for f in range(len(pose)):
        lines.append(" ".join(f"{v:.4f}" for v in [*root[f], *euler[f, order].ravel()]))
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n")


def _posed_meshes(path: Path, motion: dict, models, chunk: int = 256):
    """(faces, an iterator of upright vertex arrays (V, 3), one per frame) through the body model."""
    body = body_of(motion, models)
    if body.model is None:
        raise PrepareError(path, f"meshes need a body model ({body.missing})")
    moved = upright(motion["pose"], motion["transl"], body.ground, body.feet, body.rest_pelvis)
    params = model_params(motion)
    _, faces = body.model.vertices({k: v[:1] for k, v in params.items()})

    def frames():
        for start in range(0, len(motion["pose"]), chunk):
            vertices, _ = body.model.vertices({k: v[start:start + chunk] for k, v in params.items()})
            yield from moved.apply(vertices)
    return faces, frames()


def write_meshes(folder: Path, motion: dict, models=None) -> int:
    """One upright .ply per frame of the posed body mesh (``frame_000000.ply``, ...)."""
    import trimesh
    faces, frames = _posed_meshes(folder, motion, models)
    folder.mkdir(parents=True, exist_ok=True)
    count = 0
    for count, vertices in enumerate(frames, 1):
        trimesh.Trimesh(vertices, faces, process=False).export(folder / f"frame_{count - 1:06d}.ply")
    return count


def write_mesh_archive(path: Path, frames: Iterable[np.ndarray], faces: np.ndarray, info: dict) -> int:
    """A .zip of one binary PLY per frame (``frame_000000.ply``, ...) and ``motion.json`` (``info`` with
    the frame count): an animated mesh as one file, readable by any tool that opens PLY."""
    import trimesh
    count = 0
    with atomic_path(path) as tmp, zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as archive:
        for count, vertices in enumerate(frames, 1):
            mesh = trimesh.Trimesh(vertices, faces, process=False)
            archive.writestr(f"frame_{count - 1:06d}.ply", mesh.export(file_type="ply"))
        archive.writestr("motion.json", json.dumps({**info, "frames": count}, indent=1, sort_keys=True))
    return count


def write_mesh_zip(path: Path, motion: dict, models=None) -> int:
    """The posed body mesh of every frame, upright, in one .zip (``write_mesh_archive``)."""
    faces, frames = _posed_meshes(path, motion, models)
    actions = _actions(motion)
    spans = zip(actions["actions"], actions["action_names"], actions["action_start"], actions["action_end"])
    info = {"fps": float(motion["fps"]), "coordinates": UPRIGHT, "body_model": motion["body_model"],
            "actions": [{"code": str(c), "name": str(n), "start": int(s), "end": int(e)} for c, n, s, e in spans]}
    return write_mesh_archive(path, frames, faces, info)


def write(path: Path, motion: dict, fmt: str, models=None, say: Say = _quiet) -> None:
    """Write ``motion`` in format ``fmt`` (``format_for``)."""
    if fmt == "npz":
        write_npz(path, motion, models, say)
    elif fmt == "amass":
        write_amass(path, motion, models, say)
    elif fmt == "joints":
        write_joints(path, motion, models, say)
    elif fmt == "bvh":
        write_bvh(path, motion)
    elif fmt == "mesh" and path.suffix.lower() == ".zip":
        write_mesh_zip(path, motion, models)
    elif fmt == "mesh":
        write_meshes(path, motion, models)
    else:
        raise PrepareError(path, f"unknown output format {fmt!r}")


# --- preview ------------------------------------------------------------------------------------------

def frame_labels(names, ends, frames: int) -> list[str]:
    """The name of the action under way at each frame (``ends``: cumulative end frames)."""
    index = np.searchsorted(np.asarray(ends), np.arange(frames), side="right")
    return [str(names[min(i, len(names) - 1)]) for i in index]


def render_frames(joints: np.ndarray, parents, labels: list[str], size: int = 360) -> Iterable[np.ndarray]:
    """RGB images (size, 2 size, 3) of upright joints (N, J, 3): the front view (from the camera: x, y)
    beside the side view (z, y), the ground line, the root's path so far (joint 0: how far the body has
    travelled), and each frame's label written at the top."""
    import cv2
    margin = 0.15
    low, high = joints.reshape(-1, 3).min(0), joints.reshape(-1, 3).max(0)
    low[1] = min(low[1], 0.0)
    span = float(max((high - low).max(), 0.5)) * (1 + 2 * margin)
    centre = (low + high) / 2
    scale = size / span

    def pixel(u, v, cu, cv):
        return round(size / 2 + (u - cu) * scale), round(size / 2 - (v - cv) * scale)

    for f, (frame, label) in enumerate(zip(joints, labels)):
        image = np.full((size, 2 * size, 3), 255, np.uint8)
        for panel, (axis, cu) in enumerate(((0, centre[0]), (2, centre[2]))):
            x0 = panel * size
            ground = pixel(0, 0, 0, centre[1])[1]
            cv2.line(image, (x0, ground), (x0 + size - 1, ground), (170, 170, 170), 1)
            path = [(x0 + px, py) for px, py in (pixel(p[axis], p[1], cu, centre[1]) for p in joints[:f + 1, 0])]
            cv2.polylines(image, [np.int32(path)], False, (120, 200, 120), 2, cv2.LINE_AA)
            points = [(x0 + px, py) for px, py in (pixel(p[axis], p[1], cu, centre[1]) for p in frame)]
            for j, parent in enumerate(parents[:len(frame)]):
                if parent >= 0:
                    cv2.line(image, points[parent], points[j], (40, 90, 200), 2, cv2.LINE_AA)
            for point in points:
                cv2.circle(image, point, 3, (200, 60, 40), -1, cv2.LINE_AA)
        cv2.line(image, (size, 0), (size, size - 1), (210, 210, 210), 1)
        cv2.putText(image, label, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(image, "front", (8, size - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (120, 120, 120), 1, cv2.LINE_AA)
        cv2.putText(image, "side", (size + 8, size - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (120, 120, 120), 1,
                    cv2.LINE_AA)
        yield image


def check_preview(path: Path) -> str:
    """The preview's suffix, one of ``PREVIEWS``."""
    suffix = path.suffix.lower()
    if suffix not in PREVIEWS:
        raise PrepareError(path, f"unknown preview suffix {path.suffix or '(none)'!r}: use {', '.join(PREVIEWS)}")
    return suffix


def write_video(path: Path, images: Iterable[np.ndarray], fps: float) -> int:
    """RGB images as an .mp4 (OpenCV, mp4v) or an animated .gif (Pillow); returns the frame count."""
    suffix = check_preview(path)
    images = iter(images)
    first = next(images, None)
    if first is None:
        raise PrepareError(path, "no frames to preview")
    count = 1
    with atomic_path(path) as tmp:
        if suffix == ".gif":
            count = _write_gif(tmp, first, images, fps)
        else:
            import cv2
            height, width = first.shape[:2]
            staging = tmp.with_name(tmp.name + suffix)  # OpenCV picks the container by the file name
            writer = cv2.VideoWriter(os.fspath(staging), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (width, height))
            try:
                if not writer.isOpened():
                    raise PrepareError(path, "OpenCV cannot write mp4 here; use a .gif preview")
                writer.write(np.ascontiguousarray(first[:, :, ::-1]))
                for image in images:
                    writer.write(np.ascontiguousarray(image[:, :, ::-1]))
                    count += 1
                writer.release()
                os.replace(staging, tmp)
            finally:
                writer.release()
                staging.unlink(missing_ok=True)
    return count


def _gif_parts(image) -> tuple[bytes, bytes]:
    """A one-frame GIF from Pillow, cut into its header with the colour table, and its image (descriptor
    and LZW data), without the extensions between them and the trailer after."""
    import io
    buffer = io.BytesIO()
    image.save(buffer, format="GIF", optimize=False)
    data = buffer.getvalue()
    at = 13 + (3 << ((data[10] & 7) + 1) if data[10] & 0x80 else 0)
    head = data[:at]
    while data[at] == 0x21:  # an extension: its label, then sub-blocks up to one of length 0
        at += 2
        while data[at]:
            at += data[at] + 1
        at += 1
    return head, data[at:-1]


def _write_gif(path: Path, first: np.ndarray, images, fps: float) -> int:
    """An animated GIF written a frame at a time, so that memory holds one frame however long the motion
    (Pillow's animated save holds them all): every frame in one palette, the first frame's 128 main colours
    and a 5 x 5 x 5 grid of the rest (within 32 of any colour), encoded by Pillow and written after a graphic
    control block with the frame's delay. Returns the frame count."""
    from PIL import Image
    levels = (0, 64, 128, 191, 255)
    grid = [c for r in levels for g in levels for b in levels for c in (r, g, b)]
    palette = Image.new("P", (1, 1))
    palette.putpalette(Image.fromarray(first).quantize(128, dither=Image.Dither.NONE).getpalette()[:3 * 128] + grid)

    def indexed(frame: np.ndarray):
        return Image.fromarray(frame).quantize(palette=palette, dither=Image.Dither.NONE)

    head, image = _gif_parts(indexed(first))
    delay = max(round(100 / fps), 2).to_bytes(2, "little")  # in 1/100 s
    control = b"\x21\xf9\x04\x04" + delay + b"\x00\x00"  # disposal: keep the frame; no transparency
    count = 1
    with open(path, "wb") as out:
        out.write(b"GIF89a" + head[6:] + b"\x21\xff\x0bNETSCAPE2.0\x03\x01\x00\x00\x00")  # loop for ever
        out.write(control + image)
        for frame in images:
            out.write(control + _gif_parts(indexed(frame))[1])
            count += 1
        out.write(b"\x3b")
    return count


def write_preview(path: Path, motion: dict, models=None) -> int:
    """A skeleton animation of the motion (upright, front and side views) with the action under way
    written on each frame."""
    body = body_of(motion, models)
    moved = upright(motion["pose"], motion["transl"], body.ground, body.feet, body.rest_pelvis)
    actions = _actions(motion)
    labels = frame_labels(actions["action_names"], actions["action_end"], len(motion["pose"]))
    return write_video(path, render_frames(moved.apply(body.smpl), SMPL_PARENTS, labels), float(motion["fps"]))
