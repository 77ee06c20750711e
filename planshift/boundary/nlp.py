"""The CasADi/IPOPT problems behind :func:`planshift.boundary.fit.fit_boundary`.

Two NLPs, both from paper III-E and both solved by IPOPT (DESIGN point 7 —
the paper uses plain gradient descent, III.25):

* curve: minimise ``w_ext Σ_k (F([q_k; y_d]) / f_range)² + w_int 4 ‖Q Gᵀ‖²``
  over the interior nodes ``q_1 … q_{L-1}`` with ``q_0, q_L`` fixed
  (III.21, III.23, III.24; ``v2 = G q`` from ``V = A^† Q``, III.16–III.19);
* point: minimise ``(F([y; y_d]) / f_range)²`` over a scalar ``y`` — the
  same energy with ``E_int ≡ 0``, for a boundary that is a point;
* projection: the point of ``F = 0`` nearest to an observed datum, for an end
  node whose datum the learned ``F`` puts off the boundary.

Everything that changes between bins and components (end nodes, the upper
value ``y_d``, ``f_range``, the weights) is an NLP *parameter*, so a solver is
built once per ``F`` and reused for every bin of a boundary.  How it is built
depends on what ``F`` is (:class:`Discriminant`):

* an opaque ``casadi.Function`` (a user's F): the NLP is SX-expanded with an
  exact SX Hessian — fast to solve, but its construction grows with the size
  of F's expression graph;
* a fitted :class:`~planshift.boundary.svm.estimator.BoundarySVM`: F over all
  nodes of a curve is one MX graph of matrix operations over every support
  vector (``BoundarySVM.casadi_expression``), not expanded, and the curve
  NLP's Hessian of the Lagrangian is handed to IPOPT as the sum of the two
  energies' Hessians taken apart (``hess_lag``): ``E_ext`` couples only the
  coordinates of one node, so CasADi's coloured AD needs a few sweeps for
  it where the sum's dense sparsity asks up to one per variable (``E_int``
  couples every node; its Hessian is constant).  Building is then independent of the number of support
  vectors (~0.01 s a solver, against 0.4–3 s expanded at 140–880), and the
  solves are faster too (bench/README.md, branch ``issue13l``).

Solvers are cached by what they were built from (an opaque Function by its
identity, a reference kept so the id cannot be recycled; an SVM by a digest of
its arrays), each guarded by a lock, because one CasADi Function is not safe
to call from two threads at once.
"""
from __future__ import annotations

import hashlib
import threading
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Callable, Mapping

import casadi as ca
import numpy as np

from planshift.boundary.curve import curvature_map
from planshift.errors import SolverError

__all__ = ["IPOPT_OK", "Discriminant", "ipopt_options", "curve_solver", "point_solver",
           "project_solver", "solve"]

#: IPOPT return statuses accepted as a converged fit.
IPOPT_OK = ("Solve_Succeeded", "Solved_To_Acceptable_Level")

_CACHE_SIZE = 16
_cache: "OrderedDict[tuple, _Entry]" = OrderedDict()
_cache_lock = threading.Lock()


@dataclass
class _Entry:
    held: Any  # what the key names (an opaque F keeps id(F) in the key valid)
    solver: ca.Function
    lock: threading.Lock


@dataclass(frozen=True)
class Discriminant:
    """F as the NLPs see it: F at every column of an MX matrix, and how to build.

    Attributes
    ----------
    key : tuple
        What the solver cache tells this F apart by.
    n_x : int
        Entries of ``x = [y_lower; y_upper]``.
    columns : callable
        ``X`` (MX, n_x × N) ↦ F at each column (MX, 1 × N).
    expand : bool
        True: SX-expand the NLPs (an opaque Function); False: keep the MX graph
        and hand IPOPT the curve NLP's Hessian by parts (an SVM).
    held : object
        Kept alive with the cached solvers (see ``key``).
    """

    key: tuple
    n_x: int
    columns: Callable[[Any], Any]
    expand: bool
    held: Any = None

    @classmethod
    def of_function(cls, Fc: ca.Function, F: ca.Function) -> "Discriminant":
        """An opaque F, canonical form ``Fc`` (x (n_x×1) ↦ scalar), mapped over columns."""
        def columns(X):
            return Fc(X) if X.shape[1] == 1 else Fc.map(X.shape[1])(X)

        return cls(("function", id(F)), Fc.numel_in(0), columns, True, F)

    @classmethod
    def of_svm(cls, svm) -> "Discriminant":
        """A fitted BoundarySVM: its vectorised kernel expansion (III.12), keyed by its arrays,
        so a refit in place is a new F and two boundaries with the same SVM share solvers."""
        h = hashlib.blake2b(digest_size=16)
        for arr in (svm._A, svm.dual_coef_, svm.scaler_.mean, svm.scaler_.scale,
                    np.array([svm.sigma_, svm.intercept_], float)):
            a = np.ascontiguousarray(arr, dtype=float)
            h.update(repr(a.shape).encode())
            h.update(a.tobytes())
        return cls(("svm", h.hexdigest()), int(svm.n_features_in_), svm.casadi_expression, False)


def ipopt_options(extra: Mapping[str, Any] | None) -> dict[str, Any]:
    """nlpsol options: silent IPOPT plus the caller's ``extra`` (unprefixed).

    ``print_level`` and ``sb`` from ``extra`` are ignored: output stays off.
    """
    opts: dict[str, Any] = {
        "ipopt.print_level": 0,
        "ipopt.sb": "yes",
        "ipopt.max_iter": 500,
        "print_time": False,
        "verbose": False,
    }
    for key, val in (extra or {}).items():
        if key in ("print_level", "sb"):
            continue
        opts[f"ipopt.{key}"] = val
    return opts


def _key(kind: str, D: Discriminant, shape: tuple, opts: dict) -> tuple:
    return (kind, D.key, shape, tuple(sorted((k, repr(v)) for k, v in opts.items())))


def _cached(key: tuple, D: Discriminant, build) -> _Entry:
    with _cache_lock:
        entry = _cache.get(key)
        if entry is not None and entry.held is D.held:
            _cache.move_to_end(key)
            return entry
    solver = build()  # outside the lock: building can take a while
    entry = _Entry(D.held, solver, threading.Lock())
    with _cache_lock:
        _cache[key] = entry
        _cache.move_to_end(key)
        while len(_cache) > _CACHE_SIZE:
            _cache.popitem(last=False)
    return entry


def _nlpsol(name: str, nlp: dict, opts: dict, expand: bool = True) -> ca.Function:
    try:
        return ca.nlpsol(name, "ipopt", nlp, {**opts, "expand": expand})
    except RuntimeError:
        if not expand:
            raise SolverError(f"could not build the IPOPT problem {name}",
                              solver="ipopt", status="build_failed") from None
        # expand needs an SX form of every operation in F; fall back to MX.
        try:
            return ca.nlpsol(name, "ipopt", nlp, {**opts, "expand": False})
        except RuntimeError as exc:
            raise SolverError(f"could not build the IPOPT problem {name}: {exc}",
                              solver="ipopt", status="build_failed") from None


def _hessian_by_parts(x, p, parts) -> ca.Function:
    """``hess_lag`` for an unconstrained NLP ``f = Σ w_i E_i``: ``σ Σ w_i ∇²E_i`` (upper triangle).

    CasADi would otherwise colour the Hessian of the sum, whose sparsity is that
    of its densest part; each part's own sparsity needs fewer AD sweeps.
    """
    lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", 0, 1)
    H = 0
    for w, E in parts:
        H = H + w * ca.hessian(E, x)[0]
    return ca.Function("nlp_hess_l", [x, p, lam_f, lam_g], [ca.triu(lam_f * H)],
                       ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"])


def curve_solver(D: Discriminant, n_nodes: int, dim: int, m: int, opts: dict) -> _Entry:
    """Cached curve NLP for ``F``.

    Decision variables: ``vec`` of the (dim × L-1) interior-node matrix.
    Parameters ``p = [q_0; q_L; y_d; 1/f_range; w_ext; w_int]``.
    """
    L = n_nodes - 1

    def build() -> ca.Function:
        W = ca.MX.sym("q", dim, L - 1)
        p = ca.MX.sym("p", 2 * dim + m + 3)
        q0, qL = p[0:dim], p[dim:2 * dim]
        upper = p[2 * dim:2 * dim + m]
        inv_f, w_ext, w_int = p[2 * dim + m], p[2 * dim + m + 1], p[2 * dim + m + 2]
        Q = ca.horzcat(q0, W, qL)  # dim × (L+1); end nodes fixed, as in the paper
        Fk = D.columns(ca.vertcat(Q, ca.repmat(upper, 1, L + 1)))
        E_ext = ca.sumsqr(Fk * inv_f)  # III.24, Φ = F², F made unit-free
        G = ca.DM(curvature_map(L))  # v2 = G q
        E_int = 4.0 * ca.sumsqr(ca.mtimes(Q, G.T))  # III.23
        x = ca.vec(W)
        nlp = {"x": x, "p": p, "f": w_ext * E_ext + w_int * E_int}  # III.21
        extra = {} if D.expand else {"hess_lag": _hessian_by_parts(x, p, [(w_ext, E_ext), (w_int, E_int)])}
        return _nlpsol(f"boundary_curve_L{L}", nlp, {**opts, **extra}, D.expand)

    return _cached(_key("curve", D, (n_nodes, dim, m), opts), D, build)


def point_solver(D: Discriminant, m: int, opts: dict) -> _Entry:
    """Cached 0-D NLP: minimise ``(F([y; y_d]) / f_range)²`` over scalar ``y``.

    Parameters ``p = [y_d; 1/f_range]``.
    """

    def build() -> ca.Function:
        y = ca.MX.sym("y", 1)
        p = ca.MX.sym("p", m + 1)
        f = D.columns(ca.vertcat(y, p[0:m])) * p[m]
        return _nlpsol("boundary_point", {"x": y, "p": p, "f": ca.sumsqr(f)}, opts, D.expand)

    return _cached(_key("point", D, (m,), opts), D, build)


def project_solver(D: Discriminant, dim: int, m: int, opts: dict) -> _Entry:
    """Cached projection NLP: ``min ‖(x - d)/ℓ‖²  s.t.  F([x; y_d]) / f_range = 0``.

    Parameters ``p = [d; y_d; 1/f_range; 1/ℓ]``.
    """

    def build() -> ca.Function:
        x = ca.MX.sym("x", dim)
        p = ca.MX.sym("p", dim + m + 2)
        d, upper = p[0:dim], p[dim:dim + m]
        inv_f, inv_l = p[dim + m], p[dim + m + 1]
        nlp = {"x": x, "p": p, "f": ca.sumsqr((x - d) * inv_l),
               "g": D.columns(ca.vertcat(x, upper)) * inv_f}
        return _nlpsol("boundary_project", nlp, opts, D.expand)

    return _cached(_key("project", D, (dim, m), opts), D, build)


def solve(entry: _Entry, args: dict, what: str) -> np.ndarray:
    """Run a cached solver; anything short of convergence is a SolverError.

    Raises
    ------
    SolverError
        ``status`` is IPOPT's return status (e.g. ``Maximum_Iterations_Exceeded``),
        or ``evaluation_failed`` when CasADi raised during the solve.
    """
    with entry.lock:
        try:
            sol = entry.solver(**args)
        except RuntimeError as exc:
            raise SolverError(f"IPOPT failed while fitting {what}: {exc}",
                              solver="ipopt", status="evaluation_failed") from None
        status = str(entry.solver.stats().get("return_status", "unknown"))
    if status not in IPOPT_OK:
        raise SolverError(f"IPOPT did not converge fitting {what}: {status}",
                          solver="ipopt", status=status)
    x = np.asarray(sol["x"]).reshape(-1)
    if not np.all(np.isfinite(x)):
        raise SolverError(f"IPOPT returned a non-finite solution for {what}",
                          solver="ipopt", status=status)
    return x
