"""Charades and Charades-Ego annotation files.

``Charades_v1_{train,test}.csv``: ``id,subject,scene,quality,relevance,verified,script,objects,
descriptions,actions,length`` (Charades-Ego v1 adds ``egocentric,charades_video``). ``actions`` is
``"c092 11.90 21.20;c147 0.00 12.60"`` (class, start s, end s), possibly empty; ``quality`` and
``relevance`` may be empty. Segments are returned as written: clipping (a negative start, an end past
the video) and start > end are the remapping's business (``prepare.rules.segments``). A row that cannot be
read (a malformed action, a length that is not a number, too few fields) does not stop the file: it
comes back with its ``problem``, for the video to be rejected with that reason. A UTF-8 byte order
mark and CRLF line ends, as spreadsheets write them, read as the plain file does.
"""

from __future__ import annotations

import csv
import os
import re
from dataclasses import dataclass, field

from ..core.errors import PrepareError

COLUMNS = ("id", "subject", "scene", "quality", "relevance", "verified", "script", "objects",
           "descriptions", "actions", "length")
EGO_COLUMNS = ("egocentric", "charades_video")
MAX_LENGTH_S = 24 * 3600  # an annotated length beyond a day is an error in the file, not a recording
_SEGMENT = re.compile(r"^(c\d{3}) (-?\d+(?:\.\d+)?) (-?\d+(?:\.\d+)?)$")


@dataclass(frozen=True)
class Action:
    """One annotated segment: class code and times in seconds (as written; may exceed the video)."""

    label: str
    start: float
    end: float


@dataclass
class Video:
    """One annotation row."""

    id: str
    length: float  # seconds, as annotated
    actions: list[Action]
    subject: str = ""
    scene: str = ""
    quality: int | None = None
    relevance: int | None = None
    verified: bool = False
    script: str = ""
    objects: list[str] = field(default_factory=list)
    descriptions: list[str] = field(default_factory=list)
    egocentric: bool | None = None  # Charades-Ego v1 only
    charades_video: str | None = None
    problem: str | None = None  # why the row cannot be used (the video is then rejected)


def parse_actions(text: str, where: str = "") -> list[Action]:
    """Parse the ``actions`` field; an empty string means no actions."""
    actions = []
    for part in filter(None, (p.strip() for p in text.split(";"))):
        match = _SEGMENT.match(part)
        if not match:
            raise PrepareError(where or None, f"malformed action segment {part!r}, expected 'cNNN start end'")
        actions.append(Action(match[1], float(match[2]), float(match[3])))
    return actions


def _video(row: dict) -> Video:
    """One row, or a PrepareError (naming no file: the caller adds the line) saying what is wrong."""
    if None in row or None in row.values():
        raise PrepareError(None, "has another number of fields than the header")
    try:
        length = float(row["length"])
    except ValueError:
        raise PrepareError(None, f"video {row['id']}: length {row['length']!r} is not a number") from None
    if not 0 <= length <= MAX_LENGTH_S:  # nan, inf and negative lengths too
        raise PrepareError(None, f"video {row['id']}: length {row['length']!r} is not a duration in seconds "
                                 f"(0 to {MAX_LENGTH_S:g})")
    ego = row.get("egocentric")
    return Video(id=row["id"], length=length, actions=parse_actions(row["actions"]),
                 subject=row["subject"], scene=row["scene"], quality=_optional_int(row, "quality"),
                 relevance=_optional_int(row, "relevance"), verified=row["verified"] == "Yes", script=row["script"],
                 objects=[o for o in row["objects"].split(";") if o],
                 descriptions=[d for d in row["descriptions"].split(";") if d],
                 egocentric=None if ego is None else ego == "Yes", charades_video=row.get("charades_video"))


def _optional_int(row: dict, column: str) -> int | None:
    text = row[column]
    if not text.strip():
        return None
    try:
        return int(text)
    except ValueError:
        raise PrepareError(None, f"video {row['id']}: {column} {text!r} is not an integer") from None


def read_annotations(path: str | os.PathLike) -> list[Video]:
    """Read a Charades or Charades-Ego annotation CSV (v0 or v1 columns)."""
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:
            reader = csv.DictReader(f)
            header = tuple(reader.fieldnames or ())
            missing = [c for c in COLUMNS if c not in header]
            if missing:
                raise PrepareError(path, f"missing columns {', '.join(missing)}; header is {','.join(header)}")
            videos = []
            for number, row in enumerate(reader, 2):
                try:
                    videos.append(_video(row))
                except PrepareError as exc:  # an empty id is named by its line, so that no two rows merge
                    videos.append(Video(id=row.get("id") or f"line-{number}", length=0.0, actions=[],
                                        problem=f"line {number}: {exc.problem}"))
    except FileNotFoundError:
        raise PrepareError(path, "file not found") from None
    except (csv.Error, UnicodeDecodeError) as exc:
        raise PrepareError(path, f"not a readable CSV ({exc})") from None
    return videos


def write_annotations(path: str | os.PathLike, videos: list[Video], ego: bool = False) -> None:
    """Write an annotation CSV in the official column order (quoted where a field has a comma)."""
    columns = COLUMNS + (EGO_COLUMNS if ego else ())
    with open(path, "w", newline="", encoding="utf-8") as f:
        writer = csv.writer(f, lineterminator="\n")
        writer.writerow(columns)
        for v in videos:
            row = [v.id, v.subject, v.scene, "" if v.quality is None else v.quality,
                   "" if v.relevance is None else v.relevance, "Yes" if v.verified else "No", v.script,
                   ";".join(v.objects), ";".join(v.descriptions),
                   ";".join(f"{a.label} {a.start:.2f} {a.end:.2f}" for a in v.actions), f"{v.length:.2f}"]
            if ego:
                row += ["Yes" if v.egocentric else "No", v.charades_video or ""]
            writer.writerow(row)


def read_code_file(path: str | os.PathLike) -> dict[str, str]:
    """Read ``code<space>description`` lines (classes, objects, verbs), split on the first space."""
    try:
        with open(path, encoding="utf-8-sig") as f:
            lines = [line.rstrip("\r\n") for line in f]
    except FileNotFoundError:
        raise PrepareError(path, "file not found") from None
    except UnicodeDecodeError as exc:
        raise PrepareError(path, f"not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    codes = {}
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        code, sep, name = line.partition(" ")
        if not sep:
            raise PrepareError(path, f"line {number}: expected 'code description', found {line!r}")
        codes[code] = name
    if not codes:
        raise PrepareError(path, "no entries: expected 'code description' lines")
    return codes


def read_mapping(path: str | os.PathLike) -> dict[str, tuple[str, str]]:
    """Read ``Charades_v1_mapping.txt``: action code -> (object code, verb code)."""
    mapping = {}
    with open(path, encoding="utf-8") as f:
        for number, line in enumerate(f, 1):
            parts = line.split()
            if not parts:
                continue
            if len(parts) != 3:
                raise PrepareError(path, f"line {number}: expected 'cNNN oNNN vNNN', found {line.strip()!r}")
            mapping[parts[0]] = (parts[1], parts[2])
    return mapping
