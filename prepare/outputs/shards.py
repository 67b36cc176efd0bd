"""HDF5 motion shards, schema version 2: writers and random-access reader.

Two writers make the same bytes: ``ShardWriter`` builds a shard sequence by sequence in one process (any
compression); ``lay_out`` writes an uncompressed shard's tables first and gives a ``Slot`` per sequence,
which any process fills in place, in any order.

Columnar: every frame of every sequence in one dataset per quantity (``/frames/*``), sequences and
actions as tables that point into it. Written with ``track_times=False`` so equal content gives
equal bytes. Uncompressed contiguous data reads with plain h5py; compressed shards need hdf5plugin.

Version 2 states the conventions as file attributes (``CONVENTIONS``): camera coordinates (x right,
y down, z forward) in metres, joints and keypoints in BODY_25 order, actions as half-open
[start, end) frame ranges. Version 1 shards hold the same conventions without saying so; the reader
reads both and gives every shard's ``attrs`` the conventions.

The reader opens the HDF5 file only when frames are first read, once per process, and pickles
without it: it works in ``spawn`` and ``forkserver`` worker processes (PyTorch's DataLoader).
"""

from __future__ import annotations

import errno
import io
import os
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from ..core import params as settings
from ..core.errors import PrepareError
from ..geometry.joints import BODY_25
from ..core.manifest import write_bytes
from ..rules.scores import SCORES
from ..rules.segments import exact_fps

SCHEMA = "prepare.motion-shard"
MANIFEST = "manifest.json"  # a shard folder's list of its shards, totals and classes
SCHEMA_VERSION = 2
READS_VERSIONS = (1, 2)
# File attributes of a version 2 shard that say how to read the frames.
CONVENTIONS = {
    "coordinates": "camera: x right, y down, z forward",
    "units": "metres (joints, transl)",
    "rotations": "axis-angle in radians (pose: global orientation, then the body joints in the body model's order)",
    "keypoints": "OpenPose pixels (x, y) and confidence",
    "joint_order": "BODY_25",
    "joint_names": ", ".join(BODY_25),
    "action_ranges": "half-open [start, end) frames of the sequence",
    "time_base": "frame k of a sequence is at source_frame[0] / source_rate + k / rate seconds of its video; "
                 "actions/start_seconds, end_seconds are the annotation's own times in the video",
}
FRAME_FIELDS = {"pose": np.float32, "transl": np.float32, "joints": np.float32, "keypoints": np.float32,
                "source_frame": np.int64}
MOTION = ("pose", "transl", "joints")  # finite in every row: a kept frame's body is placed (betas too, per sequence)
UNKNOWN_AS_NAN = ("keypoints",)  # NaN where there are none (mocap), never infinite; and the scores
SEQUENCE_FIELDS = {"name": str, "video": str, "start": np.int64, "length": np.int64, "fps": np.float32,
                   "betas": np.float32, "rate": str, "source_rate": str}  # rates as rationals: "30000/1001"
ACTION_FIELDS = {"sequence": np.int64, "label": np.int64, "start": np.int64, "end": np.int64}
ACTION_SECONDS = ("start_seconds", "end_seconds")  # float64, NaN where the annotation's times are unknown
COMPRESSION = ("none", "blosc-lz4", "zstd", "gzip")
settings.register({"shard.compression": settings.one_of(*COMPRESSION)})
# Per-frame motion scores (prepare.rules.scores), float32 at /frames/scores/<name>; NaN where unknown.


@dataclass(repr=False)
class Sequence:
    """One sequence: frames (N, ...) and its ordered actions [(code, start, end)]: half-open frame ranges.

    ``rate`` is the sequence's frame rate and ``source_rate`` its video's, as rationals ("30000/1001"; equal
    unless the shards were resampled); ``action_seconds`` the annotated [(start, end)] of each action.
    """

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
    rate: str = ""
    source_rate: str = ""
    action_seconds: list[tuple[float, float]] = field(default_factory=list)
    scores: dict[str, np.ndarray] = field(default_factory=dict)  # name -> (N,), of scores.SCORES

    def __len__(self) -> int:
        return len(self.source_frame)

    def __repr__(self) -> str:
        return (f"Sequence(name={self.name!r}, video={self.video!r}, frames={len(self)}, fps={self.fps:g}, "
                f"actions={len(self.actions)})")


def _rational(fps: float) -> str:
    return str(exact_fps(fps))


def clip_actions(actions: list[tuple[str, int, int]], start: int, stop: int) -> list[tuple[str, int, int]]:
    """The actions that overlap frames [start, stop), cut to them and counted from ``start``."""
    return [(code, max(a, start) - start, min(b, stop) - start) for code, a, b in actions
            if max(a, start) < min(b, stop)]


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


GATHER_ROWS = 1 << 14  # frames a writer gathers before writing them (about 15 MB): few writes, little memory


@dataclass(frozen=True)
class Entry:
    """What a shard's tables hold of a sequence, all known before its frames: the tables are written from
    these (by ``ShardWriter`` on closing, by ``lay_out`` first)."""

    name: str
    video: str
    length: int
    fps: float
    rate: str
    source_rate: str
    actions: tuple[tuple[str, int, int], ...]
    action_seconds: tuple[tuple[float, float], ...]


def entry(sequence: Sequence) -> Entry:
    """A sequence's row of the tables (its rate from its fps where it has none)."""
    rate = sequence.rate or _rational(sequence.fps)
    seconds = tuple(sequence.action_seconds) or ((np.nan, np.nan),) * len(sequence.actions)
    return Entry(sequence.name, sequence.video, len(sequence), sequence.fps, rate, sequence.source_rate or rate,
                 tuple(sequence.actions), seconds)


def _fields(path: Path, sequence: Sequence) -> dict[str, np.ndarray]:
    """A sequence's rows of each frame dataset (``frames/...``), checked: a bug upstream stops here."""
    fields = {f"frames/{name}": getattr(sequence, name) for name in FRAME_FIELDS}
    fields.update({f"frames/scores/{name}": sequence.scores[name] if name in sequence.scores
                   else np.full(len(sequence), np.nan) for name in SCORES})
    broken = [name for name in (*MOTION, "betas") if not np.isfinite(getattr(sequence, name)).all()] + \
        [name for name in fields if name.split("/")[-1] in UNKNOWN_AS_NAN or name.startswith("frames/scores/")
         if np.isinf(fields[name]).any()]
    if broken:  # a bug upstream: what the shards keep was judged and placed
        raise ValueError(f"{path}: sequence {sequence.name}: {broken[0]} holds values that are not finite")
    uneven = [name for name, values in fields.items() if len(values) != len(sequence)]
    if uneven:
        raise ValueError(f"{path}: sequence {sequence.name} has {len(sequence)} frames but {uneven[0]} has "
                         f"{len(fields[uneven[0]])}")
    return fields


class _Building:
    """A shard's HDF5 file under construction in ``image`` (a file object): its attributes, its frame datasets
    at their final size, and on ``tables`` the sequence, action and class tables."""

    def __init__(self, image, frames: int, pose_size: int, classes: list[tuple[str, str]], *, dataset: str,
                 split: str, body_model: str, compression: str):
        self.classes = classes
        self._filters = _filters(compression)
        self.file = h5py.File(image, "w", libver="earliest")
        self.file.attrs.update(schema=SCHEMA, schema_version=SCHEMA_VERSION, dataset=dataset, split=split,
                               body_model=body_model, **CONVENTIONS)
        shapes = {"pose": (pose_size,), "transl": (3,), "joints": (25, 3), "keypoints": (25, 3), "source_frame": ()}
        self.frames = {f"frames/{name}": self._create(f"frames/{name}", (frames,) + shapes[name], FRAME_FIELDS[name])
                       for name in FRAME_FIELDS}
        self.frames.update({f"frames/scores/{name}": self._create(f"frames/scores/{name}", (frames,), np.float32)
                            for name in SCORES})

    def _create(self, name, shape, dtype):
        options = {}
        if self._filters and shape[0]:
            row = int(np.prod(shape[1:], dtype=np.int64)) * np.dtype(dtype).itemsize
            options = dict(self._filters, chunks=(min(shape[0], max(1, (1 << 18) // row)),) + shape[1:])
        return self.file.create_dataset(name, shape=shape, dtype=dtype, track_times=False, **options)

    def _table(self, name, data, dtype):
        if dtype is str:
            data, dtype = np.array(data, dtype=object), h5py.string_dtype()
        else:
            data = np.asarray(data, dtype)
        self.file.create_dataset(name, data=data, dtype=dtype, track_times=False)

    def tables(self, entries: list[Entry], betas: np.ndarray) -> None:
        """The sequence table (``betas``: (sequences, 10), a row each), the action table and the classes."""
        codes = {code: i for i, (code, _) in enumerate(self.classes)}
        starts = np.cumsum([0] + [e.length for e in entries])[:-1]
        columns = {"name": [e.name for e in entries], "video": [e.video for e in entries], "start": starts,
                   "length": [e.length for e in entries], "fps": [e.fps for e in entries], "betas": betas,
                   "rate": [e.rate for e in entries], "source_rate": [e.source_rate for e in entries]}
        for name, dtype in SEQUENCE_FIELDS.items():
            self._table(f"sequences/{name}", columns[name], dtype)
        table = np.array([(i, codes[c], a, b, *t) for i, e in enumerate(entries)
                          for (c, a, b), t in zip(e.actions, e.action_seconds)], np.float64).reshape(-1, 6)
        for j, name in enumerate(ACTION_FIELDS):
            self._table(f"actions/{name}", table[:, j], np.int64)
        for j, name in enumerate(ACTION_SECONDS, len(ACTION_FIELDS)):
            self._table(f"actions/{name}", table[:, j], np.float64)
        self._table("classes/code", [c for c, _ in self.classes], str)
        self._table("classes/name", [n for _, n in self.classes], str)


class ShardWriter:
    """Write one shard sequence by sequence.

    The frame datasets are created at their final size (``frames`` rows) and filled in order, some
    ``GATHER_ROWS`` rows at a time; the sequence, action and class tables are written on ``close``.
    Labels index into ``classes``. The shard is built in memory and written to ``path`` atomically, in one
    plain write on ``close`` (then ``sha256`` is its digest): HDF5 never writes to the disk itself, so a full
    disk is an ordinary ``OSError`` (h5py can crash the process when a file whose write failed is closed).
    """

    def __init__(self, path: str | os.PathLike, frames: int, pose_size: int, classes: list[tuple[str, str]], *,
                 dataset: str, split: str, body_model: str, compression: str = "none"):
        self.path = Path(path)
        self._buffer = io.BytesIO()
        self._building = _Building(self._buffer, frames, pose_size, classes, dataset=dataset, split=split,
                                   body_model=body_model, compression=compression)
        self._pending: dict[str, list[np.ndarray]] = {name: [] for name in self._building.frames}  # not yet written
        self.sha256: str | None = None  # the written file's, once closed
        self._rows = self._written = 0
        self._entries: list[Entry] = []
        self._betas: list[np.ndarray] = []

    def add(self, sequence: Sequence) -> None:
        for name, values in _fields(self.path, sequence).items():
            self._pending[name].append(values)
        self._entries.append(entry(sequence))
        self._betas.append(sequence.betas)
        self._rows += len(sequence)
        if self._rows - self._written >= GATHER_ROWS:
            self._write_pending()

    def _write_pending(self) -> None:
        """The rows added since the last time, written to each dataset in one go."""
        rows = slice(self._written, self._rows)
        if rows.stop > rows.start:
            for name, parts in self._pending.items():
                self._building.frames[name][rows] = np.concatenate(parts) if len(parts) > 1 else parts[0]
                parts.clear()
        self._written = self._rows

    def close(self) -> None:
        total = self._building.frames["frames/pose"].shape[0]
        if self._rows != total:
            raise ValueError(f"{self.path}: {self._rows} frames added, {total} declared")
        self._write_pending()
        self._building.tables(self._entries, np.stack(self._betas) if self._betas else np.zeros((0, 10)))
        self._building.file.close()
        self.sha256 = write_bytes(self.path, self._buffer.getbuffer())

    def __enter__(self):
        return self

    def __exit__(self, kind, *exc):
        if kind is None:
            self.close()
        else:
            self._building.file.close()


def write(path: str | os.PathLike, sequences: list[Sequence], classes: list[tuple[str, str]], *,
          dataset: str, split: str, body_model: str, compression: str = "none") -> None:
    """Write sequences (in order) to one shard; labels index into ``classes`` [(code, name)]."""
    pose_size = sequences[0].pose.shape[1] if sequences else 72
    with ShardWriter(path, sum(len(q) for q in sequences), pose_size, classes, dataset=dataset, split=split,
                     body_model=body_model, compression=compression) as writer:
        for sequence in sequences:
            writer.add(sequence)


class _Recorder(io.RawIOBase):
    """A file object that keeps what is written to it as (offset, bytes), in order, and reads it back: a file
    image with holes where nothing was written."""

    def __init__(self):
        self.writes: list[tuple[int, bytes]] = []
        self.position = self.size = 0

    def readable(self) -> bool:
        return True

    def writable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        self.position = offset + {io.SEEK_SET: 0, io.SEEK_CUR: self.position, io.SEEK_END: self.size}[whence]
        return self.position

    def tell(self) -> int:
        return self.position

    def write(self, data) -> int:
        data = bytes(data)
        self.writes.append((self.position, data))
        self.position += len(data)
        self.size = max(self.size, self.position)
        return len(data)

    def readinto(self, into) -> int:
        n = max(0, min(len(into), self.size - self.position))
        out = bytearray(n)
        for offset, data in self.writes:  # later writes over earlier ones, as in a file
            lo, hi = max(offset, self.position), min(offset + len(data), self.position + n)
            if lo < hi:
                out[lo - self.position:hi - self.position] = data[lo - offset:hi - offset]
        into[:n] = out
        self.position += n
        return n

    def truncate(self, size: int | None = None) -> int:
        self.size = self.position if size is None else size
        return self.size


def _write_at(fd: int, data, offset: int) -> None:
    """All of ``data`` (bytes or a contiguous array) written at ``offset`` of the open file ``fd``."""
    view = memoryview(data).cast("B")
    while view:
        done = os.pwrite(fd, view, offset)
        if not done:  # never for a regular file, short of an error; never a loop without end
            raise OSError(errno.EIO, f"wrote nothing at byte {offset}")
        view, offset = view[done:], offset + done


@dataclass(frozen=True)
class Slot:
    """Where one sequence of a laid-out shard goes: its row of the tables and its first frame row. It pickles:
    any process may fill it."""

    path: Path
    entry: Entry
    index: int  # its row of the sequence table
    row: int  # its first row of the frame datasets
    offsets: dict  # {name: (dtype, byte offset in the file)} of each frame dataset and of sequences/betas

    def fill(self, sequence: Sequence) -> None:
        """Write the sequence's frames and betas in place; it must be the sequence laid out here."""
        if (sequence.name, len(sequence)) != (self.entry.name, self.entry.length):
            raise ValueError(f"{self.path}: sequence {sequence.name} ({len(sequence)} frames) is not the one laid out "
                             f"at row {self.index} ({self.entry.name}, {self.entry.length} frames)")
        fields = {**_fields(self.path, sequence), "sequences/betas": np.asarray(sequence.betas)[None]}
        fd = os.open(self.path, os.O_WRONLY)
        try:
            for name, values in fields.items():
                if len(values):
                    dtype, offset = self.offsets[name]
                    rows = np.ascontiguousarray(values, dtype)
                    row = self.index if name == "sequences/betas" else self.row
                    _write_at(fd, rows, offset + row * (rows.nbytes // len(rows)))
        finally:
            os.close(fd)


def lay_out(path: str | os.PathLike, entries: list[Entry], pose_size: int, classes: list[tuple[str, str]], *,
            dataset: str, split: str, body_model: str) -> list[Slot]:
    """An uncompressed shard of these sequences written to ``path`` with its tables and without its frames, which
    are holes; a ``Slot`` per sequence, to fill in any order and from any process. Once every slot is filled the
    file holds the bytes ``ShardWriter`` writes for the same sequences. The file is incomplete until then: lay it
    out where no reader looks.

    The file is built as ``ShardWriter`` builds it, in memory (HDF5 never writes to the disk itself), with one
    row of each frame dataset written so that the datasets' storage is placed where the writer's first write
    places it; then its bytes are written to the disk with plain writes."""
    image = _Recorder()
    building = _Building(image, sum(e.length for e in entries), pose_size, classes, dataset=dataset, split=split,
                         body_model=body_model, compression="none")
    offsets = {}
    for name, frames in building.frames.items():
        if frames.shape[0]:
            frames[0:1] = np.zeros((1,) + frames.shape[1:], frames.dtype)
            offsets[name] = (frames.dtype, frames.id.get_offset())
    building.tables(entries, np.zeros((len(entries), 10), np.float32))
    if entries:
        offsets["sequences/betas"] = (np.dtype(np.float32), building.file["sequences/betas"].id.get_offset())
    building.file.close()
    path = Path(path)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666)
    try:
        os.ftruncate(fd, image.size)
        for offset, data in image.writes:
            _write_at(fd, data, offset)
    finally:
        os.close(fd)
    starts = np.cumsum([0] + [e.length for e in entries])
    return [Slot(path, e, i, int(starts[i]), offsets) for i, e in enumerate(entries)]


def plain_shard_name(name) -> bool:
    """A shard's name in a manifest: a plain file name in the shard folder (``train-00000.h5``)."""
    return isinstance(name, str) and name.endswith(".h5") and Path(name).name == name and name not in (".", "..") \
        and not name.startswith(".")


def foreign(f: h5py.File) -> str | None:
    """What in a shard would make a reader read outside its bytes, or walk it for ever, or None: a soft or
    external link, an object with external raw storage, a virtual dataset, a group reached by two hard links
    (a loop, or a table in two places): shards are written as a plain tree with none of them."""
    pending, seen = [("", f)], {f.id}
    while pending:
        prefix, group = pending.pop()
        for name in group:
            path = f"{prefix}/{name}"
            link = group.get(name, getlink=True)
            if not isinstance(link, h5py.HardLink):
                return f"{path} is a {type(link).__name__}"
            item = group[name]
            if isinstance(item, h5py.Group):
                if item.id in seen:
                    return f"{path} links back to a group reached before"
                seen.add(item.id)
                pending.append((path, item))
            elif isinstance(item, h5py.Dataset) and (item.external or item.is_virtual):
                return f"{path} {'is a virtual dataset' if item.is_virtual else 'keeps its data in another file'}"
    return None


SMALL_TABLES = ("sequences", "actions", "classes")  # read whole on opening a shard
INFLATION = 64  # the most a table's declared bytes may exceed the file's (compression, fill values)


def _oversized(f: h5py.File, file_bytes: int) -> str | None:
    """The first small table that declares more bytes than the file could hold, or whose rows do not
    match its group's; in words. None when they are all plausible (checked before any is read)."""
    limit = INFLATION * file_bytes + 2**20
    for group in SMALL_TABLES:
        rows = set()
        if not isinstance(f.get(group, {}), (dict, h5py.Group)):
            return f"{group} is not a group of tables"
        for name, table in f.get(group, {}).items():
            if not isinstance(table, h5py.Dataset):
                continue
            declared = table.size * table.dtype.itemsize
            if declared > limit:
                return (f"{group}/{name} declares shape {table.shape} ({declared / 2**30:.3g} GiB), more than a "
                        f"shard of {file_bytes:,} bytes can hold")
            rows.add(table.shape[0] if table.shape else None)
        if len(rows) > 1:
            return f"the tables of {group}/ have different numbers of rows ({', '.join(map(str, sorted(rows, key=str)))})"
    return None


class ShardReader:
    """Random access to the sequences of one shard, by index or name, without loading the shard.

    The small tables (names, lengths, actions, classes) are read on opening; the file is then closed
    and reopened on the first frame read in each process. A pickled reader carries no file handle. A
    shard with links, external storage or virtual datasets (``foreign``) is refused on opening.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self._file: h5py.File | None = None
        self._pid: int | None = None
        if self.path.is_symlink():
            raise PrepareError(self.path, "refused: a symbolic link, which could read any file (a shard is a file "
                                          "of its folder)")
        with self._open() as f:
            if f.attrs.get("schema") != SCHEMA:
                raise PrepareError(self.path, f"not a {SCHEMA} shard")
            outside = foreign(f)
            if outside:
                raise PrepareError(self.path, f"refused: {outside}, which would read outside the shard")
            version = int(f.attrs.get("schema_version", -1))
            if version not in READS_VERSIONS:
                raise PrepareError(self.path, f"{SCHEMA} schema version {version}; this reader reads versions "
                                              f"{', '.join(map(str, READS_VERSIONS))}")
            self.schema_version = version
            oversized = _oversized(f, self.path.stat().st_size)
            if oversized:
                raise PrepareError(self.path, f"refused: {oversized}")
            self.attrs = {**CONVENTIONS, **f.attrs}
            self.names = list(f["sequences/name"].asstr()[:])
            self.videos = list(f["sequences/video"].asstr()[:])
            self.starts = f["sequences/start"][:]
            self.lengths = f["sequences/length"][:]
            self.fps = f["sequences/fps"][:]
            self.betas = f["sequences/betas"][:]
            self.rates = (list(f["sequences/rate"].asstr()[:]) if "sequences/rate" in f
                          else [_rational(v) for v in self.fps])
            self.source_rates = list(f["sequences/source_rate"].asstr()[:]) if "sequences/source_rate" in f \
                else list(self.rates)
            seconds = (np.stack([f[f"actions/{k}"][:] for k in ACTION_SECONDS], axis=1)
                       if "actions/start_seconds" in f else np.full((len(f["actions/sequence"]), 2), np.nan))
            self.classes = list(zip(f["classes/code"].asstr()[:], f["classes/name"].asstr()[:]))
            table = np.stack([f[f"actions/{k}"][:] for k in ACTION_FIELDS], axis=1) if len(f["actions/sequence"]) \
                else np.zeros((0, 4), np.int64)
        self.actions: list[list[tuple[str, int, int]]] = [[] for _ in self.names]
        self.action_seconds: list[list[tuple[float, float]]] = [[] for _ in self.names]
        for (seq, label, a, b), (start, end) in zip(table, seconds):
            self.actions[seq].append((self.classes[label][0], int(a), int(b)))
            self.action_seconds[seq].append((float(start), float(end)))
        self._index = {name: i for i, name in enumerate(self.names)}

    def _open(self) -> h5py.File:
        try:
            import hdf5plugin  # noqa: F401  (registers the filters of compressed shards)
        except ImportError:
            pass
        try:
            return h5py.File(self.path, "r")
        except OSError as exc:
            raise PrepareError(self.path, f"not a readable HDF5 shard ({exc})") from None

    def _frames(self) -> h5py.File:
        """This process's handle on the file, opened on first use (a forked child opens its own)."""
        if self._file is None or self._pid != os.getpid():
            self._file, self._pid = self._open(), os.getpid()
        return self._file

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_file": None, "_pid": None}

    def __len__(self) -> int:
        return len(self.names)

    def __repr__(self) -> str:
        return (f"ShardReader({os.fspath(self.path)!r}, split={self.attrs.get('split')!r}, "
                f"sequences={len(self)}, frames={int(self.lengths.sum())})")

    def _position(self, key: int | str) -> int:
        if isinstance(key, str):
            if key not in self._index:
                raise KeyError(f"{self.path}: no sequence named {key!r}")
            return self._index[key]
        i = int(key)
        if not -len(self) <= i < len(self):
            raise IndexError(f"{self.path}: sequence {key} out of range ({len(self)} sequences)")
        return i % len(self)

    def __getitem__(self, key: int | str) -> Sequence:
        return self.window(key)

    def window(self, key: int | str, start: int = 0, stop: int | None = None) -> Sequence:
        """Frames [start, stop) of a sequence (all of it by default), reading only those rows; its
        actions cut to the window and counted from its first frame."""
        i = self._position(key)
        length = int(self.lengths[i])
        stop = length if stop is None else min(stop, length)
        if not 0 <= start <= stop:
            raise IndexError(f"{self.path}: frames [{start}, {stop}) of {self.names[i]} ({length} frames)")
        first = int(self.starts[i])
        f = self._frames()
        frames = {k: f[f"frames/{k}"][first + start:first + stop] for k in FRAME_FIELDS}
        scores = {k: f[f"frames/scores/{k}"][first + start:first + stop] for k in SCORES
                  if f"frames/scores/{k}" in f}
        whole = (start, stop) == (0, length)
        actions = list(self.actions[i]) if whole else clip_actions(self.actions[i], start, stop)
        return Sequence(self.names[i], self.videos[i], float(self.fps[i]), self.betas[i], actions=actions,
                        rate=self.rates[i], source_rate=self.source_rates[i],
                        action_seconds=list(self.action_seconds[i]) if whole else [], scores=scores, **frames)

    def __iter__(self):
        return (self[i] for i in range(len(self)))

    def not_finite(self, rows: int = 1 << 18) -> dict[str, int]:
        """Each float table's rows that break its rule, where any do: the motion (``MOTION``, betas) must be
        finite, the keypoints and scores never infinite (NaN: unknown); read ``rows`` rows at a time."""
        f, found = self._frames(), {}
        tables = {f"frames/{k}": np.isfinite for k in MOTION} | {"sequences/betas": np.isfinite}
        tables |= {f"frames/{k}": lambda x: ~np.isinf(x) for k in UNKNOWN_AS_NAN}
        tables |= {f"frames/scores/{k}": lambda x: ~np.isinf(x) for k in SCORES if f"frames/scores/{k}" in f}
        for name, sound in tables.items():
            table, bad = f[name], 0
            for start in range(0, table.shape[0], rows):
                chunk = table[start:start + rows]
                bad += int((~sound(chunk).reshape(len(chunk), -1).all(1)).sum())
            if bad:
                found[name] = bad
        return found

    def frame_rows(self) -> dict[str, int]:
        """Rows of each ``/frames`` dataset (all equal in a sound shard)."""
        f = self._frames()
        return {k: int(f[f"frames/{k}"].shape[0]) for k in FRAME_FIELDS}

    def close(self) -> None:
        """Close this process's handle on the file (a later frame read opens it again)."""
        if self._file is not None and self._pid == os.getpid():
            self._file.close()
        self._file = self._pid = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
