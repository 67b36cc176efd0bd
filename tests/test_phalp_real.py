"""The PHALP / 4D-Humans reader on real ``track.py`` results (not written by this project).

Each file stores, per detection, the tracker's own projection of its joints (``2d_joints``): the record's
weak-perspective camera must land on it. The files are in tests/data/phalp (their origins in
tests/data/SOURCES.md), and in the shared real samples beside the checkout when they are there
(../shared/samples/real/phalp); ``PHALP_REAL_SAMPLES`` names another folder of ``*.pkl`` results instead.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from prepare.geometry import camera
from prepare.rules import quality
from prepare.formats import phalp, pickles
from prepare.geometry.joints import NUM_BODY_25
from prepare.pipeline import extract, extract_file, parameters
from prepare.sample import importers

SHARED = Path(__file__).resolve().parents[2] / "shared" / "samples" / "real" / "phalp"
FOLDERS = [Path(os.environ["PHALP_REAL_SAMPLES"])] if "PHALP_REAL_SAMPLES" in os.environ else \
    [Path(__file__).parent / "data" / "phalp", SHARED]
FILES = sorted({p.name: p for folder in FOLDERS for p in sorted(folder.glob("*.pkl"))}.values())  # one per name
FOLDER = FOLDERS[0]
FPS = 30.0
MAX_MEDIAN_PX = 5.0

pytestmark = pytest.mark.skipif(not FILES, reason=f"no real PHALP results in {FOLDER}")


def _detections(path: Path):
    """(frame dict, person index) of every detection the tracker made (``tracked_time`` 0), by (track, time)."""
    found = {}
    for frame in pickles.load(path).values():
        for i, (tid, since) in enumerate(zip(frame["tid"], frame["tracked_time"])):
            if since == 0:
                found[(int(tid), int(frame["time"]))] = frame, i
    return found


def _stored_pixels(frame: dict, i: int) -> np.ndarray:
    """The file's ``2d_joints`` (45, 2) in original-image pixels: PHALP divides its 256-px render of the
    padded square image by 256, so x · max(W, H) less the padding is the pixel."""
    height, width = frame["size"][i]
    side = max(height, width)
    pad = np.array([(side - width) // 2, (side - height) // 2])
    return np.asarray(frame["2d_joints"][i], np.float64).reshape(-1, 2) * side - pad


def _errors(path: Path) -> np.ndarray:
    """Pixel distances, over every detection and BODY_25 joint, between the record's weak projection of its
    joints (the pipeline's camera.weak_perspective) and the tracker's stored ``2d_joints``."""
    detections = _detections(path)
    distances = []
    for record in phalp.read(path, fps=FPS):
        for k, time in enumerate(record.frame_ids):
            frame, i = detections[(record.track_id, int(time))]
            height, width = frame["size"][i]
            uv = camera.weak_perspective(record.joints[k:k + 1].astype(np.float64),
                                         record.cam[k:k + 1].astype(np.float64), width, height)[0]
            distances.append(np.linalg.norm(uv - _stored_pixels(frame, i)[:NUM_BODY_25], axis=1))
    return np.concatenate(distances) if distances else np.zeros(0)


def test_the_real_files_hold_phalps_normalised_scale():
    for path in FILES:
        for frame, i in _detections(path).values():
            assert np.ndim(frame["scale"][i]) == 0 and 0 < float(frame["scale"][i]) <= 1, path.name


@pytest.mark.parametrize("path", FILES, ids=[p.stem for p in FILES])
def test_every_detection_of_a_real_file_is_read(path):
    records = phalp.read(path, fps=FPS)
    assert sum(len(r) for r in records) == len(_detections(path)) > 0
    for record in records:
        # sx: the crop camera's scale times the crop's share of the width (0.34-0.52 here; ~2e-4 with
        # `scale` taken for pixels), and sy / sx = W / H.
        assert np.isfinite(record.cam).all() and (record.cam[:, 0] > 0.05).all()
        np.testing.assert_allclose(record.cam[:, 1] / record.cam[:, 0], [
            f["size"][i][1] / f["size"][i][0] for f, i in
            (_detections(path)[(record.track_id, int(t))] for t in record.frame_ids)], rtol=1e-5)


@pytest.mark.parametrize("path", FILES, ids=[p.stem for p in FILES])
def test_the_record_camera_projects_onto_the_trackers_own_2d_joints(path):
    errors = _errors(path)
    print(f"{path.name}: median {np.median(errors):.2f} px, 90th percentile {np.percentile(errors, 90):.2f} px "
          f"over {len(errors)} joints")
    assert np.median(errors) <= MAX_MEDIAN_PX


@pytest.mark.parametrize("path", FILES, ids=[p.stem for p in FILES])
def test_the_stored_2d_joints_are_phalps_pinhole_of_camera(path):
    """What the comparison rests on: ``2d_joints`` is ``3d_joints`` moved by ``camera`` through PHALP's
    pinhole (focal 5000 px on the padded square resized to 256 px), normalised as ``_stored_pixels`` says."""
    for frame, i in _detections(path).values():
        height, width = frame["size"][i]
        joints = np.asarray(frame["3d_joints"][i], np.float64)[None]
        uv = importers.phalp_pixels(joints, np.asarray(frame["camera"][i], np.float64)[None], width, height)[0]
        assert np.abs(uv - _stored_pixels(frame, i)).max() < 0.05  # pixels (float32 storage)


def _write_keypoints(folder: Path, stem: str, path: Path) -> int:
    """OpenPose ``--video`` files holding, for each detection, the tracker's own 2D joints (confidence 0.9):
    keypoints that agree with the fit as far as the tracker itself can tell. Returns the frame count."""
    folder.mkdir(parents=True)
    people: dict[int, list] = {}
    for (_, time), (frame, i) in _detections(path).items():
        flat = np.c_[_stored_pixels(frame, i)[:NUM_BODY_25], np.full(NUM_BODY_25, 0.9)].ravel()
        people.setdefault(time, []).append({"person_id": [-1], "pose_keypoints_2d": flat.round(3).tolist()})
    frames = len(pickles.load(path))
    for time in range(frames):
        (folder / f"{stem}_{time:012d}_keypoints.json").write_text(
            json.dumps({"version": 1.3, "people": people.get(time, [])}))
    return frames


def test_a_real_file_keeps_its_fitted_frames_through_extract_and_the_filter_rule(tmp_path):
    """The pipeline's extract stage and bad-frame rule on the longest real file (no video: the row the
    index would make from it is given, and keypoints come from the tracker's own 2D joints)."""
    path = max(FILES, key=lambda p: len(_detections(p)))
    raw, video = tmp_path / "raw", "real"
    fits = raw / "phalp" / video / "results" / f"demo_{video}.pkl"
    fits.parent.mkdir(parents=True)
    fits.write_bytes(path.read_bytes())
    frames = _write_keypoints(raw / "openpose" / video, video, path)
    (frame, i), *_ = _detections(path).values()
    height, width = frame["size"][i]
    row = {"id": video, "frames": frames, "width": width, "height": height, "fps": FPS, "fingerprint": "real",
           "keypoints": f"openpose/{video}", "fits": str(fits.relative_to(raw))}
    params = parameters()
    extract.extract_video(extract.Extracting(raw, "charades", {"fits_format": "phalp"}, params["extract"],
                                             tmp_path / "extract"), row)
    with extract_file.read(tmp_path / "extract", video, None) as f:
        status, projected = f["status"][:], f["projected"][:]
        keypoints, ppm = f["keypoints"][:], f["pixels_per_metre"][:]
    fitted = status == quality.OK
    assert fitted.sum() == len({t for _, t in _detections(path)})
    rule = quality.FilterParams.from_params(params["filter"])
    reason = quality.decide(status, quality.judge(projected, keypoints, ppm, rule), rule.min_length)
    kept = reason < 0
    print(f"{path.name}: {int(kept.sum())} of {int(fitted.sum())} fitted frames kept; "
          f"reasons {[quality.REASONS[r] for r in np.unique(reason[reason >= 0])]}")
    assert not (reason == quality.REASONS.index("deviation")).any()
    assert kept[fitted].all()
