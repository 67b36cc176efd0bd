"""The extract file: ``WORK/extract/<video>.h5``, one per video, written by the extract stage and read back by
filter, shard and the report (uncompressed):
    keypoints (F, 25, 3) f4   the OpenPose person that best matches the projection (x, y, confidence)
    projected (F, 25, 2) f4   the fit's BODY_25 joints projected into the image (pixels; NaN without a fit)
    pixels_per_metre (F,) f4  at the head: sx W / 2 (weak perspective) or f / Z (pinhole)
    camera (F, 4) f4          weak perspective (sx, sy, tx, ty) per frame (Charades with VIBE, PHALP or PARE fits;
                              for PROX and WHAM the ``projection`` attribute holds a pinhole camera instead: matrix,
                              distortion, mirroring; for AMASS its kind is "none": nothing is projected)
    status (F,) u1            quality.OK, NO_KEYPOINTS, NO_FIT or BAD_FIT
    score_<name> (F,) f4      the fit's motion scores (prepare.rules.scores.SCORES; NaN without a usable fit)
    why_start (R,) i8, why (R,) str   why each frame has its status, in runs: frames why_start[r] up to the
                              next run's start share why[r] ("" for OK frames; paths relative to RAW)
    pose (F, P) f4, transl (F, 3) f4, joints (F, 25, 3) f4, betas (F, 10) f4   the fit
attrs: video, fps, frames, width, height, body_model, fingerprint, problems (JSON list), content (the
sha256 of the datasets: an interrupted run's file is reused only when its content is still what was written),
keypoints_note (only where the OpenPose files were normalised, ``--keypoint_scale`` 3 or 4, and ``keypoints``
holds them rescaled to pixels; the manifest's ``message`` for the video, as filter's videos.csv shows it).
"""

from __future__ import annotations

import functools
import hashlib
import json
from pathlib import Path

import h5py
import numpy as np

from ..core import manifest
from ..core.errors import WorkError
from ..core.layout import within
from ..geometry import camera
from ..rules import quality


STRING = h5py.string_dtype()  # variable-length UTF-8, as h5py stores a str
_CREATE = h5py.h5p.create(h5py.h5p.DATASET_CREATE)
_CREATE.set_obj_track_times(False)


def write(target: Path, data: dict[str, np.ndarray], attrs: dict) -> str:
    """Write a video's datasets and attributes to ``target`` (atomically); its sha256.

    Through h5py's low-level calls, which make the same bytes as ``create_dataset(..., track_times=False)``
    and ``attrs[key] = value`` (a test holds them to it) at about two thirds of the cost: a file is written per
    video.
    """
    written = manifest.HDF5File(target, track_order=False)
    with written as f:
        for key, value in data.items():
            value = np.ascontiguousarray(value, STRING if value.dtype == object else None)
            stored, given = _types(value.dtype)
            h5py.h5d.create(f.id, key.encode(), stored, h5py.h5s.create_simple(value.shape), dcpl=_CREATE).write(
                h5py.h5s.ALL, h5py.h5s.ALL, value, mtype=given)
        for key, value in attrs.items():
            value = np.asarray(value, STRING if isinstance(value, str) else None)
            stored, given = _types(value.dtype)
            h5py.h5a.create(f.id, key.encode(), stored, h5py.h5s.create(h5py.h5s.SCALAR)).write(value, mtype=given)
    return written.sha256


def _types(dtype: np.dtype):
    """The HDF5 types a value of ``dtype`` is stored as and handed over in (they differ for strings); made once
    per kind of value (a file is written per video, its values of a few kinds)."""
    return _made_types(dtype, h5py.check_string_dtype(dtype) is not None)


@functools.lru_cache(maxsize=None)
def _made_types(dtype: np.dtype, string: bool):  # string: an object dtype equals another whatever it holds
    return h5py.h5t.py_create(dtype, logical=True), h5py.h5t.py_create(dtype)


def reproject(f: ExtractFile, joints: np.ndarray, start: int) -> np.ndarray:
    """Joints (n, 25, 3) of frames ``start``.. of an extract file projected as extract projected its fit's."""
    projection = json.loads(f.attrs["projection"])
    if projection["kind"] == "none":  # mocap: nothing to project into
        return np.full(joints.shape[:-1] + (2,), np.nan, np.float32)
    if projection["kind"] == "weak":
        cam = f["camera"][start:start + len(joints)]
        return camera.weak_perspective(joints, cam, int(f.attrs["width"]), int(f.attrs["height"])).astype(np.float32)
    uv = camera.pinhole(joints, np.array(projection["camera_matrix"]), np.array(projection["dist"]))
    return (camera.mirror(uv, projection["mirror_width"]) if projection["mirror_width"] else uv).astype(np.float32)


def placement(f: ExtractFile, start: int, frames: int) -> np.ndarray | None:
    """(frames, 3) metres: where the weak-perspective cameras of frames ``start``.. place the body in the camera
    frame (``camera.weak_perspective_translation``, the focal length the image diagonal); None for the other
    projections, whose fits carry their own translation."""
    if json.loads(f.attrs["projection"])["kind"] != "weak":
        return None
    width, height = int(f.attrs["width"]), int(f.attrs["height"])
    return camera.weak_perspective_translation(f["camera"][start:start + frames], width,
                                               camera.diagonal_focal(width, height))


def why_per_frame(starts: np.ndarray, texts, frames: int) -> np.ndarray:
    """(frames,) why each frame has its status ("" for OK frames), from its runs (``why_start``, ``why``): the run
    starting at ``starts[r]`` shares ``texts[r]``."""
    return np.repeat(np.array(texts, dtype=object), np.diff(np.r_[starts, frames]))


def content(data: dict) -> str:
    """The sha256 of an extract file's datasets, in name order."""
    h = hashlib.sha256()
    for name in sorted(data):
        value = data[name]
        h.update(name.encode())
        h.update("\0".join(value).encode() if value.dtype == object else np.ascontiguousarray(value).tobytes())
    return h.hexdigest()


def reusable(target: Path, fingerprint: str) -> dict | None:
    """The summary of a file an earlier, interrupted run wrote with this fingerprint, if its content is sound."""
    try:
        with h5py.File(target, "r") as f:
            if f.attrs.get("fingerprint") != fingerprint:
                return None
            data = {k: f[k].asstr()[:].astype(object) if f[k].dtype.kind == "O" else f[k][:] for k in f}
            if f.attrs.get("content") == content(data):
                return summary(f.attrs, data["status"], target)
    except (OSError, KeyError):
        pass  # unreadable or incomplete leftovers are redone
    return None


def summary(attrs, status: np.ndarray, path: Path, sha256: str | None = None) -> dict:
    """What the manifest records of a video's extract file: its counts, and its identity (``read`` checks it)."""
    counts = np.bincount(status, minlength=4)
    note = {"message": str(attrs["keypoints_note"])} if "keypoints_note" in attrs else {}  # filter's videos.csv
    return {**note, "frames": int(attrs["frames"]), "problems": len(json.loads(attrs["problems"])),
            **{quality.STATUS_REASON[s]: int(counts[s]) for s in quality.STATUS_REASON},
            "sha256": sha256 or manifest.sha256_file(path), "stamp": manifest.file_stamp(path)}


class ExtractFile:
    """An extract file open for reading: ``f[name]`` is the dataset ``name`` read whole, once (strings as str;
    through h5py's low-level calls, at a third of the cost of ``f[name][:]``: a stage reads a file per video),
    ``f.attrs[name]`` an attribute, read once."""

    def __init__(self, path: Path):
        self._file = h5py.File(path, "r")
        self._read: dict[str, np.ndarray] = {}
        self.attrs = _Attributes(self._file.attrs)

    def __getitem__(self, name: str) -> np.ndarray:
        if name not in self._read:
            found = h5py.h5d.open(self._file.id, name.encode())
            if found.dtype.kind == "O":
                value = self._file[name].asstr()[:].astype(object)
            else:
                value = np.empty(found.shape, found.dtype)
                if value.size:
                    found.read(h5py.h5s.ALL, h5py.h5s.ALL, value)
            self._read[name] = value
        return self._read[name]

    def __enter__(self) -> "ExtractFile":
        return self

    def __exit__(self, *exc) -> None:
        self._file.close()


class _Attributes:
    def __init__(self, attrs):
        self._attrs, self._read = attrs, {}

    def __getitem__(self, name: str):
        if name not in self._read:
            self._read[name] = self._attrs[name]
        return self._read[name]

    def __contains__(self, name: str) -> bool:
        return name in self._read or name in self._attrs


def read(extract_dir: Path, video: str, recorded: dict | None) -> ExtractFile:
    """A video's extract file, opened for reading once it is the one extract wrote: ``recorded`` is its entry
    in extract's manifest (None, or no checksum: not checked). A file with the recorded size and mtime is
    taken to be it; any other must have the recorded checksum.

    A file that is missing or differs is not the input's fault: it is removed with the extract stage's
    manifest, so that the next run makes it again, and the stage reading it stops (``WorkError``).
    """
    path = within(extract_dir, f"{video}.h5")
    recorded = recorded or {}
    stamp = recorded.get("stamp")  # absent from manifests written before it was recorded
    if not recorded.get("sha256") or (stamp is not None and manifest.file_stamp(path) == stamp):
        return ExtractFile(path)
    found = manifest.sha256_file(path) if path.exists() else None
    if found != recorded["sha256"]:
        path.unlink(missing_ok=True)
        manifest.invalidate(extract_dir)
        raise WorkError(f"{path}: {'missing' if found is None else 'changed since extract wrote it'}; it is "
                        "removed and the next run makes it again")
    return ExtractFile(path)
