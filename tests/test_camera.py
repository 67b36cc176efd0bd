import cv2
import numpy as np
import pytest

from prepare.geometry import camera
from prepare.geometry.joints import BODY_25


def _opencv(points: np.ndarray, camera_matrix: np.ndarray, dist: np.ndarray | None = None) -> np.ndarray:
    """The projection through ``cv2.projectPoints``: the reference."""
    dist = np.zeros(5) if dist is None else np.asarray(dist, float)
    uv, _ = cv2.projectPoints(points.reshape(-1, 3).astype(np.float64), np.zeros(3), np.zeros(3),
                              camera_matrix.astype(np.float64), dist)
    return uv.reshape(points.shape[:-1] + (2,))


def test_numpy_pinhole_with_distortion_agrees_with_opencv():
    rng = np.random.default_rng(0)
    points = np.column_stack([rng.uniform(-1, 1, (500, 2)), rng.uniform(1.5, 6, 500)]).reshape(20, 25, 3)
    matrix = np.array([[1060.53, 0, 951.3], [0, 1060.39, 536.77], [0, 0, 1]])
    dist = np.array([0.05, -0.02, 0.001, -0.0005, 0.003])
    assert np.abs(camera.pinhole(points, matrix, dist) - _opencv(points, matrix, dist)).max() < 1e-6
    assert np.abs(camera.pinhole(points, matrix) - _opencv(points, matrix)).max() < 1e-6


def test_weak_perspective_by_hand():
    joints = np.array([[[0.5, -0.25, 3.0]]])
    cam = np.array([[0.6, 0.8, 0.1, 0.2]])
    # u = 320/2 (1 + 0.6 (0.5 + 0.1)) = 217.6 ; v = 240/2 (1 + 0.8 (-0.25 + 0.2)) = 115.2
    assert camera.weak_perspective(joints, cam, 320, 240)[0, 0].tolist() == pytest.approx([217.6, 115.2])
    assert camera.weak_pixels_per_metre(cam, 320).tolist() == pytest.approx([96.0])


def test_mirror_flips_u_and_swaps_sides():
    uv = np.zeros((1, 25, 2))
    uv[0, BODY_25.index("RWrist")] = (100, 50)
    out = camera.mirror(uv, 384)
    assert out[0, BODY_25.index("LWrist")].tolist() == [284, 50]
    assert camera.mirror(out, 384).tolist() == uv.tolist()


def test_a_weak_camera_places_the_body_where_a_pinhole_camera_sees_it_alike():
    """A body 4-6 m away seen through a pinhole camera: the weak cameras that project it alike (fitted per frame,
    by least squares on its joints) give back its translation, within the error of weak perspective itself."""
    rng = np.random.default_rng(1)
    width, height = 640, 480
    focal = camera.diagonal_focal(width, height)
    assert focal == 800
    matrix = np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1]])
    body = rng.uniform(-0.3, 0.3, (25, 3)) * [1, 3, 0.5]  # a body's joints around its origin
    where = np.column_stack([rng.uniform(-1, 1, 30), rng.uniform(-0.5, 0.5, 30), rng.uniform(4, 6, 30)])
    uv = camera.pinhole(body[None] + where[:, None], matrix)  # (30, 25, 2)
    cams = []
    for frame in uv:  # u = W/2 (1 + sx (X + tx)): linear in (sx, sx tx) given X; sy = sx W / H
        a = np.column_stack([width / 2 * body[:, 0], np.full(25, width / 2)])
        sx, sxtx = np.linalg.lstsq(a, frame[:, 0] - width / 2, rcond=None)[0]
        sy = sx * width / height
        ty = np.mean((frame[:, 1] - height / 2) / (height / 2 * sy) - body[:, 1])
        cams.append([sx, sy, sxtx / sx, ty])
    cams = np.array(cams)
    assert np.abs(camera.weak_perspective(body[None], cams, width, height) - uv).max() < 10  # pixels, of ~100 per metre
    placed = camera.weak_perspective_translation(cams, width, focal)
    assert np.abs(placed[:, :2] - where[:, :2]).max() < 0.03  # metres
    assert np.abs(placed[:, 2] / where[:, 2] - 1).max() < 0.03  # depth, within 3 %
    assert np.isnan(camera.weak_perspective_translation(np.array([[0.0, 0, 0, 0], [np.nan] * 4]), width, focal)[:, 2]).all()
