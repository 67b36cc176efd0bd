import json
import numpy as np
import pytest

from prepare.core.errors import PrepareError
from prepare.formats import prox

from conftest import DATA


@pytest.mark.parametrize("stem, number, time", [
    ("s001_frame_00001__00.00.00.029", 1, 0.029), ("s001_frame_00228__00.00.07.577", 228, 7.577),
    ("s001_frame_02920__00.01.37.300", 2920, 97.3),
])
def test_frame_names(stem, number, time):
    frame = prox.parse_frame_name(stem)
    assert (frame.number, frame.sensor) == (number, 1) and frame.time == pytest.approx(time)
    assert prox.format_frame_name(number, time) == stem


def test_frames_sort_by_number_not_string(tmp_path):
    for n in (2, 10, 1):
        (tmp_path / f"{prox.format_frame_name(n, n / 30)}.jpg").touch()
    assert [f.number for f in prox.list_frames(tmp_path)] == [1, 2, 10]


def test_recording_names():
    assert prox.parse_recording_name("N3OpenArea_00157_01") == ("N3OpenArea", "00157", "01")
    with pytest.raises(PrepareError):
        prox.parse_recording_name("N3OpenArea")


def test_real_calibration_and_cam2world():
    calibration = prox.read_calibration(DATA / "SLPfork_calibration_Color.json")
    assert calibration.camera_matrix.tolist() == [[902.6, 0, 278.4], [0, 877.4, 525.1], [0, 0, 1]]
    assert calibration.dist.shape == (5,) and calibration.focal == pytest.approx(890.0)
    assert np.array_equal(prox.read_cam2world(DATA / "SLPfork_cam2world_uncover.json"), np.eye(4))
    infrared = prox.read_calibration(DATA / "SLPfork_calibration_IR.json")
    assert infrared.camera_matrix.shape == (3, 3) and infrared.focal > 0


def test_calibration_round_trip(tmp_path):
    calibration = prox.Calibration(np.array([[212.1, 0, 190.3], [0, 212.0, 107.4], [0, 0, 1]]),
                                   np.array([0.03, -0.01, 0.0005, -0.0003, 0]))
    prox.write_calibration(tmp_path / "Color.json", calibration)
    back = prox.read_calibration(tmp_path / "Color.json")
    assert np.allclose(back.camera_matrix, calibration.camera_matrix) and np.allclose(back.dist, calibration.dist)


def test_read_actions(tmp_path):
    path = tmp_path / "actions.csv"
    path.write_text("recording,label,start,end\nN3Office_00150_01,a01,0.0,4.2\nMPH11_00151_01,a07,1.5,3\n"
                    "N3Office_00150_01,a02,4.2,10.33333\n")
    actions = prox.read_actions(path)
    assert sorted(actions) == ["MPH11_00151_01", "N3Office_00150_01"]
    assert [(a.label, a.start, a.end) for a in actions["N3Office_00150_01"]] == [("a01", 0.0, 4.2), ("a02", 4.2, 10.33333)]
    assert [(a.label, a.start, a.end) for a in actions["MPH11_00151_01"]] == [("a07", 1.5, 3.0)]
    path.write_text("recording,label,start,end\nN3Office_00150_01,a01,zero,4.2\n")
    with pytest.raises(PrepareError, match="actions.csv: line 2: expected recording,label,start,end"):
        prox.read_actions(path)


def test_bad_files(tmp_path):
    (tmp_path / "c.json").write_text('{"f": [1, 2]}')
    with pytest.raises(PrepareError, match="c.json: calibration lacks"):
        prox.read_calibration(tmp_path / "c.json")
    (tmp_path / "w.json").write_text("[[1, 0], [0, 1]]")
    with pytest.raises(PrepareError, match="expected a 4x4 matrix"):
        prox.read_cam2world(tmp_path / "w.json")


@pytest.mark.parametrize("f", [[float("nan"), 877.4], [902.6, float("inf")], [0.0, 877.4]])
def test_a_calibration_with_values_that_are_not_finite_is_refused(tmp_path, f):
    data = json.loads((DATA / "SLPfork_calibration_Color.json").read_text())
    data["f"] = f
    (tmp_path / "Color.json").write_text(json.dumps(data))  # Python's json writes NaN and Infinity
    with pytest.raises(PrepareError, match="not finite, or a focal length <= 0"):
        prox.read_calibration(tmp_path / "Color.json")


def test_prox_without_its_body_model_stops_before_any_video_naming_the_fix(prox_raw, tmp_path, monkeypatch):
    """Every PROXD fit needs the SMPL-X model: without it the run is one line naming the file, --body-models
    and PREPARE_BODY_MODELS, before any video is extracted, and nothing is recorded as a rejection."""
    import shutil
    from click.testing import CliRunner
    from prepare import cli

    raw = tmp_path / "raw"
    shutil.copytree(prox_raw, raw, symlinks=True)
    shutil.rmtree(raw / "body_models")
    monkeypatch.delenv("PREPARE_BODY_MODELS", raising=False)
    work = tmp_path / "work"
    result = CliRunner().invoke(cli.main, ["run", "--dataset", "prox", "--raw", str(raw), "--work", str(work)],
                                catch_exceptions=False)
    assert result.exit_code == 1, result.output
    error = [line for line in result.output.splitlines() if line.startswith("Error")]
    assert len(error) == 1 and "SMPLX_NEUTRAL.npz" in error[0], result.output
    assert "--body-models" in error[0] and "PREPARE_BODY_MODELS" in error[0]
    assert not (work / "extract" / "_manifest.json").exists()
