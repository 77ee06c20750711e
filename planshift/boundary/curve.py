"""Node curves on a mode boundary: the geometry of paper III-E (III.13–III.20).

A boundary curve is ``L`` quadratic segments through ``L + 1`` nodes
``q_0 … q_L`` (III.13)::

    z^(k)(p') = q_k + v1_k p' + v2_k p'^2,      p' ∈ [0, 1]

joined with continuous position (III.14) and tangent (III.15).  Those
``2L - 1`` linear conditions on the ``2L`` coefficient vectors leave one degree
of freedom per coordinate; like the paper we take the minimum-norm solution
``V = A^T (A A^T)^{-1} Q = A^† Q`` (III.16–III.19).  ``V`` is therefore a fixed
*linear* map of the node positions, which is what lets the fitter in
:mod:`planshift.boundary.fit` write ``E_int`` as a quadratic form in the nodes.
The global parameter is ``s ∈ [0, L]`` with ``z(s) = z^(k)(s - k)`` (III.20).

Fitting lives in :mod:`planshift.boundary.fit`; this module is numpy + CasADi
expression building only, and holds the two result types:

* :class:`BoundaryCurve` — a 1-D boundary (lower group 2-D or more);
* :class:`~planshift.boundary.point.BoundaryPoint` — the 0-D boundary of DESIGN point 8 (lower group on
  one line), with the same interface where it means something.

Both serialise to plain arrays (:meth:`~BoundaryCurve.to_arrays`) for the
no-pickle JSON/npz model and back (:func:`~planshift.boundary.point.boundary_from_arrays`).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Any, Mapping

import casadi as ca
import numpy as np

from planshift.errors import InvalidInputError, ModelFormatError

__all__ = [
    "BoundaryCurve",
    "segment_coefficients",
    "curvature_map",
    "NODE_F_TOL",
]

#: The acceptance check of issue 5: every node must have ``|F|`` below this
#: fraction of F's range over the data.
NODE_F_TOL = 0.05

# Gauss–Legendre rule for the arc length of each quadratic segment.  |z'| is
# the square root of a quadratic in p', smooth on [0, 1], so 8 points are
# exact to ~1e-12 for any segment that does not nearly fold back on itself.
_GL_P, _GL_W = np.polynomial.legendre.leggauss(8)
_GL_P = 0.5 * (_GL_P + 1.0)
_GL_W = 0.5 * _GL_W

# closest_s: samples per segment for the global search before Newton polish.
_CLOSEST_SAMPLES = 16


@functools.lru_cache(maxsize=64)
def _pinv_maps(n_segments: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows of ``A^†`` that give ``v1`` and ``v2`` from the node differences.

    The paper's ``A`` (III.17–III.18) acts on ``V`` stacked per segment as
    ``[v1_0, v2_0, v1_1, v2_1, …]`` and is ``A_s ⊗ I_dim`` for a scalar
    ``(2L-1) × 2L`` matrix ``A_s``; the pseudo-inverse factors the same way, so
    one scalar pseudo-inverse serves every coordinate.  ``Q`` is
    ``[Δq_0 … Δq_{L-1}; 0 … 0]`` (III.16, III.19), so only the first ``L``
    columns of ``A_s^†`` matter.
    """
    L = n_segments
    A = np.zeros((2 * L - 1, 2 * L))
    for k in range(L):  # III.14: q_k + v1_k + v2_k = q_{k+1}
        A[k, 2 * k] = 1.0
        A[k, 2 * k + 1] = 1.0
    for k in range(L - 1):  # III.15: v1_k + 2 v2_k = v1_{k+1}
        A[L + k, 2 * k] = 1.0
        A[L + k, 2 * k + 1] = 2.0
        A[L + k, 2 * k + 2] = -1.0
    # A has full row rank (each III.15 row brings in a new v1_{k+1}), so the
    # paper's explicit A^T (A A^T)^{-1} is well defined.
    A_pinv = A.T @ np.linalg.solve(A @ A.T, np.eye(2 * L - 1))
    P = A_pinv[:, :L]
    P1 = np.ascontiguousarray(P[0::2])
    P2 = np.ascontiguousarray(P[1::2])
    P1.setflags(write=False)
    P2.setflags(write=False)
    return P1, P2


def segment_coefficients(nodes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Minimum-norm C1 coefficients ``v1, v2`` for given nodes (III.16–III.19).

    Parameters
    ----------
    nodes : ndarray, shape (L + 1, dim)
        Node positions ``q_0 … q_L``, ``L ≥ 1``.

    Returns
    -------
    v1, v2 : ndarray, shape (L, dim)
        Row ``k`` holds ``v1_k`` and ``v2_k`` of segment ``k`` (III.13).

    Example
    -------
    >>> v1, v2 = segment_coefficients(np.array([[0., 0.], [1., 0.], [2., 0.]]))
    >>> np.allclose(v2, 0.0)  # a straight, evenly spaced curve has no bend
    True
    """
    nodes = np.asarray(nodes, dtype=float)
    P1, P2 = _pinv_maps(nodes.shape[0] - 1)
    dq = np.diff(nodes, axis=0)
    return P1 @ dq, P2 @ dq


def curvature_map(n_segments: int) -> np.ndarray:
    """Matrix ``G`` (L × (L+1)) with ``v2 = G @ nodes``.

    ``E_int = 4 Σ_k ‖v2_k‖² = 4 ‖G q‖²`` (III.23) is then a quadratic form in
    the node positions, which the fitter hands to CasADi directly.
    """
    _, P2 = _pinv_maps(n_segments)
    D = np.zeros((n_segments, n_segments + 1))
    idx = np.arange(n_segments)
    D[idx, idx] = -1.0
    D[idx, idx + 1] = 1.0
    return P2 @ D


def _as_float_array(value: Any, name: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{name} must be numeric: {exc}") from None
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{name} contains NaN or inf")
    return arr


def _readonly(arr: np.ndarray) -> np.ndarray:
    arr = np.array(arr, dtype=float, copy=True)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class BoundaryCurve:
    """One component of a 1-D mode boundary in the lower group's space.

    Construct it with :func:`planshift.boundary.fit.fit_boundary`, or directly from
    nodes (the coefficients are derived, never stored separately, so a curve
    cannot be internally inconsistent).

    Parameters
    ----------
    nodes : ndarray, shape (L + 1, dim)
        Node positions ``q_0 … q_L``; ``q_0`` and ``q_L`` are observed
        boundary data (the fitter fixes them there, as in the paper).
    upper_value : ndarray, shape (m,)
        The discretised upper-group value ``y_d^(j)`` this curve belongs to
        (III.24).
    node_F : ndarray, shape (L + 1,)
        ``|F([q_k; y_d])|`` at each node.
    f_range : float
        Range of ``F`` over the data region, the yardstick of the check.

    Attributes
    ----------
    v1, v2 : ndarray, shape (L, dim)
        Segment coefficients of III.13 (minimum-norm solution V = A†Q).

    Example
    -------
    >>> c = BoundaryCurve(np.array([[0., 0.], [1., 1.], [2., 0.]]),
    ...                   np.array([0.5]), np.zeros(3), 1.0)
    >>> c.z(1.0)
    array([1., 1.])
    """

    nodes: np.ndarray
    upper_value: np.ndarray
    node_F: np.ndarray
    f_range: float
    v1: np.ndarray = field(init=False, repr=False)
    v2: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        nodes = _as_float_array(self.nodes, "nodes")
        if nodes.ndim != 2 or nodes.shape[0] < 2 or nodes.shape[1] < 2:
            raise InvalidInputError(
                f"nodes must have shape (L+1, dim) with L ≥ 1 and dim ≥ 2, got {nodes.shape}"
            )
        upper = _as_float_array(self.upper_value, "upper_value").reshape(-1)
        node_F = _as_float_array(self.node_F, "node_F").reshape(-1)
        if node_F.shape[0] != nodes.shape[0]:
            raise InvalidInputError(
                f"node_F has {node_F.shape[0]} entries for {nodes.shape[0]} nodes"
            )
        f_range = float(self.f_range)
        if not (np.isfinite(f_range) and f_range > 0.0):
            raise InvalidInputError(f"f_range must be finite and > 0, got {self.f_range!r}")
        v1, v2 = segment_coefficients(nodes)
        object.__setattr__(self, "nodes", _readonly(nodes))
        object.__setattr__(self, "upper_value", _readonly(upper))
        object.__setattr__(self, "node_F", _readonly(np.abs(node_F)))
        object.__setattr__(self, "f_range", f_range)
        object.__setattr__(self, "v1", _readonly(v1))
        object.__setattr__(self, "v2", _readonly(v2))

    # ------------------------------------------------------------ summary
    @property
    def n_segments(self) -> int:
        """``L``, the number of quadratic segments; ``s`` runs over [0, L]."""
        return self.nodes.shape[0] - 1

    @property
    def dim(self) -> int:
        """Dimension of the lower group's space."""
        return self.nodes.shape[1]

    @property
    def V(self) -> np.ndarray:
        """Coefficients stacked as in III.19: rows ``v1_0, v2_0, v1_1, …``.

        Shape (2L, dim); ``V.reshape(-1)`` is the paper's vector ``V``.
        """
        out = np.empty((2 * self.n_segments, self.dim))
        out[0::2] = self.v1
        out[1::2] = self.v2
        return out

    @property
    def E_int(self) -> float:
        """Internal (bending) energy ``4 Σ ‖v2_k‖²`` (III.22–III.23)."""
        return float(4.0 * np.sum(self.v2**2))

    @property
    def E_ext(self) -> float:
        """External energy ``Σ_k Φ(q_k) = Σ_k F²`` over all nodes (III.24).

        The paper sums k = 1…L; we include q_0 as well — the end nodes are
        fixed, so this only shifts the value by a constant.
        """
        return float(np.sum(self.node_F**2))

    @property
    def rel_F_max(self) -> float:
        """``max_k |F(q_k)| / f_range`` — the issue-5 check value."""
        return float(np.max(self.node_F) / self.f_range)

    @property
    def ok(self) -> bool:
        """True when every node has ``|F|`` below 5 % of F's range."""
        return self.rel_F_max < NODE_F_TOL

    @property
    def length(self) -> float:
        """Arc length ``∫_0^L ‖dz/ds‖ ds`` (Gauss–Legendre per segment)."""
        d = self.v1[:, None, :] + 2.0 * self.v2[:, None, :] * _GL_P[None, :, None]
        return float(np.sum(np.linalg.norm(d, axis=2) * _GL_W[None, :]))

    # ------------------------------------------------------------ evaluation
    def _split(self, s: Any) -> tuple[np.ndarray, np.ndarray, bool]:
        s_arr = _as_float_array(s, "s")
        scalar = s_arr.ndim == 0
        s_arr = np.atleast_1d(s_arr)
        if s_arr.ndim != 1:
            raise InvalidInputError(f"s must be a scalar or a 1-D array, got shape {s_arr.shape}")
        L = self.n_segments
        tol = 1e-9 * max(1.0, L)
        if np.any(s_arr < -tol) or np.any(s_arr > L + tol):
            raise InvalidInputError(f"s must lie in [0, {L}]")
        s_arr = np.clip(s_arr, 0.0, L)
        # s = L belongs to the last segment at p' = 1 (III.20 is half-open).
        k = np.minimum(np.floor(s_arr).astype(int), L - 1)
        return k, s_arr - k, scalar

    def z(self, s: Any) -> np.ndarray:
        """Point on the curve, ``z(s)`` of III.20.

        Parameters
        ----------
        s : float or array_like, shape (n,)
            Curve parameter(s) in ``[0, L]``.

        Returns
        -------
        ndarray, shape (dim,) for scalar ``s``, else (n, dim)

        Raises
        ------
        InvalidInputError
            ``s`` outside ``[0, L]`` or not finite.
        """
        k, p, scalar = self._split(s)
        p = p[:, None]
        out = self.nodes[k] + self.v1[k] * p + self.v2[k] * p**2
        return out[0] if scalar else out

    def dz(self, s: Any) -> np.ndarray:
        """Tangent ``dz/ds = v1_k + 2 v2_k p'``; same shapes as :meth:`z`."""
        k, p, scalar = self._split(s)
        out = self.v1[k] + 2.0 * self.v2[k] * p[:, None]
        return out[0] if scalar else out

    def ddz(self, s: Any) -> np.ndarray:
        """Second derivative ``2 v2_k`` (piecewise constant); shapes as :meth:`z`."""
        k, _, scalar = self._split(s)
        out = 2.0 * self.v2[k]
        return out[0] if scalar else out

    def _closest_grid(self) -> tuple[np.ndarray, np.ndarray]:
        """The dense sample of :meth:`closest_s` (grid, z(grid)), computed once per curve.

        The curve is immutable and learning's transition labelling (III.27) asks for the
        nearest point of the same curves thousands of times.
        """
        cached = self.__dict__.get("_grid_cache")
        if cached is None:
            grid = np.linspace(0.0, self.n_segments, _CLOSEST_SAMPLES * self.n_segments + 1)
            cached = (grid, self.z(grid))
            object.__setattr__(self, "_grid_cache", cached)
        return cached

    def closest_s(self, y: Any) -> float | np.ndarray:
        """Parameter of the curve point nearest to ``y``.

        A dense sample (16 per segment) finds the right basin, then a few
        safeguarded Newton steps on ``(z(s) - y)·z'(s) = 0`` polish it.

        Parameters
        ----------
        y : array_like, shape (dim,) or (n, dim)

        Returns
        -------
        float, or ndarray of shape (n,)

        Example
        -------
        >>> c = BoundaryCurve(np.array([[0., 0.], [1., 0.], [2., 0.]]),
        ...                   np.zeros(1), np.zeros(3), 1.0)
        >>> round(c.closest_s([1.5, 3.0]), 6)
        1.5
        """
        Y = _as_float_array(y, "y")
        single = Y.ndim == 1
        Y = np.atleast_2d(Y)
        if Y.ndim != 2 or Y.shape[1] != self.dim:
            raise InvalidInputError(f"y must have shape ({self.dim},) or (n, {self.dim})")
        L = self.n_segments
        grid, Z = self._closest_grid()
        d2 = np.sum((Y[:, None, :] - Z[None, :, :]) ** 2, axis=2)
        s = grid[np.argmin(d2, axis=1)]
        best = np.min(d2, axis=1)
        h = 1.0 / _CLOSEST_SAMPLES
        lo, hi = np.maximum(s - h, 0.0), np.minimum(s + h, float(L))
        for _ in range(8):
            # s stays in [0, L] (clipped below), so the segment split is done once per
            # step for z, z' and z'' together -- the same arithmetic as z/dz/ddz
            k = np.minimum(np.floor(s).astype(int), L - 1)
            p = (s - k)[:, None]
            r = self.nodes[k] + self.v1[k] * p + self.v2[k] * p**2 - Y
            t = self.v1[k] + 2.0 * self.v2[k] * p
            g = np.sum(r * t, axis=1)
            gp = np.sum(t * t, axis=1) + np.sum(r * (2.0 * self.v2[k]), axis=1)
            step = np.where(gp > 1e-300, -g / np.where(gp > 1e-300, gp, 1.0), 0.0)
            s_new = np.clip(s + step, lo, hi)
            k = np.minimum(np.floor(s_new).astype(int), L - 1)
            p = (s_new - k)[:, None]
            d_new = np.sum((self.nodes[k] + self.v1[k] * p + self.v2[k] * p**2 - Y) ** 2, axis=1)
            better = d_new <= best
            s = np.where(better, s_new, s)
            best = np.where(better, d_new, best)
        return float(s[0]) if single else s

    # ------------------------------------------------------------ CasADi
    def z_casadi(self, s: Any) -> Any:
        """CasADi expression for ``z(s)``, piecewise through ``if_else``.

        For the planner's via-point NLP.  ``s`` is an SX/MX scalar (or a
        float); the result is a (dim × 1) expression of the same type.  Outside
        ``[0, L]`` the first/last segment polynomials extrapolate, so bound
        ``s`` to ``[0, L]`` in the NLP.

        Example
        -------
        >>> import casadi as ca
        >>> c = BoundaryCurve(np.array([[0., 0.], [1., 1.], [2., 0.]]),
        ...                   np.zeros(1), np.zeros(3), 1.0)
        >>> s = ca.SX.sym("s")
        >>> zf = ca.Function("z", [s], [c.z_casadi(s)])
        >>> np.allclose(np.array(zf(0.5)).ravel(), c.z(0.5))
        True
        """
        return self._casadi_piecewise(s, derivative=False)

    def dz_casadi(self, s: Any) -> Any:
        """CasADi expression for the tangent ``dz/ds`` (see :meth:`z_casadi`)."""
        return self._casadi_piecewise(s, derivative=True)

    def _casadi_piecewise(self, s: Any, *, derivative: bool) -> Any:
        def seg(k: int) -> Any:
            p = s - k
            if derivative:
                return ca.DM(self.v1[k]) + 2.0 * ca.DM(self.v2[k]) * p
            return ca.DM(self.nodes[k]) + ca.DM(self.v1[k]) * p + ca.DM(self.v2[k]) * p**2

        L = self.n_segments
        expr = seg(L - 1)
        for k in range(L - 2, -1, -1):
            expr = ca.if_else(s < k + 1, seg(k), expr)
        return expr

    # ------------------------------------------------------------ storage
    def to_arrays(self) -> dict[str, np.ndarray]:
        """Plain arrays for ``np.savez`` (no pickle) or JSON (``.tolist()``).

        ``v1``/``v2`` are not stored: they are a function of the nodes and are
        recomputed on load, so a stored curve cannot disagree with itself.
        """
        return {
            "kind": np.array("curve"),
            "nodes": np.array(self.nodes),
            "upper_value": np.array(self.upper_value),
            "node_F": np.array(self.node_F),
            "f_range": np.array(self.f_range),
        }

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, Any]) -> "BoundaryCurve":
        """Inverse of :meth:`to_arrays`; accepts arrays or JSON lists.

        Raises
        ------
        ModelFormatError
            Missing keys, wrong kind, wrong shapes or non-finite values.
        """
        _check_kind(arrays, "curve")
        try:
            return cls(arrays["nodes"], arrays["upper_value"], arrays["node_F"], arrays["f_range"])
        except (InvalidInputError, KeyError, TypeError, ValueError) as exc:
            raise ModelFormatError(f"bad boundary curve record: {exc}") from None

    def summary(self) -> dict[str, Any]:
        """JSON-friendly statistics of this curve."""
        return {
            "kind": "curve",
            "n_nodes": int(self.nodes.shape[0]),
            "length": self.length,
            "E_int": self.E_int,
            "E_ext": self.E_ext,
            "rel_F_max": self.rel_F_max,
            "ok": self.ok,
        }


def _check_kind(arrays: Mapping[str, Any], expected: str) -> None:
    if not isinstance(arrays, Mapping):
        raise ModelFormatError("a boundary record must be a mapping of arrays")
    try:
        kind = str(np.asarray(arrays["kind"]).item())
    except (KeyError, ValueError) as exc:
        raise ModelFormatError(f"boundary record has no valid 'kind': {exc}") from None
    if kind != expected:
        raise ModelFormatError(f"boundary record is a {kind!r}, expected {expected!r}")
