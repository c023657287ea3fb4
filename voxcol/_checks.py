"""Argument checks shared by the host code: each names the parameter and the value."""

from __future__ import annotations

import math

import numpy as np


def positive(name: str, value) -> float:
    """``value`` as a float, or ValueError unless it is finite and > 0."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a positive number, got {value!r}") from None
    if not math.isfinite(x) or x <= 0.0:
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return x


def non_negative(name: str, value) -> float:
    """``value`` as a float, or ValueError unless it is finite and >= 0."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a non-negative number, got {value!r}") from None
    if not math.isfinite(x) or x < 0.0:
        raise ValueError(f"{name} must be a non-negative finite number, got {value!r}")
    return x


def finite(name: str, value) -> float:
    """``value`` as a float, or ValueError unless it is finite."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(x):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return x


def positive_int(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def vector3(name: str, value) -> np.ndarray:
    """A finite 3-vector as float64, or ValueError."""
    try:
        v = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a 3-vector of numbers, got {value!r}") from None
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must be a finite 3-vector, got {value!r}")
    return v


def array(name: str, value, *, shape: tuple, kind: str) -> np.ndarray:
    """``value`` as a numpy array of the given shape (None = any length) and kind.

    ``kind`` is "float" (finite reals, returned as float64) or "int" (integers,
    returned as int64). Raises ValueError naming ``name`` and what is wrong.
    """
    a = np.asarray(value)
    if kind == "float":
        if a.dtype.kind not in "fiu":
            raise ValueError(f"{name} must hold real numbers, got dtype {a.dtype}")
        a = a.astype(np.float64)
    else:
        if a.dtype.kind not in "iu":
            raise ValueError(f"{name} must hold integers, got dtype {a.dtype}")
        a = a.astype(np.int64)
    if a.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, a.shape)):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {want}, got {a.shape}")
    if kind == "float" and not np.all(np.isfinite(a)):
        bad = a[~np.isfinite(a)].flat[0]
        raise ValueError(f"{name} must be finite, got {bad}")
    return a


def choice(name: str, value, choices: tuple) -> str:
    """``value`` if it is one of ``choices``, else ValueError naming them."""
    if value not in choices:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, choices))}, got {value!r}")
    return value
