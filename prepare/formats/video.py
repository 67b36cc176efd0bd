"""Videos through OpenCV: frame rate, frame count, size and frame grabs."""

from __future__ import annotations

import os
from dataclasses import dataclass

import cv2
import numpy as np

from ..core.errors import PrepareError


@dataclass(frozen=True)
class VideoInfo:
    fps: float
    frames: int
    width: int
    height: int


def _open(path) -> cv2.VideoCapture:
    if not os.path.exists(path):
        raise PrepareError(path, "video not found")
    if os.path.getsize(path) == 0:
        raise PrepareError(path, "video file is empty")
    # One decoding thread: the tool reads a few frames of a video, a seek each, where FFmpeg's frame threads
    # cost more than they give (here twice the time and three times the CPU); the workers are the parallelism.
    capture = cv2.VideoCapture(os.fspath(path), cv2.CAP_ANY, [cv2.CAP_PROP_N_THREADS, 1])
    if not capture.isOpened():
        raise PrepareError(path, "OpenCV cannot open the video (unreadable or truncated)")
    return capture


MAX_FRAMES = 24 * 3600 * 120  # a day at 120 fps: a larger count is a damaged or crafted container
MAX_FPS = 1000
MAX_SIDE = 16384  # pixels: the report decodes a few frames of each video


def probe(path: str | os.PathLike) -> VideoInfo:
    """Read a video's rate, frame count and size from its container.

    No frame is decoded: the pipeline reads keypoints and fits, never pixels (the report's overlays grab
    a few frames and say where one does not decode), so a video whose container opens and lists its
    frames is usable even when its last frames are damaged; seeking to the last frame to check would
    cost a decode of up to a whole group of pictures per video.
    """
    capture = _open(path)
    try:
        fps = capture.get(cv2.CAP_PROP_FPS)
        frames = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
        width = int(capture.get(cv2.CAP_PROP_FRAME_WIDTH))
        height = int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT))
        if not fps or fps <= 0 or frames <= 0 or width <= 0:
            raise PrepareError(path, f"no usable stream (fps {fps}, {frames} frames, {width}x{height})")
        if not (fps <= MAX_FPS and frames <= MAX_FRAMES and width <= MAX_SIDE and height <= MAX_SIDE):
            raise PrepareError(path, f"claims {frames} frames at {fps:g} fps of {width}x{height}, beyond what this "
                                     f"tool reads (at most {MAX_FRAMES:,} frames, {MAX_FPS} fps, {MAX_SIDE} pixels a side)")
    finally:
        capture.release()
    return VideoInfo(float(fps), frames, width, height)


def grab(path: str | os.PathLike, frame: int) -> np.ndarray:
    """One frame as a BGR uint8 image (H, W, 3)."""
    image = grab_frames(path, [frame])[frame]
    if image is None:
        raise PrepareError(path, f"frame {frame} does not decode")
    return image


def grab_frames(path: str | os.PathLike, frames) -> dict[int, np.ndarray | None]:
    """Several frames through one open capture: {frame: BGR image, or None where it does not decode}."""
    capture = _open(path)
    images = {}
    try:
        for frame in sorted(set(frames)):
            capture.set(cv2.CAP_PROP_POS_FRAMES, frame)
            ok, image = capture.read()
            images[frame] = image if ok else None
    finally:
        capture.release()
    return images


def write(path: str | os.PathLike, frames, fps: float, size: tuple[int, int]) -> None:
    """Write BGR frames to an mp4 (MPEG-4 part 2, which every OpenCV build can encode)."""
    writer = cv2.VideoWriter(os.fspath(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, size)
    if not writer.isOpened():
        raise PrepareError(path, "OpenCV cannot write this video")
    try:
        for frame in frames:
            writer.write(frame)
    finally:
        writer.release()
