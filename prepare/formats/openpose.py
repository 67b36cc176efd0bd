"""OpenPose ``--write_json`` output: one JSON file per frame.

Versions 1.0-1.3 (``pose_keypoints_2d``) and older builds (``pose_keypoints``); BODY_25 (75 values
per person) and COCO-18 (54 values, mapped into BODY_25 order with the missing joints zero).
Coordinates are pixels of the input image (``--keypoint_scale 0``, the default), confidence in [0, 1];
``0,0,0`` is a missing joint. Files written with ``--keypoint_scale 3`` ([0, 1]) or ``4`` ([-1, 1]) are
told from the coordinates and rescaled to pixels (``to_pixels``).
"""

from __future__ import annotations

import errno
import os
import stat
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import simdjson

from ..core.errors import PrepareError, is_input_error
from ..geometry.joints import COCO_18_TO_BODY_25, NUM_BODY_25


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
    note: what ``to_pixels`` did to the coordinates, in words ("" when they were pixels as read).
    unread: a message for each keypoint file that is not read as a frame: its name gives no frame number,
        or its frame lies past the video's end.
    """

    people: np.ndarray
    count: np.ndarray
    present: np.ndarray
    problems: dict[int, str]
    note: str = ""
    unread: tuple[str, ...] = ()

    @classmethod
    def empty(cls, frames: int) -> "VideoKeypoints":
        """A video without keypoint files."""
        return cls(np.zeros((frames, 1, NUM_BODY_25, 3), np.float32), np.zeros(frames, np.int32),
                   np.zeros(frames, bool), {})


_DIGITS = slice(-len(SUFFIX) - _FRAME_DIGITS, -len(SUFFIX))
_SEPARATOR = -len(SUFFIX) - _FRAME_DIGITS - 1


def frame_index(name: str) -> int | None:
    """Frame number of ``<stem>_<frame:012d>_keypoints.json`` (twelve ASCII digits); None for other names."""
    digits = name[_DIGITS]
    if not name.endswith(SUFFIX) or len(name) <= -_SEPARATOR or name[_SEPARATOR] != "_" or not (
            digits.isascii() and digits.isdigit()):  # str.isdigit alone takes Arabic-Indic digits and superscripts
        return None
    return int(digits)


def _body_25_buffer(flat: simdjson.Array, path):
    """One person's keypoints as a buffer of 75 float64s in BODY_25 order (COCO-18 is mapped)."""
    size = len(flat)
    if size == 3 * NUM_BODY_25:
        return flat.as_buffer(of_type="d")
    if size == 54:
        out = np.zeros((NUM_BODY_25, 3))
        out[_COCO] = np.frombuffer(flat.as_buffer(of_type="d"), np.float64).reshape(18, 3)
        return out.tobytes()
    raise PrepareError(path, f"pose_keypoints_2d has {size} values, expected 75 (BODY_25) or 54 (COCO-18)")


def parse_buffers(data: bytes, path, parser: simdjson.Parser) -> list:
    """Parse one OpenPose file's bytes: each person's BODY_25 keypoints as a buffer of 75 float64s.

    simdjson copies the numbers straight into the buffer, so no Python floats are made.
    """
    try:
        doc = parser.parse(data)
    except (ValueError, RuntimeError) as exc:
        raise PrepareError(path, f"not valid JSON ({exc})") from None
    found = person = flat = None
    try:
        found = doc.get("people") if isinstance(doc, simdjson.Object) else None
        if not isinstance(found, simdjson.Array):
            raise PrepareError(path, 'no "people" array')
        people = []
        for person in found:
            flat = person.get("pose_keypoints_2d")
            if flat is None:
                flat = person.get("pose_keypoints")  # builds before 1.0
            if flat is None:
                raise PrepareError(path, "a person has no pose_keypoints_2d")
            if len(flat) == 0:  # body not requested in this run
                continue
            try:
                people.append(_body_25_buffer(flat, path))
            except (TypeError, ValueError):
                raise PrepareError(path, "pose_keypoints_2d holds values that are not numbers") from None
        return people
    finally:
        del doc, found, person, flat  # the parser can only be reused once nothing references its document


def parse(data: bytes, path, parser: simdjson.Parser | None = None) -> np.ndarray:
    """Parse one OpenPose file's bytes into a (people, 25, 3) float64 array (people may be 0)."""
    people = parse_buffers(data, path, parser or simdjson.Parser())
    return np.frombuffer(b"".join(people), np.float64).reshape(len(people), NUM_BODY_25, 3)


def read_file(path: str | os.PathLike) -> np.ndarray:
    """Read one OpenPose JSON file into a (people, 25, 3) array."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        if not is_input_error(exc):
            raise
        raise PrepareError(path, f"cannot read ({exc.strerror})") from None
    return parse(data, path)


def list_frames(folder: str | os.PathLike) -> tuple[dict[int, str], list[str]]:
    """Map frame index -> file name for the keypoint files in ``folder``, and the names of the files that end
    like keypoint files but give no frame number (sorted)."""
    frames, misnamed = {}, []
    with os.scandir(folder) as entries:
        for entry in entries:
            index = frame_index(entry.name)
            if index is not None:
                frames[index] = entry.name
            elif entry.name.endswith(SUFFIX):
                misnamed.append(entry.name)
    return frames, sorted(misnamed)


MAX_FILE_BYTES = 16 << 20  # an OpenPose file with faces and hands for many people is well under 1 MB


def read_video(folder: str | os.PathLike, num_frames: int, max_people: int = 8,
               max_file_bytes: int = MAX_FILE_BYTES) -> VideoKeypoints:
    """Read every ``<stem>_<frame:012d>_keypoints.json`` of a video (``--video`` output) into one array; a
    file named otherwise is a problem of that file (``unread``), not a frame."""
    names, misnamed = list_frames(folder)
    found = read_frames(folder, names, num_frames, max_people, max_file_bytes)
    return replace(found, unread=tuple(
        f"{os.path.join(folder, name)}: not named <stem>_<frame: 12 ASCII digits>_keypoints.json; not read"
        for name in misnamed) + found.unread)


def read_frames(folder: str | os.PathLike, names: dict[int, str], num_frames: int, max_people: int = 8,
                max_file_bytes: int = MAX_FILE_BYTES) -> VideoKeypoints:
    """Read the keypoint files ``names`` ({frame: file name in folder}) into one array.

    A corrupt, unreadable, wrong-length or too large file drops that frame, its problem recorded naming the
    file; a missing file leaves the frame absent. Files past ``num_frames`` are not read (``unread``).
    An OS error that is not the file's (an I/O error, too many open files) is raised.
    """
    folder = os.fspath(folder)
    parser = simdjson.Parser()
    count = np.zeros(num_frames, np.int32)
    problems: dict[int, str] = {}
    rows, columns, buffers = [], [], []  # gathered, then copied into the array in one go
    wanted, unread = [], []
    for index, name in sorted(names.items()):
        if index < num_frames:
            wanted.append((index, name))
        else:
            unread.append(f"{os.path.join(folder, name)}: frame {index} is past the video's {num_frames} frames; "
                          "not read")
    directory = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    contents = _contents([name for _, name in wanted], directory, max_file_bytes)
    try:
        for (index, name), data in zip(wanted, contents):
            try:
                if isinstance(data, Exception):
                    raise data
                found = parse_buffers(data, name, parser)
            except OSError as exc:
                if not is_input_error(exc):
                    raise
                problems[index] = f"{os.path.join(folder, name)}: cannot read ({exc.strerror})"
            except PrepareError as exc:  # raised naming the file alone; name it in full
                problems[index] = f"{os.path.join(folder, name)}: {exc.problem}"
            else:
                found = found[:max_people]
                count[index] = len(found)
                rows.extend([index] * len(found))
                columns.extend(range(len(found)))
                buffers.extend(found)
                continue
    finally:
        contents.close()  # its readers are done before the folder they read is closed
        os.close(directory)
    people = np.zeros((num_frames, max(1, int(count.max(initial=0))), NUM_BODY_25, 3), np.float32)
    if buffers:
        people[rows, columns] = np.frombuffer(b"".join(buffers), np.float64).reshape(-1, NUM_BODY_25, 3)
    present = np.zeros(num_frames, bool)
    present[[i for i in names if i < num_frames and i not in problems]] = True
    return VideoKeypoints(people, count, present, problems, unread=tuple(unread))


READERS = 8  # keypoint files read at a time once they come from the disk: a cold disk or a network file
BATCH = 32  # system serves several at once; each reader reads this many files in one go
WAITED_S = 0.0005  # a read this slow waited for the disk (one from memory takes a few microseconds)


def _contents(names: list[str], directory: int, max_bytes: int):
    """Each file's bytes, or the exception reading it raised, in order.

    Files are read one after the other while they come from memory (threads would only contend for the
    GIL); once reads have to wait for the disk, the rest are read ahead by ``READERS`` threads (a read
    releases the GIL) while the caller parses.
    """
    def read(name: str):
        try:
            return _read(name, directory, max_bytes)
        except (OSError, PrepareError) as exc:
            return exc

    done = waits = 0
    while done < len(names) and waits < 2:  # two slow reads in a row: the disk's, not a busy machine's
        started = time.perf_counter()
        found = read(names[done])
        done += 1
        waits = waits + 1 if time.perf_counter() - started > WAITED_S else 0
        yield found
    parts = [names[i:i + BATCH] for i in range(done, len(names), BATCH)]
    if parts:
        pool = ThreadPoolExecutor(min(READERS, len(parts)))
        try:
            for found in pool.map(lambda part: [read(name) for name in part], parts):
                yield from found
        finally:  # also when the caller stops early: no read outlives the call
            pool.shutdown(wait=True, cancel_futures=True)


def _read(name: str, directory: int, max_bytes: int, block: int = 1 << 16) -> bytes:
    """A whole small file, opened relative to an open folder (no path joins, one read as a rule).

    A symbolic link is refused; so is what is not a regular file (a FIFO, which would block, or a device)
    and a file over ``max_bytes``, both told by ``fstat``. A read that returns part of a block is a small
    file's whole (an open that does not block gives a FIFO's nothing or what its writer wrote, a device a
    full block), so ``fstat`` is asked only when a read returns nothing or a full block, as it rarely does
    for a keypoint file: one system call fewer a frame.
    """
    try:
        fd = os.open(name, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK, dir_fd=directory)
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise PrepareError(name, "is a symbolic link; keypoint files must be regular files") from None
        raise
    try:
        try:
            data = os.read(fd, block)
        except BlockingIOError:  # a FIFO with a writer that wrote nothing yet
            data = b""
        if 0 < len(data) < block and len(data) <= max_bytes:
            return data
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise PrepareError(name, "not a regular file")
        if info.st_size > max_bytes:
            raise PrepareError(name, f"{info.st_size:,} bytes, more than the {max_bytes:,} a keypoint file may have "
                                     "(extract.max_keypoint_file_mb)")
        if len(data) == block:  # rare: files with faces and hands can be larger
            parts = [data]
            while chunk := os.read(fd, block):
                parts.append(chunk)
            data = b"".join(parts)
        return data
    finally:
        os.close(fd)


# OpenPose's --keypoint_scale: 0 pixels of the input image (the default), 1 of the net output, 2 of
# --output_resolution, 3 the input image in [0, 1], 4 in [-1, 1] with (-1, -1) the top-left corner (later
# builds add 5 and 6: the same with a fixed aspect ratio). src/openpose/core/keypointScaler.cpp writes
# x / (W - 1) for 3 and 2 x / (W - 1) - 1 for 4 (y likewise with H), and utilities/keypoint.cpp's
# scaleKeypoints2d moves every joint, the missing ones too: scale 4 writes a missing joint -1,-1,0 where 0 and 3
# write 0,0,0. Only 3 and 4 are told from the numbers (1, 2, 5 and 6 need sizes the video does not give).
PIXELS = 0
MIN_IMAGE_SIDE = 64  # smaller videos are not checked: there a person in pixels could fit the normalised boxes
MARGIN = 0.05  # how far past the boxes' edges normalised keypoints may lie (peaks at the image's border)
PIXEL_EXTENT = 2.0  # a coordinate beyond this is a pixel: no person in a video of hundreds of pixels is this small
_SCAN_FRAMES = 64  # frames looked at a time for a pixel coordinate, so that a pixel video is told at its start


def keypoint_scale(kp: VideoKeypoints, width: int, height: int, min_confidence: float = 0.0,
                   where: str | os.PathLike | None = None) -> int:
    """The ``--keypoint_scale`` a video's keypoints were written with: ``PIXELS`` (0), 3 or 4.

    Told from the keypoints of the people found that are more confident than ``min_confidence``, over
    the whole video: all within [0, 1]² (give or take ``MARGIN``) is scale 3 or 4 (a scale-4 person who
    stays in the image's lower-right quadrant looks the same), which the missing joints tell apart: 3
    writes them 0,0,0, 4 writes -1,-1,0; within [-1, 1]² with some coordinate below -``MARGIN`` is 4;
    anything beyond ``PIXEL_EXTENT`` is pixels, as is a video without a confident keypoint or smaller
    than ``MIN_IMAGE_SIDE`` on a side. Raises ``PrepareError`` (naming ``where``) when the numbers fit
    none of these or the missing joints cannot tell 3 from 4.
    """
    people = kp.people
    if width < MIN_IMAGE_SIDE or height < MIN_IMAGE_SIDE or not people.size:
        return PIXELS
    threshold = max(min_confidence, 0.0)  # rows past a frame's count are zero: never above it
    for start in range(0, len(people), _SCAN_FRAMES):  # pixels show in the first frames with a person
        part = people[start:start + _SCAN_FRAMES]
        if ((np.abs(part[..., :2]) > PIXEL_EXTENT).any(-1) & (part[..., 2] > threshold)).any():
            return PIXELS
    confidence, xy = people[..., 2], people[..., :2]
    seen = (confidence > threshold)[..., None]
    low = float(np.min(xy, where=seen, initial=np.inf))
    high = float(np.max(xy, where=seen, initial=-np.inf))
    if low > high:  # no confident keypoint: nothing to tell
        return PIXELS
    size = f"{width}×{height}"
    if low >= -MARGIN and high <= 1 + MARGIN:
        listed = (np.arange(people.shape[1])[None] < kp.count[:, None])[..., None]  # not the padding rows
        missing = xy[listed & (confidence == 0)]
        zeros, corners = bool((missing == 0).all(-1).any()), bool((missing == -1).all(-1).any())
        if zeros != corners:
            return 3 if zeros else 4
        why = ("no joint is missing, and OpenPose writes a missing one 0,0,0 at scale 3 and -1,-1,0 at scale 4"
               if not zeros else "the missing joints are written both 0,0,0 (scale 3) and -1,-1,0 (scale 4)")
        raise PrepareError(where, f"every keypoint lies within [0, 1]: OpenPose --keypoint_scale 3, or "
                                  f"--keypoint_scale 4 with every person in the image's lower-right quadrant, and "
                                  f"{why}; rerun OpenPose with --keypoint_scale 0 (pixels) or convert the files to "
                                  f"pixels of the {size} video")
    if low >= -1 - MARGIN and high <= 1 + MARGIN:
        return 4
    raise PrepareError(where, f"keypoint coordinates span {low:.3g} to {high:.3g}: neither pixels of the {size} "
                              "video nor OpenPose --keypoint_scale 3 ([0, 1]) or 4 ([-1, 1]); rerun OpenPose with "
                              "--keypoint_scale 0 (pixels)")


def rescale(people: np.ndarray, scale: int, width: int, height: int) -> np.ndarray:
    """(..., 25, 3) keypoints written with ``--keypoint_scale`` 3 or 4 in pixels of a width×height image, as
    OpenPose scaled them (x·(W − 1), or (x + 1)/2·(W − 1)); a joint of confidence 0 becomes 0,0,0 (missing)."""
    out = np.array(people, copy=True)
    xy = out[..., :2]
    if scale == 4:
        xy += 1
        xy /= 2
    xy *= np.array([width - 1, height - 1], out.dtype)
    xy[out[..., 2] == 0] = 0
    return out


def to_pixels(kp: VideoKeypoints, width: int, height: int, min_confidence: float = 0.0,
              where: str | os.PathLike | None = None) -> VideoKeypoints:
    """A video's keypoints in pixels: as read, or rescaled (with a ``note`` saying so) when they were written
    with ``--keypoint_scale`` 3 or 4 (``keypoint_scale``; its ``PrepareError`` when the form is unclear)."""
    scale = keypoint_scale(kp, width, height, min_confidence, where)
    if scale == PIXELS:
        return kp
    note = f"keypoints normalised by OpenPose --keypoint_scale {scale}: rescaled to {width}×{height} pixels"
    return replace(kp, people=rescale(kp.people, scale, width, height), note=note)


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
