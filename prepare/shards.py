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
        return len(self.pose)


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


def write(path: str | os.PathLike, sequences: list[Sequence], classes: list[tuple[str, str]], *,
          dataset: str, split: str, body_model: str, compression: str = "none") -> None:
    """Write sequences (in order) to one shard; labels index into ``classes`` [(code, name)]."""
    codes = {code: i for i, (code, _) in enumerate(classes)}
    filters = _filters(compression)
    starts = np.cumsum([0] + [len(s) for s in sequences])[:-1]
    with h5py.File(path, "w", libver="earliest") as f:
        f.attrs.update(schema=SCHEMA, schema_version=SCHEMA_VERSION, dataset=dataset, split=split,
                       body_model=body_model)

        def put(name, data, dtype):
            if dtype is str:
                f.create_dataset(name, data=np.array(data, dtype=object), dtype=h5py.string_dtype(), track_times=False)
                return
            data = np.asarray(data, dtype)
            chunked = filters and data.size and data.ndim
            options = dict(filters, chunks=(min(len(data), max(1, (1 << 18) // max(1, data[0].nbytes))),)
                           + data.shape[1:]) if chunked else {}
            f.create_dataset(name, data=data, track_times=False, **options)

        for field, dtype in FRAME_FIELDS.items():
            parts = [getattr(s, field) for s in sequences]
            width = {"pose": (sequences[0].pose.shape[1],) if sequences else (0,), "transl": (3,),
                     "joints": (25, 3), "keypoints": (25, 3), "source_frame": ()}[field]
            put(f"frames/{field}", np.concatenate(parts) if parts else np.zeros((0,) + width), dtype)
        put("sequences/name", [s.name for s in sequences], str)
        put("sequences/video", [s.video for s in sequences], str)
        put("sequences/start", starts, np.int64)
        put("sequences/length", [len(s) for s in sequences], np.int64)
        put("sequences/fps", [s.fps for s in sequences], np.float32)
        put("sequences/betas", np.stack([s.betas for s in sequences]) if sequences else np.zeros((0, 10)), np.float32)
        actions = [(i, codes[c], a, b) for i, s in enumerate(sequences) for c, a, b in s.actions]
        table = np.array(actions, np.int64).reshape(-1, 4)
        for j, field in enumerate(ACTION_FIELDS):
            put(f"actions/{field}", table[:, j], np.int64)
        put("classes/code", [c for c, _ in classes], str)
        put("classes/name", [n for _, n in classes], str)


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

    def close(self) -> None:
        self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
