"""HDF5 motion shards, schema version 1: writer and random-access reader.

Columnar: every frame of every sequence in one dataset per quantity (``/frames/*``), sequences and
actions as tables that point into it. Written with ``track_times=False`` so equal content gives
equal bytes. Uncompressed contiguous data reads with plain h5py; compressed shards need hdf5plugin.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from .errors import PrepareError

SCHEMA = "prepare.motion-shard"
SCHEMA_VERSION = 1
FRAME_FIELDS = {"pose": np.float32, "transl": np.float32, "joints": np.float32, "keypoints": np.float32,
                "source_frame": np.int64}
SEQUENCE_FIELDS = {"name": str, "video": str, "start": np.int64, "length": np.int64, "fps": np.float32,
                   "betas": np.float32}
ACTION_FIELDS = {"sequence": np.int64, "label": np.int64, "start": np.int64, "end": np.int64}
COMPRESSION = ("none", "blosc-lz4", "zstd", "gzip")


@dataclass
class Sequence:
    """One sequence: frames (N, ...) and its ordered actions [(code, start, end)] in frames."""

    name: str
    video: str
    fps: float
    betas: np.ndarray
    pose: np.ndarray
    transl: np.ndarray
    joints: np.ndarray
    keypoints: np.ndarray
    source_frame: np.ndarray
    actions: list[tuple[str, int, int]]

    def __len__(self) -> int:
        return len(self.source_frame)


def _filters(compression: str) -> dict:
    if compression == "none":
        return {}
    if compression == "gzip":
        return {"compression": "gzip", "compression_opts": 4, "shuffle": True}
    import hdf5plugin

    if compression == "blosc-lz4":
        return dict(hdf5plugin.Blosc(cname="lz4", clevel=5, shuffle=hdf5plugin.Blosc.SHUFFLE))
    if compression == "zstd":
        return dict(hdf5plugin.Blosc(cname="zstd", clevel=3, shuffle=hdf5plugin.Blosc.SHUFFLE))
    raise ValueError(f"unknown compression {compression!r} (one of {', '.join(COMPRESSION)})")


class ShardWriter:
    """Write one shard sequence by sequence, holding one sequence in memory at a time.

    The frame datasets are created at their final size (``frames`` rows) and filled in order; the
    sequence, action and class tables are written on ``close``. Labels index into ``classes``.
    """

    def __init__(self, path: str | os.PathLike, frames: int, pose_size: int, classes: list[tuple[str, str]], *,
                 dataset: str, split: str, body_model: str, compression: str = "none"):
        self.classes = classes
        self._codes = {code: i for i, (code, _) in enumerate(classes)}
        self._filters = _filters(compression)
        self._file = h5py.File(path, "w", libver="earliest")
        self._file.attrs.update(schema=SCHEMA, schema_version=SCHEMA_VERSION, dataset=dataset, split=split,
                                body_model=body_model)
        shapes = {"pose": (pose_size,), "transl": (3,), "joints": (25, 3), "keypoints": (25, 3), "source_frame": ()}
        self._frames = {name: self._create(f"frames/{name}", (frames,) + shapes[name], FRAME_FIELDS[name])
                        for name in FRAME_FIELDS}
        self._rows = 0
        self._table_rows: list[tuple[str, str, int, int, float, np.ndarray]] = []  # one per sequence
        self._actions: list[tuple[int, int, int, int]] = []

    def _create(self, name, shape, dtype):
        options = {}
        if self._filters and shape[0]:
            row = int(np.prod(shape[1:], dtype=np.int64)) * np.dtype(dtype).itemsize
            options = dict(self._filters, chunks=(min(shape[0], max(1, (1 << 18) // row)),) + shape[1:])
        return self._file.create_dataset(name, shape=shape, dtype=dtype, track_times=False, **options)

    def _table(self, name, data, dtype):
        if dtype is str:
            data, dtype = np.array(data, dtype=object), h5py.string_dtype()
        else:
            data = np.asarray(data, dtype)
        self._file.create_dataset(name, data=data, dtype=dtype, track_times=False)

    def add(self, sequence: Sequence) -> None:
        rows = slice(self._rows, self._rows + len(sequence))
        for name, dataset in self._frames.items():
            dataset[rows] = getattr(sequence, name)
        self._actions += [(len(self._table_rows), self._codes[c], a, b) for c, a, b in sequence.actions]
        self._table_rows.append((sequence.name, sequence.video, rows.start, len(sequence), sequence.fps,
                                 sequence.betas))
        self._rows = rows.stop

    def close(self) -> None:
        total = self._frames["pose"].shape[0]
        if self._rows != total:
            raise ValueError(f"{self._file.filename}: {self._rows} frames added, {total} declared")
        columns = list(zip(*self._table_rows)) or [[]] * 6
        for (field, dtype), values in zip(SEQUENCE_FIELDS.items(), columns):
            if field == "betas":
                values = np.stack(values) if values else np.zeros((0, 10))
            self._table(f"sequences/{field}", list(values) if dtype is str else values, dtype)
        table = np.array(self._actions, np.int64).reshape(-1, 4)
        for j, field in enumerate(ACTION_FIELDS):
            self._table(f"actions/{field}", table[:, j], np.int64)
        self._table("classes/code", [c for c, _ in self.classes], str)
        self._table("classes/name", [n for _, n in self.classes], str)
        self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, kind, *exc):
        if kind is None:
            self.close()
        else:
            self._file.close()


def write(path: str | os.PathLike, sequences: list[Sequence], classes: list[tuple[str, str]], *,
          dataset: str, split: str, body_model: str, compression: str = "none") -> None:
    """Write sequences (in order) to one shard; labels index into ``classes`` [(code, name)]."""
    pose_size = sequences[0].pose.shape[1] if sequences else 72
    with ShardWriter(path, sum(len(q) for q in sequences), pose_size, classes, dataset=dataset, split=split,
                     body_model=body_model, compression=compression) as writer:
        for sequence in sequences:
            writer.add(sequence)


class ShardReader:
    """Random access to the sequences of one shard, by index or name, without loading the shard."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        try:
            self._file = h5py.File(self.path, "r")
        except OSError as exc:
            raise PrepareError(self.path, f"not a readable HDF5 shard ({exc})") from None
        f = self._file
        if f.attrs.get("schema") != SCHEMA or int(f.attrs.get("schema_version", -1)) != SCHEMA_VERSION:
            raise PrepareError(self.path, f"not a {SCHEMA} v{SCHEMA_VERSION} shard")
        try:
            import hdf5plugin  # noqa: F401  (registers the filters of compressed shards)
        except ImportError:
            pass
        self.attrs = dict(f.attrs)
        self.names = list(f["sequences/name"].asstr()[:])
        self.videos = list(f["sequences/video"].asstr()[:])
        self.starts = f["sequences/start"][:]
        self.lengths = f["sequences/length"][:]
        self.fps = f["sequences/fps"][:]
        self.betas = f["sequences/betas"][:]
        self.classes = list(zip(f["classes/code"].asstr()[:], f["classes/name"].asstr()[:]))
        table = np.stack([f[f"actions/{k}"][:] for k in ACTION_FIELDS], axis=1) if len(f["actions/sequence"]) \
            else np.zeros((0, 4), np.int64)
        self.actions: list[list[tuple[str, int, int]]] = [[] for _ in self.names]
        for seq, label, a, b in table:
            self.actions[seq].append((self.classes[label][0], int(a), int(b)))
        self._index = {name: i for i, name in enumerate(self.names)}

    def __len__(self) -> int:
        return len(self.names)

    def __getitem__(self, key: int | str) -> Sequence:
        i = self._index[key] if isinstance(key, str) else int(key)
        if not -len(self) <= i < len(self):
            raise IndexError(f"{self.path}: sequence {key} out of range ({len(self)} sequences)")
        i %= len(self)
        rows = slice(int(self.starts[i]), int(self.starts[i] + self.lengths[i]))
        frames = {k: self._file[f"frames/{k}"][rows] for k in FRAME_FIELDS}
        return Sequence(self.names[i], self.videos[i], float(self.fps[i]), self.betas[i], actions=self.actions[i],
                        **frames)

    def __iter__(self):
        return (self[i] for i in range(len(self)))

    def frame_rows(self) -> dict[str, int]:
        """Rows of each ``/frames`` dataset (all equal in a sound shard)."""
        return {k: int(self._file[f"frames/{k}"].shape[0]) for k in FRAME_FIELDS}

    def close(self) -> None:
        self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
