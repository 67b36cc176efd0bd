"""The filtered-frame report: its numbers, its files, its overlays, and that a browser opens it."""

import csv
import re
import shutil
import subprocess

import cv2
import h5py
import numpy as np
import pytest

from prepare import manifest, overlay, quality
from prepare.pipeline import run

from conftest import make_context


def referenced(page):
    return re.findall(r'(?:src|href)="([^"#]+)"', page.read_text())


def test_report_numbers_equal_the_shard_manifest(charades_work):
    page = (charades_work / "reports" / "index.html").read_text()
    totals = manifest.read_json(charades_work / "shards" / "manifest.json")["totals"]
    cell = lambda name: int(re.search(rf'id="{name}">([\d,]+)<', page)[1].replace(",", ""))  # noqa: E731
    for key in ("videos", "videos_rejected", "frames_in", "frames_kept", "sequences", "actions"):
        assert cell(key) == totals[key], key
    for reason in quality.REASONS:
        assert cell(f"dropped_{reason}") == totals["frames_dropped"][reason], reason


def test_every_file_the_pages_reference_exists(charades_work):
    reports = charades_work / "reports"
    pages = [reports / "index.html", *(reports / "videos").glob("*.html")]
    assert len(pages) == 8
    for page in pages:
        for target in referenced(page):
            assert (page.parent / target).exists(), f"{page.name} -> {target}"
    assert "S0005.mp4: OpenCV cannot open" in (reports / "index.html").read_text()  # rejected, with its message
    tables = {"videos.csv": charades_work / "filter" / "videos.csv", "frames.csv": charades_work / "filter" / "frames.csv",
              "segments.csv": charades_work / "shards" / "sequences.csv"}
    for table, source in tables.items():
        with open(reports / table, newline="") as copy, open(source, newline="") as original:
            copied, rows = list(csv.DictReader(copy)), list(csv.DictReader(original))
        assert len(copied) == len(rows) > 0 and copied == rows, table


def _overlay(work, video, frame):
    with h5py.File(work / "extract" / f"{video}.h5") as f:
        keypoints, projected, ppm = f["keypoints"][frame], f["projected"][frame], f["pixels_per_metre"][frame]
    image = cv2.imread(str(work / "reports" / "videos" / video / f"frame-{frame:06d}.png"))
    return image, keypoints, projected, ppm * 0.2


def _pixel(image, point):
    return tuple(int(v) for v in image[int(round(point[1])), int(round(point[0]))])


def test_drift_overlay_shows_the_point_sets_apart(charades_work):
    shown = sorted((charades_work / "reports" / "videos" / "S0001").glob("frame-*.png"))
    drift = [int(p.stem[6:]) for p in shown if 120 <= int(p.stem[6:]) < 165]
    assert drift, "an overlay of a planted drift frame"
    image, keypoints, projected, head = _overlay(charades_work, "S0001", drift[0])
    joints = quality.FilterParams().compared()
    assert np.median(np.linalg.norm(projected[joints] - keypoints[joints, :2], axis=1)) > 2 * head
    for j in joints:
        assert _pixel(image, projected[j]) == overlay.PROJECTED
        if np.linalg.norm(projected - keypoints[j, :2], axis=1).min() > 2 * overlay.RADIUS + 1:
            assert _pixel(image, keypoints[j]) == overlay.OBSERVED


def test_kept_overlay_shows_the_point_sets_together(charades_work):
    image, keypoints, projected, head = _overlay(charades_work, "S0001", 61)  # mid-frame of S0001_0
    joints = quality.FilterParams().compared()
    assert np.linalg.norm(projected[joints] - keypoints[joints, :2], axis=1).max() < 0.5 * head
    for j in joints:
        assert _pixel(image, projected[j]) == overlay.PROJECTED


def test_prox_report_draws_on_the_mirrored_colour_frames(prox_work):
    video = "N3Office_00150_01"
    shown = sorted((prox_work / "reports" / "videos" / video).glob("frame-*.png"))
    assert any(100 <= int(p.stem[6:]) < 140 for p in shown)  # the planted drift
    image, keypoints, projected, head = _overlay(prox_work, video, int(shown[-1].stem[6:]))  # a kept frame
    assert image.shape == (216, 384, 3)
    for j in quality.FilterParams().compared():
        assert _pixel(image, projected[j]) == overlay.PROJECTED
        assert np.linalg.norm(projected[j] - keypoints[j, :2]) < 0.5 * head


def test_report_reruns_only_when_upstream_changes(charades_work, tmp_path):
    work = tmp_path / "work"
    shutil.copytree(charades_work, work)
    assert run(make_context(work), "report").skipped
    assert not run(make_context(work, ["report.worst_frames=1"]), "report").skipped
    assert len(list((work / "reports" / "videos" / "S0001").glob("frame-*.png"))) == 1 + 2


@pytest.mark.skipif(shutil.which("chromium") is None,
                    reason="Chromium is not installed (Debian package chromium); no screenshot taken")
def test_headless_chromium_opens_the_report(charades_work, tmp_path):
    shot = tmp_path / "report.png"
    done = subprocess.run(
        ["chromium", "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         f"--user-data-dir={tmp_path / 'profile'}", "--window-size=1200,2000", "--enable-logging=stderr",
         f"--screenshot={shot}", (charades_work / "reports" / "index.html").as_uri()],
        capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "Failed to load resource" not in done.stderr and "Uncaught" not in done.stderr
    image = cv2.imread(str(shot))
    assert image.shape[:2] == (2000, 1200) and image.std() > 10  # a page was drawn, not a blank
