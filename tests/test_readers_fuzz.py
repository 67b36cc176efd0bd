"""Every reader, fed malformed input: it returns data or raises the project's one error, nothing else.

Inputs are drawn by hypothesis around real files (mutated bytes of real samples, text built from the
formats' own pieces) so that the parsers get past their first check and into their corners.
"""

from __future__ import annotations

import io
import pickle
from pathlib import Path

import joblib
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from prepare.errors import PrepareError
from prepare.formats import charades, fits, openpose, pickles, prox

DATA = Path(__file__).parent / "data"
FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def _mutations(seed: bytes):
    """Seed bytes with a few bytes flipped, cut short, or with bytes inserted."""
    flips = st.lists(st.tuples(st.integers(0, max(0, len(seed) - 1)), st.integers(0, 255)), max_size=6)
    return st.one_of(
        st.builds(lambda f: bytes(_flip(seed, f)), flips),
        st.integers(0, len(seed)).map(lambda n: seed[:n]),
        st.tuples(st.integers(0, len(seed)), st.binary(max_size=16)).map(lambda t: seed[:t[0]] + t[1] + seed[t[0]:]),
        st.binary(max_size=200))


def _flip(seed: bytes, flips) -> bytearray:
    data = bytearray(seed)
    for at, value in flips:
        if data:
            data[at % len(data)] = value
    return data


def _reads(path: Path, data: bytes, *readers) -> None:
    """Write ``data`` to ``path``; each reader returns data or raises one line naming the file."""
    path.write_bytes(data)
    for read in readers:
        try:
            read(path)
        except PrepareError as error:
            assert "\n" not in str(error) and str(path) in str(error)


OPENPOSE = (DATA / "openpose_body25_v1.2_spin_im1010_keypoints.json").read_bytes()  # a real file, face and hands


@FUZZ
@given(data=_mutations(OPENPOSE))
def test_openpose_files(tmp_path, data):
    _reads(tmp_path / "v_000000000000_keypoints.json", data, openpose.read_file)
    kp = openpose.read_video(tmp_path, 1)  # a whole folder never fails: the frame is dropped with its reason
    assert kp.present[0] == (0 not in kp.problems)


def _vibe_bytes() -> bytes:
    n = 3
    track = {"pose": np.zeros((n, 72)), "betas": np.zeros((n, 10)), "joints3d": np.zeros((n, 49, 3)),
             "orig_cam": np.ones((n, 4)), "frame_ids": np.arange(n)}
    buffer = io.BytesIO()
    joblib.dump({1: track}, buffer)
    return buffer.getvalue()


@FUZZ
@given(data=_mutations(_vibe_bytes()))
def test_vibe_fits(tmp_path, data):
    _reads(tmp_path / "vibe_output.pkl", data, fits.read_vibe)


def _proxd_bytes() -> bytes:
    fit = {"global_orient": np.zeros((1, 3), np.float32), "body_pose": np.zeros((1, 63), np.float32),
           "transl": np.zeros((1, 3), np.float32), "betas": np.zeros((1, 10), np.float32)}
    return pickle.dumps(fit, protocol=2)


@FUZZ
@given(data=_mutations(_proxd_bytes()))
def test_proxd_fits_and_any_pickle(tmp_path, data):
    _reads(tmp_path / "000.pkl", data, fits.read_proxd, pickles.load)


ROW = (DATA / "Charades_v1_train.HEAD11LINES.csv").read_text(encoding="utf-8").splitlines()[1]  # a real row
PIECES = st.sampled_from([",", ";", "\"", "\n", "\r\n", " ", "c001", "-1.5", "abc", "1e309", "nan", "", "\ufeff",
                          "c153 0.65 3.16", "Yes", "S0001"])


@FUZZ
@given(extra=st.lists(PIECES, max_size=12), cut=st.integers(0, len(ROW)))
def test_charades_annotations(tmp_path, extra, cut):
    path = tmp_path / "Charades_v1_train.csv"
    header = ",".join(charades.COLUMNS)
    path.write_text(f"{header}\n{ROW}\n{ROW[:cut]}{''.join(extra)}\n", encoding="utf-8")
    try:
        videos = charades.read_annotations(path)
    except PrepareError as error:
        assert "\n" not in str(error)
        return
    assert videos[0].id == ROW.split(",")[0] and videos[0].problem is None  # a bad row never spoils a good one


@FUZZ
@given(text=st.text(alphabet=st.sampled_from(list("c0123 abAB\n\r\t;,\ufeff")), max_size=80))
def test_class_files(tmp_path, text):
    _reads(tmp_path / "Charades_v1_classes.txt", text.encode(), charades.read_code_file)


@FUZZ
@given(text=st.text(alphabet=st.sampled_from(list("N3Office_0150,a01.5-e\n\"")), max_size=120))
def test_prox_actions(tmp_path, text):
    _reads(tmp_path / "actions.csv", ("recording,label,start,end\n" + text).encode(), prox.read_actions)


@pytest.mark.parametrize("reader, sample", [(prox.read_calibration, "SLPfork_calibration_Color.json"),
                                            (prox.read_cam2world, "SLPfork_cam2world_uncover.json")])
def test_prox_json_files(tmp_path, reader, sample):
    seed, name = (DATA / sample).read_bytes(), sample

    @FUZZ
    @given(data=_mutations(seed))
    def check(data):
        _reads(tmp_path / name, data, reader)

    check()
