"""Dataset layouts: where each input lives under RAW, from ``manifests/<dataset>.toml``."""

from __future__ import annotations

import os
import re
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

from .errors import PrepareError

MANIFESTS = resources.files("prepare._manifests")  # the checkout's manifests/, shipped in the package
DATASETS = ("charades", "charades-ego", "prox", "sample", "phalp", "pare", "wham", "amass")
KINDS = ("charades", "prox", "amass")
FITS_FORMATS = ("vibe", "phalp", "pare", "wham")  # the readers of prepare/formats a Charades layout's fits may be in


ID_CHARACTERS = 128  # the longest id: every file named after one (<id>.h5, <id>.html) stays a plain name
SAFE_ID = re.compile(rf"[A-Za-z0-9][A-Za-z0-9._-]{{0,{ID_CHARACTERS - 1}}}")
SAFE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,199}")
PLAIN = f"letters, digits, '.', '_', '-'; at most {ID_CHARACTERS} characters"  # what a plain id is, in messages


def safe_id(text: str) -> bool:
    """A video or recording id that is a plain file name, short enough that every file named after it is
    one too: used in paths, it cannot leave its folder."""
    return SAFE_ID.fullmatch(text) is not None


def within(folder: str | os.PathLike, name: str) -> Path:
    """``folder / name`` for a file a stage writes or reads back: refused unless ``name`` is a plain file name.

    Ids are checked where they are read (``safe_id``); this second guard keeps a bug from writing
    anywhere but inside the stage's own folder.
    """
    if SAFE_NAME.fullmatch(name) is None:
        raise ValueError(f"{name!r} is not a plain file name; nothing is written for it under {folder}")
    return Path(folder) / name


def relative(text: str, *folders: str | os.PathLike) -> str:
    """``text`` with every path under one of ``folders`` (RAW, WORK) written relative to it."""
    for folder in folders:
        for form in {os.fspath(folder), os.path.abspath(folder)}:
            text = text.replace(form.rstrip(os.sep) + os.sep, "")
    return text


@dataclass(frozen=True)
class Layout:
    """Path templates relative to RAW ({id}: video or recording, {scene}: PROX scene)."""

    name: str
    kind: str  # one of KINDS
    body_model: str
    classes: str
    keypoints: str
    fits: str
    annotations: dict[str, str] = field(default_factory=dict)
    videos: str = ""
    recordings: str = ""
    color: str = ""
    calibration: str = ""
    cam2world: str = ""
    actions: str = ""
    body_models: str = ""
    keypoints_mirrored: bool = False
    test_scenes: tuple[str, ...] = ()
    fits_format: str = "vibe"  # Charades kind: which reader the fit files are in (FITS_FORMATS)
    motion: str = ""  # AMASS kind: the AMASS root (BABEL's feat_p is relative to it)

    def relative(self, template: str, **names) -> str:
        """A template's file relative to RAW, as ``os.path.relpath`` of RAW joined with it gives it (templates are
        relative to RAW: ``load`` refuses others), at a sixth of its cost: an index names three files a video,
        9,848 videos for Charades."""
        return os.path.normpath(template.format(**names))

    def as_dict(self) -> dict:
        """The fields as plain data. ``LATER`` fields are left out while they hold their default, so a
        layout that does not use them keeps the form recorded in manifests and recipes before they existed
        (readers of the dict take the default: ``layout.get("fits_format", "vibe")``)."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()
                if k not in LATER or v != LATER[k]}


LATER = {"fits_format": "vibe", "motion": ""}  # fields added after the first layouts, with their defaults


def read_toml(path, missing: str) -> dict:
    """A layout or settings file's tables, or one line naming the file and the problem."""
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise PrepareError(path, missing) from None
    except tomllib.TOMLDecodeError as exc:
        raise PrepareError(path, f"not valid TOML ({exc})") from None
    except RecursionError:
        raise PrepareError(path, "not valid TOML (nested too deeply)") from None


TEMPLATES = ("videos", "color", "keypoints", "fits")  # a video's files, named from its id: relative to RAW


def load(name: str, directory=MANIFESTS) -> Layout:
    path = directory / f"{name}.toml"
    known = ", ".join(sorted(p.name[:-5] for p in directory.iterdir() if p.name.endswith(".toml")))
    data = read_toml(path, f"unknown dataset {name!r} (known: {known})")
    if "extends" in data:
        base = load(data.pop("extends"), directory)
        data = {**base.as_dict(), **data}
    data["name"] = name
    if "test_scenes" in data:
        data["test_scenes"] = tuple(data["test_scenes"])
    try:
        found = Layout(**data)
    except TypeError as exc:
        raise PrepareError(path, f"bad layout ({exc})") from None
    if found.kind not in KINDS:
        raise PrepareError(path, f"bad layout (kind {found.kind!r} is not one of {', '.join(KINDS)})")
    if found.fits_format not in FITS_FORMATS:
        raise PrepareError(path, f"bad layout (fits_format {found.fits_format!r} is not one of {', '.join(FITS_FORMATS)})")
    absolute = next((key for key in TEMPLATES if os.path.isabs(getattr(found, key))), None)
    if absolute:
        raise PrepareError(path, f"bad layout ({absolute} {getattr(found, absolute)!r} is not relative to RAW)")
    return found
