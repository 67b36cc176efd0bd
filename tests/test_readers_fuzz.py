"""Every reader, fed malformed input: it returns data or raises the project's one error, nothing else.

Inputs are drawn by hypothesis around real files (mutated bytes of real samples, text built from the
formats' own pieces) so that the parsers get past their first check and into their corners.
"""

from __future__ import annotations

import io
import os
import pickle
from pathlib import Path

import joblib
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings, strategies as st

from prepare.core.errors import PrepareError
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


class _Touch:
    def __reduce__(self):
        return os.system, ("touch ran",)


RUNS = pickle.dumps(_Touch(), protocol=2)  # a pickle that leaves "ran" where it runs, if anything runs it
ALLOCATES = b"\x80\x02c__builtin__\nbytearray\nJ\x00\x00\x00\x04\x85R."  # bytearray(64 MiB), from 29 bytes
HEADER = {"subclass": np.ndarray, "shape": (1,), "order": "C", "dtype": np.dtype(object), "allow_mmap": False}
CALLABLES = st.sampled_from([
    ("joblib.numpy_pickle", "NumpyArrayWrapper"), ("numpy", "ndarray"), ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "scalar"), ("numpy.core.numeric", "_frombuffer"), ("numpy", "dtype"),
    ("builtins", "bytearray"), ("__builtin__", "bytearray"), ("_codecs", "encode"), ("builtins", "dict"),
    ("collections", "defaultdict"), ("builtins", "complex"), ("os", "system"), ("builtins", "eval")])
VALUES = st.recursive(
    st.one_of(st.none(), st.sampled_from([0, 1, 3, -1, 1 << 26, 1 << 29, 1 << 40, -(1 << 62)]), st.booleans(),
              st.sampled_from(["b", "f8", "O", "latin1", "hex", "base64", "zlib", "C", "shape", "dtype", "subclass",
                               "touch ran"]), st.binary(max_size=12),
              st.sampled_from([np.dtype(object), np.dtype("f8"), np.dtype("i4"), np.ndarray]), st.just(HEADER)),
    lambda inner: st.one_of(st.lists(inner, max_size=4).map(tuple), st.dictionaries(st.sampled_from(
        ["shape", "dtype", "order", "subclass", "allow_mmap", "numpy_array_alignment_bytes", "x"]), inner,
        max_size=6)), max_leaves=10)
WRAPPER = ("joblib.numpy_pickle", "NumpyArrayWrapper")


@FUZZ
@example(callable_=("numpy", "ndarray"), args=(1 << 26,), state=None, how=pickle.REDUCE, payload=b"", tail=b"")
@example(callable_=WRAPPER, args=(), state=(None, HEADER), how=pickle.NEWOBJ, payload=ALLOCATES, tail=b"")  # slot state
@example(callable_=WRAPPER, args=(), state=({}, HEADER), how=pickle.NEWOBJ, payload=ALLOCATES, tail=b"")
@example(callable_=WRAPPER, args=(), state=HEADER, how=pickle.NEWOBJ, payload=ALLOCATES, tail=b"")  # an object dtype
@example(callable_=WRAPPER, args=(np.ndarray, (1,), "C", np.dtype(object)), state={}, how=pickle.REDUCE,
         payload=ALLOCATES, tail=b"")  # the header from the constructor's arguments
@example(callable_=WRAPPER, args=(), state=(None, HEADER), how=pickle.NEWOBJ, payload=RUNS, tail=b"")
@given(callable_=CALLABLES, args=st.lists(VALUES, max_size=4).map(tuple), state=st.none() | VALUES,
       how=st.sampled_from([pickle.REDUCE, pickle.NEWOBJ]), payload=st.sampled_from([b"", RUNS, ALLOCATES]) | st.binary(max_size=8),
       tail=st.binary(max_size=16))
def test_calls_and_states_the_unpickler_is_asked_to_make(tmp_path, monkeypatch, callable_, args, state, how, payload,
                                                         tail):
    """A named callable, called (REDUCE or NEWOBJ) with drawn arguments and built with a drawn state (then a
    payload, which joblib reads as the array's data: an object array's is read by an unpickler of joblib's
    own, which counts no memory): the load returns plain data or one line naming the file, never runs a
    command, never makes more than its limit."""
    import tracemalloc
    monkeypatch.chdir(tmp_path)  # where "touch ran" would leave its mark
    body = pickle.dumps(args, protocol=2)[2:-1] + how  # the arguments without their PROTO and STOP, then the call
    if state is not None:
        body += pickle.dumps(state, protocol=2)[2:-1] + pickle.BUILD + payload
    path = tmp_path / "vibe_output.pkl"
    path.write_bytes(b"\x80\x02c%s\n%s\n" % tuple(p.encode() for p in callable_) + body + pickle.STOP + tail)
    tracemalloc.start()
    try:
        _reads(path, path.read_bytes(), lambda p: pickles.load(p, max_bytes=1 << 20))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 8 << 20
    assert not (tmp_path / "ran").exists()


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
