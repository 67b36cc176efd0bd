"""A restricted unpickler for fit files: numpy arrays, numpy scalars and dtypes, builtin containers.

Fits arrive as pickles (VIBE's ``joblib.dump``, PROXD's ``pickle.dump``), and unpickling can run any
code the file names. This loader admits only the classes below; anything else is refused before it
is imported or called, with an error naming the file and the class.
"""

from __future__ import annotations

import os
import pickle
import struct

from joblib import numpy_pickle

from ..errors import PrepareError

ALLOWED = frozenset({
    ("builtins", "dict"), ("builtins", "list"), ("builtins", "tuple"), ("builtins", "set"),
    ("builtins", "frozenset"), ("builtins", "bytearray"), ("builtins", "complex"),
    ("collections", "OrderedDict"),
    ("_codecs", "encode"),  # how protocol-2 pickles store bytes
    ("numpy", "ndarray"), ("numpy", "dtype"),
    ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
    ("numpy.core.numeric", "_frombuffer"), ("numpy._core.numeric", "_frombuffer"),
    ("joblib.numpy_pickle", "NumpyArrayWrapper"),
})


class _Unpickler(numpy_pickle.NumpyUnpickler):
    """joblib's unpickler (it reads the arrays joblib stores beside the pickle stream), restricted."""

    def find_class(self, module: str, name: str):
        if (module, name) in ALLOWED or (module == "numpy.dtypes" and name.endswith("DType")):
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refused to load {module}.{name}: only numpy arrays and builtin containers are allowed")


def load(path: str | os.PathLike):
    """Load a pickle or joblib file, admitting only plain data."""
    path = os.fspath(path)
    try:
        with open(path, "rb") as raw:
            with numpy_pickle._validate_fileobject_and_memmap(raw, path, None) as (stream, _):
                unpickler = _Unpickler(path, stream, ensure_native_byte_order=True)
                unpickler.encoding = "latin1"  # pickles written by Python 2 (PROXD)
                return unpickler.load()
    except FileNotFoundError:
        raise PrepareError(path, "file not found") from None
    except pickle.UnpicklingError as exc:
        raise PrepareError(path, str(exc)) from None
    except (EOFError, ValueError, TypeError, KeyError, IndexError, AttributeError, OSError, struct.error) as exc:
        raise PrepareError(path, f"not a readable pickle ({type(exc).__name__}: {exc})") from None
