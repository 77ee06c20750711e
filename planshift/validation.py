"""Input checks shared by several stages (the world, the planner, the controller).

Bad input is a named exception, never a traceback: every check raises
:class:`~planshift.errors.InvalidInputError` with one sentence naming the value,
and NaN and infinity are bad input.
"""
from __future__ import annotations

import numpy as np

from planshift.errors import InvalidInputError


def finite_vector(v, n: int, name: str) -> np.ndarray:
    """``v`` as a float vector of length ``n``; InvalidInputError naming ``name`` otherwise (NaN/inf too)."""
    try:
        arr = np.asarray(v, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise InvalidInputError(f"{name} must be a list of {n} numbers") from None
    if arr.shape != (n,):
        raise InvalidInputError(f"{name} must have {n} entries, got {arr.size}")
    if not np.isfinite(arr).all():  # the method: np.all's dispatch was ~2 us of every plan's two checks
        raise InvalidInputError(f"{name} must be finite (no NaN or infinity)")
    return arr


def finite_matrix(a, name: str, cols: int | None = None) -> np.ndarray:
    """``a`` as a 2-D float array (a 1-D one is one row, or one column when ``cols == 1``); InvalidInputError otherwise."""
    try:
        arr = np.asarray(a, dtype=float)
    except (TypeError, ValueError):
        raise InvalidInputError(f"{name} must be numbers") from None
    if arr.ndim == 1:
        arr = arr[:, None] if cols == 1 else arr[None, :]
    if arr.ndim != 2 or (cols is not None and arr.shape[1] != cols):
        raise InvalidInputError(f"{name} must be a 2-D array" + ("" if cols is None else f" with {cols} columns"))
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{name} must be finite (no NaN or infinity)")
    return arr
