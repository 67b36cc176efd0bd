"""Generate motion for any ordered list of actions and any number of frames, and write it out.

Outputs: ``npz`` (pose (N, P) axis-angle, transl (N, 3), actions, fps, and BODY_25 joints (N, 25, 3)
when a body model is available), ``bvh`` (a skeleton a 3D tool can open), ``mesh`` (the posed body
per frame as .ply, through trimesh, when a body model is available).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from ..errors import PrepareError
from ..joints import BODY_POSE_SIZE, SMPL_JOINTS, SMPL_PARENTS, SMPL_REST
from .rotation import six_d_to_axis_angle
from .train import load, torch_threads


def parse_actions(text: str, frames: int | None) -> tuple[list[str], list[int] | None, int]:
    """``c097:60,c151:90,c083`` -> (codes, ends, frames): each action's code with an optional frame count.

    Only the last may omit its count, and takes the rest of ``frames``; when every count is given they
    must sum to ``frames``, which may then be left out (None). Without any count, ends is None: only the
    total length is known, and ``frames`` must be given.
    """
    parts = [p.strip() for p in text.split(",")]
    if not parts or not all(p.partition(":")[0].strip() for p in parts):
        raise PrepareError(None, f"--actions {text!r}: expected CODE[:FRAMES],... e.g. c097:60,c151:90,c083")
    codes = [p.partition(":")[0].strip() for p in parts]
    counts = [p.partition(":")[2].strip() if ":" in p else None for p in parts]
    if all(c is None for c in counts):
        if frames is None:
            raise PrepareError(None, f"--actions {text!r}: give --frames, or a frame count for each action")
        return codes, None, frames
    if any(c is None for c in counts[:-1]):
        raise PrepareError(None, f"--actions {text!r}: only the last action may omit its frame count")
    if not all(c.isdigit() and int(c) > 0 for c in counts if c is not None):
        raise PrepareError(None, f"--actions {text!r}: a frame count must be a whole number > 0")
    ends = np.cumsum([int(c) for c in counts if c is not None]).tolist()
    if counts[-1] is not None:
        if frames is not None and ends[-1] != frames:
            raise PrepareError(None, f"--actions {text!r}: the frame counts sum to {ends[-1]}, not --frames {frames}")
        return codes, ends, ends[-1]
    if frames is None:
        raise PrepareError(None, f"--actions {text!r}: give --frames, or a frame count for the last action too")
    if ends[-1] >= frames:
        raise PrepareError(None, f"--actions {text!r}: the frame counts sum to {ends[-1]}, leaving no frame for "
                                 f"the last action of --frames {frames}")
    return codes, ends + [frames], frames


def labels_for(codes: list[str], classes: list[str], trained: list[str]) -> list[int]:
    """Class indices of action codes; the checkpoint knows the classes it was trained on."""
    unknown = [c for c in codes if c not in trained]
    if unknown:
        raise PrepareError(None, f"unknown action {', '.join(unknown)}; this checkpoint knows {', '.join(trained)}")
    if not codes:
        raise PrepareError(None, "no actions given")
    return [classes.index(c) for c in codes]


def to_pose(features: torch.Tensor, pose_dim: int) -> tuple[np.ndarray, np.ndarray]:
    """(N, F) features -> axis-angle pose (N, P) and translation (N, 3)."""
    joints = pose_dim // 3
    six = features[:, : joints * 6].reshape(len(features), joints, 6)
    pose = six_d_to_axis_angle(six).reshape(len(features), pose_dim)
    return pose.cpu().numpy().astype(np.float32), features[:, joints * 6:].cpu().numpy().astype(np.float32)


def generate(checkpoint: str | Path, actions: list[str], frames: int, seed: int = 0, device: str = "cpu",
             chunk: int = 64, ends: list[int] | None = None) -> dict:
    """Pose and translation for ``frames`` frames of ``actions`` (codes) from a trained checkpoint;
    ``ends``: the cumulative end frame of each action (``parse_actions``), or None."""
    if frames < 1:
        raise PrepareError(None, "--frames must be at least 1")
    with torch_threads(0):
        return _generate(checkpoint, actions, frames, seed, device, chunk, ends)


def _generate(checkpoint, actions, frames, seed, device, chunk, ends) -> dict:
    net, state = load(checkpoint, device)
    labels = torch.tensor(labels_for(actions, state["classes"], state["trained_classes"]), device=device)
    generator = torch.Generator(device=device).manual_seed(seed)
    pose_dim = state["model_config"]["pose_dim"]
    pose = np.empty((frames, pose_dim), np.float32)
    transl = np.empty((frames, 3), np.float32)
    at = 0
    try:
        for block in net.generate(labels, frames, chunk=chunk, generator=generator, ends=ends):
            pose[at:at + len(block)], transl[at:at + len(block)] = to_pose(block, pose_dim)
            at += len(block)
    except ValueError as exc:
        raise PrepareError(checkpoint, str(exc)) from None
    return {"pose": pose, "transl": transl, "actions": np.array(actions), "fps": np.float32(state["fps"]),
            "body_model": state["body_model"]}


def _model_params(pose: np.ndarray, transl: np.ndarray, body_model: str) -> dict:
    return {"global_orient": pose[:, :3], "body_pose": pose[:, 3:3 + BODY_POSE_SIZE[body_model]], "transl": transl}


def body_joints(motion: dict, models: str | os.PathLike | None):
    """BODY_25 joints (N, 25, 3) through the body model, or None when no model is available."""
    from ..body import BodyModel, model_dir
    try:
        model = BodyModel(model_dir(models), motion["body_model"])
    except PrepareError:
        return None
    return model.joints(_model_params(motion["pose"], motion["transl"], motion["body_model"]))


def write_npz(path: Path, motion: dict, models=None) -> None:
    joints = body_joints(motion, models)
    arrays = {k: motion[k] for k in ("pose", "transl", "actions", "fps")}
    if joints is not None:
        arrays["joints"] = joints.astype(np.float32)
    with open(path, "wb") as f:
        np.savez(f, **arrays)


def write_bvh(path: Path, motion: dict) -> None:
    """A BVH file: the SMPL joint tree (the first P/3 joints) with ZYX Euler channels, root translated."""
    pose, transl, fps = motion["pose"], motion["transl"], float(motion["fps"])
    count = pose.shape[1] // 3
    rest = np.array(SMPL_REST)[:count] * 100  # centimetres
    children = {j: [c for c in range(count) if SMPL_PARENTS[c] == j] for j in range(count)}
    lines = ["HIERARCHY"]

    def joint(j: int, depth: int) -> None:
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
    euler = Rotation.from_rotvec(pose.reshape(-1, 3)).as_euler("ZYX", degrees=True).reshape(len(pose), count, 3)
    lines += ["MOTION", f"Frames: {len(pose)}", f"Frame Time: {1 / fps:.6f}"]
    root = transl * 100 + rest[0]
    for f in range(len(pose)):
        values = list(root[f]) + list(euler[f].ravel())
        lines.append(" ".join(f"{v:.4f}" for v in values))
    path.write_text("\n".join(lines) + "\n")


def write_meshes(folder: Path, motion: dict, models=None) -> int:
    """One .ply per frame of the posed body mesh."""
    import trimesh

    from ..body import BodyModel, model_dir
    model = BodyModel(model_dir(models), motion["body_model"])
    folder.mkdir(parents=True, exist_ok=True)
    params = _model_params(motion["pose"], motion["transl"], motion["body_model"])
    for start in range(0, len(motion["pose"]), 256):
        vertices, faces = model.vertices({k: v[start:start + 256] for k, v in params.items()})
        for i, v in enumerate(vertices):
            trimesh.Trimesh(v, faces, process=False).export(folder / f"frame_{start + i:06d}.ply")
    return len(motion["pose"])
