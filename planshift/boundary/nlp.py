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
value ``y_d``, ``f_range``, the weights) is an NLP *parameter*, so the solver
— whose construction (SX expansion, exact Hessian) costs far more than a
solve for an SVM with hundreds of support vectors — is built once per
``F`` and reused for every bin of a boundary.  Solvers are cached by the
identity of ``F`` (a reference is kept, so an id cannot be recycled), guarded
by a lock each, because one CasADi Function is not safe to call from two
threads at once.
"""
from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Mapping

import casadi as ca
import numpy as np

from planshift.boundary.curve import curvature_map
from planshift.errors import SolverError

__all__ = ["IPOPT_OK", "ipopt_options", "curve_solver", "point_solver", "project_solver", "solve"]

#: IPOPT return statuses accepted as a converged fit.
IPOPT_OK = ("Solve_Succeeded", "Solved_To_Acceptable_Level")

_CACHE_SIZE = 16
_cache: "OrderedDict[tuple, _Entry]" = OrderedDict()
_cache_lock = threading.Lock()


@dataclass
class _Entry:
    F: ca.Function  # keeps id(F) in the key valid
    solver: ca.Function
    lock: threading.Lock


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


def _key(kind: str, F: ca.Function, shape: tuple, opts: dict) -> tuple:
    return (kind, id(F), shape, tuple(sorted((k, repr(v)) for k, v in opts.items())))


def _cached(key: tuple, F: ca.Function, build) -> _Entry:
    with _cache_lock:
        entry = _cache.get(key)
        if entry is not None and entry.F is F:
            _cache.move_to_end(key)
            return entry
    solver = build()  # outside the lock: building can take a while
    entry = _Entry(F, solver, threading.Lock())
    with _cache_lock:
        _cache[key] = entry
        _cache.move_to_end(key)
        while len(_cache) > _CACHE_SIZE:
            _cache.popitem(last=False)
    return entry


def _nlpsol(name: str, nlp: dict, opts: dict) -> ca.Function:
    try:
        return ca.nlpsol(name, "ipopt", nlp, {**opts, "expand": True})
    except RuntimeError:
        # expand needs an SX form of every operation in F; fall back to MX.
        try:
            return ca.nlpsol(name, "ipopt", nlp, {**opts, "expand": False})
        except RuntimeError as exc:
            raise SolverError(f"could not build the IPOPT problem {name}: {exc}",
                              solver="ipopt", status="build_failed") from None


def curve_solver(F: ca.Function, Fc: ca.Function, n_nodes: int, dim: int, m: int,
                 opts: dict) -> _Entry:
    """Cached curve NLP for ``F`` (canonical form ``Fc``: x (n_x×1) ↦ scalar).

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
        Fk = Fc.map(L + 1)(ca.vertcat(Q, ca.repmat(upper, 1, L + 1)))
        E_ext = ca.sumsqr(Fk * inv_f)  # III.24, Φ = F², F made unit-free
        G = ca.DM(curvature_map(L))  # v2 = G q
        E_int = 4.0 * ca.sumsqr(ca.mtimes(Q, G.T))  # III.23
        nlp = {"x": ca.vec(W), "p": p, "f": w_ext * E_ext + w_int * E_int}  # III.21
        return _nlpsol(f"boundary_curve_L{L}", nlp, opts)

    return _cached(_key("curve", F, (n_nodes, dim, m), opts), F, build)


def point_solver(F: ca.Function, Fc: ca.Function, m: int, opts: dict) -> _Entry:
    """Cached 0-D NLP: minimise ``(F([y; y_d]) / f_range)²`` over scalar ``y``.

    Parameters ``p = [y_d; 1/f_range]``.
    """

    def build() -> ca.Function:
        y = ca.MX.sym("y", 1)
        p = ca.MX.sym("p", m + 1)
        f = Fc(ca.vertcat(y, p[0:m])) * p[m]
        return _nlpsol("boundary_point", {"x": y, "p": p, "f": ca.sumsqr(f)}, opts)

    return _cached(_key("point", F, (m,), opts), F, build)


def project_solver(F: ca.Function, Fc: ca.Function, dim: int, m: int, opts: dict) -> _Entry:
    """Cached projection NLP: ``min ‖(x - d)/ℓ‖²  s.t.  F([x; y_d]) / f_range = 0``.

    Parameters ``p = [d; y_d; 1/f_range; 1/ℓ]``.
    """

    def build() -> ca.Function:
        x = ca.MX.sym("x", dim)
        p = ca.MX.sym("p", dim + m + 2)
        d, upper = p[0:dim], p[dim:dim + m]
        inv_f, inv_l = p[dim + m], p[dim + m + 1]
        nlp = {"x": x, "p": p, "f": ca.sumsqr((x - d) * inv_l),
               "g": Fc(ca.vertcat(x, upper)) * inv_f}
        return _nlpsol("boundary_project", nlp, opts)

    return _cached(_key("project", F, (dim, m), opts), F, build)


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
