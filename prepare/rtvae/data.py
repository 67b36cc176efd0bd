"""Training data from prepare's shards: windows of motion with their ordered actions.

Each item is a window of one sequence, of a length drawn from [``min_frames``, ``num_frames``]: x (T, F)
= the 6D rotation of every joint plus the root translation relative to the window's first frame, the
ordered action labels (K,) and per-frame membership (T, K). ``collate`` pads items into a batch with masks.

The shard folder is opened through ``prepare.outputs.dataset.ShardFolder`` (resolved once; readers that open
their files lazily per process), so a dataset pickles into DataLoader workers of any start method.

Class balance (``draw``): a class first, uniformly over the classes present, then one of its action
instances, uniformly, and a window around it; so every class is the focus of equally many windows.
"""

from __future__ import annotations

import functools
from collections import Counter
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from ..outputs.dataset import ShardFolder, membership, pose_6d
from ..core.errors import PrepareError
from ..rules.splits import held_out


def features(pose: np.ndarray, transl: np.ndarray) -> torch.Tensor:
    """(T, P) axis-angle and (T, 3) metres -> (T, P/3*6 + 3): 6D rotations, translation from frame 0."""
    return rebased(stored(pose, transl))


def stored(pose: np.ndarray, transl: np.ndarray) -> torch.Tensor:
    """(T, P) axis-angle and (T, 3) metres -> the features with the translation as stored."""
    return torch.cat([pose_6d(pose), torch.as_tensor(transl, dtype=torch.float32)], dim=1)


def rebased(x: torch.Tensor) -> torch.Tensor:
    """Features (T, F) whose last three columns (the translation) start at 0 on frame 0 (a new tensor)."""
    x = x.clone()
    x[:, -3:] -= x[:1, -3:].clone()
    return x


def one_rate(rates: list[str]) -> tuple[float, list[str]]:
    """The frame rate a model of these sequences works at: their rate, or, when the shards mix rates
    (not resampled: ``shard.fps``), the most common one; and the rates found when they are mixed."""
    counts = Counter(rates)
    common = max(counts, key=lambda r: (counts[r], Fraction(r)))
    return float(Fraction(common)), sorted(counts, key=Fraction) if len(counts) > 1 else []


VALIDATION = "val"  # the split held out of train (``holdout``): where trainer settings are chosen


@dataclass(frozen=True)
class Selection:
    """Which sequences of a split a dataset keeps: the actions of ``classes`` (codes) and/or the
    ``top_classes`` most frequent in the training split (none given: every class); ``holdout``: the share
    of the train split's videos held out as the validation split (``held_out``)."""

    classes: tuple = ()
    top_classes: int = 0
    holdout: float = 0.0


class MotionDataset(Dataset):
    """The sequences of one split of a shard set that carry at least one action (of the kept classes).

    mode "multi": windows with the actions in them (at most ``max_actions`` consecutive ones when given);
    mode "single": the frames of one action (ACTOR, RTVAE-Single), cut to the drawn length.
    ``keep`` (a ``Selection``): a subset of the classes, whose others' actions are dropped (their frames
    stay, unlabelled); and the share of the train split's videos held out of it (``held_out``) as the
    validation split, ``split="val"``, which train then leaves out.
    """

    def __init__(self, shards: str | Path | ShardFolder, split: str = "train", num_frames: int = 80, mode: str = "multi",
                 max_actions: int | None = None, min_frames: int | None = None, keep: Selection = Selection()):
        self.folder = shards if isinstance(shards, ShardFolder) else ShardFolder(shards)
        self.root, self.manifest = self.folder.root, self.folder.manifest
        self.classes, self.class_names = self.folder.classes, self.folder.class_names
        self.split, self.num_frames, self.min_frames = split, num_frames, min(min_frames or num_frames, num_frames)
        self.mode, self.max_actions = mode, max_actions
        holdout = keep.holdout
        if split == VALIDATION and not holdout:
            raise PrepareError(self.folder.shown, "the validation split is held out of train: give a holdout share above 0")
        self.readers = self.folder.readers("train" if split == VALIDATION else split)
        codes = self._subset(list(keep.classes), keep.top_classes)
        self.index, self.actions = [], []
        for r, reader in enumerate(self.readers):
            for i, actions in enumerate(reader.actions):
                kept = [a for a in actions if codes is None or a[0] in codes]
                if split in ("train", VALIDATION) and holdout and held_out(reader.videos[i], holdout) != (split == VALIDATION):
                    continue
                if kept:
                    self.index.append((r, i))
                    self.actions.append(kept)
        if not self.index:
            raise PrepareError(self.folder.shown, f"no {split} sequence with an action (of the kept classes) in these shards")
        self.pose_dim = self.readers[0][0].pose.shape[1]
        self.fps, self.mixed_rates = one_rate([self.readers[r].rates[i] for r, i in self.index])
        self.labels = [[self.classes.index(a[0]) for a in actions] for actions in self.actions]
        self.occurrences: dict[int, list[tuple[int, int]]] = {}  # class -> its (sequence, action) instances
        for i, labels in enumerate(self.labels):
            for j, label in enumerate(labels):
                self.occurrences.setdefault(label, []).append((i, j))
        self.present = sorted(self.occurrences)
        self._load = functools.lru_cache(maxsize=4096)(self._read)

    def __getstate__(self) -> dict:  # the cache stays in its process
        return {k: v for k, v in self.__dict__.items() if k != "_load"}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._load = functools.lru_cache(maxsize=4096)(self._read)

    def __repr__(self) -> str:
        return (f"MotionDataset({str(self.root)!r}, split={self.split!r}, mode={self.mode!r}, sequences={len(self)}, "
                f"classes={len(self.present)}, frames={self.min_frames}-{self.num_frames})")

    def _subset(self, codes: list[str], top: int) -> set[str] | None:
        if not codes and not top:
            return None
        unknown = [c for c in codes if c not in self.classes]
        if unknown:
            raise PrepareError(self.folder.shown, f"classes: unknown code {', '.join(unknown)}")
        if top:  # the N most frequent action classes of the training split (ties by code)
            counts = Counter(a[0] for reader in self.folder.readers("train") for actions in reader.actions
                             for a in actions)
            codes = codes + [c for c, _ in sorted(counts.items(), key=lambda x: (-x[1], x[0]))[:top]]
        return set(codes)

    def __len__(self) -> int:
        return len(self.index)

    def _read(self, i: int) -> torch.Tensor:
        """Sequence i's features, its translation as stored (a window re-bases it): converted once."""
        r, j = self.index[i]
        seq = self.readers[r][j]
        return stored(seq.pose, seq.transl)

    def feature_stats(self, transform=None) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-feature mean and standard deviation over every frame of the split's sequences, of their
        features or of ``transform(features)`` (as a network reads them: ``model.to_steps``).

        Summed sequence by sequence (in float64), so memory holds one sequence, however large the split.
        """
        total = squares = None
        frames = 0
        for r, j in self.index:
            seq = self.readers[r][j]
            x = features(seq.pose, seq.transl).double()
            x = x if transform is None else transform(x)
            total = x.sum(0) if total is None else total + x.sum(0)
            squares = (x ** 2).sum(0) if squares is None else squares + (x ** 2).sum(0)
            frames += len(x)
        mean = total / frames
        variance = (squares - frames * mean ** 2).clamp_min(0) / max(frames - 1, 1)
        return mean.float(), variance.sqrt().float()

    def weights(self) -> np.ndarray:
        """Per-sequence sampling weights, inversely proportional to how often its labels occur (the
        paper's sequence-level balancing; the trainer uses ``draw``, which balances the windows)."""
        counts = np.bincount([label for labels in self.labels for label in set(labels)], minlength=len(self.classes))
        weights = np.array([np.mean([1.0 / counts[label] for label in labels]) for labels in self.labels])
        return weights / weights.sum()

    def draw(self, rng: np.random.Generator, balanced: bool = True) -> dict:
        """A training item: balanced, a window around an instance of a class drawn uniformly; else a
        random window of a uniformly drawn sequence."""
        if not balanced:
            return self.item(int(rng.integers(len(self))), rng)
        instances = self.occurrences[self.present[rng.integers(len(self.present))]]
        i, j = instances[rng.integers(len(instances))]
        return self.item(i, rng, focus=j)

    def item(self, i: int, rng: np.random.Generator, focus: int | None = None) -> dict:
        """Sequence i: a random window (or action) drawn with ``rng``, around its action ``focus`` if given."""
        x, actions = self._load(i), self.actions[i]
        length, size = len(x), int(rng.integers(self.min_frames, self.num_frames + 1))
        if self.mode == "single":
            label, a, b = actions[rng.integers(len(actions)) if focus is None else focus]
            start = int(rng.integers(a, max(a, b - size) + 1))
            end = min(b, start + size)
            actions = [(label, 0, end - start)]
        else:
            start, end, actions = self._window(actions, length, size, rng, focus)
        return {"x": rebased(x[start:end]),
                "membership": membership([(a, b) for _, a, b in actions], end - start),
                "labels": torch.tensor([self.classes.index(label) for label, _, _ in actions], dtype=torch.long)}

    def _window(self, actions, length: int, size: int, rng: np.random.Generator, focus: int | None):
        """[start, end) of ``size`` frames (overlapping action ``focus``) and its actions, relative to start."""
        if focus is None:
            low, high = 0, max(0, length - size)
        else:
            a, b = actions[focus][1:]
            high = max(0, min(b - 1, length - size))
            low = min(max(0, a - size + 1), high)

        def overlaps(start):
            end = min(length, start + size)
            return start, end, [(n, max(a, start), min(b, end)) for n, (_, a, b) in enumerate(actions)
                                if max(a, start) < min(b, end)]

        start, end, inside = overlaps(int(rng.integers(low, high + 1)))
        if not inside:  # the window missed every action: start at the first one instead
            start, end, inside = overlaps(actions[0][1])
        inside.sort(key=lambda x: (x[1], actions[x[0]][0]))
        if self.max_actions and len(inside) > self.max_actions:  # M consecutive actions, with the focus
            at = next((p for p, x in enumerate(inside) if x[0] == focus), 0)
            first = int(rng.integers(max(0, at - self.max_actions + 1), min(at, len(inside) - self.max_actions) + 1))
            inside = inside[first:first + self.max_actions]
            start, end = min(x[1] for x in inside), max(x[2] for x in inside)
        return start, end, [(actions[n][0], a - start, b - start) for n, a, b in inside]

    def __getitem__(self, i: int) -> dict:
        return self.item(i, np.random.default_rng(i))  # a fixed window per index: evaluation is repeatable


def spans(membership: torch.Tensor) -> list[tuple[int, int]]:
    """(start, end) of each action (column) of a (T, K) membership."""
    out = []
    for k in range(membership.shape[1]):
        frames = torch.nonzero(membership[:, k]).flatten()
        out.append((int(frames[0]), int(frames[-1]) + 1) if len(frames) else (0, 0))
    return out


def each_keeps_a_frame(inner: Sequence[int], frames: int) -> list[int]:
    """Cumulative ends (K,) of ``frames`` frames from K - 1 proposed inner ends, each moved just enough that
    every one of the K actions keeps a frame."""
    k = len(inner) + 1
    if not k <= frames:
        raise ValueError(f"cannot give {k} actions a frame each in {frames} frames")
    ends = []
    for i, boundary in enumerate(inner):
        low = ends[-1] + 1 if ends else 1
        ends.append(min(max(int(boundary), low), frames - (k - 1 - i)))
    return ends + [frames]


def partition(action_spans: Sequence[tuple[int, int]], frames: int) -> list[int]:
    """Cumulative ends (K,) of a partition of ``frames`` frames that follows the ordered actions' spans: each
    inner end halfway between one action's end and the next one's start."""
    if not action_spans:
        raise ValueError(f"cannot give 0 actions a frame each in {frames} frames")
    return each_keeps_a_frame([(a[1] + b[0]) // 2 for a, b in zip(action_spans, action_spans[1:])], frames)


def collate(items: list[dict]) -> dict:
    """Pad items of unequal length and action count into a batch with masks.

    x (B, T, F), mask (B, T), lengths (B,), labels (B, K), label_mask (B, K), membership (B, T, K),
    action_end (B, K) one past the last frame of each action, ends (B, K) the cumulative ends of the
    partition of the frames that follows the actions (``partition``; padding: the length), spans (B,)
    whether the decoder is told the frames of each action (the trainer hides them from some items).
    """
    b = len(items)
    t = max(len(it["x"]) for it in items)
    k = max(len(it["labels"]) for it in items)
    f = items[0]["x"].shape[1]
    batch = {"x": torch.zeros(b, t, f), "mask": torch.zeros(b, t, dtype=torch.bool),
             "lengths": torch.tensor([len(it["x"]) for it in items]),
             "labels": torch.zeros(b, k, dtype=torch.long), "label_mask": torch.zeros(b, k, dtype=torch.bool),
             "membership": torch.zeros(b, t, k, dtype=torch.bool), "action_end": torch.zeros(b, k, dtype=torch.long),
             "ends": torch.zeros(b, k, dtype=torch.long), "spans": torch.ones(b, dtype=torch.bool)}
    for n, it in enumerate(items):
        length, count = len(it["x"]), len(it["labels"])
        batch["x"][n, :length] = it["x"]
        batch["mask"][n, :length] = True
        batch["labels"][n, :count] = it["labels"]
        batch["label_mask"][n, :count] = True
        batch["membership"][n, :length, :count] = it["membership"]
        frames = torch.arange(length)[:, None].expand(length, count)
        batch["action_end"][n, :count] = torch.where(it["membership"], frames + 1, 0).amax(0) if length else 0
        batch["ends"][n] = length
        if count:
            batch["ends"][n, :count] = torch.tensor(partition(spans(it["membership"]), length))
    return batch
