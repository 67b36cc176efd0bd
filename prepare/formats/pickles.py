"""A restricted unpickler for fit files: numpy arrays, numpy scalars and dtypes, builtin containers.

Fits arrive as pickles (VIBE's ``joblib.dump``, PROXD's ``pickle.dump``), and unpickling can run any
code the file names. This loader admits only the classes below; anything else is refused before it
is imported or called, with an error naming the file and the class. It is safe by itself, whatever
joblib does: arrays of Python objects are refused before joblib reads them (some joblib versions
read those with a plain, unrestricted ``pickle.load``). Only regular files are read (no FIFO, device
or symbolic link). Memory is capped at ``max_bytes`` twice over, so that a small file cannot fill it:
by what the file decompresses to, and by what the calls it makes would allocate from their arguments
(an array's shape, a bytearray's length, a codec that multiplies its input), counted before each call.

numpy takes what its own pickles hold on trust: ``dtype.__setstate__`` sets flags, fields, offsets and sizes
unchecked (a float flagged as holding references, a field past the end of its dtype, a dtype that is its own
field) and ``ndarray.__setstate__`` reads an object array's list past its end, and the interpreter then crashes
on the array. So the calls to numpy's constructors and the states given to its dtypes and arrays must be the
ones numpy itself writes: a dtype is made from a type code such as ``'f4'`` and given its state once, the state
numpy writes for the dtype that state describes (rebuilt through numpy's checked constructor and compared); an
array is made by ``_reconstruct`` and given its state once, with data that fill its shape exactly. A structured
dtype holding Python objects is refused (an array made with the dtype before its state was set would have its
bytes read as objects).
"""

from __future__ import annotations

import _codecs
import _compat_pickle
import codecs
import errno
import os
import pickle
import re
import stat
import struct
import sys

import joblib
import numpy as np
from joblib import numpy_pickle

from ..core.errors import PrepareError, is_input_error

MAX_BYTES = 4 << 30  # 4 GiB: a VIBE file of a long video with vertices is a few hundred MB
JOBLIB = "1.6.0"  # the release whose NumpyUnpickler this reader builds on and is tested with

ALLOWED = frozenset({
    ("builtins", "dict"), ("builtins", "list"), ("builtins", "tuple"), ("builtins", "set"),
    ("builtins", "frozenset"), ("builtins", "bytearray"), ("builtins", "complex"),
    ("collections", "OrderedDict"), ("collections", "defaultdict"),  # WHAM writes a defaultdict of tracks
    ("_codecs", "encode"),  # how protocol-2 pickles store bytes
    ("numpy", "ndarray"), ("numpy", "dtype"),
    ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
    ("numpy.core.numeric", "_frombuffer"), ("numpy._core.numeric", "_frombuffer"),
    ("joblib.numpy_pickle", "NumpyArrayWrapper"),
})


try:  # numpy >= 2 (numpy.core is its deprecated alias)
    from numpy._core.multiarray import _reconstruct, scalar
    from numpy._core.numeric import _frombuffer
    NUMPY_CORE = "numpy._core"
except ImportError:  # pragma: no cover - numpy 1.x
    from numpy.core.multiarray import _reconstruct, scalar
    from numpy.core.numeric import _frombuffer
    NUMPY_CORE = "numpy.core"


def _array_bytes(shape, dtype) -> int:
    """The bytes an array of this shape and dtype takes (an item of no size counted as one: numpy iterates it)."""
    shape = (shape,) if isinstance(shape, int) else tuple(shape)
    return int(np.prod([int(n) for n in shape], dtype=object)) * max(np.dtype(dtype).itemsize, 1)


TYPE_CODE = re.compile(r"[biufcmMOSUV][0-9]{1,12}")  # how numpy names a dtype in its pickles: kind, size ('f4', 'V24')
REFERENCES = 0x07  # the flags that say a dtype's items are Python objects (ITEM_REFCOUNT, LIST_PICKLE, ITEM_IS_POINTER)
LIST_PICKLE = 0x02  # numpy pickles such an array's items as a list
ALIGNED_STRUCT = 0x80
DTYPE_DEPTH = 16  # structured dtypes nested deeper (numpy walks them recursively, in C) are refused
NATIVE = "<" if sys.byteorder == "little" else ">"


def _is_flag(value) -> bool:
    return type(value) in (bool, int) and value in (0, 1)


def _is_shape(value) -> bool:
    return type(value) is tuple and all(type(n) is int and n >= 0 for n in value)


def check_call(func, args: tuple, kwargs: dict) -> None:
    """Refuse a call to numpy's constructors with other arguments than numpy's own pickles give them."""
    if func is np.dtype:
        if kwargs or len(args) != 3:
            raise pickle.UnpicklingError("a dtype made from other arguments than numpy writes (type code, align, copy)")
        code, align, copy = args
        if type(code) is not str or not TYPE_CODE.fullmatch(code):
            raise pickle.UnpicklingError("a dtype made from something other than a type code such as 'f4'")
        if not (_is_flag(align) and _is_flag(copy) and copy):  # a copy: its state is set on it, not on numpy's own
            raise pickle.UnpicklingError("a dtype made with align and copy other than the flags numpy writes")
    elif isinstance(func, type) and issubclass(func, np.dtype):
        raise pickle.UnpicklingError(f"refused a call to numpy.dtypes.{func.__name__}: numpy writes a dtype as "
                                     "numpy.dtype(type code)")
    elif func is _reconstruct:
        if (kwargs or len(args) != 3 or args[0] is not np.ndarray or not _is_shape(args[1])
                or type(args[2]) not in (bytes, str) or args[2] not in (b"b", "b")):
            raise pickle.UnpicklingError("an array made from other arguments than numpy writes (ndarray, shape, b'b')")
    elif func is np.ndarray:
        if len(args) > 2 or not set(kwargs) <= {"shape", "dtype", "order"}:
            raise pickle.UnpicklingError("refused an array made on a buffer, offset or strides the file gives")
    elif func is scalar:
        if (kwargs or len(args) != 2 or not isinstance(args[0], np.dtype) or type(args[1]) not in (bytes, str)
                or len(args[1]) != args[0].itemsize):
            raise pickle.UnpicklingError("a numpy scalar made from other than its dtype and its bytes")
        if args[0].hasobject:
            raise pickle.UnpicklingError("refused a numpy scalar of Python objects")
    elif func is _frombuffer:
        if (kwargs or len(args) not in (4, 5) or type(args[0]) not in (bytes, bytearray)
                or not isinstance(args[1], np.dtype) or not _is_shape(args[2]) or type(args[3]) is not str
                or args[3] not in (("C", "F") if len(args) == 4 else ("K",))
                or (len(args) == 5 and not _is_shape(args[4]))):
            raise pickle.UnpicklingError("an array made from a buffer with other arguments than numpy writes")


def _same(given, want) -> bool:
    """Whether a value from the file is the one numpy writes: equal, and of the same types all through (a dict
    compares equal to the dtype it describes, and numpy would then take it for one)."""
    if given is want:
        return True
    if type(given) is not type(want):
        return False
    if type(given) in (tuple, list):
        return len(given) == len(want) and all(map(_same, given, want))
    if type(given) is dict:
        return given.keys() == want.keys() and all(_same(given[key], want[key]) for key in given)
    if isinstance(given, (np.dtype, int, float, complex, str, bytes)):
        return bool(given == want)
    return False


def _depth(parts, unset: dict, seen: dict) -> int:
    """How deep dtypes nest in a dtype made of these fields and subarray bases; refuses a part whose own state
    is not set yet (it could then come to hold the dtype made of it, or nest without end)."""
    depth = 0
    for part in parts:
        if id(part) not in seen:
            if id(part) in unset:
                raise pickle.UnpicklingError("a dtype used in another before its own state is set")
            inner = [field[0] for field in (part.fields or {}).values()] + ([part.subdtype[0]] if part.subdtype else [])
            seen[id(part)] = _depth(inner, unset, seen)
        depth = max(depth, seen[id(part)])
    if depth + 1 > DTYPE_DEPTH:
        raise pickle.UnpicklingError(f"a dtype nested more than {DTYPE_DEPTH} deep")
    return depth + 1


def _numpy_dtype(*args, **kwargs) -> np.dtype:
    """numpy's checked constructor, of a dtype rebuilt from a state: what it refuses is a malformed state."""
    try:
        return np.dtype(*args, **kwargs)
    except (TypeError, ValueError, KeyError, OverflowError) as exc:
        first = (str(exc).strip().splitlines() or [""])[0][:200]
        raise pickle.UnpicklingError(f"a malformed dtype state ({first})") from None


def dtype_state(dtype: np.dtype, state, unset: dict) -> tuple:
    """The state numpy writes for ``dtype`` as ``state`` describes it, rebuilt through numpy's checked constructor,
    to be set in its place; refuses a state numpy would not write."""
    if type(state) is not tuple or len(state) not in (8, 9):
        raise pickle.UnpicklingError("a malformed dtype state (numpy writes a tuple of 8 or 9 items)")
    version, endian, subarray, names, fields, elsize, alignment, flags = state[:8]
    metadata = extra = state[8] if len(state) == 9 else None  # the dtype's metadata, a datetime's unit beside it
    if (type(endian) is not str or endian not in ("<", ">", "|", "=")
            or type(flags) is not int or not -128 <= flags < 1 << 64):  # Python 2's numpy wrote them as a char
        raise pickle.UnpicklingError("a malformed dtype state (its byte order or flags)")
    kind = dtype.kind
    if subarray is not None:
        if not (type(subarray) is tuple and len(subarray) == 2 and isinstance(subarray[0], np.dtype)
                and _is_shape(subarray[1])) or names is not None or fields is not None:
            raise pickle.UnpicklingError("a malformed dtype state (its subarray)")
        _depth([subarray[0]], unset, {})
        expected = _numpy_dtype(subarray)
    elif names is not None or fields is not None:
        if (type(names) is not tuple or type(fields) is not dict or not all(type(name) is str for name in names)
                or type(elsize) is not int):
            raise pickle.UnpicklingError("a malformed dtype state (its field names)")
        described = [fields.get(name) for name in names]
        if not all(type(field) is tuple and len(field) in (2, 3) and isinstance(field[0], np.dtype)
                   and type(field[1]) is int for field in described):
            raise pickle.UnpicklingError("a malformed dtype state (a field that is not a dtype and an offset)")
        _depth([field[0] for field in described], unset, {})
        expected = _numpy_dtype({"names": list(names), "formats": [field[0] for field in described],
                                 "offsets": [field[1] for field in described],
                                 "titles": [field[2] if len(field) == 3 else None for field in described],
                                 "itemsize": elsize}, align=bool(flags & ALIGNED_STRUCT or flags < 0))
    elif kind in "mM":
        if not (type(metadata) is tuple and len(metadata) == 2 and type(metadata[1]) is tuple
                and len(metadata[1]) == 4 and type(metadata[1][0]) in (bytes, str) and type(metadata[1][1]) is int
                and metadata[1][2:] == (1, 1)):
            raise pickle.UnpicklingError("a malformed dtype state (its datetime unit)")
        unit = metadata[1][0] if type(metadata[1][0]) is str else metadata[1][0].decode("latin-1")
        if not unit.isalpha():
            raise pickle.UnpicklingError("a malformed dtype state (its datetime unit)")
        expected = _numpy_dtype(f"{kind}8" if unit == "generic" else f"{kind}8[{metadata[1][1]}{unit}]")
        metadata, extra = (metadata[0], (unit.encode("latin-1"), *metadata[1][1:])), metadata[0]
    else:
        expected = dtype
    if endian in "<>":
        expected = expected.newbyteorder(endian)
    if extra is not None:
        if type(extra) is not dict:
            raise pickle.UnpicklingError("a malformed dtype state (its metadata is not a dict)")
        expected = _numpy_dtype(expected, metadata=extra)
    constructor, want = expected.__reduce__()[1:]
    if constructor[0] != dtype.__reduce__()[1][0]:
        raise pickle.UnpicklingError(f"a dtype state for a {constructor[0]} dtype given to a {dtype.str} one")
    if (want[7] & REFERENCES) != (dtype.flags & REFERENCES):  # what an array made with it earlier holds would change
        raise pickle.UnpicklingError("refused a structured dtype holding Python objects")
    if flags != want[7] and not (flags < 0 and flags + 256 == want[7]):  # Python 2's numpy wrote a signed char
        # numpy reads items by their flags: bytes as pointers to Python objects, objects in memory not zeroed first
        raise pickle.UnpicklingError("a dtype state whose flags are not its type's (numpy reads its items by them)")
    given = (version, NATIVE if endian == "=" else endian, subarray, names, fields, elsize, alignment)
    if not _same(given, want[:7]) or not _same(metadata, want[8] if len(want) == 9 else None):
        raise pickle.UnpicklingError("a dtype state other than the one numpy writes for the dtype it describes")
    return (*want[:7], flags + 128 if flags < 0 else flags, *want[8:])  # numpy's reading of a signed char, as before


def array_state(state) -> int:
    """Refuse an array's state other than numpy writes: version 1, a shape, a dtype without a subarray (numpy
    writes its dimensions in the shape), the order, and data that fill the shape exactly (numpy reads an object
    array's list as far as its shape says). Returns the bytes numpy allocates for it."""
    if not (type(state) is tuple and len(state) == 5 and type(state[0]) is int and state[0] == 1
            and _is_shape(state[1]) and isinstance(state[2], np.dtype) and _is_flag(state[3])):
        raise pickle.UnpicklingError("a malformed array state (numpy writes its version, shape, dtype, order and data)")
    _, shape, dtype, _, data = state
    if dtype.subdtype is not None:
        raise pickle.UnpicklingError("a malformed array state (a dtype with a subarray)")
    count = int(np.prod(shape, dtype=object))
    if dtype.flags & LIST_PICKLE:
        if type(data) is not list or len(data) != count:
            raise pickle.UnpicklingError("an array of Python objects whose list does not fill its shape")
    elif type(data) not in (bytes, str) or len(data) != count * dtype.itemsize:
        raise pickle.UnpicklingError("an array whose data do not fill its shape")
    return count * max(dtype.itemsize, 1)


def allocates(func, args: tuple, kwargs: dict) -> int:
    """The bytes a call the unpickler is asked to make would allocate beyond its arguments' own size (0 for
    the containers, whose size is what the file holds); refuses the calls that make memory from a number."""
    if func is bytearray and args and not isinstance(args[0], (bytes, bytearray, str, list, tuple)):
        raise pickle.UnpicklingError("a bytearray made from a number: pickles store a bytearray's contents")
    if func is _codecs.encode:
        encoding = args[1] if len(args) > 1 else kwargs.get("encoding", "utf-8")
        try:
            latin = isinstance(args[0], str) and isinstance(encoding, str) and codecs.lookup(encoding).name == "iso8859-1"
        except (IndexError, LookupError):
            latin = False
        if not latin:  # what pickles write for bytes; other codecs (hex, base64, zlib) multiply or expand data
            raise pickle.UnpicklingError(f"refused _codecs.encode({encoding!r}): pickles store bytes as latin-1 text")
    if func is numpy_pickle.NumpyArrayWrapper and (args or kwargs):
        raise pickle.UnpicklingError("an array header made by a call: joblib writes it as the wrapper's plain state")
    if func is np.ndarray:
        return _array_bytes(args[0] if args else kwargs.get("shape", ()), args[1] if len(args) > 1 else
                            kwargs.get("dtype", float))
    if func is _reconstruct:
        return _array_bytes(args[1], args[2])
    if func is scalar:
        return np.dtype(args[0]).itemsize
    return 0


# What joblib's array wrapper holds (its __init__'s fields), the only state it may be built with.
WRAPPER_FIELDS = frozenset({"subclass", "shape", "order", "dtype", "allow_mmap", "numpy_array_alignment_bytes"})


class _Unpickler(numpy_pickle.NumpyUnpickler):
    """joblib's unpickler (it reads the arrays joblib stores beside the pickle stream), restricted."""

    dispatch = dict(numpy_pickle.NumpyUnpickler.dispatch)

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.unset = {}  # id -> the dtypes and arrays made by the file's calls whose state is not set yet

    def find_class(self, module: str, name: str):
        if self.proto < 3 and self.fix_imports:  # Python 2's names, as pickle itself maps them (__builtin__.set)
            module, name = _compat_pickle.NAME_MAPPING.get((module, name), (module, name))
            module = _compat_pickle.IMPORT_MAPPING.get(module, module)
        if module.startswith("numpy.core") and NUMPY_CORE != "numpy.core":  # older files' name of numpy >= 2's module
            module = NUMPY_CORE + module[len("numpy.core"):]
        if (module, name) in ALLOWED or (module == "numpy.dtypes" and name.endswith("DType")):
            return super().find_class(module, name)
        named = f"{module}.{name}"[:120]
        named = named if named.isprintable() else repr(named)  # a name the file made up stays on one line
        raise pickle.UnpicklingError(f"refused to load {named}: only numpy arrays and builtin containers are allowed")

    max_bytes = MAX_BYTES
    made = 0  # bytes the file's calls have allocated so far

    def _call(self, func, args, kwargs=None) -> None:
        """Count what a call would allocate against ``max_bytes``, before it is made."""
        try:
            check_call(func, tuple(args), dict(kwargs or {}))
            self.made += allocates(func, tuple(args), dict(kwargs or {}))
        except (TypeError, ValueError, OverflowError) as exc:
            raise pickle.UnpicklingError(f"a malformed call to {getattr(func, '__name__', func)} ({exc})") from None
        if self.made > self.max_bytes:
            raise pickle.UnpicklingError(f"makes arrays of {self.made / 2**20:.0f} MB, more than the limit")

    def _made(self, func) -> None:
        """A dtype or an array made to be given its state: remembered, so that it is given one once."""
        if func is np.dtype or func is _reconstruct:
            self.unset[id(self.stack[-1])] = self.stack[-1]

    def load_reduce(self):
        func = self.stack[-2]
        self._call(func, self.stack[-1])
        numpy_pickle.NumpyUnpickler.load_reduce(self)
        self._made(func)

    def load_newobj(self):
        func = self.stack[-2]
        self._call(func, self.stack[-1])
        numpy_pickle.NumpyUnpickler.load_newobj(self)
        self._made(func)

    def load_newobj_ex(self):
        func = self.stack[-3]
        self._call(func, self.stack[-2], self.stack[-1])
        numpy_pickle.NumpyUnpickler.load_newobj_ex(self)
        self._made(func)

    def load_build(self):
        """Refuse an array of Python objects, or one larger than the file may hold, before joblib reads it; and a
        dtype's or an array's state other than numpy writes, or given to one not made for it or twice."""
        target, state = self.stack[-2], self.stack[-1]
        if isinstance(target, (np.dtype, np.ndarray)):
            if self.unset.get(id(target)) is not target:
                what = "dtype" if isinstance(target, np.dtype) else "array"
                raise pickle.UnpicklingError(f"a state given to a numpy {what} twice, or to one not made to take it")
            if isinstance(target, np.dtype):  # still unset while checked: a state naming the dtype itself is refused
                self.stack[-1] = dtype_state(target, state, self.unset)
            else:
                self.made += array_state(state)
                if self.made > self.max_bytes:
                    raise pickle.UnpicklingError(f"makes arrays of {self.made / 2**20:.0f} MB, more than the limit")
            del self.unset[id(target)]
        elif isinstance(target, numpy_pickle.NumpyArrayWrapper):
            if type(state) is not dict or not set(state) <= WRAPPER_FIELDS:
                # pickle's slot-state path, (dict, slots), would set any attribute unchecked, an object dtype too
                raise pickle.UnpicklingError("a malformed array header (not a plain dict of the array's fields)")
            try:  # its header is its state alone: a wrapper made by a call with arguments is refused (allocates)
                dtype = np.dtype(state.get("dtype", np.float64))
                size = int(np.prod([int(n) for n in state.get("shape", ())], dtype=object)) * max(dtype.itemsize, 1)
            except (TypeError, ValueError) as exc:
                raise pickle.UnpicklingError(f"a malformed array header ({exc})") from None
            if dtype.hasobject:
                raise pickle.UnpicklingError("refused an array of Python objects: only arrays of numbers are allowed")
            if size > self.max_bytes:
                raise pickle.UnpicklingError(f"an array of {size / 2**20:.0f} MB, more than the limit")
        numpy_pickle.NumpyUnpickler.load_build(self)

    def load_bytearray8(self):
        """Protocol 5 allocates the bytearray before reading it: check the claimed size first."""
        (size,) = struct.unpack("<Q", self.read(8))
        if size > self.max_bytes:
            raise pickle.UnpicklingError(f"a bytearray of {size / 2**20:.0f} MB, more than the limit")
        buffer = bytearray(size)
        self.readinto(buffer)
        self.append(buffer)

    dispatch[pickle.BUILD[0]] = load_build
    dispatch[pickle.BYTEARRAY8[0]] = load_bytearray8
    dispatch[pickle.REDUCE[0]] = load_reduce
    dispatch[pickle.NEWOBJ[0]] = load_newobj
    dispatch[pickle.NEWOBJ_EX[0]] = load_newobj_ex


class _Bounded:
    """A read-only stream that refuses to give more than ``limit`` bytes."""

    def __init__(self, stream, limit: int):
        self._stream, self._left, self._limit = stream, limit, limit

    def _count(self, data):
        self._left -= len(data)
        if self._left < 0:
            raise pickle.UnpicklingError(f"holds more than {self._limit / 2**20:.0f} MB of data (the limit)")
        return data

    def read(self, size=-1):
        return self._count(self._stream.read(size if size is None or size < 0 or size <= self._left + 1
                                             else self._left + 1))

    def readline(self, size=-1):
        return self._count(self._stream.readline(size))

    def readinto(self, buffer):
        view = memoryview(buffer)[: self._left + 1]
        n = self._stream.readinto(view)
        self._count(view[:n])
        return n

    def peek(self, size=0):
        return self._stream.peek(size)

    def __getattr__(self, name):  # seek, tell and the like, for joblib's array reader
        return getattr(self._stream, name)


def load(path: str | os.PathLike, max_bytes: int = MAX_BYTES):
    """Load a pickle or joblib file, admitting only plain data of at most ``max_bytes`` decompressed.

    Another joblib than ``JOBLIB`` is the environment's problem, not the file's: RuntimeError, which stops the
    stage (no video is rejected for it, nothing is cached)."""
    if joblib.__version__ != JOBLIB:
        raise RuntimeError(f"joblib {joblib.__version__} is installed, and fit files are read through joblib "
                           f"{JOBLIB}'s internals: pip install joblib=={JOBLIB}")
    path = os.fspath(path)
    try:
        with open(path, "rb", opener=_regular_file) as raw:
            with numpy_pickle._validate_fileobject_and_memmap(raw, path, None) as (stream, _):
                unpickler = _Unpickler(path, _Bounded(stream, max_bytes), ensure_native_byte_order=True)
                unpickler.max_bytes = max_bytes
                unpickler.encoding = "latin1"  # pickles written by Python 2 (PROXD)
                return unpickler.load()
    except FileNotFoundError:
        raise PrepareError(path, "file not found") from None
    except OSError as exc:
        if not is_input_error(exc):
            raise  # the machine's problem (an I/O error, too many open files): the stage stops, nothing is cached
        problem = f"cannot read ({exc.strerror})" if exc.errno else f"not a readable pickle ({type(exc).__name__}: {exc})"
        raise PrepareError(path, problem) from None
    except pickle.UnpicklingError as exc:
        raise PrepareError(path, str(exc)) from None
    except MemoryError:
        raise  # the machine's problem, not the file's: the stage stops and nothing is cached
    except Exception as exc:  # noqa: BLE001 - anything decoding a malformed file raises (zlib, struct, numpy, ...)
        first = (str(exc).strip().splitlines() or [""])[0]
        raise PrepareError(path, f"not a readable pickle ({type(exc).__name__}: {first})") from None


def _regular_file(path: str, flags: int) -> int:
    """Open a regular file only: not a FIFO (which would block), a device, a folder or a symbolic link."""
    try:
        fd = os.open(path, flags | os.O_NONBLOCK | os.O_NOFOLLOW)
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise pickle.UnpicklingError("is a symbolic link; fit files must be regular files") from None
        raise
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise pickle.UnpicklingError("not a regular file")
    return fd
