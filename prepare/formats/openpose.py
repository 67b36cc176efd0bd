"""OpenPose ``--write_json`` output: one JSON file per frame.

Versions 1.0-1.3 (``pose_keypoints_2d``) and older builds (``pose_keypoints``); BODY_25 (75 values
per person) and COCO-18 (54 values, mapped into BODY_25 order with the missing joints zero).
Coordinates are pixels of the input image, confidence in [0, 1]; ``0,0,0`` is a missing joint.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import simdjson

from ..errors import PrepareError
from ..joints import COCO_18_TO_BODY_25, NUM_BODY_25

log = logging.getLogger(__name__)

SUFFIX = "_keypoints.json"
_FRAME_DIGITS = 12
_COCO = np.array(COCO_18_TO_BODY_25)


@dataclass
class VideoKeypoints:
    """All keypoints of one video.

    people: (frames, max_people, 25, 3) float32, x/y in pixels and confidence; rows past a frame's
        people count are zero.
    count: (frames,) int, people found in each frame (0 for an empty or missing file).
    present: (frames,) bool, the frame had a readable file.
    problems: {frame: message} for files that were unreadable (their frames are not present).
    """

    people: np.ndarray
    count: np.ndarray
    present: np.ndarray
    problems: dict[int, str]


def frame_index(name: str) -> int | None:
    """Frame number of ``<stem>_<frame:012d>_keypoints.json``; None for other names."""
    if not name.endswith(SUFFIX):
        return None
    digits = name[-len(SUFFIX) - _FRAME_DIGITS:-len(SUFFIX)]
    if len(digits) != _FRAME_DIGITS or not digits.isdigit() or name[-len(SUFFIX) - _FRAME_DIGITS - 1] != "_":
        return None
    return int(digits)


def _person_array(values: np.ndarray, path) -> np.ndarray:
    if values.size == 3 * NUM_BODY_25:
        return values.reshape(NUM_BODY_25, 3)
    if values.size == 54:
        out = np.zeros((NUM_BODY_25, 3))
        out[_COCO] = values.reshape(18, 3)
        return out
    raise PrepareError(path, f"pose_keypoints_2d has {values.size} values, expected 75 (BODY_25) or 54 (COCO-18)")


def parse(data: bytes, path, parser: simdjson.Parser | None = None) -> np.ndarray:
    """Parse one OpenPose file's bytes into a (people, 25, 3) float64 array (people may be 0)."""
    parser = parser or simdjson.Parser()
    try:
        doc = parser.parse(data)
    except (ValueError, RuntimeError) as exc:
        raise PrepareError(path, f"not valid JSON ({exc})") from None
    person = flat = None
    try:
        if not isinstance(doc, simdjson.Object) or "people" not in doc:
            raise PrepareError(path, 'no "people" array')
        people = []
        for person in doc["people"]:
            key = "pose_keypoints_2d" if "pose_keypoints_2d" in person else "pose_keypoints"
            if key not in person:
                raise PrepareError(path, "a person has no pose_keypoints_2d")
            flat = person[key]
            if len(flat) == 0:  # body not requested in this run
                continue
            try:
                values = np.frombuffer(flat.as_buffer(of_type="d"), dtype=np.float64)
            except (TypeError, ValueError):
                raise PrepareError(path, f"{key} holds values that are not numbers") from None
            people.append(_person_array(values, path))
    finally:
        del doc, person, flat  # the parser can only be reused once nothing references its document
    if not people:
        return np.zeros((0, NUM_BODY_25, 3))
    return np.stack(people)


def read_file(path: str | os.PathLike) -> np.ndarray:
    """Read one OpenPose JSON file into a (people, 25, 3) array."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise PrepareError(path, f"cannot read ({exc.strerror})") from None
    return parse(data, path)


def list_frames(folder: str | os.PathLike) -> dict[int, str]:
    """Map frame index -> file name for the keypoint files in ``folder``."""
    frames = {}
    with os.scandir(folder) as entries:
        for entry in entries:
            index = frame_index(entry.name)
            if index is not None:
                frames[index] = entry.name
    return frames


def read_video(folder: str | os.PathLike, num_frames: int, max_people: int = 8) -> VideoKeypoints:
    """Read every ``<stem>_<frame:012d>_keypoints.json`` of a video (``--video`` output) into one array."""
    return read_frames(folder, list_frames(folder), num_frames, max_people)


def read_frames(folder: str | os.PathLike, names: dict[int, str], num_frames: int,
                max_people: int = 8) -> VideoKeypoints:
    """Read the keypoint files ``names`` ({frame: file name in folder}) into one array.

    A corrupt or wrong-length file drops that frame with a warning naming the file; a missing file
    leaves the frame absent. Files past ``num_frames`` are ignored with a warning.
    """
    folder = os.fspath(folder)
    parser = simdjson.Parser()
    people = np.zeros((num_frames, 1, NUM_BODY_25, 3), np.float32)
    count = np.zeros(num_frames, np.int32)
    present = np.zeros(num_frames, bool)
    problems: dict[int, str] = {}
    for index, name in sorted(names.items()):
        path = os.path.join(folder, name)
        if index >= num_frames:
            log.warning("%s: frame %d is past the video's %d frames; ignored", path, index, num_frames)
            continue
        try:
            fd = os.open(path, os.O_RDONLY)
            try:
                data = os.read(fd, os.fstat(fd).st_size)
            finally:
                os.close(fd)
            found = parse(data, path, parser)
        except OSError as exc:
            problems[index] = f"{path}: cannot read ({exc.strerror})"
        except PrepareError as exc:
            problems[index] = str(exc)
        else:
            n = min(len(found), max_people)
            if n > people.shape[1]:
                people = np.concatenate(
                    [people, np.zeros((num_frames, n - people.shape[1], NUM_BODY_25, 3), np.float32)], axis=1)
            people[index, :n] = found[:n]
            count[index] = n
            present[index] = True
            continue
        log.warning("%s; frame dropped as no_keypoints", problems[index])
    return VideoKeypoints(people, count, present, problems)


def format_file(people: np.ndarray, version: float = 1.3) -> str:
    """Write (people, 25, 3) keypoints as OpenPose writes them: compact, 6 significant digits."""
    persons = []
    for person in people:
        values = ",".join("0" if v == 0 else f"{v:.6g}" for v in np.asarray(person, float).ravel())
        fields = ['"person_id":[-1]'] if version >= 1.3 else []
        fields += [f'"pose_keypoints_2d":[{values}]', '"face_keypoints_2d":[]', '"hand_left_keypoints_2d":[]',
                   '"hand_right_keypoints_2d":[]', '"pose_keypoints_3d":[]', '"face_keypoints_3d":[]',
                   '"hand_left_keypoints_3d":[]', '"hand_right_keypoints_3d":[]']
        persons.append("{" + ",".join(fields) + "}")
    return '{"version":%s,"people":[%s]}' % (f"{version:g}" if version != 1 else "1.0", ",".join(persons))
