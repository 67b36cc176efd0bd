"""AMASS motion files (``.npz``) and the BABEL action labels over them (``.json``).

AMASS (SMPL+H G, ``*_poses.npz``): ``poses`` (N, 156) axis-angle, SMPL-H order (root, 21 body joints,
2 x 15 hand joints), ``trans`` (N, 3) metres, ``betas`` (16,), ``gender`` (a 0-d string), and
``mocap_framerate`` (0-d); frames whose values are not finite are kept as read (extract marks them
``bad_fit``). SMPL-X G (``*_stageii.npz``) files have ``poses`` (N, 165), SMPL-X order,
``mocap_frame_rate`` and ``surface_model_type`` ("smplx"). The world is z up.

BABEL (``train.json`` ...): ``{babel_sid: {feat_p, dur, seq_ann, frame_ann, ...}}``. ``feat_p`` is the
AMASS file, relative to the AMASS root. ``frame_ann`` labels carry ``start_t``/``end_t`` seconds from
the start of the sequence; ``seq_ann`` labels span the whole sequence. The "extra" files hold lists
(``frame_anns``, ``seq_anns``), one per annotator. docs/formats.md gives the sources.
"""

from __future__ import annotations

import os
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.errors import PrepareError
from . import read_json
from .pickles import MAX_BYTES
from .record import GENDERS, MODEL_JOINTS, MotionRecord, checked

RATE_KEYS = ("mocap_framerate", "mocap_frame_rate")
WANTED = ("poses", "trans", "betas", "gender", "surface_model_type") + RATE_KEYS
MODEL_BY_WIDTH = {3 * MODEL_JOINTS["smplh"]: "smplh", 3 * MODEL_JOINTS["smplx"]: "smplx"}


@dataclass(frozen=True)
class Action:
    """One BABEL label: seconds from the start of the AMASS sequence, its text and its action categories."""

    start: float
    end: float
    label: str  # proc_label
    categories: tuple[str, ...]  # act_cat


@dataclass(frozen=True)
class BabelSequence:
    sid: str
    feat_p: str
    duration: float
    actions: tuple[Action, ...]  # ordered by start, then end


def _check_sizes(path, max_bytes: int) -> dict[str, tuple]:
    """Refuse an archive whose arrays read here would take more than ``max_bytes``, or whose array header
    claims more than its member holds, from the zip's directory and the arrays' headers, before any is read
    (a zip member never gives more than its declared size, so a small file cannot fill memory). Returns
    the shape each array's header declares."""
    total, shapes = 0, {}
    with zipfile.ZipFile(path) as archive:
        for name in (f"{key}.npy" for key in WANTED):
            if name not in archive.NameToInfo:
                continue
            info = archive.getinfo(name)
            with archive.open(info) as member:
                version = np.lib.format.read_magic(member)
                read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else \
                    np.lib.format.read_array_header_2_0
                shape, _, dtype = read_header(member)
            shapes[name[:-4]] = tuple(shape)
            claimed = int(np.prod(shape, dtype=object)) * dtype.itemsize
            if claimed > info.file_size:
                raise PrepareError(path, f"{name}: its header claims {claimed:,} bytes, the archive holds {info.file_size:,}")
            total += info.file_size
    if total > max_bytes:
        raise PrepareError(path, f"holds {total / 2**20:.0f} MB of arrays, more than the limit of "
                                 f"{max_bytes / 2**20:.0f} MB (extract.max_fit_mb)")
    return shapes


def read_amass(path: str | os.PathLike, max_bytes: int = MAX_BYTES) -> MotionRecord:
    """One AMASS sequence: SMPL-H or SMPL-X, world z up, every mocap frame; an archive whose arrays take
    more than ``max_bytes`` is refused before they are read."""
    try:  # only the arrays read here are loaded, never a pickled object (allow_pickle=False)
        if not zipfile.is_zipfile(path):  # np.load would read a bare array, of whatever size its header claims
            raise PrepareError(path, "not a readable npz (not a zip archive of .npy arrays)")
        _check_sizes(path, max_bytes)
        with np.load(path, allow_pickle=False) as npz:
            data = {k: npz[k] for k in WANTED if k in npz.files}
    except FileNotFoundError:
        raise PrepareError(path, "file not found") from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        first = (str(exc).strip().splitlines() or [""])[0]
        raise PrepareError(path, f"not a readable npz ({type(exc).__name__}: {first})") from None
    rate_key = next((k for k in RATE_KEYS if k in data), None)
    missing = [k for k in ("poses", "trans", "betas", "gender") if k not in data] + ([] if rate_key else [
        " or ".join(RATE_KEYS)])
    if missing:
        raise PrepareError(path, f"lacks {', '.join(missing)}")
    poses = checked(path, "", "poses", data["poses"], ((None, None),), finite=False)
    n = len(poses)
    model = _text(path, "surface_model_type", data["surface_model_type"]) if "surface_model_type" in data else (
        MODEL_BY_WIDTH.get(poses.shape[1]))
    if model not in MODEL_BY_WIDTH.values() or poses.shape[1] != 3 * MODEL_JOINTS[model]:
        raise PrepareError(path, f"poses has shape {poses.shape}, expected (n, 156) for SMPL-H or (n, 165) for SMPL-X"
                           + (f" (surface_model_type {model!r})" if "surface_model_type" in data else ""))
    gender = _text(path, "gender", data["gender"])
    if gender not in GENDERS:
        raise PrepareError(path, f"gender {gender!r} is not one of {', '.join(GENDERS)}")
    fps = float(checked(path, "", rate_key, data[rate_key], ((), (1,)), np.float64).ravel()[0])
    if not fps > 0:
        raise PrepareError(path, f"{rate_key} {fps} is not positive")
    betas = checked(path, "", "betas", data["betas"], ((None,),), finite=False)
    return MotionRecord(body_model=model, pose=poses, betas=np.tile(betas, (n, 1)),
                        trans=checked(path, "", "trans", data["trans"], ((n, 3),), finite=False),
                        frame_ids=np.arange(n, dtype=np.int64), fps=fps, frame="world-z-up", gender=gender)


def _text(path, name: str, value: np.ndarray) -> str:
    """A 0-d (or one-element) string or bytes array as text."""
    if value.dtype.kind not in "US" or value.size != 1:
        raise PrepareError(path, f"{name} is a {value.dtype} array of shape {value.shape}, expected a string")
    item = value.ravel()[0]
    return (item.decode("latin1") if isinstance(item, bytes) else str(item)).strip().lower()


def read_babel(path: str | os.PathLike) -> list[BabelSequence]:
    """Every labelled sequence of a BABEL file, with its ordered actions (labels without text are skipped)."""
    data = read_json(path)
    if not isinstance(data, dict):
        raise PrepareError(path, f"expected an object of sequences keyed by babel_sid, found {type(data).__name__}")
    return [_sequence(path, str(sid), ann) for sid, ann in data.items()]


def _sequence(path, sid: str, ann) -> BabelSequence:
    where = f"sequence {sid}: "
    if not isinstance(ann, dict):
        raise PrepareError(path, f"{where}a {type(ann).__name__}, expected an object")
    missing = [k for k in ("feat_p", "dur") if k not in ann]
    if missing:
        raise PrepareError(path, f"{where}lacks {', '.join(missing)}")
    duration = float(checked(path, where, "dur", ann["dur"], ((),), np.float64))
    if not isinstance(ann["feat_p"], str) or not ann["feat_p"]:
        raise PrepareError(path, f"{where}feat_p {ann['feat_p']!r} is not a path")
    frame_ann, seq_ann = (_first(ann.get(k), ann.get(k + "s")) for k in ("frame_ann", "seq_ann"))
    if frame_ann is None and seq_ann is None:
        raise PrepareError(path, f"{where}has neither frame_ann nor seq_ann labels")
    chosen, timed = (frame_ann, True) if frame_ann is not None else (seq_ann, False)
    if not isinstance(chosen, dict) or not isinstance(chosen.get("labels"), list):
        raise PrepareError(path, f"{where}{'frame_ann' if timed else 'seq_ann'} lacks a list of labels")
    actions = [_action(path, f"{where}label {i}: ", label, timed, duration) for i, label in enumerate(chosen["labels"])]
    actions = sorted((a for a in actions if a is not None), key=lambda a: (a.start, a.end, a.label))
    return BabelSequence(sid, ann["feat_p"], duration, tuple(actions))


def _first(dense, extra):
    """The dense file's annotation, or the first annotator's in an extra file."""
    if dense is not None:
        return dense
    return extra[0] if isinstance(extra, list) and extra else None


def _action(path, where: str, label, timed: bool, duration: float) -> Action | None:
    if not isinstance(label, dict):
        raise PrepareError(path, f"{where}a {type(label).__name__}, expected an object")
    if label.get("proc_label") is None or not label.get("act_cat"):
        return None  # the test files hold timings without text
    if timed:
        missing = [k for k in ("start_t", "end_t") if k not in label]
        if missing:
            raise PrepareError(path, f"{where}lacks {', '.join(missing)}")
        start, end = (float(checked(path, where, k, label[k], ((),), np.float64)) for k in ("start_t", "end_t"))
    else:
        start, end = 0.0, duration
    if not isinstance(label["act_cat"], list) or not all(isinstance(c, str) for c in label["act_cat"]):
        raise PrepareError(path, f"{where}act_cat {label['act_cat']!r} is not a list of categories")
    return Action(start, end, str(label["proc_label"]), tuple(label["act_cat"]))


def amass_path(root: str | os.PathLike, feat_p: str) -> Path:
    """The AMASS file a BABEL ``feat_p`` names under ``root``: ``root/feat_p``, or without its first folder
    (``feat_p`` repeats the dataset folder, "CMU/CMU/141/141_05_poses.npz", which an archive extracted
    in place does not). Raises PrepareError (naming ``root/feat_p``) when neither exists."""
    parts = Path(feat_p).parts
    if Path(feat_p).is_absolute() or ".." in parts:
        raise PrepareError(Path(root) / feat_p, "feat_p must be a path inside the AMASS root")
    for candidate in (Path(root, *parts), Path(root, *parts[1:]) if len(parts) > 1 else None):
        if candidate is not None and candidate.is_file():
            return candidate
    raise PrepareError(Path(root) / feat_p, "no such AMASS file (nor without its first folder)")


def read_labelled(root: str | os.PathLike, sequence: BabelSequence) -> tuple[MotionRecord, tuple[Action, ...]]:
    """A BABEL sequence's AMASS motion and its ordered actions (seconds)."""
    return read_amass(amass_path(root, sequence.feat_p)), sequence.actions


def read_categories(path: str | os.PathLike) -> dict[str, str]:
    """BABEL's action categories (``action_label_2_idx.json``: ``{"walk": 0, ...}``) as {code: category},
    in index order; the code is ``a`` and the index in three digits (``a000``): plain, as the tables need."""
    data = read_json(path)
    if not isinstance(data, dict) or not all(isinstance(i, int) and not isinstance(i, bool) and i >= 0
                                             for i in data.values()):
        raise PrepareError(path, "expected an object of action categories and their indices ({\"walk\": 0, ...})")
    if len(set(data.values())) != len(data):
        raise PrepareError(path, "two categories share an index")
    return {category_code(i): str(name) for name, i in sorted(data.items(), key=lambda item: item[1])}


def category_code(index: int) -> str:
    return f"a{index:03d}"


def probe(path: str | os.PathLike):
    """A motion file's rate and frame count, as ``video.probe`` gives a video's (no image: size 0 x 0), from
    the archive's directory and the array headers and its one-number rate: no array of frames is read (an
    archive of a few MB may decompress to gigabytes of frames, which the index would read only to count)."""
    from .video import VideoInfo
    try:
        if not zipfile.is_zipfile(path):
            raise PrepareError(path, "not a readable npz (not a zip archive of .npy arrays)")
        shapes = _check_sizes(path, MAX_BYTES)
        rate_key = next((k for k in RATE_KEYS if k in shapes), None)
        if "poses" not in shapes or rate_key is None:
            raise PrepareError(path, f"lacks {'poses' if 'poses' not in shapes else ' or '.join(RATE_KEYS)}")
        if int(np.prod(shapes[rate_key], dtype=object)) != 1:
            raise PrepareError(path, f"{rate_key} has shape {shapes[rate_key]}, expected one number")
        with np.load(path, allow_pickle=False) as npz:
            fps = float(checked(path, "", rate_key, npz[rate_key], ((), (1,)), np.float64).ravel()[0])
    except FileNotFoundError:
        raise PrepareError(path, "file not found") from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        first = (str(exc).strip().splitlines() or [""])[0]
        raise PrepareError(path, f"not a readable npz ({type(exc).__name__}: {first})") from None
    frames = int(shapes["poses"][0]) if shapes["poses"] else 0
    if not frames:
        raise PrepareError(path, "holds no frames")
    if not fps > 0:
        raise PrepareError(path, f"{rate_key} {fps} is not positive")
    return VideoInfo(fps, frames, 0, 0)
