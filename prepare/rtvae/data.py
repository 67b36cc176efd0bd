"""Training data from prepare's shards: windows of motion with their ordered actions.

Each item is a window of at most ``num_frames`` frames of one sequence: x (T, F) = the 6D rotation of
every joint plus the root translation relative to the window's first frame, the ordered action labels
(K,) and per-frame membership (T, K). ``collate`` pads a list of items into a batch with masks.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset, WeightedRandomSampler

from ..errors import PrepareError
from ..manifest import read_json
from ..shards import ShardReader
from .rotation import axis_angle_to_6d


def features(pose: np.ndarray, transl: np.ndarray) -> torch.Tensor:
    """(T, P) axis-angle and (T, 3) metres -> (T, P/3*6 + 3): 6D rotations, translation from frame 0."""
    pose = torch.as_tensor(pose, dtype=torch.float32)
    six = axis_angle_to_6d(pose.reshape(len(pose), -1, 3)).reshape(len(pose), -1)
    transl = torch.as_tensor(transl, dtype=torch.float32)
    return torch.cat([six, transl - transl[:1]], dim=1)


class MotionDataset(Dataset):
    """The sequences of one split of a shard set that carry at least one action.

    mode "multi": windows with all the actions in them (at most ``max_actions`` when given);
    mode "single": the frames of one action (ACTOR), cut to ``num_frames``.
    """

    def __init__(self, shards: str | Path, split: str = "train", num_frames: int = 80, mode: str = "multi",
                 max_actions: int | None = None):
        self.root = Path(shards)
        try:
            self.manifest = read_json(self.root / "manifest.json")
        except FileNotFoundError:
            raise PrepareError(self.root / "manifest.json", "no shard manifest; run `prepare shard` first") from None
        self.classes = [c["code"] for c in self.manifest["classes"]]
        self.class_names = [c["name"] for c in self.manifest["classes"]]
        self.num_frames, self.mode, self.max_actions = num_frames, mode, max_actions
        self.readers = [ShardReader(self.root / s["file"]) for s in self.manifest["shards"] if s["split"] == split]
        self.index = [(r, i) for r, reader in enumerate(self.readers) for i in range(len(reader)) if reader.actions[i]]
        if not self.index:
            raise PrepareError(self.root, f"no {split} sequence with an action in these shards")
        self.pose_dim = self.readers[0][0].pose.shape[1]
        self.fps = float(np.median([self.readers[r].fps[i] for r, i in self.index]))
        self.labels = [[self.classes.index(a[0]) for a in self.readers[r].actions[i]] for r, i in self.index]
        self._load = functools.lru_cache(maxsize=4096)(self._read)

    def __len__(self) -> int:
        return len(self.index)

    def _read(self, i: int):
        r, j = self.index[i]
        seq = self.readers[r][j]
        return seq.pose, seq.transl, seq.actions

    def weights(self) -> np.ndarray:
        """Sampling weights: inversely proportional to how often a sequence's action labels occur."""
        counts = np.bincount([label for labels in self.labels for label in set(labels)], minlength=len(self.classes))
        weights = np.array([np.mean([1.0 / counts[label] for label in labels]) for labels in self.labels])
        return weights / weights.sum()

    def sampler(self, num_samples: int, generator: torch.Generator | None = None) -> WeightedRandomSampler:
        """A class-balanced sampler for a DataLoader."""
        return WeightedRandomSampler(self.weights().tolist(), num_samples, replacement=True, generator=generator)

    def item(self, i: int, rng: np.random.Generator) -> dict:
        """Sequence i: a random window (or action) drawn with ``rng``."""
        pose, transl, actions = self._load(i)
        length = len(pose)
        if self.mode == "single":
            label, a, b = actions[rng.integers(len(actions))]
            start = int(rng.integers(a, max(a, b - self.num_frames) + 1))
            end = min(b, start + self.num_frames)
            actions = [(label, 0, end - start)]
        else:
            def window(start):
                end = min(length, start + self.num_frames)
                return start, end, [(label, max(a, start) - start, min(b, end) - start) for label, a, b in actions
                                    if max(a, start) < min(b, end)]

            start, end, inside = window(int(rng.integers(0, max(0, length - self.num_frames) + 1)))
            if not inside:  # the window missed every action: start at the first one instead
                start, end, inside = window(actions[0][1])
            actions = sorted(inside, key=lambda x: (x[1], x[0]))[: self.max_actions]
        membership = torch.zeros(end - start, len(actions), dtype=torch.bool)
        for k, (_, a, b) in enumerate(actions):
            membership[a:b, k] = True
        return {"x": features(pose[start:end], transl[start:end]), "membership": membership,
                "labels": torch.tensor([self.classes.index(label) for label, _, _ in actions], dtype=torch.long)}

    def __getitem__(self, i: int) -> dict:
        return self.item(i, np.random.default_rng(i))  # a fixed window per index: evaluation is repeatable


def collate(items: list[dict]) -> dict:
    """Pad items of unequal length and action count into a batch with masks.

    x (B, T, F), mask (B, T), lengths (B,), labels (B, K), label_mask (B, K), membership (B, T, K),
    action_end (B, K) one past the last frame of each action.
    """
    b = len(items)
    t = max(len(it["x"]) for it in items)
    k = max(len(it["labels"]) for it in items)
    f = items[0]["x"].shape[1]
    batch = {"x": torch.zeros(b, t, f), "mask": torch.zeros(b, t, dtype=torch.bool),
             "lengths": torch.tensor([len(it["x"]) for it in items]),
             "labels": torch.zeros(b, k, dtype=torch.long), "label_mask": torch.zeros(b, k, dtype=torch.bool),
             "membership": torch.zeros(b, t, k, dtype=torch.bool), "action_end": torch.zeros(b, k, dtype=torch.long)}
    for n, it in enumerate(items):
        length, count = len(it["x"]), len(it["labels"])
        batch["x"][n, :length] = it["x"]
        batch["mask"][n, :length] = True
        batch["labels"][n, :count] = it["labels"]
        batch["label_mask"][n, :count] = True
        batch["membership"][n, :length, :count] = it["membership"]
        frames = torch.arange(length)[:, None].expand(length, count)
        batch["action_end"][n, :count] = torch.where(it["membership"], frames + 1, 0).amax(0) if length else 0
    return batch
