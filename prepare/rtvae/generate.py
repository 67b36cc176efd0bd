"""Generate motion for any ordered list of actions and any number of frames.

Actions are named by code (``c097``) or by name: a class whose name is the given text, or the one
class the checkpoint was trained on whose name contains it (case-insensitive, e.g. ``walk``). The
motion is in camera coordinates, as the shards; ``prepare.outputs.export`` writes it out (npz, AMASS npz,
BVH, joint positions, meshes, previews).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..core.errors import PrepareError
from ..geometry.rotation import six_d_to_axis_angle
from .model import frame_ends
from .train import load, smoke_test, torch_threads


def parse_actions(text: str, frames: int | None) -> tuple[list[str], list[int] | None, int]:
    """``c097:60,c151:90,c083`` -> (actions, ends, frames): each action's code (or name, see
    ``resolve_actions``) with an optional frame count.

    Only the last may omit its count, and takes the rest of ``frames``; when every count is given they
    must sum to ``frames``, which may then be left out (None). Without any count, ends is None: only the
    total length is known, and ``frames`` must be given.
    """
    parts = [p.strip() for p in text.split(",")]
    if not parts or not all(p.partition(":")[0].strip() for p in parts):
        raise PrepareError(None, f"--actions {text!r}: expected CODE[:FRAMES],... e.g. c097:60,c151:90,c083 "
                                 f"(a class name instead of a code works too)")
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


def resolve_actions(actions: list[str], classes: list[str], names: list[str] | None,
                    trained: list[str]) -> list[str]:
    """The codes of ``actions``, each a code or a class name (or a unique part of one), case-insensitive.

    A name is looked for among the classes the checkpoint was trained on; a class of the dataset the
    checkpoint never saw, an unknown action and a part of several names are each a one-line error.
    """
    if not actions:
        raise PrepareError(None, "no actions given")
    names = list(names) if names else list(classes)
    name_of = dict(zip(classes, names))
    return [_resolve(action, classes, name_of, trained) for action in actions]


def _resolve(action: str, classes, name_of: dict, trained: list[str]) -> str:
    wanted = " ".join(action.split()).lower()
    exact = [c for c in classes if wanted in (c.lower(), " ".join(name_of[c].split()).lower())]
    found = exact or [c for c in trained if wanted in name_of[c].lower()]
    if len(found) > 1:
        raise PrepareError(None, f"action {action!r} matches several classes: "
                                 f"{', '.join(f'{c} ({name_of[c]})' for c in found)}; give its code")
    if found and found[0] in trained:
        return found[0]
    unseen = found or [c for c in classes if wanted in name_of[c].lower()]
    knows = ", ".join(trained)
    if unseen:
        which = ", ".join(f"{c} ({name_of[c]})" for c in unseen)
        raise PrepareError(None, f"action {which}: in the dataset, but this checkpoint was never trained on it; "
                                 f"it knows {knows}")
    raise PrepareError(None, f"unknown action {action}; this checkpoint knows {knows} "
                             f"({'; '.join(name_of[c] for c in trained)})")


def to_pose(features: torch.Tensor, pose_dim: int) -> tuple[np.ndarray, np.ndarray]:
    """(N, F) features -> axis-angle pose (N, P) and translation (N, 3)."""
    joints = pose_dim // 3
    six = features[:, : joints * 6].reshape(len(features), joints, 6)
    pose = six_d_to_axis_angle(six).reshape(len(features), pose_dim)
    return pose.cpu().numpy().astype(np.float32), features[:, joints * 6:].cpu().numpy().astype(np.float32)


def generate(checkpoint: str | Path, actions: list[str], frames: int, seed: int = 0, device: str = "cpu",
             chunk: int = 64, ends: list[int] | None = None) -> dict:
    """Pose and translation for ``frames`` frames of ``actions`` (codes or names, ``resolve_actions``)
    from a trained checkpoint; ``ends``: the cumulative end frame of each action (``parse_actions``), or
    None (the model decides the timing; the motion then records the split its decoder followed).

    Returns pose (N, P), transl (N, 3) in camera coordinates, actions (codes), names, ends, timing
    ("given", "decided" by the model from its latents, or "even": a model that splits the frames evenly),
    fps, body_model and note (a line when the checkpoint is a smoke test, ``train.smoke_test``)."""
    if frames < 1:
        raise PrepareError(None, "--frames must be at least 1")
    with torch_threads(0):
        return _generate(checkpoint, actions, frames, seed, device, chunk, ends)


def _generate(checkpoint, actions, frames, seed, device, chunk, ends) -> dict:
    net, state = load(checkpoint, device)
    classes = state["classes"]
    names = state.get("class_names") or classes
    codes = resolve_actions(actions, classes, names, state["trained_classes"])
    labels = torch.tensor([classes.index(c) for c in codes], device=device)
    generator = torch.Generator(device=device).manual_seed(seed)
    pose_dim = state["model_config"]["pose_dim"]
    pose = np.empty((frames, pose_dim), np.float32)
    transl = np.empty((frames, 3), np.float32)
    at = 0
    try:
        plan = net.plan(labels, frames, generator=generator, ends=ends)
        for block in net.play(plan, chunk=chunk):
            pose[at:at + len(block)], transl[at:at + len(block)] = to_pose(block, pose_dim)
            at += len(block)
    except ValueError as exc:
        raise PrepareError(checkpoint, str(exc)) from None
    decided = ends if ends is not None else frame_ends(plan["batch"]["bounds"][0].cpu())
    decides = net.cfg.model.startswith("rtvae") and net.cfg.durations == "learned"
    timing = "given" if ends is not None else "decided" if decides else "even"
    return {"pose": pose, "transl": transl, "actions": np.array(codes),
            "names": np.array([names[classes.index(c)] for c in codes]),
            "ends": np.array(decided, np.int64), "timing": timing, "fps": np.float32(state["fps"]),
            "body_model": state["body_model"], "note": smoke_test(state["step"], state.get("sequences"))}
