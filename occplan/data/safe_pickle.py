"""Read pickles without running code from them: a restricted ``pickle.Unpickler``.

A pickle is a program: ``pickle.load`` calls whatever callable the file names
(``os.system`` included). Info pickles come from other people (a VAD / OccWorld
conversion, a shared dataset), so occplan reads them with :class:`SafeUnpickler`,
whose ``find_class`` admits only what those files hold: builtin containers and
scalars, and numpy arrays, dtypes and scalars (the reconstruction functions of
numpy 2.x, ``numpy._core``, and of numpy 1.x, ``numpy.core``). Any other global
ends the read with a :class:`occplan.errors.DataError` naming the file and the
global; nothing the file names is called. ``docs/data.md`` (Trust model) says
what occplan trusts.
"""

from __future__ import annotations

import builtins
import codecs
import collections
import io
import os
import pickle
from pathlib import Path
from typing import Any

import numpy as np

from occplan.errors import DataError

try:
    from numpy._core import multiarray as _multiarray
    from numpy._core import numeric as _numeric
except ImportError:  # numpy 1.x
    from numpy.core import multiarray as _multiarray
    from numpy.core import numeric as _numeric

_BUILTINS = frozenset({
    "dict", "list", "tuple", "set", "frozenset", "bytes", "bytearray", "str", "int", "float",
    "complex", "bool", "slice", "range",
})
# (module, name) -> the object find_class returns. Module names as numpy 2.x and 1.x
# (and Python 2, "__builtin__") write them; numpy 1.x names resolve to numpy 2.x's.
_NUMPY = {
    "_reconstruct": _multiarray._reconstruct,
    "scalar": _multiarray.scalar,
    "_frombuffer": _numeric._frombuffer,
}
ALLOWED_GLOBALS: dict[tuple[str, str], Any] = {
    **{(mod, name): getattr(builtins, name)
       for mod in ("builtins", "__builtin__") for name in _BUILTINS},
    ("_codecs", "encode"): codecs.encode,  # how protocol-2 pickles hold bytes
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
    **{(f"numpy.{core}.multiarray", n): _NUMPY[n] for core in ("_core", "core")
       for n in ("_reconstruct", "scalar")},
    **{(f"numpy.{core}.numeric", "_frombuffer"): _NUMPY["_frombuffer"]
       for core in ("_core", "core")},
}


class SafeUnpickler(pickle.Unpickler):
    """An Unpickler that resolves only :data:`ALLOWED_GLOBALS` (``where`` names the file)."""

    def __init__(self, file, where: str):
        super().__init__(file, encoding="latin1")  # numpy arrays of Python 2 pickles
        self.where = where

    def find_class(self, module: str, name: str) -> Any:
        try:
            return ALLOWED_GLOBALS[(module, name)]
        except KeyError:
            raise DataError(
                f"{self.where}: refused to load: the pickle references '{module}.{name}', which "
                "is not a builtin container or a numpy array / scalar type (pickles can run "
                "code; occplan reads only plain data, see docs/data.md 'Trust model')"
            ) from None


def safe_loads(data: bytes, where: str) -> Any:
    """Unpickle ``data`` with :class:`SafeUnpickler`; DataError on a disallowed global or a
    damaged pickle (``where`` names the source in the message)."""
    try:
        return SafeUnpickler(io.BytesIO(data), where).load()
    except DataError:
        raise
    except (pickle.UnpicklingError, EOFError, AttributeError, ImportError, IndexError,
            TypeError, ValueError, KeyError, MemoryError) as err:
        raise DataError(f"{where}: not a readable pickle ({type(err).__name__}: {err})") from None


def safe_load(path: str | os.PathLike) -> Any:
    """Read a pickle file with :class:`SafeUnpickler` (DataError names the file)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as err:
        raise DataError(f"{path}: cannot read ({err.strerror or err})") from None
    return safe_loads(data, str(path))


__all__ = ["ALLOWED_GLOBALS", "SafeUnpickler", "safe_load", "safe_loads"]
