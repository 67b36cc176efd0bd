import pickle
import warnings

import joblib
import numpy as np
import pytest

from prepare.core.errors import PrepareError
from prepare.formats import fits, record


def test_sample_vibe_file(charades_raw):
    tracks = fits.read_vibe(charades_raw / "vibe" / "S0000" / "vibe_output.pkl")
    assert sorted(t.track_id for t in tracks) == [0, 1]
    subject = record.subject([record.from_vibe(t, 30.0) for t in tracks])
    assert subject.track_id == 1 and len(subject.frame_ids) == 300
    assert subject.joints.shape == (300, 25, 3) and subject.cam.shape == (300, 4) and subject.pose.shape == (300, 72)


def test_subject_is_the_track_covering_most_frames(tmp_path):
    def track(n, start=0):
        return {"pose": np.zeros((n, 72)), "betas": np.zeros((n, 10)), "joints3d": np.zeros((n, 49, 3)),
                "orig_cam": np.ones((n, 4)), "frame_ids": np.arange(start, start + n)}
    joblib.dump({3: track(10), 7: track(40, 5), 9: track(40, 50)}, tmp_path / "v.pkl")
    tracks = fits.read_vibe(tmp_path / "v.pkl")
    assert record.subject([record.from_vibe(t, 30.0) for t in tracks]).track_id == 7  # ties go to the lower id


@pytest.mark.parametrize("change, problem", [
    (lambda t: t.pop("orig_cam"), "lacks orig_cam"),
    (lambda t: t.update(pose=np.zeros((5, 69))), "pose has shape"),
    (lambda t: t.update(joints3d=np.zeros((5, 10, 3))), "joints3d has shape"),
])
def test_vibe_shape_errors(tmp_path, change, problem):
    track = {"pose": np.zeros((5, 72)), "betas": np.zeros((5, 10)), "joints3d": np.zeros((5, 49, 3)),
             "orig_cam": np.ones((5, 4)), "frame_ids": np.arange(5)}
    change(track)
    joblib.dump({1: track}, tmp_path / "vibe_output.pkl")
    with pytest.raises(PrepareError, match=problem):
        fits.read_vibe(tmp_path / "vibe_output.pkl")


def test_sample_proxd_file(prox_raw):
    path = next((prox_raw / "PROXD").glob("*/results/*/000.pkl"))
    fit = fits.read_proxd(path)
    assert fit["body_pose"].shape == (63,) and fit["left_hand_pose"].shape == (12,) and fit["transl"][2] > 1


def test_proxd_beta_alias_and_missing_keys(tmp_path):
    data = {"global_orient": np.zeros((1, 3)), "body_pose": np.zeros((1, 63)), "transl": np.zeros((1, 3)),
            "beta": np.ones((1, 10))}
    with open(tmp_path / "000.pkl", "wb") as f:
        pickle.dump(data, f, protocol=2)
    assert fits.read_proxd(tmp_path / "000.pkl")["betas"].tolist() == [1.0] * 10
    del data["transl"]
    with open(tmp_path / "000.pkl", "wb") as f:
        pickle.dump(data, f, protocol=2)
    with pytest.raises(PrepareError, match="lacks transl"):
        fits.read_proxd(tmp_path / "000.pkl")


def _vibe_track(n=5):
    return {"pose": np.zeros((n, 72)), "betas": np.zeros((n, 10)), "joints3d": np.zeros((n, 49, 3)),
            "orig_cam": np.ones((n, 4)), "frame_ids": np.arange(n)}


@pytest.mark.parametrize("tracks, problem", [
    ({"a": _vibe_track()}, "track id 'a' is a str, expected an integer"),
    ({(1, 2): _vibe_track()}, r"track id '\(1, 2\)' is a tuple, expected an integer"),
    ({True: _vibe_track()}, "track id 'True' is a bool, expected an integer"),
    ({1: {**_vibe_track(), "pose": "x" * 72}}, "track 1: pose holds str"),
    ({1: {**_vibe_track(), "pose": np.full((5, 72), None)}}, "refused an array of Python objects"),
    ({1: {**_vibe_track(), "frame_ids": np.zeros((5, 1), int)}}, r"frame_ids has shape \(5, 1\)"),
    ({1: {**_vibe_track(), "frame_ids": np.arange(5) + 0.5}}, "expected \\(n,\\) whole numbers"),
])
def test_a_vibe_file_of_other_types_is_a_problem_of_that_file(tmp_path, tracks, problem):
    joblib.dump(tracks, tmp_path / "vibe_output.pkl")
    with pytest.raises(PrepareError, match=problem):
        fits.read_vibe(tmp_path / "vibe_output.pkl")


def test_vibe_values_past_float32_are_read_as_infinite_without_a_warning(tmp_path):
    huge = _vibe_track()
    huge["pose"][2, 5] = -1e300  # float64, as VIBE writes them
    joblib.dump({1: huge}, tmp_path / "vibe_output.pkl")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        track, = fits.read_vibe(tmp_path / "vibe_output.pkl")
    assert track.pose[2, 5] == -np.inf and np.isfinite(np.delete(track.pose, 2, axis=0)).all()


def test_vibe_frame_ids_stored_as_whole_floats_are_read(tmp_path):
    joblib.dump({np.int64(2): {**_vibe_track(), "frame_ids": np.arange(5.0)}}, tmp_path / "vibe_output.pkl")
    track, = fits.read_vibe(tmp_path / "vibe_output.pkl")
    assert track.track_id == 2 and track.frame_ids.tolist() == [0, 1, 2, 3, 4]
