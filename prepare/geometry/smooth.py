"""Smoothing a kept segment's fit in time: Savitzky–Golay, rotations on a continuous representation.

Rotations are filtered as their 6D representation (the first two columns of the rotation matrix,
continuous where axis-angle jumps) and turned back into rotations by Gram–Schmidt; translation and joints
are filtered as they are. A window longer than the segment shrinks to the longest odd one it holds; a
segment too short for the polynomial is left as it is.

The filter is scipy.signal.savgol_filter's (mode "interp"), computed here from its definition: importing
scipy.signal takes over a second (it imports scipy.stats), which every shard stage would pay.
"""

from __future__ import annotations

import numpy as np

from .vectors import cross, lengths


def _window(frames: int, window: int, order: int) -> int | None:
    fit = min(window, frames if frames % 2 else frames - 1)
    return fit if fit > order else None


def to_6d(pose: np.ndarray) -> np.ndarray:
    """Axis-angle (N, 3J) -> (N, J, 6): the first two columns of each rotation matrix."""
    from scipy.spatial.transform import Rotation  # imported when used: a second off every command's start
    matrices = Rotation.from_rotvec(pose.reshape(-1, 3).astype(np.float64)).as_matrix()
    return matrices[:, :, :2].transpose(0, 2, 1).reshape(len(pose), -1, 6)


def from_6d(six: np.ndarray) -> np.ndarray:
    """(N, J, 6) -> axis-angle (N, 3J), through Gram–Schmidt."""
    from scipy.spatial.transform import Rotation
    a, b = six[..., :3], six[..., 3:]
    x = a / lengths(a)[..., None]
    b = b - (x * b).sum(-1, keepdims=True) * x
    y = b / lengths(b)[..., None]
    matrices = np.stack([x, y, cross(x, y)], axis=-1)
    return Rotation.from_matrix(matrices.reshape(-1, 3, 3)).as_rotvec().reshape(len(six), -1)


def savgol(pose: np.ndarray, transl: np.ndarray, joints: np.ndarray, window: int,
           order: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A segment's pose (N, 3J), translation (N, 3) and joints (N, 25, 3), smoothed (same shapes and types)."""
    if _window(len(pose), window, order) is None:
        return pose, transl, joints
    return (from_6d(savgol_series(to_6d(pose), window, order)).astype(pose.dtype),
            savgol_series(transl, window, order), savgol_series(joints, window, order))


def savgol_series(values: np.ndarray, window: int, order: int) -> np.ndarray:
    """Values (N, ...) smoothed along the first axis (same shape and type).

    Each value is the least-squares polynomial of degree ``order`` over the window centred on it, at its
    centre; the first and last half-windows are the polynomial of the first and last whole window.
    """
    size = _window(len(values), window, order)
    if size is None:
        return values
    half = size // 2
    x = values.reshape(len(values), -1).astype(np.float64)
    vander = np.vander(np.arange(-half, half + 1, dtype=np.float64), order + 1, increasing=True)
    fit = np.linalg.pinv(vander)  # a window's values -> its polynomial's coefficients
    out = np.empty_like(x)
    out[half:len(x) - half] = np.lib.stride_tricks.sliding_window_view(x, size, axis=0) @ fit[0]
    out[:half] = vander[:half] @ (fit @ x[:size])
    out[len(x) - half:] = vander[half + 1:] @ (fit @ x[len(x) - size:])
    return out.reshape(values.shape).astype(values.dtype)
