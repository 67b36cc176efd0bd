import errno
import os
import pickle
import subprocess
import sys
from pathlib import Path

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


class _Made:
    """Pickles as ``func(*args)``, then given ``state`` (if any): a call and a state as numpy's own pickles hold
    them, with the arguments and state the test chooses."""

    def __init__(self, func, args, state=None):
        self.reduced = (func, args) if state is None else (func, args, state)

    def __reduce__(self):
        return self.reduced


def _dtype(code, state, align=False, copy=True):  # numpy.dtype(code, align, copy), then its state
    return _Made(np.dtype, (code, align, copy), state)


def _array(shape, dtype, data):  # _reconstruct(ndarray, (0,), b"b"), then its state, as numpy writes an array
    return _Made(pickles._reconstruct, (np.ndarray, (0,), b"b"), (1, shape, dtype, False, data))


FLOAT = (3, "<", None, None, None, -1, -1, 0)  # what numpy writes for float32: version, order, ..., flags
OBJECT = (3, "|", None, None, None, -1, -1, 63)


def _state_with_itself() -> bytes:
    """A void dtype whose one field is the dtype itself (the memo lets the state name it): numpy then recurses
    without end."""
    return (b"\x80\x02cnumpy\ndtype\nX\x02\x00\x00\x00V8\x89\x88\x87Rq\x00(K\x03X\x01\x00\x00\x00|NX\x01\x00\x00\x00x"
            b"\x85}X\x01\x00\x00\x00xh\x00K\x00\x86sK\x08K\x01K\x10tb.")


def _void_used_then_given_objects() -> bytes:
    """A void dtype that an array of 'A' bytes is made with, then given a field of Python objects: the array's
    bytes are then read as pointers."""
    void = b"cnumpy\ndtype\nX\x02\x00\x00\x00V8\x89\x88\x87Rq\x000"
    array = (b"cnumpy._core.multiarray\n_reconstruct\ncnumpy\nndarray\nK\x00\x85C\x01b\x87R"
             b"(K\x01K\x01\x85h\x00\x89C\x08AAAAAAAAtbq\x010")
    objects = (b"cnumpy\ndtype\nX\x02\x00\x00\x00O8\x89\x88\x87R(K\x03X\x01\x00\x00\x00|NNNJ\xff\xff\xff\xffJ\xff\xff"
               b"\xff\xffK?tbq\x020")
    fields = b"h\x00(K\x03X\x01\x00\x00\x00|NX\x01\x00\x00\x00a\x85}X\x01\x00\x00\x00ah\x02K\x00\x86sK\x08K\x01K\x1btb0"
    return b"\x80\x02" + void + array + objects + fields + b"h\x01."


# Calls and states numpy never writes, which its dtype and array __setstate__ take unchecked: until the reader
# refused them, each crashed the interpreter (segmentation fault), left an error numpy could not raise, raised
# another error than the reader's one line, or loaded.
NUMPY_NEVER_WRITES = {
    "a float dtype flagged as holding Python objects": (_array((3,), _dtype("f4", FLOAT[:7] + (1,)), b"\0" * 12),
                                                        "flags are not its type's"),  # the fuzzer's find
    "a float dtype flagged as objects in a list": (_array((2,), _dtype("f8", FLOAT[:7] + (0xB1,)), b"\0" * 16),
                                                   "flags are not its type's"),
    "an object dtype flagged as plain bytes": (_array((2,), _dtype("O8", OBJECT[:7] + (0,)), b"A" * 16),
                                               "flags are not its type's"),
    "an object dtype whose memory is not zeroed": (_array((2,), _dtype("O8", OBJECT[:7] + (39,)), [1, 2]),
                                                   "flags are not its type's"),
    "an object array whose list is shorter than its shape": (_array((100000,), _dtype("O8", OBJECT), []),
                                                             "list does not fill its shape"),
    "an object array of 2**40 items": (_array((1 << 40,), _dtype("O8", OBJECT), []), "list does not fill its shape"),
    "a field past the end of its dtype": (
        _array((1,), _dtype("V1", (3, "|", None, ("x",), {"x": (np.dtype("f8"), 1 << 40)}, 1, 1, 16)), b"\0"),
        "a malformed dtype state"),
    "a field that is not a dtype": (
        _array((1,), _dtype("V8", (3, "|", None, ("x",), {"x": ("f8", 0)}, 8, 1, 16)), b"\0" * 8), "not a dtype"),
    "a field name without its field": (
        _array((1,), _dtype("V8", (3, "|", None, ("x",), {}, 8, 1, 16)), b"\0" * 8), "not a dtype"),
    "a dtype that is its own field": (_state_with_itself(), "before its own state is set"),
    "a void dtype given Python objects after an array was made with it": (_void_used_then_given_objects(),
                                                                          "holding Python objects"),
    "a subarray larger than its dtype": (  # its items are read far past the array's 16 bytes
        _array((2,), _dtype("V8", (3, "|", (np.dtype("f8"), (1 << 26,)), None, None, 8, 8, 0)), b"\0" * 16),
        "V536870912 dtype given to a |V8 one"),
    "a dtype's align given as a tuple": (_Made(np.dtype, ("f4", ((),), True)), "align and copy"),
    "a scalar of no size, made without its bytes": (
        _Made(pickles.scalar, (_dtype("V0", (3, "|", None, None, None, 0, 1, 0)),)), "scalar made from other than"),
}

LOAD_AND_USE = r"""
import gc, os, sys
import numpy as np
from prepare.core.errors import PrepareError
from prepare.formats import pickles

def unraisable(info):  # numpy meets an error it cannot raise (freeing an array whose dtype says it holds objects)
    print(f"unraisable {info.exc_type.__name__}: {info.exc_value}", flush=True)
    os._exit(3)

def use(value):  # what a reader may do with what it loads
    if isinstance(value, dict):
        value = list(value.values())
    if isinstance(value, (list, tuple)):
        for item in value:
            use(item)
    elif isinstance(value, np.dtype):
        repr(value), np.zeros(2, value).tolist()
    elif isinstance(value, (np.ndarray, np.generic)):
        repr(value), np.array(value).tolist()

sys.unraisablehook = unraisable
try:
    use(pickles.load(sys.argv[1]))
except PrepareError as error:
    print(error)
gc.collect()
"""


@pytest.mark.parametrize("case", list(NUMPY_NEVER_WRITES))
def test_a_numpy_call_or_state_numpy_never_writes_is_refused(tmp_path, case):
    """Refused in one line naming the file, before numpy is handed it; loaded in a process of its own, so that
    a crash fails this test rather than ending the run."""
    made, problem = NUMPY_NEVER_WRITES[case]
    path = tmp_path / "000.pkl"
    path.write_bytes(made if isinstance(made, bytes) else pickle.dumps(made, protocol=2))
    here = str(Path(pickles.__file__).parents[2])  # the process loads this checkout's reader, as the test does
    done = subprocess.run([sys.executable, "-X", "faulthandler", "-c", LOAD_AND_USE, str(path)], capture_output=True,
                          text=True, timeout=300, cwd=tmp_path, env={**os.environ, "PYTHONPATH": here})
    assert done.returncode == 0, f"exit {done.returncode}: {done.stdout}{done.stderr[-3000:]}"
    assert done.stdout.count("\n") == 1 and done.stdout.startswith(f"{path}: ") and problem in done.stdout, done.stdout


NUMPY_WRITES = {  # the dtypes numpy pickles, every kind and form a fit file could hold
    "float32": "f4", "float16": "f2", "big-endian float": ">f8", "complex": "c16", "int8": "i1", "uint64": "u8",
    "bool": "?", "bytes": "S5", "unicode": "U3", "big-endian unicode": ">U2", "void": "V4", "datetime": "M8[ns]",
    "big-endian datetime": ">M8[D]", "timedelta": "m8[10us]", "generic datetime": "M8",
    "struct with a subarray": [("x", "<f4", (2,)), ("y", "i1")],
    "nested struct": [("a", [("b", "f8"), ("c", ">i2", (2, 2))])],
    "aligned struct": np.dtype([("x", "f4"), ("y", "i8")], align=True),
    "struct with gaps": {"names": ["a", "b"], "formats": ["f4", "u1"], "offsets": [0, 12], "itemsize": 16},
    "struct with titles": {"names": ["a"], "formats": ["f4"], "titles": ["T"], "offsets": [0], "itemsize": 8},
    "metadata": np.dtype("f4", metadata={"k": 1}), "subarray": np.dtype(("f4", (2, 3))), "object": "O",
}


@pytest.mark.parametrize("protocol", [2, 5])
@pytest.mark.parametrize("kind", list(NUMPY_WRITES))
def test_every_dtype_numpy_writes_loads_as_pickle_loads_it(tmp_path, kind, protocol):
    """Each loads as pickle itself loads it (the dtype's state is the one numpy writes, rebuilt and compared)."""
    dtype = np.dtype(NUMPY_WRITES[kind])
    array = np.zeros(3, dtype) if dtype.names or dtype.subdtype or dtype.kind == "V" else np.arange(1, 4).astype(dtype)
    data = {"dtype": dtype, "array": array, "fortran": np.asfortranarray(np.zeros((2, 3), dtype)),
            "scalar": None if dtype.hasobject or dtype.subdtype else array[0]}
    path = tmp_path / "000.pkl"
    path.write_bytes(pickle.dumps(data, protocol=protocol))
    back, want = pickles.load(path), pickle.loads(path.read_bytes())
    for key in data:
        got, expected = back[key], want[key]
        if isinstance(expected, (np.ndarray, np.generic)):
            assert got.shape == expected.shape and np.array_equal(got, expected)
            assert got.tobytes() == expected.tobytes() or dtype.hasobject or dtype.names  # (a struct's padding)
            got, expected = got.dtype, expected.dtype
        if expected is not None:
            assert (got == expected and got.flags == expected.flags and got.metadata == expected.metadata
                    and got.alignment == expected.alignment and got.isalignedstruct == expected.isalignedstruct)
