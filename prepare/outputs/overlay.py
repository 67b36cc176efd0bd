"""Overlays like the paper's Fig. 3: observed keypoints beside the projected fit on the video frame."""

from __future__ import annotations

import cv2
import numpy as np

from ..geometry.joints import BODY_25_LIMBS

# BGR colours: OpenPose keypoints green, projected joints pink, the miss between them white; a keypoint
# OpenPose found but less confident than the rule's minimum (so not compared) is an orange cross.
OBSERVED = (80, 220, 60)
PROJECTED = (200, 80, 255)
MISS = (255, 255, 255)
UNSURE = (0, 160, 255)
RADIUS = 3
UNSURE_SIZE = 4 * RADIUS + 3  # the cross's width in pixels: wider than a dot, so it shows around one


def _point(p) -> tuple[int, int]:
    return int(round(float(p[0]))), int(round(float(p[1])))


def draw(image: np.ndarray, keypoints: np.ndarray, projected: np.ndarray, min_confidence: float = 0.1,
         joints=range(25)) -> np.ndarray:
    """Draw keypoints (25, 3) and projected joints (25, 2) on a copy of a BGR image.

    Limbs of each skeleton are drawn thin, a white line joins each pair of corresponding joints, then the
    keypoints' dots and the projected joints' (so the pixel at a projected joint is pink), and last a keypoint
    below ``min_confidence`` (but found) as a wide orange cross, on top of whatever lies under it.
    """
    out = image.copy()
    seen = keypoints[:, 2] >= min_confidence
    unsure = (keypoints[:, 2] > 0) & ~seen & np.isfinite(keypoints[:, :2]).all(axis=1)
    fitted = np.isfinite(projected).all(axis=1)
    for a, b in BODY_25_LIMBS:
        if seen[a] and seen[b]:
            cv2.line(out, _point(keypoints[a]), _point(keypoints[b]), OBSERVED, 1, cv2.LINE_AA)
        if fitted[a] and fitted[b]:
            cv2.line(out, _point(projected[a]), _point(projected[b]), PROJECTED, 1, cv2.LINE_AA)
    for j in joints:
        if seen[j] and fitted[j]:
            cv2.line(out, _point(keypoints[j]), _point(projected[j]), MISS, 1, cv2.LINE_AA)
    for j in joints:
        if seen[j]:
            cv2.circle(out, _point(keypoints[j]), RADIUS, OBSERVED, -1)
    for j in joints:
        if fitted[j]:
            cv2.circle(out, _point(projected[j]), RADIUS, PROJECTED, -1)
    for j in joints:  # on top: a keypoint left out of the comparison must not hide under a projected joint
        if unsure[j]:
            cv2.drawMarker(out, _point(keypoints[j]), UNSURE, cv2.MARKER_TILTED_CROSS, UNSURE_SIZE, 2)
    return out
