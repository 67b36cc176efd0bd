import numpy as np
import pytest

from prepare import camera
from prepare.joints import BODY_25


def test_numpy_pinhole_with_distortion_agrees_with_opencv():
    rng = np.random.default_rng(0)
    points = np.column_stack([rng.uniform(-1, 1, (500, 2)), rng.uniform(1.5, 6, 500)]).reshape(20, 25, 3)
    matrix = np.array([[1060.53, 0, 951.3], [0, 1060.39, 536.77], [0, 0, 1]])
    dist = np.array([0.05, -0.02, 0.001, -0.0005, 0.003])
    assert np.abs(camera.pinhole(points, matrix, dist) - camera.pinhole_opencv(points, matrix, dist)).max() < 1e-6
    assert np.abs(camera.pinhole(points, matrix) - camera.pinhole_opencv(points, matrix)).max() < 1e-6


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
