"""Projection of 3D joints into the image, vectorised over frames.

Weak perspective (VIBE's ``orig_cam``): u = W/2 (1 + sx (X + tx)), v = H/2 (1 + sy (Y + ty)), joints in
the camera's orientation (x right, y down). Pinhole with OpenCV distortion (k1 k2 p1 p2 k3) for PROX.
The projections take (frames, joints, 3) metres and return (frames, joints, 2) pixels.

A weak-perspective camera is a pinhole camera of focal length f at the body's depth Z: both give
W/2 sx = f / Z pixels per metre, so the body sits at (tx, ty, 2 f / (sx W)) (as SPIN and VIBE relate
their crop camera to a translation). f is not known from a weak camera; ``diagonal_focal`` is the usual
assumption (WHAM's demo, CLIFF), a field of view of about 53 degrees across the diagonal.
"""

from __future__ import annotations

import numpy as np

from .joints import BODY_25_FLIP


def weak_perspective(joints: np.ndarray, cam: np.ndarray, width: int, height: int) -> np.ndarray:
    """Project (F, J, 3) joints with per-frame cameras (F, 4) = (sx, sy, tx, ty)."""
    sx, sy, tx, ty = (cam[:, i, None] for i in range(4))
    u = (width / 2) * (1 + sx * (joints[..., 0] + tx))
    v = (height / 2) * (1 + sy * (joints[..., 1] + ty))
    return np.stack([u, v], axis=-1)


def weak_pixels_per_metre(cam: np.ndarray, width: int) -> np.ndarray:
    """(F,) pixels per metre of a weak-perspective camera: sx W / 2."""
    return cam[:, 0] * (width / 2)


def diagonal_focal(width: float, height: float) -> float:
    """The focal length (pixels) assumed for a camera that is not calibrated: the image diagonal."""
    return float((width * width + height * height) ** 0.5)


def weak_perspective_translation(cam: np.ndarray, width: int, focal: float) -> np.ndarray:
    """(F, 3) metres: where a pinhole camera of ``focal`` pixels sees the body as the weak cameras (F, 4) do:
    (tx, ty, 2 focal / (sx width)). NaN where a camera is not finite or its scale is not positive."""
    cam = np.asarray(cam, np.float64)
    sx = np.where(cam[:, 0] > 0, cam[:, 0], np.nan)
    return np.stack([cam[:, 2], cam[:, 3], 2 * focal / (sx * width)], axis=1)


def weak_depth(cam: np.ndarray, width: int, height: int) -> np.ndarray:
    """(F,) metres: the depth at which weak cameras (F, 4) place the body, the focal length the image
    diagonal (``weak_perspective_translation``); NaN where a camera is not finite or its scale not positive."""
    return weak_perspective_translation(cam, width, diagonal_focal(width, height))[:, 2]


def pinhole(points: np.ndarray, camera_matrix: np.ndarray, dist: np.ndarray | None = None) -> np.ndarray:
    """Project camera-frame points (..., 3) through K and OpenCV's radial-tangential distortion."""
    x = points[..., 0] / points[..., 2]
    y = points[..., 1] / points[..., 2]
    if dist is not None and np.any(dist):
        k1, k2, p1, p2, k3 = (float(d) for d in np.asarray(dist, float)[:5])
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        x, y = (x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
                y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y)
    fx, fy, cx, cy = camera_matrix[0, 0], camera_matrix[1, 1], camera_matrix[0, 2], camera_matrix[1, 2]
    return np.stack([fx * x + cx, fy * y + cy], axis=-1)


def pinhole_pixels_per_metre(depth: np.ndarray, focal: float) -> np.ndarray:
    """(F,) pixels per metre at depth Z: f / Z."""
    return focal / depth


def mirror(uv: np.ndarray, width: int) -> np.ndarray:
    """BODY_25 pixels of a horizontally flipped image in the original image: u' = W - u, left <-> right."""
    out = uv[..., BODY_25_FLIP, :].copy()
    out[..., 0] = width - out[..., 0]
    return out
