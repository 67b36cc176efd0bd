"""A toy shard set of three classes, each a distinct pose held with a little sway, in every order.

``write(folder)`` writes a train and a test shard and their manifest; ``nearest_class`` is the rule
that recognises a frame's class from its pose (the nearest of the three held poses).
"""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np

from prepare.core import manifest
from prepare.outputs import shards

CLASSES = [("c000", "arm up"), ("c001", "leg out"), ("c002", "bend")]
HELD = np.zeros((3, 72), np.float32)  # the pose of each class: one joint turned by 1.2 rad
HELD[0, 16 * 3 + 2] = 1.2  # left shoulder about z
HELD[1, 2 * 3 + 2] = -1.2  # right hip about z
HELD[2, 3 * 3 + 0] = 1.2  # spine about x


EVEN = ((25, 45),) * 3  # frames per action, by class: each class as long as the others
UNEVEN = ((15, 25), (35, 45), (60, 80))  # each class its own duration


def sequence(rng: np.random.Generator, order: tuple[int, ...], name: str, durations=EVEN) -> shards.Sequence:
    """The actions of ``order`` one after another, of ``durations[class]`` (low, high) frames each, blended
    over 6 frames."""
    lengths = np.array([rng.integers(durations[c][0], durations[c][1] + 1) for c in order])
    frames = int(lengths.sum())
    target = np.concatenate([np.repeat(HELD[c][None], n, 0) for c, n in zip(order, lengths)])
    kernel = np.ones(6) / 6
    pose = np.stack([np.convolve(np.pad(target[:, j], 3, mode="edge"), kernel, "same")[3:-3]
                     for j in range(72)], 1)
    pose = (pose + 0.03 * np.sin(np.arange(frames) / 4)[:, None] + rng.normal(0, 0.01, pose.shape)).astype(np.float32)
    ends = np.cumsum(lengths)
    actions = [(CLASSES[c][0], int(e - n), int(e)) for c, n, e in zip(order, lengths, ends)]
    zeros = np.zeros((frames, 25, 3), np.float32)
    return shards.Sequence(name=name, video=name, fps=30.0, betas=np.zeros(10, np.float32), pose=pose,
                           transl=np.zeros((frames, 3), np.float32), joints=zeros, keypoints=zeros,
                           source_frame=np.arange(frames, dtype=np.int64), actions=actions, rate="30", source_rate="30",
                           action_seconds=[(a / 30, b / 30) for _, a, b in actions])


def write(folder: Path, per_order: int = 8, seed: int = 0, durations=EVEN) -> Path:
    """Every order of one, two and three distinct classes, ``per_order`` sequences each (train), one (test);
    each action of its class's ``durations``."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    orders = [o for k in (1, 2, 3) for o in itertools.permutations(range(3), k)]
    entries = []
    for split, count in (("train", per_order), ("test", 1)):
        sequences = [sequence(rng, order, f"{split}{i}_{n}", durations) for i, order in enumerate(orders)
                     for n in range(count)]
        shards.write(folder / f"{split}-00000.h5", sequences, CLASSES, dataset="toy", split=split, body_model="smpl")
        entries.append({"file": f"{split}-00000.h5", "split": split, "sequences": len(sequences),
                        "frames": sum(len(s) for s in sequences)})
    manifest.write_json(folder / "manifest.json", {
        "schema": shards.SCHEMA, "schema_version": shards.SCHEMA_VERSION, "dataset": "toy", "body_model": "smpl",
        "fingerprint": f"toy-{seed}",
        "classes": [{"code": c, "name": n} for c, n in CLASSES], "shards": entries})
    return folder


def nearest_class(pose: np.ndarray) -> np.ndarray:
    """(T,) the class of each frame of an axis-angle pose (T, 72): the nearest held pose."""
    return np.argmin(((pose[:, None, :] - HELD[None]) ** 2).sum(-1), 1)


def found(pose: np.ndarray, min_run: int = 5) -> list[int]:
    """The classes of the frames in order, runs shorter than ``min_run`` frames left out, repeats merged."""
    labels = nearest_class(pose)
    runs = [(int(c), len(list(g))) for c, g in itertools.groupby(labels)]
    kept = [c for c, n in runs if n >= min_run]
    return [c for i, c in enumerate(kept) if i == 0 or kept[i - 1] != c]
