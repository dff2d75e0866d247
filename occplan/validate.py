"""Shared input checks: numeric arrays of a given shape, finite floats, class ids.

Every check raises :class:`occplan.errors.DataError` with one line that names the input,
what was expected and what came, so each module that reads input validates it the same
way instead of keeping its own copy. Shapes use ``None`` for any length, printed as ``N``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from occplan.constants import NUM_CLASSES
from occplan.errors import DataError


def shape_text(shape: tuple[int | None, ...]) -> str:
    """``(6, None)`` -> ``"(6, N)"``: a shape as the error messages print it."""
    return "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"


def _check_shape(name: str, arr: np.ndarray, shape: tuple[int | None, ...] | None) -> None:
    if shape is not None and (arr.ndim != len(shape) or any(
            s is not None and a != s for a, s in zip(arr.shape, shape, strict=True))):
        raise DataError(f"{name}: expected shape {shape_text(shape)}, got {arr.shape}")


def float_array(name: str, value: Any, shape: tuple[int | None, ...] | None = None, *,
                finite: bool = True, dtype=np.float64) -> np.ndarray:  # fmt: skip
    """``value`` as a float array of ``dtype`` and ``shape`` (None: any shape); with
    ``finite``, NaN or inf is refused, naming the first bad index."""
    if isinstance(value, (str, bytes)):
        raise DataError(f"{name}: expected a numeric array, got {type(value).__name__}")
    try:
        arr = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as err:
        raise DataError(f"{name}: expected a numeric array, got {type(value).__name__} "
                        f"({err})") from None
    _check_shape(name, arr, shape)
    if finite and arr.size and not np.all(np.isfinite(arr)):
        bad = tuple(int(i) for i in np.argwhere(~np.isfinite(arr))[0])
        raise DataError(f"{name}: non-finite value {arr[bad]} at index {bad}")
    return arr


def polyline(name: str, value: Any) -> np.ndarray:
    """``value`` as a float64 (M >= 2, 2) polyline of finite points [m] (a route, a lane
    centreline)."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise DataError(f"{name} must be a finite (M >= 2, 2) array of points, got "
                        f"{type(value).__name__}") from None  # fmt: skip
    if arr.ndim != 2 or arr.shape[1] != 2 or len(arr) < 2 or not np.all(np.isfinite(arr)):
        raise DataError(f"{name} must be a finite (M >= 2, 2) array of points, got shape "
                        f"{arr.shape}" + ("" if np.all(np.isfinite(arr)) else " with NaN/inf"))
    return arr


def class_ids(name: str, value: Any, shape: tuple[int | None, ...] | None = None) -> np.ndarray:
    """``value`` as uint8 semantic class ids (0 .. NUM_CLASSES - 1) of ``shape``."""
    arr = np.asarray(value)
    _check_shape(name, arr, shape)
    if not np.issubdtype(arr.dtype, np.integer):
        raise DataError(f"{name}: expected integer class ids, got dtype {arr.dtype}")
    if arr.size and (arr.min() < 0 or arr.max() >= NUM_CLASSES):
        raise DataError(f"{name}: class ids must lie in 0..{NUM_CLASSES - 1}, got "
                        f"{arr.min()}..{arr.max()}")  # fmt: skip
    return arr.astype(np.uint8, copy=False)
