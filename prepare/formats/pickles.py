"""A restricted unpickler for fit files: numpy arrays, numpy scalars and dtypes, builtin containers.

Fits arrive as pickles (VIBE's ``joblib.dump``, PROXD's ``pickle.dump``), and unpickling can run any
code the file names. This loader admits only the classes below; anything else is refused before it
is imported or called, with an error naming the file and the class. It is safe by itself, whatever
joblib does: arrays of Python objects are refused before joblib reads them (some joblib versions
read those with a plain, unrestricted ``pickle.load``). Only regular files are read (no FIFO, device
or symbolic link). Memory is capped at ``max_bytes`` twice over, so that a small file cannot fill it:
by what the file decompresses to, and by what the calls it makes would allocate from their arguments
(an array's shape, a bytearray's length, a codec that multiplies its input), counted before each call.
"""

from __future__ import annotations

import _codecs
import _compat_pickle
import codecs
import errno
import os
import pickle
import stat
import struct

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
    NUMPY_CORE = "numpy._core"
except ImportError:  # pragma: no cover - numpy 1.x
    from numpy.core.multiarray import _reconstruct, scalar
    NUMPY_CORE = "numpy.core"


def _array_bytes(shape, dtype) -> int:
    """The bytes an array of this shape and dtype takes."""
    shape = (shape,) if isinstance(shape, int) else tuple(shape)
    return int(np.prod([int(n) for n in shape], dtype=object)) * np.dtype(dtype).itemsize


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
            self.made += allocates(func, tuple(args), dict(kwargs or {}))
        except (TypeError, ValueError, OverflowError) as exc:
            raise pickle.UnpicklingError(f"a malformed call to {getattr(func, '__name__', func)} ({exc})") from None
        if self.made > self.max_bytes:
            raise pickle.UnpicklingError(f"makes arrays of {self.made / 2**20:.0f} MB, more than the limit")

    def load_reduce(self):
        self._call(self.stack[-2], self.stack[-1])
        numpy_pickle.NumpyUnpickler.load_reduce(self)

    def load_newobj(self):
        self._call(self.stack[-2], self.stack[-1])
        numpy_pickle.NumpyUnpickler.load_newobj(self)

    def load_newobj_ex(self):
        self._call(self.stack[-3], self.stack[-2], self.stack[-1])
        numpy_pickle.NumpyUnpickler.load_newobj_ex(self)

    def load_build(self):
        """Refuse an array of Python objects, or one larger than the file may hold, before joblib reads it."""
        target, state = self.stack[-2], self.stack[-1]
        if isinstance(target, numpy_pickle.NumpyArrayWrapper):
            if type(state) is not dict or not set(state) <= WRAPPER_FIELDS:
                # pickle's slot-state path, (dict, slots), would set any attribute unchecked, an object dtype too
                raise pickle.UnpicklingError("a malformed array header (not a plain dict of the array's fields)")
            try:  # its header is its state alone: a wrapper made by a call with arguments is refused (allocates)
                dtype = np.dtype(state.get("dtype", np.float64))
                size = int(np.prod([int(n) for n in state.get("shape", ())], dtype=object)) * dtype.itemsize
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
