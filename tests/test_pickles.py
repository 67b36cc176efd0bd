import errno
import os
import pickle

import joblib
import numpy as np
import pytest

from prepare.core.errors import PrepareError
from prepare.formats import pickles


class RunsACommand:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_refuses_a_pickle_that_would_run_a_command(tmp_path):
    marker = tmp_path / "ran"
    path = tmp_path / "vibe_output.pkl"
    joblib.dump({1: {"pose": np.zeros((2, 72)), "evil": RunsACommand(marker)}}, path)
    with pytest.raises(PrepareError) as info:
        pickles.load(path)
    assert str(path) in str(info.value) and "system" in str(info.value)
    assert not marker.exists()


def test_refuses_arbitrary_classes_by_name(tmp_path):
    path = tmp_path / "fit.pkl"
    with open(path, "wb") as f:
        pickle.dump({"when": __import__("datetime").date(2020, 1, 1)}, f)
    with pytest.raises(PrepareError, match="refused to load datetime.date"):
        pickles.load(path)


def test_a_class_name_with_a_line_break_is_refused_in_one_line(tmp_path):
    def text(value: str) -> bytes:  # SHORT_BINUNICODE
        return b"\x8c" + bytes([len(value.encode())]) + value.encode()

    path = tmp_path / "fit.pkl"
    path.write_bytes(b"\x80\x04" + text("\noblib.numpy_pickle") + text("NumpyArrayWrapper") + b"\x93.")  # STACK_GLOBAL
    with pytest.raises(PrepareError) as info:
        pickles.load(path)
    assert "\n" not in str(info.value) and "refused to load '\\noblib.numpy_pickle.NumpyArrayWrapper'" in str(info.value)


@pytest.mark.parametrize("compress", [0, 3])
def test_loads_joblib_arrays_scalars_and_containers(tmp_path, compress):
    data = {0: {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "s": np.float64(2.5), "l": [1, (2, "x")],
                "n": None}}
    joblib.dump(data, tmp_path / "x.pkl", compress=compress)
    back = pickles.load(tmp_path / "x.pkl")
    assert np.array_equal(back[0]["a"], data[0]["a"]) and back[0]["a"].dtype == np.float32
    assert back[0]["s"] == 2.5 and back[0]["l"] == [1, (2, "x")] and back[0]["n"] is None


def test_loads_protocol_2_pickles(tmp_path):
    with open(tmp_path / "000.pkl", "wb") as f:
        pickle.dump({"betas": np.ones((1, 10), np.float32), "dtype": np.dtype("f4")}, f, protocol=2)
    back = pickles.load(tmp_path / "000.pkl")
    assert back["betas"].shape == (1, 10) and back["dtype"] == np.float32


def test_garbage_and_missing_files(tmp_path):
    (tmp_path / "junk.pkl").write_bytes(b"\x80\x04junk")
    with pytest.raises(PrepareError, match="junk.pkl: not a readable pickle"):
        pickles.load(tmp_path / "junk.pkl")
    with pytest.raises(PrepareError, match="file not found"):
        pickles.load(tmp_path / "none.pkl")


@pytest.mark.parametrize("compress", [0, 3])
def test_refuses_an_array_of_python_objects_before_joblib_reads_it(tmp_path, compress):
    """Some joblib versions read such an array with a plain pickle.load: refused in our unpickler itself."""
    path = tmp_path / "vibe_output.pkl"
    joblib.dump({1: {"pose": np.array([1, "a", None], dtype=object)}}, path, compress=compress)
    with pytest.raises(PrepareError, match="vibe_output.pkl: refused an array of Python objects"):
        pickles.load(path)


def test_a_file_that_expands_past_the_limit_is_refused(tmp_path):
    path = tmp_path / "bomb.pkl"
    joblib.dump({1: {"verts": np.zeros((1000, 6890, 3), np.float32)}}, path, compress=9)  # 83 MB in ~80 kB
    assert path.stat().st_size < 1 << 20
    with pytest.raises(PrepareError, match="bomb.pkl: an array of 79 MB, more than the limit"):
        pickles.load(path, max_bytes=16 << 20)  # refused from its header, before anything is allocated
    many = tmp_path / "many.pkl"
    joblib.dump({1: [np.zeros(1 << 18, np.float32) for _ in range(20)]}, many, compress=9)  # 20 arrays of 1 MB
    with pytest.raises(PrepareError, match="many.pkl: holds more than 16 MB of data"):
        pickles.load(many, max_bytes=16 << 20)
    assert pickles.load(path, max_bytes=100 << 20)[1]["verts"].shape == (1000, 6890, 3)


def test_only_regular_files_are_read(tmp_path):
    fifo = tmp_path / "000.pkl"
    os.mkfifo(fifo)  # opening a FIFO for reading would wait for a writer forever
    with pytest.raises(PrepareError, match="000.pkl: not a regular file"):
        pickles.load(fifo)
    with pytest.raises(PrepareError, match="not a regular file"):
        pickles.load(tmp_path)
    joblib.dump({1: {}}, tmp_path / "elsewhere.pkl")
    (tmp_path / "vibe_output.pkl").symlink_to(tmp_path / "elsewhere.pkl")  # a link could point out of RAW
    with pytest.raises(PrepareError, match="vibe_output.pkl: is a symbolic link"):
        pickles.load(tmp_path / "vibe_output.pkl")


def test_an_io_error_is_raised_and_a_bad_gzip_is_the_files_fault(tmp_path, monkeypatch):
    path = tmp_path / "vibe_output.pkl"
    joblib.dump({1: {"pose": np.zeros((2, 72))}}, path, compress=("gzip", 3))
    data = bytearray(path.read_bytes())
    path.write_bytes(bytes(data[:10]) + b"\0" * 16)  # a gzip header, then garbage
    with pytest.raises(PrepareError, match="not a readable pickle"):
        pickles.load(path)

    def failing(*args):
        raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr(pickles, "_regular_file", failing)
    with pytest.raises(OSError, match="Input/output error") as info:
        pickles.load(path)
    assert not isinstance(info.value, PrepareError)


def _wrapper_with_state(state, payload: bytes) -> bytes:
    """A pickle of joblib's array wrapper built with ``state``, followed in the stream by ``payload`` (where
    joblib reads the array's data), as a crafted fit file would be: PROTO 2, GLOBAL, EMPTY_TUPLE, NEWOBJ,
    the state, BUILD, the payload, STOP."""
    state_ops = pickle.dumps(state, protocol=2)[2:-1]  # without its PROTO and STOP
    return (b"\x80\x02cjoblib.numpy_pickle\nNumpyArrayWrapper\n)\x81" + state_ops + pickle.BUILD + payload
            + pickle.STOP)


@pytest.mark.parametrize("form", ["slots", "dict and slots", "not a dict"])
def test_an_array_wrapper_whose_state_is_not_a_plain_header_is_refused(tmp_path, form):
    """The wrapper's state must be its plain header: given through pickle's slot-state path it would set an
    object dtype unchecked, and joblib would then read the array with an unrestricted pickle.load."""
    marker = tmp_path / "ran"
    header = {"subclass": np.ndarray, "shape": (1,), "order": "C", "dtype": np.dtype(object), "allow_mmap": False,
              "numpy_array_alignment_bytes": None}
    state = {"slots": (None, header), "dict and slots": ({"shape": (1,)}, header), "not a dict": [header]}[form]
    path = tmp_path / "vibe_output.pkl"
    path.write_bytes(_wrapper_with_state(state, pickle.dumps(RunsACommand(marker), protocol=2)))
    with pytest.raises(PrepareError, match="array header") as info:
        pickles.load(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)
    assert not marker.exists()


@pytest.mark.parametrize("dtype", ["float64", "object"])
def test_an_array_wrapper_made_by_a_call_is_refused(tmp_path, dtype):
    """A wrapper whose header comes from its constructor (REDUCE with arguments), then an empty state, would
    pass a check of the state alone: an 8 TiB array, or an array of objects that joblib reads without limits."""
    header = (np.ndarray, (1 << 40,) if dtype == "float64" else (1,), "C", np.dtype(dtype))
    call = (b"\x80\x02" + _global("joblib.numpy_pickle", "NumpyArrayWrapper")
            + pickle.dumps(header, protocol=2)[2:-1] + pickle.REDUCE + b"}" + pickle.BUILD + pickle.STOP)
    path = tmp_path / "vibe_output.pkl"
    path.write_bytes(call)
    with pytest.raises(PrepareError, match="array header made by a call"):
        pickles.load(path)


def _global(module: str, name: str) -> bytes:
    return f"c{module}\n{name}\n".encode()


def _int(n: int) -> bytes:
    return b"\x8a" + bytes([len(n.to_bytes(8, "little", signed=True))]) + n.to_bytes(8, "little", signed=True)  # LONG1


def _text(value: str) -> bytes:  # BINUNICODE
    return b"X" + len(value.encode()).to_bytes(4, "little") + value.encode()


HALF_GB = 1 << 29
MADE = {  # 17-60 byte files whose calls would allocate hundreds of MB from a number
    "bytearray of a number": _global("builtins", "bytearray") + _int(HALF_GB) + b"\x85R.",
    "ndarray by shape": _global("numpy", "ndarray") + _int(HALF_GB) + b"\x85\x85R.",
    "ndarray by shape, newobj": _global("numpy", "ndarray") + _int(HALF_GB) + b"\x85\x85\x81.",
    "reconstruct by shape": (_global("numpy.core.multiarray", "_reconstruct") + _global("numpy", "ndarray")
                             + _int(HALF_GB) + b"\x85" + _text("b") + b"\x87R."),
    "nested codecs": (_global("_codecs", "encode") + b"q\x00" + b"h\x00" * 29 + _text("ab") + _text("latin1")
                      + b"\x86R" + (b"\x8c\x03hex\x86R") * 29 + b"."),  # 2 bytes doubled 29 times: 1 GB
}


@pytest.mark.parametrize("case", list(MADE))
def test_memory_made_from_a_number_counts_against_the_limit(tmp_path, case):
    """The limit caps what the file's calls allocate, not only the bytes read: a few bytes cannot ask for 512 MB."""
    path = tmp_path / "vibe_output.pkl"
    path.write_bytes(b"\x80\x02" + MADE[case])
    assert path.stat().st_size < 400
    with pytest.raises(PrepareError) as info:
        pickles.load(path, max_bytes=1 << 20)
    assert str(path) in str(info.value) and ("limit" in str(info.value) or "refused" in str(info.value)
                                             or "number" in str(info.value))


def test_what_pickles_write_for_bytes_and_bytearrays_still_loads(tmp_path):
    data = {"b": b"\x00\xffab", "a": bytearray(b"xy"), "s": np.float32(1.5), "z": np.zeros((3, 2), np.float16)}
    for protocol in (2, 4, 5):
        path = tmp_path / f"p{protocol}.pkl"
        path.write_bytes(pickle.dumps(data, protocol=protocol))
        back = pickles.load(path, max_bytes=1 << 20)
        assert back["b"] == data["b"] and back["a"] == data["a"] and back["s"] == 1.5
        assert back["z"].shape == (3, 2) and back["z"].dtype == np.float16
    path.write_bytes(pickle.dumps(np.zeros(1 << 18, np.float32), protocol=2))  # 1 MB of array
    with pytest.raises(PrepareError, match="limit"):
        pickles.load(path, max_bytes=1 << 19)
