"""Fit node curves to a learned mode boundary (paper III-E, DESIGN points 7–8).

For one discretised value ``y_d`` of the upper group (a bin of the box
position, say) and the observed boundary data of that bin in the lower group's
space (the hand plane), :func:`fit_boundary` returns one
:class:`~planshift.boundary.curve.BoundaryCurve` per connected component of the
boundary — or a :class:`~planshift.boundary.point.BoundaryPoint` per component
when the lower group is 1-D (the boundary is then a point).

Per component the fitter

0. splits the data into components (single linkage on the minimum spanning
   tree: an edge is cut when it is longer than ``gap`` or when F at its
   midpoint is far from zero, i.e. it crosses the object between two faces);
1. orders the data along the component (longest path of its minimum spanning
   tree) and takes the two extremes as the end nodes ``q_0``, ``q_L`` — the
   paper keeps the end nodes "constrained to the nearest observed data".
   Beyond the paper: when the learned F itself puts such a datum off the
   boundary (``|F| > 2.5 %`` of its range), the end node is the nearest point
   of ``F = 0`` to the datum instead, so that one noisy observation cannot
   fail the 5 % check;
2. initialises the interior nodes evenly along the (smoothed) data;
3. minimises ``E = α_ext E_ext + α_int E_int`` (III.21) over the interior
   nodes as one CasADi NLP solved by IPOPT (DESIGN point 7; the paper iterates
   plain gradient descent III.25 instead).  ``E_ext = Σ Φ(q_k)`` with
   ``Φ = F²`` (III.24) uses the symbolic SVM function, and ``E_int =
   4 Σ ‖v2_k‖²`` (III.23) is a quadratic form in the nodes because ``V = A^† Q``
   is linear in them (III.16–III.19).

Scale: an SVM's ``F`` has arbitrary units and the hand plane has metres, so
the NLP sees ``F / f_range`` and lengths divided by the component's length; the
default weights are then unit-free.  Reported energies (``E_ext``, ``E_int``)
are in the original units, as the paper defines them.

Orientation (2-D): each curve runs so that mode i's side (``F > 0``) is on the
left of increasing ``s``.  This makes ``s`` comparable across bins of the upper
group, which the reach database discretises.
"""
from __future__ import annotations

from typing import Any, Mapping, Sequence

import casadi as ca
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import (
    connected_components,
    minimum_spanning_tree,
    shortest_path,
)
from scipy.spatial.distance import cdist

from planshift.boundary.curve import NODE_F_TOL, BoundaryCurve, segment_coefficients
from planshift.boundary.nlp import Discriminant, curve_solver, point_solver, project_solver, solve
from planshift.boundary.nlp import ipopt_options as _ipopt_options
from planshift.boundary.point import Boundary, BoundaryPoint, boundary_from_arrays
from planshift.boundary.svm.estimator import BoundarySVM
from planshift.errors import InvalidInputError, SolverError

__all__ = [
    "BoundaryCurve",
    "BoundaryPoint",
    "boundary_from_arrays",
    "boundary_stats",
    "fit_boundary",
    "segment_coefficients",
]

# Default gap of the single-linkage split, in units of the median MST edge.
# Uniform random samples along a curve have a largest spacing of about
# ln(n)/ln(2) median spacings (≈ 5.6 at n = 50), so 8 rarely over-splits one arc;
# faces that are closer than that are separated by the midpoint test instead.
_GAP_MEDIAN_FACTOR = 8.0

# Margin around the data, as a fraction of its largest extent: the region over
# which F's range is measured and the box the nodes must stay in.
_MARGIN = 0.25

# An end node stays on its observed datum (the paper) when |F| there is below
# this fraction of f_range — half the 5 % acceptance; otherwise the learned F
# disagrees with that observation and the end node moves to the nearest point
# of F = 0 instead, so that one noisy datum cannot fail the whole check.
_END_F_TOL = 0.5 * NODE_F_TOL


def fit_boundary(
    F: ca.Function,
    upper_value: Any,
    data_lower: Any,
    *,
    n_nodes: int = 9,
    alpha_ext: float = 1.0,
    alpha_int: float = 0.05,
    gap: float | None = None,
    split_tol: float = 0.15,
    f_range: float | None = None,
    min_points: int | None = None,
    ipopt_options: Mapping[str, Any] | None = None,
) -> list[Boundary]:
    """Parameterise the boundary ``F = 0`` of one upper-group bin (III-E).

    Parameters
    ----------
    F : casadi.Function or fitted BoundarySVM
        The SVM discrimination function: one input ``x = [y_lower; y_upper]``
        (``dim + m`` entries, any shape with that many elements), scalar
        output; ``F > 0`` on mode i's side, ``F < 0`` on mode j's.  Pass the
        fitted :class:`~planshift.boundary.svm.estimator.BoundarySVM` itself
        when you have it: its NLPs are then built from its vectorised kernel
        expansion (:mod:`planshift.boundary.nlp`), at a cost that does not
        grow with its support vectors.
    upper_value : float or array_like, shape (m,)
        The discretised upper-group value ``y_d^(j)`` (III.24), e.g. the bin
        centre of the box position.
    data_lower : array_like, shape (n, dim) (or (n,) for dim = 1)
        Observed boundary points of this bin, lower-group coordinates.
    n_nodes : int, default 9
        Nodes per curve, ``L + 1`` (so ``L = n_nodes - 1`` segments); ≥ 3.
        Prefer odd values: with an odd number of segments the paper's
        minimum-norm ``V = A^† Q`` makes the speed along the curve alternate
        from segment to segment (the geometry is still fine).
    alpha_ext, alpha_int : float
        Weights of III.21, applied to the normalised energies
        ``Σ (F/f_range)²`` and ``E_int / ℓ²`` (ℓ = component length).
    gap : float, optional
        Single-linkage threshold: boundary points farther apart than ``gap``
        are in different components.  Default: 8 × the median minimum-
        spanning-tree edge length of the data.
    split_tol : float, default 0.15
        Two neighbouring points are also split when ``|F|`` at their midpoint
        exceeds the larger ``|F|`` at the two points by ``split_tol · f_range``
        — e.g. the segment from the box's left face to its right face runs
        through the box, far from ``F = 0``.
    f_range : float, optional
        Range of ``F`` used as its scale and for the 5 % check.  Default: the
        range of ``F`` over a grid spanning the data's bounding box plus a 25 %
        margin (pass the range over the SVM training data if you have it).
    min_points : int, optional
        Components with fewer (distinct) points are dropped as outliers.
        Default 3 for curves (dim ≥ 2), 1 for points (dim = 1).
    ipopt_options : mapping, optional
        Extra IPOPT options (without the ``ipopt.`` prefix), e.g.
        ``{"max_iter": 200}``.  Output is silenced regardless.

    Returns
    -------
    list of BoundaryCurve (dim ≥ 2) or BoundaryPoint (dim = 1)
        One per component, ordered by the lexicographic order of the
        components' centroids (components of 1-D data that converge to the
        same root are reported once).  Check ``.ok`` / :func:`boundary_stats` for the
        5 % node criterion; a failed check is reported, not raised.

    Raises
    ------
    InvalidInputError
        ``F`` is neither a one-input scalar ``casadi.Function`` of the right size
        nor a BoundarySVM,
        data contain NaN/inf, too few points, bad parameters, ``F`` is not
        finite or constant over the data region.
    NotFittedError
        ``F`` is a BoundarySVM that has not been fitted.
    SolverError
        IPOPT did not converge (``solver="ipopt"``, ``status`` its return
        status), or CasADi failed while evaluating the NLP.

    Example
    -------
    >>> import casadi as ca
    >>> x = ca.SX.sym("x", 3)       # [hand x, hand y, box q]
    >>> F = ca.Function("F", [x], [0.01 - (x[0] - x[2])**2 - x[1]**2])
    >>> a = np.linspace(-1.0, 1.0, 20)
    >>> data = np.c_[0.5 + 0.1 * np.cos(a), 0.1 * np.sin(a)]
    >>> [c] = fit_boundary(F, 0.5, data)
    >>> c.ok
    True
    """
    D, F_eval, F_grad, dim, upper = _canonical_F(F, upper_value, data_lower)
    data = _check_data(data_lower, dim)
    if isinstance(n_nodes, bool) or not isinstance(n_nodes, (int, np.integer)) or n_nodes < 3:
        raise InvalidInputError(f"n_nodes must be an integer ≥ 3, got {n_nodes!r}")
    alpha_ext = _positive("alpha_ext", alpha_ext)
    alpha_int = _positive("alpha_int", alpha_int)
    split_tol = _positive("split_tol", split_tol)
    gap = None if gap is None else _positive("gap", gap)
    if min_points is None:
        min_points = 1 if dim == 1 else 3
    if min_points < (1 if dim == 1 else 2):
        raise InvalidInputError(
            f"min_points must be ≥ {1 if dim == 1 else 2} for a {dim}-D lower group, got {min_points!r}"
        )

    # Duplicates carry no information and would be zero-weight (= missing)
    # edges in the MST; np.unique also sorts, which makes everything below
    # independent of the order the data came in.
    data = np.unique(data, axis=0)
    if data.shape[0] < min_points:
        raise InvalidInputError(
            f"need at least {min_points} distinct boundary points, got {data.shape[0]}"
        )

    lo_box, hi_box = _box(data)
    if f_range is None:
        f_range = _estimate_f_range(F_eval, data, lo_box, hi_box)
    else:
        f_range = _positive("f_range", f_range)

    comps = _components(data, F_eval, f_range, gap, split_tol)
    comps = [c for c in comps if c.shape[0] >= min_points]
    if not comps:
        raise InvalidInputError(
            f"no boundary component has {min_points} or more points; too few boundary data"
        )

    opts = _ipopt_options(ipopt_options)
    out: list[Boundary] = []
    for idx, comp in enumerate(comps):
        pts = data[comp]
        if dim == 1:
            p = _fit_point(D, F_eval, upper, pts, f_range, opts, idx)
            # Two components that find the same root were one boundary point
            # (split by noise): keep it once.
            tol = 1e-6 * float(np.max(hi_box - lo_box))
            if all(abs(p.point[0] - o.point[0]) > tol for o in out):
                out.append(p)
        else:
            out.append(
                _fit_curve(D, F_eval, F_grad, upper, pts, f_range, n_nodes, alpha_ext, alpha_int,
                           opts, idx)
            )
    return out


def boundary_stats(parts: Sequence[Boundary], tol: float = NODE_F_TOL) -> dict[str, Any]:
    """The issue-5 check and smoothness report for one bin's fitted boundary.

    Parameters
    ----------
    parts : sequence of BoundaryCurve / BoundaryPoint
        The output of :func:`fit_boundary`.
    tol : float, default 0.05
        Allowed ``max |F(q_k)| / f_range``.

    Returns
    -------
    dict
        ``n_components``, ``kinds``, ``max_rel_F`` (worst node over all parts),
        ``E_int`` (per part), ``E_int_total``, ``length`` (per part) and
        ``ok`` (every node below ``tol``) — all JSON-serialisable.

    Example
    -------
    >>> boundary_stats([BoundaryPoint(np.array([0.4]), np.zeros(1), np.zeros(1), 1.0)])["ok"]
    True
    """
    rel = [p.rel_F_max for p in parts]
    e_int = [float(p.E_int) for p in parts]
    max_rel = float(max(rel)) if rel else 0.0
    return {
        "n_components": len(parts),
        "kinds": ["point" if isinstance(p, BoundaryPoint) else "curve" for p in parts],
        "max_rel_F": max_rel,
        "E_int": e_int,
        "E_int_total": float(sum(e_int)),
        "length": [float(p.length) for p in parts],
        "ok": bool(parts) and max_rel < tol,
    }


# ---------------------------------------------------------------- validation
def _canonical_F(F: Any, upper_value: Any, data_lower: Any):
    """F as the NLPs (:class:`~planshift.boundary.nlp.Discriminant`) and the numeric
    steps see it, with ``dim`` and the upper value checked.

    An opaque Function is wrapped as ``x (n_x × 1) ↦ scalar`` so that ``map``
    and symbolic calls do not depend on whether its author chose a row or a
    column input; F and ∇F on data are then CasADi evaluations of it.  A
    fitted BoundarySVM is evaluated by its own numpy methods (the arithmetic
    of every other use of the model) and gives the NLPs its vectorised MX form.
    """
    if isinstance(F, BoundarySVM):
        F._check_fitted()
        n_x = int(F.n_features_in_)
    elif isinstance(F, ca.Function):
        if F.n_in() != 1 or F.n_out() < 1 or F.numel_out(0) != 1:
            raise InvalidInputError(
                f"F must have one input and a scalar first output, got {F.n_in()} inputs, "
                f"output of {F.numel_out(0) if F.n_out() else 0} elements"
            )
        n_x = F.numel_in(0)
    else:
        raise InvalidInputError(
            f"F must be a casadi.Function or a fitted BoundarySVM, got {type(F).__name__}")
    try:
        upper = np.asarray(upper_value, dtype=float).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"upper_value must be numeric: {exc}") from None
    if not np.all(np.isfinite(upper)):
        raise InvalidInputError("upper_value contains NaN or inf")
    dim = n_x - upper.size
    try:
        shape = np.shape(data_lower)
    except Exception:  # ragged input; _check_data reports it properly
        shape = ()
    got = 1 if len(shape) == 1 else (shape[1] if len(shape) == 2 else None)
    if dim < 1 or (got is not None and got != dim):
        raise InvalidInputError(
            f"F takes {n_x} inputs but upper_value has {upper.size} and data_lower rows "
            f"have {got}; expected x = [y_lower; y_upper]"
        )
    if isinstance(F, BoundarySVM):
        def rows(points: np.ndarray) -> np.ndarray:
            pts = np.atleast_2d(points)
            return np.hstack([pts, np.repeat(upper[None, :], pts.shape[0], axis=0)])

        return (Discriminant.of_svm(F), lambda pts: F.decision_function(rows(pts)),
                lambda pts: F.gradient(rows(pts))[:, :dim], dim, upper)
    x = ca.MX.sym("x", n_x)
    Fc = ca.Function("F_canonical", [x], [ca.reshape(F(ca.reshape(x, F.size_in(0)))[0], 1, 1)])
    return Discriminant.of_function(Fc, F), _numeric_F(Fc, upper), _grad_lower(Fc, upper, dim), dim, upper


def _positive(name: str, value: Any) -> float:
    try:
        val = float(value)
    except (TypeError, ValueError):
        raise InvalidInputError(f"{name} must be a number, got {value!r}") from None
    if not (np.isfinite(val) and val > 0.0):
        raise InvalidInputError(f"{name} must be finite and > 0, got {value!r}")
    return val


def _check_data(data_lower: Any, dim: int) -> np.ndarray:
    try:
        data = np.asarray(data_lower, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"data_lower must be a numeric (n, dim) array: {exc}") from None
    if data.ndim == 1 and dim == 1:
        data = data[:, None]
    if data.ndim != 2 or data.shape[1] != dim:
        raise InvalidInputError(f"data_lower must have shape (n, {dim}), got {data.shape}")
    if data.shape[0] == 0:
        raise InvalidInputError("data_lower is empty; too few boundary points")
    if not np.all(np.isfinite(data)):
        raise InvalidInputError("data_lower contains NaN or inf")
    return data


# ---------------------------------------------------------------- helpers
def _numeric_F(Fc: ca.Function, upper: np.ndarray):
    """Vectorised numeric F over lower-group points at the fixed upper value."""

    def evaluate(points: np.ndarray) -> np.ndarray:
        pts = np.atleast_2d(points)
        X = np.vstack([pts.T, np.repeat(upper[:, None], pts.shape[0], axis=1)])
        try:
            vals = np.asarray(Fc.map(pts.shape[0])(X)).reshape(-1)
        except RuntimeError as exc:
            raise InvalidInputError(f"F could not be evaluated: {exc}") from None
        return vals

    return evaluate


def _box(data: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bounding box plus a margin of 25 % of the largest extent (at least a
    small absolute margin, so that a single point still has a region)."""
    lo, hi = data.min(axis=0), data.max(axis=0)
    ext = float(np.max(hi - lo))
    margin = _MARGIN * ext if ext > 0 else 0.05 * (1.0 + float(np.max(np.abs(data))))
    return lo - margin, hi + margin


def _estimate_f_range(F_eval, data: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    dim = data.shape[1]
    per_axis = {1: 201, 2: 41}.get(dim, max(3, int(round(4000 ** (1.0 / dim)))))
    axes = [np.linspace(lo[i], hi[i], per_axis) for i in range(dim)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, dim)
    vals = F_eval(np.vstack([grid, data]))
    if not np.all(np.isfinite(vals)):
        raise InvalidInputError("F is not finite over the boundary data region")
    rng = float(vals.max() - vals.min())
    if not rng > 0.0:
        raise InvalidInputError("F is constant over the boundary data region; no boundary to fit")
    return rng


def _mst(points: np.ndarray):
    """Minimum spanning tree (scipy sparse) of distinct points."""
    return minimum_spanning_tree(cdist(points, points)).tocoo()


def _components(data, F_eval, f_range, gap, split_tol) -> list[np.ndarray]:
    """Single-linkage components: cut MST edges that are longer than ``gap``
    or whose midpoint is far from ``F = 0``.  Deterministic: sorted input,
    components ordered by centroid."""
    n = data.shape[0]
    if n == 1:
        if not np.isfinite(F_eval(data)[0]):
            raise InvalidInputError("F is not finite at the boundary data")
        return [np.array([0])]
    tree = _mst(data)
    i, j, w = tree.row, tree.col, tree.data
    if gap is None:
        gap = _GAP_MEDIAN_FACTOR * float(np.median(w))
    # |F| at the midpoint is compared with |F| at the two ends, so noisy data
    # (all a little off F = 0) are not split; only a midpoint much farther from
    # the boundary than both ends — across the object between two faces — is.
    f_abs = np.abs(F_eval(data))
    if not np.all(np.isfinite(f_abs)):
        raise InvalidInputError("F is not finite at the boundary data")
    mid_F = np.abs(F_eval(0.5 * (data[i] + data[j])))
    keep = (w <= gap) & (mid_F - np.maximum(f_abs[i], f_abs[j]) <= split_tol * f_range)
    graph = coo_matrix((np.ones(int(keep.sum())), (i[keep], j[keep])), shape=(n, n))
    n_comp, labels = connected_components(graph, directed=False)
    comps = [np.flatnonzero(labels == c) for c in range(n_comp)]
    comps.sort(key=lambda c: tuple(data[c].mean(axis=0)))
    return comps


def _backbone(points: np.ndarray) -> np.ndarray:
    """Indices of the longest path through the component's MST, end to end.

    Its two ends are the extremes of the boundary arc, which become the fixed
    end nodes; the path itself orders the data for initialisation.
    """
    n = points.shape[0]
    tree = _mst(points)
    sym = tree + tree.T
    d0 = shortest_path(sym, directed=False, indices=0)
    a = int(np.argmax(d0))
    da, pred = shortest_path(sym, directed=False, indices=a, return_predecessors=True)
    b = int(np.argmax(da))
    path = [b]
    while path[-1] != a:
        path.append(int(pred[path[-1]]))
        if len(path) > n:  # cannot happen on a tree; guard against a cycle
            break
    return np.array(path[::-1])


def _initial_nodes(path_pts: np.ndarray, n_nodes: int) -> tuple[np.ndarray, float]:
    """Nodes evenly spaced in arc length along the smoothed backbone.

    The paper starts its nodes "around the center of the boundary" and lets
    gradient descent spread them; starting them along the data puts IPOPT in
    the right basin for arcs of any length.  A running mean (window 5) takes
    the zig-zag of noisy data out of the backbone; the ends stay raw data.
    """
    m = path_pts.shape[0]
    smooth = path_pts.copy()
    if m > 2:
        for t in range(1, m - 1):
            w = min(2, t, m - 1 - t)
            smooth[t] = path_pts[t - w : t + w + 1].mean(axis=0)
    seg = np.linalg.norm(np.diff(smooth, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = float(cum[-1])
    targets = np.linspace(0.0, total, n_nodes)
    nodes = np.column_stack([np.interp(targets, cum, smooth[:, i]) for i in range(smooth.shape[1])])
    nodes[0], nodes[-1] = path_pts[0], path_pts[-1]
    return nodes, total


def _orient(F_eval_grad, path_pts: np.ndarray) -> bool:
    """True when the backbone should be reversed so that F > 0 lies left.

    Sums ``t × ∇F`` over the backbone (t its tangent); positive means F grows
    to the left.  Only defined in 2-D; elsewhere the lexicographically smaller
    end comes first.
    """
    if path_pts.shape[1] != 2 or path_pts.shape[0] < 2:
        return tuple(path_pts[-1]) < tuple(path_pts[0])
    t = np.gradient(path_pts, axis=0)
    g = F_eval_grad(path_pts)
    cross = float(np.sum(t[:, 0] * g[:, 1] - t[:, 1] * g[:, 0]))
    if abs(cross) <= 1e-12 * (np.sum(np.abs(t)) * np.sum(np.abs(g)) + 1e-300):
        return tuple(path_pts[-1]) < tuple(path_pts[0])
    return cross < 0.0


def _grad_lower(Fc: ca.Function, upper: np.ndarray, dim: int):
    """∂F/∂y_lower at lower-group points; its Jacobian Function is built on first use
    (once per call of fit_boundary, not per component)."""
    J: list = []

    def evaluate(points: np.ndarray) -> np.ndarray:
        if not J:
            x = ca.MX.sym("x", Fc.numel_in(0))
            J.append(ca.Function("dF", [x], [ca.jacobian(Fc(x), x)[:, :dim].T]))
        X = np.vstack([points.T, np.repeat(upper[:, None], points.shape[0], axis=1)])
        return np.asarray(J[0].map(points.shape[0])(X)).T

    return evaluate


# ---------------------------------------------------------------- fitting
def _fit_curve(D, F_eval, F_grad, upper, pts, f_range, n_nodes, alpha_ext, alpha_int, opts, idx):
    dim = pts.shape[1]
    L = n_nodes - 1
    path_pts = pts[_backbone(pts)]
    if _orient(F_grad, path_pts):
        path_pts = path_pts[::-1]
    init, ell = _initial_nodes(path_pts, n_nodes)
    if not ell > 0.0:
        raise InvalidInputError(f"boundary component {idx} has no extent")
    lo, hi = _box(pts)  # keep nodes near their data; F far away is SVM guesswork
    # End nodes: the two extreme observed data of the component (the paper),
    # unless F puts a datum off its own zero level (see _END_F_TOL).
    q0 = _end_node(D, F_eval, upper, path_pts[0], f_range, ell, lo, hi, opts)
    qL = _end_node(D, F_eval, upper, path_pts[-1], f_range, ell, lo, hi, opts)
    init[0], init[-1] = q0, qL

    entry = curve_solver(D, n_nodes, dim, upper.size, opts)
    args = {
        "x0": init[1:-1].reshape(-1),  # row k = node k+1 = column of W (vec)
        "lbx": np.tile(lo, L - 1),
        "ubx": np.tile(hi, L - 1),
        # Lengths are measured in units of the component length ℓ, so
        # α_int weighs E_int / ℓ² (unit-free, like (F / f_range)²).
        "p": np.concatenate([q0, qL, upper, [1.0 / f_range, alpha_ext, alpha_int / ell**2]]),
    }
    x = solve(entry, args, f"boundary component {idx}")
    nodes = np.vstack([q0, x.reshape(L - 1, dim), qL])
    return BoundaryCurve(nodes, upper, F_eval(nodes), f_range)


def _end_node(D, F_eval, upper, datum, f_range, ell, lo, hi, opts) -> np.ndarray:
    """The datum itself if F agrees it is on the boundary, else the nearest
    point of F = 0 to it (projection NLP); the datum if that projection fails."""
    if abs(float(F_eval(datum[None, :])[0])) <= _END_F_TOL * f_range:
        return datum
    entry = project_solver(D, datum.size, upper.size, opts)
    args = {"x0": datum, "lbx": lo, "ubx": hi, "lbg": 0.0, "ubg": 0.0,
            "p": np.concatenate([datum, upper, [1.0 / f_range, 1.0 / ell]])}
    try:
        return solve(entry, args, "an end-node projection")
    except SolverError:
        return datum  # no zero of F nearby: keep the paper's choice; the check reports it


def _fit_point(D, F_eval, upper, pts, f_range, opts, idx):
    """0-D boundary: minimise Φ = (F/f_range)² on the line — III.21 with
    ``E_int ≡ 0`` — started at the component's median, kept near its data."""
    entry = point_solver(D, upper.size, opts)
    lo, hi = _box(pts)
    args = {
        "x0": float(np.median(pts[:, 0])),
        "lbx": lo,
        "ubx": hi,
        "p": np.concatenate([upper, [1.0 / f_range]]),
    }
    point = solve(entry, args, f"boundary point {idx}").reshape(1)
    return BoundaryPoint(point, upper, F_eval(point[None, :]), f_range)
