"""JSON text of what the service stores and answers: strict, finite, and (on the plan path) fast.

* :func:`dumps` -- the stdlib's strict JSON (refuses NaN/inf rather than writing invalid JSON), for
  every row but the plan path's;
* :func:`finite_json` -- an object made JSON-safe: non-finite floats ``None``, tuples lists, numpy
  values plain;
* :func:`fast_dumps` / :func:`loads` -- orjson, for the plan row and its response, which every plan
  request writes once and reads once.  The stdlib's encoder and decoder were ~0.2 ms of a plan
  request and pydantic's validation and serialisation of the response another ~0.2 ms (issue 13,
  in-process timing of a paper plan of ~1.2 kB): orjson does each in ~10 us.  It writes the same
  document ``dumps(finite_json(obj))`` writes -- NaN and inf as ``null``, tuples and numpy arrays as
  arrays, keys sorted -- so a stored plan reads back as it did before.
"""
from __future__ import annotations

import json
import math
from typing import Any

import orjson

#: sorted keys, as :func:`dumps`; numpy values as :func:`finite_json` makes them
_FAST = orjson.OPT_SORT_KEYS | orjson.OPT_SERIALIZE_NUMPY

loads = orjson.loads


def dumps(obj: Any) -> str:
    """Strict JSON: refuses NaN/inf rather than writing invalid JSON."""
    return json.dumps(obj, allow_nan=False, separators=(",", ":"), sort_keys=True)


def finite_json(obj: Any) -> Any:
    """``obj`` with every non-finite float replaced by ``None`` and tuples made lists.

    The library may report NaN (say, a statistic over an empty set); JSON has no NaN.
    """
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): finite_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_json(v) for v in obj]
    if hasattr(obj, "tolist"):  # numpy arrays and scalars
        return finite_json(obj.tolist())
    return obj


def fast_dumps(obj: Any) -> bytes:
    """``dumps(finite_json(obj))`` as UTF-8, by orjson: NaN/inf are written ``null`` (orjson's own rule,
    finite_json's too).  What orjson does not take as it is (a non-string key) goes through
    :func:`finite_json` first.

    Raises
    ------
    TypeError : a value JSON cannot hold even then (an arbitrary object).
    """
    try:
        return orjson.dumps(obj, option=_FAST)
    except orjson.JSONEncodeError:
        return orjson.dumps(finite_json(obj), option=_FAST)


def document_bytes(doc: dict[str, Any]) -> bytes:
    """A response document of plain JSON values (parsed JSON, str, float, bool), by orjson, its keys
    in the order given (a response model's field order)."""
    return orjson.dumps(doc)
