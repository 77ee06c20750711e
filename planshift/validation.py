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
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{name} must be finite (no NaN or infinity)")
    return arr
