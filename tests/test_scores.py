import csv
import json
import shutil

import numpy as np
import pytest
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from prepare import cli
from prepare.rules import scores
from prepare.geometry.joints import SMPL_JOINTS
from prepare.pipeline import run
from prepare.pipeline.selection import dry_run

from conftest import make_context

FPS = 30.0


def still(frames=300):
    joints = np.zeros((frames, 25, 3))
    joints[:, :, 1] = np.linspace(-0.9, 0.9, 25)  # a body 1.8 m tall, y down
    return joints


def run_scores(joints, pose=None, betas=None):
    frames = len(joints)
    return scores.frame_scores(joints, np.zeros((frames, 72)) if pose is None else pose,
                               np.zeros((frames, 10)) if betas is None else betas, FPS, np.ones(frames, bool))


def test_jitter_of_known_size_gives_the_acceleration_and_jerk_it_should():
    sigma = 0.001  # 1 mm of noise on every coordinate of a body standing still
    noisy = still() + np.random.default_rng(0).normal(0, sigma, (300, 25, 3))
    found = run_scores(noisy)
    chi3 = 1.5958  # the mean length of a 3D standard normal vector
    # second differences of white noise have variance 6 sigma², third differences 20 sigma²
    assert np.nanmean(found["acceleration"]) == pytest.approx(np.sqrt(6) * sigma * FPS ** 2 * chi3, rel=0.05)
    assert np.nanmean(found["jerk"]) == pytest.approx(np.sqrt(20) * sigma * FPS ** 3 * chi3, rel=0.05)
    assert np.nanmax(run_scores(still())["jerk"]) < 1e-9
    assert np.isnan(found["acceleration"][[0, -1]]).all() and np.isnan(found["jerk"][[0, -2, -1]]).all()


def test_a_foot_sliding_on_the_ground_skates_and_a_lifted_one_does_not():
    joints = still(120)
    feet = list(scores.FEET)
    joints[:, feet, 1] = 1.0  # on the ground (the lowest, y down)
    joints[60:, feet, 1] = 0.7  # lifted 30 cm for the second half
    joints[:, feet, 0] = np.arange(120)[:, None] * 0.5 / FPS  # moving forward at 0.5 m/s all along
    found = run_scores(joints)["foot_skate"]
    assert found[1:59] == pytest.approx(0.5, rel=1e-4) and (found[61:119] == 0).all()


def test_joint_limits_and_a_shape_outlier():
    pose = np.zeros((10, 72))
    knee = SMPL_JOINTS.index("left_knee")
    pose[3, 3 * knee:3 * knee + 3] = Rotation.from_euler("x", 170, degrees=True).as_rotvec()
    pose[4, 3 * knee:3 * knee + 3] = Rotation.from_euler("x", 120, degrees=True).as_rotvec()
    betas = np.random.default_rng(1).normal(0, 0.01, (10, 10))
    betas[7] += 2.0
    found = run_scores(still(10), pose=pose, betas=betas)
    assert found["joint_limits"].tolist() == [0, 0, 0, 1, 0, 0, 0, 0, 0, 0]
    assert found["shape"][7] > 10 and np.abs(np.delete(found["shape"], 7)).max() < 5


def test_thresholds_as_numbers_or_dataset_percentiles():
    values = {"jerk": np.arange(101, dtype=float), "foot_skate": np.array([0.1, np.nan, 0.2])}
    asked = []
    limits = scores.Limits.resolve({"jerk": "p90", "foot_skate": "0.15", "shape": ""},
                                   lambda: asked.append(1) or values)
    assert limits.values == {"jerk": 90.0, "foot_skate": 0.15} and asked == [1]
    beyond = limits.beyond({"jerk": np.array([89.0, 91.0, np.nan]), "foot_skate": np.array([0.2, 0.1, 0.3])})
    assert beyond["jerk"].tolist() == [False, True, False] and beyond["foot_skate"].tolist() == [True, False, True]
    assert limits.detail({"jerk": np.array([91.0]), "foot_skate": np.array([0.1])}, 0) == \
        "jerk 91 m/s³ beyond 90 (p90)"
    assert scores.Limits.resolve({"jerk": "12"}, lambda: pytest.fail("no percentile: no samples")).values == \
        {"jerk": 12.0}
    assert [scores.is_threshold(t) for t in ("", "p99", "p99.5", "p100", "3", "-1", "q9", "p101")] == \
        [True, True, True, True, True, False, False, False]


def test_the_dry_run_counts_what_the_real_run_keeps_and_drops(charades_work, tmp_path):
    work = tmp_path / "work"
    shutil.copytree(charades_work, work, symlinks=True)
    settings = ("filter.max_jerk=p99", "filter.max_foot_skate=4")
    ctx = make_context(work, settings)
    before = (work / "filter" / "frames.csv").read_bytes()
    predicted, limits = dry_run(ctx, ctx.params["filter"])
    assert (work / "filter" / "frames.csv").read_bytes() == before  # nothing was written
    assert predicted["frames_dropped"]["implausible"] > 0 and set(limits) == {"jerk", "foot_skate"}
    done = run(ctx, "filter").manifest
    assert done["counts"] == predicted and done["limits"] == limits
    result = CliRunner().invoke(cli.main, ["filter", "--work", str(work), "--dry-run",
                                           *[a for s in settings for a in ("--set", s)]], catch_exceptions=False)
    assert result.exit_code == 0 and f"implausible  {predicted['frames_dropped']['implausible']:>9,d}" in result.output
    with open(work / "filter" / "frames.csv", newline="") as f:
        implausible = [r for r in csv.DictReader(f) if r["reason"] == "implausible"]
    assert implausible and all(r["rule"] in ("jerk", "foot_skate", "jerk+foot_skate") for r in implausible)
    assert all(" beyond " in r["detail"] for r in implausible)


def test_motion_scores_reach_the_shards(charades_work):
    from prepare.outputs.shards import ShardReader
    with ShardReader(next((charades_work / "shards").glob("train-*.h5"))) as reader:
        seq = reader[0]
        assert set(seq.scores) == set(scores.SCORES) and len(seq.scores["jerk"]) == len(seq)
        assert np.nanmedian(seq.scores["jerk"]) > 0
    summary = json.loads((charades_work / "shards" / "manifest.json").read_text())["scores"]
    assert summary["jerk"]["p50"] <= summary["jerk"]["p99"] <= summary["jerk"]["max"]


def test_smoothing_keeps_rotations_valid_and_takes_the_jitter_out():
    from prepare.geometry import smooth
    rng = np.random.default_rng(5)
    t = np.arange(90) / FPS
    clean = Rotation.from_euler("x", 0.8 * np.sin(2 * np.pi * 0.5 * t)[:, None]).as_rotvec()  # a swinging joint
    noisy = (Rotation.from_rotvec(rng.normal(0, 0.02, (90, 3))) * Rotation.from_rotvec(clean)).as_rotvec()
    joints = still(90) + rng.normal(0, 0.005, (90, 25, 3))
    pose, transl, smoothed = smooth.savgol(noisy.reshape(90, 3), np.zeros((90, 3)), joints, 9, 2)
    error = lambda p: (Rotation.from_rotvec(p) * Rotation.from_rotvec(clean).inv()).magnitude().mean()  # noqa: E731
    assert error(pose) < 0.7 * error(noisy) and pose.shape == (90, 3) and pose.dtype == noisy.dtype
    assert np.nanmean(run_scores(smoothed)["jerk"]) < 0.2 * np.nanmean(run_scores(joints)["jerk"])
    assert np.allclose(smooth.from_6d(smooth.to_6d(clean)), clean, atol=1e-9)  # the 6D round trip
    short = np.zeros((2, 3))
    assert smooth.savgol(short, short, np.zeros((2, 25, 3)), 9, 2)[0] is short  # too short: left as it is


@pytest.mark.parametrize("frames, window, order", [(90, 9, 2), (31, 31, 2), (40, 41, 3), (8, 9, 2), (12, 5, 4)])
def test_savgol_is_scipys_filter(frames, window, order):
    """The hand-written filter (scipy.signal is slow to import) is scipy.signal.savgol_filter, edges included."""
    from scipy.signal import savgol_filter
    from prepare.geometry import smooth
    values = np.random.default_rng(frames).normal(size=(frames, 4, 3)).cumsum(0).astype(np.float32)
    fitted = min(window, frames - 1 + frames % 2)  # the longest odd window the series holds
    expected = savgol_filter(values.astype(np.float64), fitted, order, axis=0, mode="interp").astype(np.float32)
    found = smooth.savgol_series(values, window, order)
    assert found.dtype == np.float32 and np.allclose(found, expected, rtol=1e-6, atol=1e-6)


def test_a_smoothed_build_reports_jitter_and_reprojection_before_and_after(charades_work, tmp_path):
    work = tmp_path / "work"
    shutil.copytree(charades_work, work, symlinks=True)
    ctx = make_context(work, ["shard.smooth=savgol"])
    run(ctx, "shard")
    found = json.loads((work / "shards" / "manifest.json").read_text())["smoothing"]
    assert found["method"] == "savgol" and found["jerk_smoothed"] < 0.5 * found["jerk"]
    assert found["reprojection_smoothed"] <= found["reprojection"] * 1.05  # no worse against the keypoints
    run(ctx, "report")
    page = (work / "reports" / "index.html").read_text()
    assert "<h2>Smoothing</h2>" in page and f"{found['jerk_smoothed']}" in page
    assert "<h2>Smoothing</h2>" not in (charades_work / "reports" / "index.html").read_text()


def test_the_dry_run_draws_the_proposal_beside_the_run(charades_work, tmp_path):
    import cv2
    plots = {}
    for setting in ("filter.max_jerk=p95", "filter.max_jerk=p50"):
        plots[setting] = tmp_path / f"{setting[-3:]}.png"
        result = CliRunner().invoke(cli.main, ["filter", "--work", str(charades_work), "--dry-run", "--set", setting,
                                               "--plot", str(plots[setting])], catch_exceptions=False)
        assert result.exit_code == 0
    images = [cv2.imread(str(p)) for p in plots.values()]
    assert all(i is not None and i.shape[1] > 400 for i in images)
    assert images[0].shape != images[1].shape or (images[0] != images[1]).any()  # other proposals, other bars
    result = CliRunner().invoke(cli.main, ["filter", "--work", str(tmp_path), "--plot", str(tmp_path / "x.png")],
                                catch_exceptions=False)
    assert result.exit_code == 2 and "--plot goes with --dry-run" in result.output


def test_a_sequences_motion_figures_are_the_median_over_its_known_joints_and_frames():
    fps, speed = 30.0, 1.5
    frames = np.arange(40, dtype=np.float64)[:, None, None]
    direction = np.array([0.6, 0.0, 0.8])  # a unit vector
    joints = np.broadcast_to(frames * speed / fps * direction, (40, 25, 3)).astype(np.float32).copy()
    joints[10, 3] = np.nan  # a joint lost in one frame, a whole frame lost in another
    joints[20] = np.nan
    moving, accelerating = scores.motion(joints, fps)
    assert moving == pytest.approx(speed, rel=1e-5) and accelerating == pytest.approx(0.0, abs=1e-3)
    assert all(np.isnan(scores.motion(np.full((40, 25, 3), np.nan), fps)))  # nothing known
    assert all(np.isnan(scores.motion(joints[:2], fps)))  # too short for an acceleration
