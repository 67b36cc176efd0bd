"""A shard folder as a PyTorch dataset: ``ShardFolder`` opens the folder, ``ShardDataset`` reads a split.

A shard folder (``WORK/shards``) holds ``manifest.json`` and the HDF5 shards it lists per split. The
folder may be a symbolic link that is switched to a newer generation at any moment, so it is resolved
once, on opening, and the manifest and every shard are read from that resolved path: a dataset never
mixes two generations.

Frames are in camera coordinates (x right, y down, z forward) in metres, joints in BODY_25 order, and
action ranges are half-open [start, end) frames (``prepare.outputs.shards.CONVENTIONS``). Readers open their
HDF5 files lazily, once per process, so a dataset works with any DataLoader worker start method.

Example::

    from torch.utils.data import DataLoader
    from prepare.outputs.dataset import ShardDataset

    data = ShardDataset("build/sample/shards", "train", window=60, stride=30, pad=True, rotation="6d")
    for batch in DataLoader(data, batch_size=16, shuffle=True, num_workers=4):
        batch["pose"]     # (16, 60, 144): the 6D rotation of the global orientation, then of each body joint
        batch["joints"]   # (16, 60, 25, 3) BODY_25 joints, metres
        batch["mask"]     # (16, 60): True on the window's frames, False on padding past the sequence's end
        batch["actions"]  # (16, 60, C): frame t lies in an action of class data.classes[c]
"""

from __future__ import annotations

import os
import weakref
from pathlib import Path

import torch
from torch.utils.data import Dataset

from ..core.errors import PrepareError
from ..core.manifest import lease, read_json
from ..geometry.rotation import axis_angle_to_6d
from .shards import MANIFEST, SCHEMA, ShardReader, clip_actions, plain_shard_name

ROTATIONS = ("axis-angle", "6d")


def pose_6d(pose) -> torch.Tensor:
    """(T, 3J) axis-angle -> (T, 6J) float32: each joint's rotation as the first two columns of its matrix."""
    pose = torch.as_tensor(pose, dtype=torch.float32)
    return axis_angle_to_6d(pose.reshape(len(pose), -1, 3)).reshape(len(pose), -1)


def membership(ranges: list[tuple[int, int]], frames: int) -> torch.Tensor:
    """(frames, K) bool: whether frame t lies in the half-open range [start, end) k."""
    t = torch.arange(frames)[:, None]
    starts = torch.tensor([a for a, _ in ranges], dtype=torch.long).reshape(1, -1)
    ends = torch.tensor([b for _, b in ranges], dtype=torch.long).reshape(1, -1)
    return (t >= starts) & (t < ends)


def window_starts(length: int, window: int | None = None, stride: int | None = None, pad: bool = False) -> list[int]:
    """The first frames of a sequence's windows: one every ``stride`` frames (default ``window``) that
    fits in ``length`` frames; with ``pad`` also the next one, which runs past the end, if frames at the
    end are left over (a sequence shorter than the window gives one such window). No ``window``: the
    whole sequence."""
    if window is None:
        return [0]
    stride = stride or window
    starts = list(range(0, length - window + 1, stride))
    tail = starts[-1] + stride if starts else 0
    if pad and tail < length and (not starts or starts[-1] + window < length):
        starts.append(tail)
    return starts


class ShardFolder:
    """A shard folder, resolved once: its manifest, classes, and the shard readers of each split.

    While it is open (in any process it is passed to), its generation of WORK/shards stays on disk,
    however many times `prepare shard` writes a new one."""

    def __init__(self, folder: str | os.PathLike):
        self.root = self._hold(Path(folder))
        self.shown = Path(folder)  # as given (WORK/shards, not the generation it resolves to): for messages
        path = self.shown / MANIFEST
        try:
            self.manifest = read_json(self.root / MANIFEST)  # the generation held, whatever WORK/shards points to now
        except PrepareError as exc:  # damaged: named as given
            raise PrepareError(path, exc.problem) from None
        except (FileNotFoundError, NotADirectoryError):
            inner = self.root / "shards"
            if (inner / MANIFEST).is_file():  # a WORK folder given for its shards
                raise PrepareError(path, f"no shard manifest; did you mean {Path(folder) / 'shards'}?") from None
            raise PrepareError(path, "no shard manifest; run `prepare shard` first") from None
        if not isinstance(self.manifest, dict) or self.manifest.get("schema") != SCHEMA:
            raise PrepareError(path, f"not a {SCHEMA} manifest")
        strange = [s.get("file") for s in self.manifest.get("shards", []) if not plain_shard_name(s.get("file"))]
        if strange:
            raise PrepareError(path, f"names the shard {str(strange[0])[:80]!r}: not a plain file name in its folder")
        self.classes = [c["code"] for c in self.manifest["classes"]]
        self.class_names = [c["name"] for c in self.manifest["classes"]]

    def _hold(self, folder: Path) -> Path:
        """``folder`` resolved, with a lease on the generation it resolved to. It is resolved again once leased,
        until both agree: new generations published in between could have removed the first one."""
        for _ in range(100):
            root = folder.resolve()
            fd = lease(root)
            if folder.resolve() == root:
                if fd is not None:
                    weakref.finalize(self, os.close, fd)
                return root
            if fd is not None:
                os.close(fd)
        raise PrepareError(folder, "switched to a new generation on every try to open it; try again")

    def __setstate__(self, state: dict) -> None:  # a worker process takes its own lease on the same generation
        self.__dict__.update(state)
        self._hold(self.root)

    @property
    def splits(self) -> list[str]:
        return sorted({s["split"] for s in self.manifest["shards"]})

    def readers(self, split: str) -> list[ShardReader]:
        """The readers of a split's shards, in the manifest's order (no file stays open)."""
        return [ShardReader(self.root / s["file"]) for s in self.manifest["shards"] if s["split"] == split]

    def __repr__(self) -> str:
        return f"ShardFolder({os.fspath(self.root)!r}, dataset={self.manifest.get('dataset')!r}, splits={self.splits})"


class ShardDataset(Dataset):
    """The frames of one split of a shard folder, as whole sequences or fixed windows.

    ``window`` frames every ``stride`` frames (default: windows side by side); ``pad`` also yields the
    windows that run past a sequence's end, zero-padded (otherwise a sequence shorter than the window
    gives none). Without ``window`` an item is a whole sequence (items differ in length: batch them one
    at a time or with your own collate). ``rotation="6d"`` gives ``pose`` as 6D rotations.

    An item: ``name`` and ``start`` (the sequence and the window's first frame in it), ``pose`` (T, P)
    axis-angle or (T, 2P) 6D, ``transl`` (T, 3), ``joints`` (T, 25, 3), ``keypoints`` (T, 25, 3),
    ``betas`` (10,), ``mask`` (T,) True on real frames, ``actions`` (T, C) per-frame membership in each
    class of ``classes``. ``window_actions(i)`` gives item i's ordered actions [(code, start, end)].
    """

    def __init__(self, folder: str | os.PathLike | ShardFolder, split: str = "train", *, window: int | None = None,
                 stride: int | None = None, pad: bool = False, rotation: str = "axis-angle"):
        if rotation not in ROTATIONS:
            raise ValueError(f"rotation {rotation!r}: one of {', '.join(ROTATIONS)}")
        for option, value in (("window", window), ("stride", stride)):
            if value is not None and value < 1:
                raise ValueError(f"{option} {value}: a window needs at least one frame")
        if stride is not None and window is None:
            raise ValueError("stride without window: give the window's length")
        self.folder = folder if isinstance(folder, ShardFolder) else ShardFolder(folder)
        self.split, self.window, self.stride, self.pad, self.rotation = split, window, stride, pad, rotation
        self.classes, self.class_names = self.folder.classes, self.folder.class_names
        self._class_index = {code: c for c, code in enumerate(self.classes)}
        self.readers = self.folder.readers(split)
        if not self.readers:
            raise PrepareError(self.folder.shown / MANIFEST,
                               f"no shards of split {split!r} (splits: {', '.join(self.folder.splits) or 'none'})")
        self.index = [(r, j, start) for r, reader in enumerate(self.readers)
                      for j, length in enumerate(reader.lengths)
                      for start in window_starts(int(length), window, stride, pad)]

    def __len__(self) -> int:
        return len(self.index)

    def _bounds(self, i: int) -> tuple[ShardReader, int, int, int]:
        r, j, start = self.index[i]
        reader = self.readers[r]
        return reader, j, start, self.window or int(reader.lengths[j])

    def window_actions(self, i: int) -> list[tuple[str, int, int]]:
        """Item i's ordered actions (code, start, end), cut to the window and counted from its first frame."""
        reader, j, start, size = self._bounds(i)
        return clip_actions(reader.actions[j], start, start + size)

    def __getitem__(self, i: int) -> dict:
        reader, j, start, size = self._bounds(i)
        seq = reader.window(j, start, start + size)
        pose = pose_6d(seq.pose) if self.rotation == "6d" else torch.from_numpy(seq.pose)
        inside = membership([(a, b) for _, a, b in seq.actions], size)
        actions = torch.zeros(size, len(self.classes), dtype=torch.bool)
        for k, (code, _, _) in enumerate(seq.actions):
            actions[:, self._class_index[code]] |= inside[:, k]

        def padded(x) -> torch.Tensor:
            x = torch.as_tensor(x)
            return torch.cat([x, x.new_zeros((size - len(x),) + x.shape[1:])])

        return {"name": seq.name, "start": start, "pose": padded(pose), "transl": padded(seq.transl),
                "joints": padded(seq.joints), "keypoints": padded(seq.keypoints), "betas": torch.from_numpy(seq.betas),
                "mask": torch.arange(size) < len(seq), "actions": actions}

    def __repr__(self) -> str:
        return (f"ShardDataset({os.fspath(self.folder.root)!r}, split={self.split!r}, items={len(self)}, "
                f"window={self.window}, stride={self.stride or self.window}, pad={self.pad}, "
                f"rotation={self.rotation!r})")
