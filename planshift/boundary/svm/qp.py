"""The Lagrangian-SVM dual QP of the mode-boundary SVM (paper III.9-III.10), solved by OSQP.

Paper III-C applies Lagrangian SVM (Mangasarian & Musicant 2001).  With the
Gaussian kernel K (III.7) the dual is

    minimise   1/2 w^T Q w - e^T w      subject to   w >= 0,
    Q = diag(1 / (nu c_k)) + D (K + b^2 e e^T) D,        D = diag(d),

which is III.9 with III.10 (H = D[A  -e]) kernelised, A A^T -> K.  The e e^T
term is the offset gamma of the separating surface folded into the kernel;
``b`` (``bias_scale``) is 1 in the paper.  The primal behind it is

    min  nu/2 sum_k c_k xi_k^2 + 1/2 (|u|^2 + gamma^2 / b^2)
    s.t. d_k (u . phi(a_k) - gamma) + xi_k >= 1,

i.e. a squared-hinge SVM whose offset is regularised too.  c_k are per-point
weights: the class weight (for unbalanced modes) times the number of original
points a kept point stands for (see :mod:`planshift.boundary.svm.working_set`).  The paper
has c_k = 1.

The classifier is F(x) = sum_k d_k w_k (K(x, a_k) + b^2), i.e. III.12 plus the
offset -gamma = b^2 e^T D w that III.12 as printed leaves out.

Only OSQP solves it, through its own Python interface (issue 13): one
workspace per dual, so that a tighter rerun continues from ADMM's iterate (primal
and dual) without a new set-up or factorisation, and a hard dual gets a
fallback that still uses OSQP (:func:`solve_lsvm_dual`).
"""
from __future__ import annotations

import contextlib
import io
import warnings
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import osqp

from planshift.errors import InvalidInputError, SolverError
from planshift.boundary.svm.kernel import matvec

RHO_FACTOR = 0.3
ADAPTIVE_RHO = True
ADAPTIVE_RHO_INTERVAL = 50
ADAPTIVE_RHO_TOLERANCE = 3.0
# statuses whose iterate is still a usable provisional answer
_PROVISIONAL_OK = ("solved inaccurate", "maximum iterations reached", "run time limit reached")
# A hard dual (large nu, importance weights: ADMM stalls) is not an error to the
# user: when the strict passes fail, the best iterate is accepted if its natural
# KKT residual -- the certificate, in margin units -- is below this, i.e. every
# margin d_k F(a_k) is right to a hundredth (the planner uses F's zero set, and a
# point's class flips only where |F| < that).  See the fallback in solve_lsvm_dual.
FALLBACK_KKT_TOL = 1e-2
_TRIU_CACHE: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}


def _triu_pattern(m: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Row indices, column indices and indptr of a dense upper triangle in CSC order."""
    pat = _TRIU_CACHE.get(m)
    if pat is None:
        # tril_indices is sorted by (r, c) with r >= c; read as (col=r, row=c) it is
        # the upper triangle sorted column by column, exactly CSC order.
        col, row = np.tril_indices(m)
        indptr = np.concatenate(([0], np.cumsum(np.arange(1, m + 1))))
        pat = (row.astype(np.int64), col.astype(np.int64), indptr.astype(np.int64))
        if m <= 4096:
            _TRIU_CACHE.clear()  # keep one pattern: the working-set size rarely changes
            _TRIU_CACHE[m] = pat
    return pat


def dense_triu_csc(Q: np.ndarray) -> sp.csc_matrix:
    """Upper triangle of a dense symmetric matrix as CSC (what OSQP reads)."""
    m = Q.shape[0]
    row, col, indptr = _triu_pattern(m)
    return sp.csc_matrix((Q[row, col], row, indptr), shape=(m, m))


def admm_rho(Q: np.ndarray, diag_min: float, factor: float = 0.3, iters: int = 8) -> float:
    """OSQP step size rho for this dual, from the spectrum of Q.

    ADMM on a bound-constrained QP needs about sqrt(lambda_max / lambda_min)
    iterations at the best rho, which lies near sqrt(lambda_max lambda_min).
    Here lambda_min >= min 1/(nu c_k) (the diagonal of III.10; the kernel part
    is PSD and nearly singular for a smooth kernel, so the bound is tight) and
    lambda_max comes from a few power iterations.  ``factor`` was measured on
    paper-like and shell data (bench/README.md): 0.15-0.45 of the geometric
    mean was within a factor 2 of the best iteration count over rho in 0.003-3.

    Examples
    --------
    >>> round(admm_rho(np.diag([1.0, 100.0]), 1.0), 3)
    3.0
    """
    v = np.ones(Q.shape[0]) / np.sqrt(Q.shape[0])
    lam = 1.0
    for _ in range(iters):
        u = matvec(Q, v)
        lam = float(np.linalg.norm(u))
        if lam == 0.0:
            return 0.1
        v = u / lam
    return float(factor * np.sqrt(lam * diag_min))


def lsvm_hessian(K: np.ndarray, d: np.ndarray, c: np.ndarray, nu: float,
                 bias_scale: float = 1.0) -> np.ndarray:
    """Q = diag(1/(nu c)) + D (K + b^2 e e^T) D  (III.10, kernelised).

    Parameters
    ----------
    K : (m, m) kernel matrix of the working set
    d : (m,) labels, +1 (lower mode i) / -1 (mode j)
    c : (m,) positive point weights
    nu : float, > 0
    bias_scale : float, b in the docstring of this module (paper: 1)

    Returns
    -------
    (m, m) symmetric positive-definite array.

    Examples
    --------
    >>> lsvm_hessian(np.eye(2), np.array([1.0, -1.0]), np.ones(2), 1.0)
    array([[ 3., -1.],
           [-1.,  3.]])
    """
    Q = K + bias_scale * bias_scale
    Q *= d[:, None]
    Q *= d[None, :]
    Q[np.diag_indices_from(Q)] += 1.0 / (nu * c)
    return Q


@dataclass
class LSVMSolution:
    """Outcome of one dual solve, able to check itself.

    Attributes
    ----------
    w : (m,) array
        Dual variables, projected onto w >= 0.
    status : str
        OSQP's status string (e.g. ``"solved"``).
    iterations : int
        ADMM iterations, summed over the continuation passes.
    polished : bool
        Whether OSQP's polishing step succeeded (then w is exact up to round-off).
    objective : float
        1/2 w^T Q w - e^T w.
    primal_residual : float
        max(0, -min w) before projection.
    dual_residual : float
        ||min(g, 0)||_inf with g = Q w - e: a positive w_k must have g_k = 0.
    complementarity : float
        max_k |w_k max(g_k, 0)|.
    natural_residual : float
        ||min(w, g)||_inf, zero exactly at the optimum of a bound-constrained QP.
        In units of the margin (the e in e^T w), so 1e-3 means margins are off by
        at most a thousandth.
    solve_time : float
        Seconds OSQP reported for set-up, solve and polish.
    passes : int
        OSQP calls made (1, or more when the KKT check asked for a tighter rerun).
    fallback : str
        ``""`` when the strict passes met ``kkt_tol``; otherwise which OSQP fallback
        gave the answer: ``"working-set restart"`` (natural residual within the
        requested tolerance), ``"looser certificate"`` or ``"restart"`` (within
        :data:`FALLBACK_KKT_TOL`).

    Examples
    --------
    >>> sol = solve_lsvm_dual(np.eye(2), np.array([1.0, -1.0]), np.ones(2), 1.0)
    >>> sol.is_optimal(1e-6), sol.status
    (True, 'solved')
    """

    w: np.ndarray = field(repr=False)
    status: str = ""
    iterations: int = 0
    polished: bool = False
    objective: float = 0.0
    primal_residual: float = 0.0
    dual_residual: float = 0.0
    complementarity: float = 0.0
    natural_residual: float = 0.0
    solve_time: float = 0.0
    passes: int = 1
    fallback: str = ""
    extras: dict = field(default_factory=dict, repr=False)

    def is_optimal(self, tol: float = 1e-3) -> bool:
        """True when the KKT conditions of the dual QP hold within ``tol``."""
        return (self.status == "solved" and self.primal_residual <= tol
                and self.natural_residual <= tol)

    def kkt(self) -> dict:
        """The KKT residuals as a dict (for reports and JSON)."""
        return {"primal": self.primal_residual, "dual": self.dual_residual,
                "complementarity": self.complementarity, "natural": self.natural_residual}


def _kkt(Q: np.ndarray, w_raw: np.ndarray) -> tuple[np.ndarray, dict]:
    w = np.maximum(w_raw, 0.0)
    g = matvec(Q, w) - 1.0
    res = {
        "primal_residual": float(max(0.0, -float(w_raw.min()))) if w_raw.size else 0.0,
        "dual_residual": float(np.abs(np.minimum(g, 0.0)).max()) if w.size else 0.0,
        "complementarity": float(np.abs(w * np.maximum(g, 0.0)).max()) if w.size else 0.0,
        "natural_residual": float(np.abs(np.minimum(w, g)).max()) if w.size else 0.0,
        "objective": float(0.5 * w @ (g - 1.0)),  # 1/2 wQw - ew = 1/2 w(g+1) - ew
    }
    return w, res


class _Workspace(osqp.OSQP):
    """``osqp.OSQP`` whose set-up factorises the KKT matrix once, at the requested rho.

    osqp-python 1.x's ``setup(..., rho=r)`` puts r in the settings its first
    factorisation uses and then calls ``update_rho(r)``, which factorises the same
    matrix again: on a dense 980-point dual of the 4x paper learn, 0.7 of 3.1 s
    (2.3 s of the 4x learn's 38).  Here rho reaches the settings only, while the
    C solver does not exist yet, so ``setup`` sees no ``rho`` keyword and makes
    no second call.
    """

    def __init__(self, rho: float | None):
        super().__init__()
        self._setup_rho = rho

    def update_settings(self, **kwargs):
        if self._solver is None and self._setup_rho is not None:
            kwargs.setdefault("rho", self._setup_rho)
        return super().update_settings(**kwargs)


def _osqp_workspace(Q: np.ndarray, settings: dict) -> osqp.OSQP:
    """An OSQP workspace for min 1/2 w^T Q w - e^T w, w >= 0 (one factorisation)."""
    m = Q.shape[0]
    settings = dict(settings)
    solver = _Workspace(settings.pop("rho", None))
    try:
        solver.setup(dense_triu_csc(Q), np.full(m, -1.0), sp.identity(m, format="csc"),
                     np.zeros(m), np.full(m, np.inf), **settings)
    except (ValueError, TypeError) as exc:  # OSQP setup error, e.g. non-convexity
        raise SolverError(f"OSQP could not set up the boundary SVM dual: {exc}",
                          solver="osqp", status="setup failed") from exc
    return solver


def _run(solver: osqp.OSQP) -> tuple[str, np.ndarray | None, object]:
    with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
        # OSQP warns about raise_error and may print about polishing even with
        # verbose off: keep stdout clean for the CLI and the service.
        warnings.simplefilter("ignore")
        res = solver.solve(raise_error=False)
    x = None if res.x is None else np.array(res.x, dtype=float)
    return str(res.info.status), x, res.info


def solve_lsvm_dual(K: np.ndarray, d: np.ndarray, c: np.ndarray, nu: float, *,
                    bias_scale: float = 1.0, initvals: np.ndarray | None = None,
                    eps: float = 1e-4, max_iter: int = 10000, polish: bool = True,
                    kkt_tol: float | None = 1e-3, max_passes: int = 5,
                    osqp_settings: dict | None = None, strict: bool = True,
                    fallback: bool = True) -> LSVMSolution:
    """Solve the LSVM dual (III.9) with OSQP and check the answer.

    OSQP's own stopping test is relative to the size of Q w, which for a
    kernel matrix can be large; so after OSQP reports ``solved`` we also check
    the natural KKT residual ||min(w, Qw - e)||_inf against ``kkt_tol`` and, if
    it is too large, rerun OSQP in the same workspace (ADMM continues from its
    primal and dual iterate, no new factorisation) with a tolerance ten times
    tighter (at most ``max_passes`` calls in all).

    When those passes fail (ADMM out of iterations, "solved inaccurate", or a
    residual still above ``kkt_tol``) and ``fallback`` is on, OSQP gets more
    chances, and an answer is accepted only with a certificate on all points:
    (1) a working-set restart -- OSQP on the best iterate's support and KKT
    violators, repeated (:func:`_working_set_restart`), accepted within
    ``kkt_tol``; (2) the best iterate so far, if its natural residual is at
    most :data:`FALLBACK_KKT_TOL`; (3) a restart in a fresh workspace with
    OSQP's Ruiz equilibration and a fresh step size, warm-started from that
    iterate, with the same certificate.  ``LSVMSolution.fallback`` says which.

    Parameters
    ----------
    K : (m, m) kernel matrix
    d : (m,) +1/-1 labels
    c : (m,) positive point weights
    nu : float, > 0
    bias_scale : float
    initvals : (m,) array or None
        Warm start (e.g. the solution for a neighbouring nu).
    eps : float
        OSQP ``eps_abs`` = ``eps_rel`` of the first pass.
    max_iter : int
        OSQP iteration limit per pass.
    polish : bool
        Ask OSQP to polish (one extra factorisation on the guessed active set;
        when it succeeds the solution is exact).
    kkt_tol : float or None
        Required natural residual; None accepts OSQP's "solved" as it is (used
        for provisional solves whose answer is never returned to the user).
    max_passes : int
    osqp_settings : dict or None
        Extra OSQP settings (override the defaults above).
    strict : bool
        False accepts "solved inaccurate" and "maximum iterations reached" (the
        iterate is returned with its residuals): only for provisional solves
        whose answer never reaches the user.
    fallback : bool
        Try the certified fallbacks above before raising.

    Returns
    -------
    LSVMSolution

    Raises
    ------
    InvalidInputError
        nu or weights not positive and finite.
    SolverError
        OSQP did not report ``solved`` (status attached, e.g. ``"maximum
        iterations reached"``), returned non-finite numbers, or the KKT check
        still failed after ``max_passes`` calls and the fallbacks.  Never
        returns None.

    Examples
    --------
    >>> K = np.eye(3); d = np.array([1.0, 1.0, -1.0])
    >>> sol = solve_lsvm_dual(K, d, np.ones(3), 10.0)
    >>> bool(np.all(sol.w >= 0))
    True
    """
    if not (np.isfinite(nu) and nu > 0):
        raise InvalidInputError(f"nu must be positive and finite, got {nu!r}")
    if not (np.all(np.isfinite(c)) and np.all(c > 0)):
        raise InvalidInputError("point weights must be positive and finite")
    m = K.shape[0]
    Q = lsvm_hessian(K, d, c, nu, bias_scale)
    settings = {
        "eps_abs": eps, "eps_rel": eps, "max_iter": int(max_iter),
        "polishing": bool(polish), "verbose": False,
        # Measured on these duals (bench/README.md): Ruiz equilibration did not
        # reduce the ADMM iterations; a start rho from the spectrum (admm_rho)
        # matters most, and letting OSQP adapt it rarely (every 50 iterations,
        # only if off by 3x: each change refactorises the dense KKT matrix)
        # rescues the cases where the estimate is poor.
        "scaling": 0, "adaptive_rho": ADAPTIVE_RHO,
        "adaptive_rho_interval": ADAPTIVE_RHO_INTERVAL, "adaptive_rho_tolerance": ADAPTIVE_RHO_TOLERANCE,
    }
    if osqp_settings:
        settings.update(osqp_settings)
    if "rho" not in settings:
        # OSQP's own interface takes rho at set-up: one factorisation.
        settings["rho"] = admm_rho(Q, float(np.min(1.0 / (nu * c))), RHO_FACTOR)
    solver = _osqp_workspace(Q, settings)
    if initvals is not None:
        solver.warm_start(x=np.maximum(np.asarray(initvals, float), 0.0))
    total_iter, total_time, passes = 0, 0.0, 0
    best = None  # (natural residual, w, res, status, polished) of the best finite iterate
    accepted = False
    while True:
        passes += 1
        status, x, info = _run(solver)
        total_iter += int(info.iter)
        total_time += float(info.run_time)
        if x is None or x.shape != (m,) or not np.all(np.isfinite(x)):
            if status == "solved":
                raise SolverError("OSQP returned a non-finite solution for the boundary SVM dual",
                                  solver="osqp", status=status)
            break
        w, res = _kkt(Q, x)
        polished = int(getattr(info, "status_polish", 0)) == 1
        resid = max(res["natural_residual"], res["primal_residual"])
        if best is None or resid < best[0]:
            best = (resid, w, res, status, polished)
        usable = status == "solved" or (not strict and status in _PROVISIONAL_OK)
        if usable and (kkt_tol is None or resid <= kkt_tol):
            accepted = True
            break
        if status != "solved" and strict:
            break  # ADMM stalled at this tolerance: tightening it will not help
        if passes >= max_passes:
            if not strict and usable:
                accepted = True  # provisional: the best iterate is good enough to rank points
            break
        # Continue from where ADMM stopped (same workspace: warm primal and dual) tighter.
        settings["eps_abs"] *= 0.1
        settings["eps_rel"] *= 0.1
        solver.update_settings(eps_abs=settings["eps_abs"], eps_rel=settings["eps_rel"])
    how = ""
    if accepted:
        if not strict and best[0] < resid:  # provisional: the best iterate of the passes
            _, w, res, status, polished = best
    else:
        w, res, status, polished, how = _fallback(Q, best, settings, fallback, m, status, passes, total_iter,
                                                  kkt_tol if kkt_tol is not None else FALLBACK_KKT_TOL)
        total_iter += int(res.pop("iterations", 0))
    return LSVMSolution(
        w=w, status=status, iterations=total_iter, polished=polished,
        objective=res["objective"], primal_residual=res["primal_residual"],
        dual_residual=res["dual_residual"], complementarity=res["complementarity"],
        natural_residual=res["natural_residual"], solve_time=total_time, passes=passes,
        fallback=how, extras={"osqp_settings": dict(settings)})


def _working_set_restart(Q, w, settings, kkt_tol, rounds: int = 4):
    """OSQP on the support of ``w`` plus the points violating their KKT condition, repeated.

    The duals that stall are those with large nu and few support vectors (a 202-point dual
    of a noisy, permuted paper learn: 6 support vectors, ADMM needed 14,000 iterations):
    restricted to the candidates, the QP is a few dozen points, far better conditioned
    and cheap per iteration.  Points left out keep w_k = 0, which is optimal for the full
    QP exactly when their g_k = (Q w - e)_k >= 0: the natural residual on *all* points is
    the certificate.  Returns (w, kkt dict, iterations) of the best round, or None.
    """
    m = Q.shape[0]
    best, iters = None, 0
    sub_settings = {**settings, "polishing": True, "eps_abs": 1e-6, "eps_rel": 1e-6}
    sub_settings.pop("rho", None)
    for _ in range(rounds):
        g = matvec(Q, w) - 1.0
        keep = (w > 1e-9 * max(float(w.max()), 1e-300)) | (g < 0.0)
        if not keep.any() or keep.sum() > 0.7 * m:
            break  # nothing to restrict to, or no smaller problem than the one that stalled
        idx = np.flatnonzero(keep)
        Qs = Q[np.ix_(idx, idx)]
        sub = {**sub_settings, "rho": admm_rho(Qs, float(np.min(np.diag(Qs))), RHO_FACTOR)}
        solver = _osqp_workspace(Qs, sub)
        solver.warm_start(x=w[idx])
        _, x, info = _run(solver)
        iters += int(info.iter)
        if x is None or not np.all(np.isfinite(x)):
            break
        w = np.zeros(m)
        w[idx] = np.maximum(x, 0.0)
        w, res = _kkt(Q, w)
        resid = max(res["natural_residual"], res["primal_residual"])
        if best is None or resid < best[0]:
            best = (resid, w, res)
        if resid <= kkt_tol:
            break
    return None if best is None else (best[1], best[2], iters)


def _fallback(Q, best, settings, enabled, m, status, passes, iters, kkt_tol):
    """The certified OSQP fallbacks of :func:`solve_lsvm_dual`, or the SolverError."""
    if enabled and best is not None and settings["max_iter"] > 50:
        ws = _working_set_restart(Q, best[1], settings, kkt_tol)
        if ws is not None and max(ws[1]["natural_residual"], ws[1]["primal_residual"]) <= kkt_tol:
            w, res, it = ws
            res["iterations"] = it
            return w, res, "solved", False, "working-set restart"
        if ws is not None and max(ws[1]["natural_residual"], ws[1]["primal_residual"]) < best[0]:
            best = (max(ws[1]["natural_residual"], ws[1]["primal_residual"]), ws[0], dict(ws[1]),
                    best[3], best[4])
    if enabled and best is not None and best[0] <= FALLBACK_KKT_TOL:
        _, w, res, st, pol = best
        return w, dict(res), "solved", pol, "looser certificate"
    if enabled and settings["max_iter"] > 50:
        # Restart: Ruiz equilibration and a fresh rho (the ill-conditioned
        # direction is usually a few heavily weighted points), warm-started.
        again = {**settings, "scaling": 10, "adaptive_rho_interval": 0, "polishing": True,
                 "eps_abs": 1e-5, "eps_rel": 1e-5}
        again.pop("rho", None)
        solver = _osqp_workspace(Q, again)
        if best is not None:
            solver.warm_start(x=best[1])
        st, x, info = _run(solver)
        if x is not None and x.shape == (m,) and np.all(np.isfinite(x)):
            w, res = _kkt(Q, x)
            resid = max(res["natural_residual"], res["primal_residual"])
            if resid <= FALLBACK_KKT_TOL:
                res["iterations"] = int(info.iter)
                return w, res, "solved", int(getattr(info, "status_polish", 0)) == 1, "restart"
    if status == "solved" and best is not None:
        raise SolverError(
            f"OSQP reported {status!r} but the boundary SVM dual's KKT residual "
            f"{best[2]['natural_residual']:.3g} exceeds the tolerance after {passes} passes",
            solver="osqp", status=status)
    raise SolverError(
        f"OSQP did not solve the boundary SVM dual (III.9) on {m} points: status "
        f"{status!r} after {iters} iterations (max_iter={settings['max_iter']}, "
        f"eps_rel={settings['eps_rel']:g})", solver="osqp", status=status)
