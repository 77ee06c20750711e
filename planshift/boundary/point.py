"""The 0-dimensional mode boundary (paper IV, DESIGN point 8), and reading either kind back.

Where the pusher moves on a line (object 1 pushing object 2 on one rail) the
boundary of III-E degrades to a point: the root of F on the line, with the
same interface as :class:`~planshift.boundary.curve.BoundaryCurve` where it
means something.  :func:`boundary_from_arrays` rebuilds either kind from the
plain arrays of the no-pickle model file.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Union

import casadi as ca
import numpy as np

from planshift.boundary.curve import (
    NODE_F_TOL,
    BoundaryCurve,
    _as_float_array,
    _check_kind,
    _readonly,
)
from planshift.errors import InvalidInputError, ModelFormatError

__all__ = ["Boundary", "BoundaryPoint", "boundary_from_arrays"]


@dataclass(frozen=True, eq=False)
class BoundaryPoint:
    """A 0-dimensional boundary: the root of F on a line (DESIGN point 8).

    Shares :class:`BoundaryCurve`'s interface where it is meaningful: one node,
    ``L = 0``, ``z(s)`` is the point for every ``s``, ``dz`` is zero,
    ``length`` and ``E_int`` are 0 and ``closest_s`` is 0.

    Parameters
    ----------
    point : ndarray, shape (dim,)
        Position in the lower group's space (``dim`` is 1 in practice).
    upper_value : ndarray, shape (m,)
        The discretised upper-group value.
    node_F : ndarray, shape (1,)
        ``|F|`` at the point.
    f_range : float
        Range of ``F`` over the data region.

    Example
    -------
    >>> p = BoundaryPoint(np.array([0.4]), np.array([0.5]), np.zeros(1), 1.0)
    >>> p.z([0.0, 0.0])
    array([[0.4],
           [0.4]])
    """

    point: np.ndarray
    upper_value: np.ndarray
    node_F: np.ndarray
    f_range: float

    def __post_init__(self) -> None:
        point = _as_float_array(self.point, "point").reshape(-1)
        if point.size < 1:
            raise InvalidInputError("point must have at least one coordinate")
        upper = _as_float_array(self.upper_value, "upper_value").reshape(-1)
        node_F = _as_float_array(self.node_F, "node_F").reshape(-1)
        if node_F.shape != (1,):
            raise InvalidInputError(f"node_F must have one entry, got {node_F.shape}")
        f_range = float(self.f_range)
        if not (np.isfinite(f_range) and f_range > 0.0):
            raise InvalidInputError(f"f_range must be finite and > 0, got {self.f_range!r}")
        object.__setattr__(self, "point", _readonly(point))
        object.__setattr__(self, "upper_value", _readonly(upper))
        object.__setattr__(self, "node_F", _readonly(np.abs(node_F)))
        object.__setattr__(self, "f_range", f_range)

    n_segments = 0
    length = 0.0
    E_int = 0.0

    @property
    def dim(self) -> int:
        return self.point.shape[0]

    @property
    def nodes(self) -> np.ndarray:
        """The point as a (1, dim) node array."""
        return self.point[None, :]

    @property
    def V(self) -> np.ndarray:
        return np.zeros((0, self.dim))

    @property
    def E_ext(self) -> float:
        return float(self.node_F[0] ** 2)

    @property
    def rel_F_max(self) -> float:
        return float(self.node_F[0] / self.f_range)

    @property
    def ok(self) -> bool:
        return self.rel_F_max < NODE_F_TOL

    def z(self, s: Any) -> np.ndarray:
        """The point, broadcast: (dim,) for scalar ``s``, else (n, dim)."""
        s_arr = _as_float_array(s, "s")
        if s_arr.ndim == 0:
            return np.array(self.point)
        return np.tile(self.point, (np.atleast_1d(s_arr).shape[0], 1))

    def dz(self, s: Any) -> np.ndarray:
        """Zero tangent, shaped like :meth:`z`."""
        return np.zeros_like(self.z(s))

    def closest_s(self, y: Any) -> float | np.ndarray:
        """Always 0 (the only parameter value); (n,) zeros for (n, dim) input."""
        Y = _as_float_array(y, "y")
        return 0.0 if Y.ndim <= 1 else np.zeros(Y.shape[0])

    def z_casadi(self, s: Any) -> Any:
        """The point as a constant (dim × 1) CasADi ``DM``."""
        return ca.DM(self.point)

    def dz_casadi(self, s: Any) -> Any:
        return ca.DM.zeros(self.dim, 1)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Plain arrays for npz/JSON (see :meth:`BoundaryCurve.to_arrays`)."""
        return {
            "kind": np.array("point"),
            "point": np.array(self.point),
            "upper_value": np.array(self.upper_value),
            "node_F": np.array(self.node_F),
            "f_range": np.array(self.f_range),
        }

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, Any]) -> "BoundaryPoint":
        """Inverse of :meth:`to_arrays`; raises ModelFormatError on bad records."""
        _check_kind(arrays, "point")
        try:
            return cls(arrays["point"], arrays["upper_value"], arrays["node_F"], arrays["f_range"])
        except (InvalidInputError, KeyError, TypeError, ValueError) as exc:
            raise ModelFormatError(f"bad boundary point record: {exc}") from None

    def summary(self) -> dict[str, Any]:
        return {
            "kind": "point",
            "n_nodes": 1,
            "length": 0.0,
            "E_int": 0.0,
            "E_ext": self.E_ext,
            "rel_F_max": self.rel_F_max,
            "ok": self.ok,
        }


Boundary = Union[BoundaryCurve, BoundaryPoint]



def boundary_from_arrays(arrays: Mapping[str, Any]) -> Boundary:
    """Rebuild a :class:`BoundaryCurve` or :class:`BoundaryPoint` from its arrays.

    Raises
    ------
    ModelFormatError
        Unknown kind or a malformed record.

    Example
    -------
    >>> p = BoundaryPoint(np.array([0.4]), np.array([0.5]), np.zeros(1), 1.0)
    >>> boundary_from_arrays(p.to_arrays()).point
    array([0.4])
    """
    if not isinstance(arrays, Mapping) or "kind" not in arrays:
        raise ModelFormatError("boundary record has no 'kind'")
    kind = str(np.asarray(arrays["kind"]).item())
    if kind == "curve":
        return BoundaryCurve.from_arrays(arrays)
    if kind == "point":
        return BoundaryPoint.from_arrays(arrays)
    raise ModelFormatError(f"unknown boundary kind {kind!r}")
