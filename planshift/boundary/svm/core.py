"""One boundary-SVM fit at fixed (sigma, nu): working set -> kernel -> OSQP -> expansion.

This is the numerical core that :class:`planshift.boundary.svm.estimator.BoundarySVM` and the
hyperparameter search (:mod:`planshift.boundary.svm.selection`) share.  It works on scaled
features and validated labels; input checking lives in :mod:`planshift.boundary.svm.estimator`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planshift.errors import InvalidInputError
from planshift.boundary.svm.kernel import gaussian_kernel, kernel_expansion
from planshift.boundary.svm.nystrom import NystroemMap, l2svm_path
from planshift.boundary.svm.qp import LSVMSolution, solve_lsvm_dual
from planshift.boundary.svm.working_set import (NEAR_FRACTION, WorkingSet, compress_candidates,
                                                refine_working_set, select_working_set)

# A dual variable this small relative to the largest is OSQP round-off, not a
# support vector; dropping it changes F by < m * 1e-10 * max(w) * (1 + b^2).
_SUPPORT_RTOL = 1e-10
# Working-set schedule (measured on paper, paper-like and shell data; see
# bench/README.md).
ROUND0_SIZE = 200       # round-0 sample size (at most half of max_points)
ROUNDS = 2              # refinement rounds after round 0
EXTRA_ROUNDS = 3        # more while the set is exact but not yet certified
SLACK = 0.1             # candidates: margin < 1 + SLACK under the previous F
ANCHOR_FRACTION = 0.1   # share of the budget for anchors beyond the margin
# Candidates of the first working set from the Nystroem margins (start="nystroem"):
# margin < 1 + this.  0, not SLACK: the stand-in's margins are already a round
# ahead of round 0's, and every extra point slows ADMM (paper learn, B_01 at
# nu = 1000: 485 points took 4,575 iterations, 297 points 1,075; 0.1 -> 0 cut
# the fit from 4.4 to 2.1 s; -0.2 took more rounds).
NYSTROEM_SLACK = 0.0
NU_LADDER = 3  # decades of nu the stand-in climbs before the first nu of a fit
# A working set that holds every candidate is solved without slack points and
# anchors (ours, issue 13): only the points with margin < 1 + this under the
# previous F.  ADMM's cost on these duals is finding which w_k sit at the bound
# w_k = 0: the 4x paper learn's B_01 dual took 1,500 iterations on 917 points
# (600 support vectors) and 75 on its support alone.  Points the tight set leaves
# out are checked by the certificate on all n points as before, and violators
# join the next round; B_01 at 4x: 14.1 -> 5.2 s, the same certified F (1e-9).
TIGHT_SLACK = 0.02
# When the tight candidates do not fit, they are merged into weighted cells of
# side <= sigma / 4 (working_set.compress_candidates, ours, issue 13) instead of
# subsampled with SLACK and anchors: every candidate keeps its loss weight.  4x
# paper learn, B_01's capped refit (12,755 points, sigma 1.4, nu 1000, 1,394 support
# vectors in the exact QP): 10.3 -> 6.1 s, and against the exact QP's F 18 sign
# flips instead of 55, max |dF| 1.65 instead of 8.0 (bench/README.md, issue13k).
COMPRESS = True
# Iteration cap of a refinement round (typical: 50-2500; see fit_dual_path).
LENIENT_MAX_ITER = 5000
# Round 0 only ranks points for round 1: it may stop at a looser KKT residual.
ROUND0_KKT_TOL = 1e-2
# A refinement that would change at most this share of the working set (and
# keep its weights) is not worth another QP.  0: only an identical set stops
# the rounds early (larger values were measured to save nothing).
SETTLE_FRACTION = 0.0


@dataclass
class DualFit:
    """Result of one fit on scaled data.

    Attributes
    ----------
    support : (k,) int array
        Training rows with w_k > 0 (the kept a_k of III.12).
    coef : (k,) array
        d_k w_k for those rows.
    intercept : float
        b^2 sum_k d_k w_k, the offset of F (see :mod:`planshift.boundary.svm.qp`).
    solution : LSVMSolution
        The last OSQP solve (on the final working set), with its KKT check.
    working_set : WorkingSet
        The final working set.
    w : (m,) array
        Dual variables on the working set.
    rounds : int
        Working-set rounds run (1 = a single QP).
    certified : bool
        True when the answer is the optimum of the *full* QP of III.9 on all n
        points: nothing was subsampled and every left-out point satisfies its
        margin (so its w_k = 0 is optimal), within ``kkt_tol``.
    left_out_violating : int
        Left-out training points with margin < 1 - kkt_tol under the final F
        (0 when certified).
    left_out_max_violation : float
        Their largest 1 - margin.
    """

    support: np.ndarray
    coef: np.ndarray
    intercept: float
    solution: LSVMSolution
    working_set: WorkingSet
    w: np.ndarray
    rounds: int = 1
    certified: bool = False
    left_out_violating: int = 0
    left_out_max_violation: float = 0.0


def class_weights(d: np.ndarray, class_weight) -> np.ndarray:
    """Per-point loss weight c_k from the class-weight rule.

    ``"balanced"`` gives c = n / (2 n_class), so each mode has the same total
    weight however few mode-j points there are (paper data: a few percent).
    ``None`` gives c = 1 (the paper's plain LSVM).  A dict ``{1: a, -1: b}``
    sets them directly.

    Parameters
    ----------
    d : (n,) labels +1/-1
    class_weight : "balanced", None or dict

    Returns
    -------
    (n,) positive array.

    Raises
    ------
    InvalidInputError
        Unknown rule or non-positive weights.

    Examples
    --------
    >>> class_weights(np.array([1.0, 1.0, 1.0, -1.0]), "balanced")
    array([0.66666667, 0.66666667, 0.66666667, 2.        ])
    """
    n = len(d)
    if class_weight is None:
        return np.ones(n)
    if isinstance(class_weight, str):
        if class_weight != "balanced":
            raise InvalidInputError(f"class_weight must be 'balanced', None or a dict, got {class_weight!r}")
        n_pos = float(np.sum(d > 0))
        return np.where(d > 0, n / (2.0 * n_pos), n / (2.0 * (n - n_pos)))
    if isinstance(class_weight, dict):
        try:
            wp, wm = float(class_weight[1]), float(class_weight[-1])
        except (KeyError, TypeError, ValueError) as exc:
            raise InvalidInputError("class_weight dict needs numeric keys 1 and -1") from exc
        if not (np.isfinite(wp) and np.isfinite(wm) and wp > 0 and wm > 0):
            raise InvalidInputError("class weights must be positive and finite")
        return np.where(d > 0, wp, wm)
    raise InvalidInputError(f"class_weight must be 'balanced', None or a dict, got {class_weight!r}")


def _expansion(ws: WorkingSet, d: np.ndarray, w: np.ndarray, bias_scale: float):
    """(support rows, coef, intercept) of F from working-set duals."""
    dw = d[ws.index]
    keep = w > _SUPPORT_RTOL * max(float(w.max()) if w.size else 0.0, np.finfo(float).tiny)
    # offset -gamma = b^2 e^T D w over all of w, so that F on the working set is
    # exactly the one the KKT check saw (the dropped part is < 1e-10 relative).
    return ws.index[keep], dw[keep] * w[keep], float(bias_scale * bias_scale * np.dot(dw, w))


def _transfer(ws_old: WorkingSet, w_old: np.ndarray, ws_new: WorkingSet) -> np.ndarray:
    """Warm start on a new working set: a point's weight per represented point carries over."""
    init = np.zeros(len(ws_new.index))
    pos = np.searchsorted(ws_old.index, ws_new.index)
    pos = np.minimum(pos, len(ws_old.index) - 1)
    common = ws_old.index[pos] == ws_new.index
    init[common] = (w_old[pos[common]] / ws_old.multiplicity[pos[common]]
                    * ws_new.multiplicity[common])
    return init


def _settled(ws: WorkingSet, ws_new: WorkingSet) -> bool:
    """True when ws_new differs from ws in at most SETTLE_FRACTION of its points.

    Points present in both must keep their weights (else the QP changed).
    """
    common, ia, ib = np.intersect1d(ws.index, ws_new.index, assume_unique=True, return_indices=True)
    if not np.allclose(ws.multiplicity[ia], ws_new.multiplicity[ib], rtol=1e-12, atol=0.0):
        return False
    changed = len(ws.index) + len(ws_new.index) - 2 * len(common)
    return changed <= SETTLE_FRACTION * len(ws.index)


def _fit_all(S, d, c, sigma, nus, bias_scale, opts) -> list[DualFit]:
    """The paper's QP on all points, once per nu, warm-started along nu."""
    n = len(d)
    ws = WorkingSet(np.arange(n), np.ones(n), True)
    K = gaussian_kernel(S, S, sigma)
    out, w, nu_prev = [], None, None
    for nu in nus:
        init = None if w is None else w * (nu / nu_prev)
        sol = solve_lsvm_dual(K, d, c, nu, bias_scale=bias_scale, initvals=init, **opts)
        w, nu_prev = sol.w, nu
        sup, coef, b0 = _expansion(ws, d, w, bias_scale)
        out.append(DualFit(sup, coef, b0, sol, ws, w, rounds=1, certified=True))
    return out


def fit_dual_path(S: np.ndarray, d: np.ndarray, c: np.ndarray, sigma: float,
                  nus: list[float], *, max_points: int | None, rng: np.random.Generator,
                  bias_scale: float = 1.0, solver_options: dict | None = None,
                  rounds: int | None = None, slack: float | None = None,
                  near_fraction: float = NEAR_FRACTION,
                  extra_rounds: int | None = None, final: bool = True,
                  start: str = "nystroem") -> list[DualFit]:
    """Fit at one sigma and several nu (working-set rounds, warm starts).

    * ``max_points`` None (or ``n <= max_points`` with ``start="sample"``): one QP
      on all points, the paper's problem exactly.
    * Otherwise round 0 solves on a stratified importance sample
      (:func:`planshift.boundary.svm.working_set.select_working_set`); each further round
      evaluates the margins of *all* points under the provisional F and solves
      on the points that can carry dual weight
      (:func:`planshift.boundary.svm.working_set.refine_working_set`), warm-started.  The
      rounds stop early once the answer is certified optimal for the full QP,
      and run on (up to ``extra_rounds`` more) while every candidate fits but
      left-out points still violate their margin.  When the candidates do not
      fit, they are merged into weighted cells
      (:func:`planshift.boundary.svm.working_set.compress_candidates`; see
      ``COMPRESS``), and only if even cells of sigma / 4 do not fit are they
      subsampled with anchors.  A refinement round whose ADMM stalls is retried
      on half the budget.

    Round 0 is shared across the nu values (same points, same kernel), and
    successive nu are warm-started from the previous one (w grows roughly in
    proportion to nu).

    Parameters
    ----------
    S : (n, p) scaled features
    d : (n,) labels
    c : (n,) class weights (see :func:`class_weights`)
    sigma : float
    nus : list of float, best in increasing order
    max_points : int or None
        Working-set budget (:mod:`planshift.boundary.svm.working_set`).
    rng : numpy Generator
    bias_scale : float
    solver_options : dict
        Keyword arguments for :func:`planshift.boundary.svm.qp.solve_lsvm_dual`.
    rounds : int or None
        Refinement rounds after round 0 (default ``ROUNDS``).
    slack : float or None
        Margin slack of the candidate set (default ``SLACK``).
    near_fraction : float
        Share of a subsampled class kept nearest the zero set
        (:func:`planshift.boundary.svm.working_set.refine_working_set`).
    extra_rounds : int or None
        Further rounds allowed while the working set holds every candidate
        but left-out points still violate their margin (default
        ``EXTRA_ROUNDS``; the search passes 0).
    start : "nystroem" or "sample"
        How the first working set is found.  "sample" (round 0 above); "nystroem"
        (ours, issue 13): the low-rank primal of :mod:`planshift.boundary.svm.nystrom`
        at the same (sigma, nu) gives every point's margin, the points with a
        margin below 1 + ``NYSTROEM_SLACK`` are the first working set and w_k = nu c_k xi_k
        its warm start -- then also when ``n <= max_points``, where the rounds'
        certificate makes the answer the full QP's.  Measured: fewer ADMM
        iterations and rounds (bench/README.md).
    final : bool
        False for fits that only rank (sigma, nu) in the search: every solve is
        provisional (KKT residual ``ROUND0_KKT_TOL``, no strict re-solve of the
        last round), since only the sign of F on held-out points is used; the
        answer the user gets is always a ``final`` fit.  (Switching OSQP's
        polish off here as well was measured to cost more ADMM iterations than
        the polish it saves: 4775 against 3150 on the paper data.)

    Returns
    -------
    list of DualFit, one per nu.

    Raises
    ------
    SolverError
        From the QP solve.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> S = rng.normal(size=(60, 2)); d = np.where(np.hypot(*S.T) < 1.0, -1.0, 1.0)
    >>> fits = fit_dual_path(S, d, np.ones(60), 1.0, [10.0], max_points=None, rng=rng)
    >>> fits[0].solution.status, fits[0].certified
    ('solved', True)
    """
    opts = dict(solver_options or {})
    kkt_tol = float(opts.get("kkt_tol", 1e-3))
    n = len(d)
    rounds = ROUNDS if rounds is None else int(rounds)
    extra_rounds = EXTRA_ROUNDS if extra_rounds is None else int(extra_rounds)
    slack = SLACK if slack is None else float(slack)
    if max_points is None or (n <= max_points and start != "nystroem"):
        if not final:
            opts = {**opts, "kkt_tol": max(kkt_tol, ROUND0_KKT_TOL), "max_passes": 2, "strict": False}
        return _fit_all(S, d, c, sigma, nus, bias_scale, opts)
    # No solve before the last one raises: round 0 may stop at a looser KKT
    # residual, refinement rounds at the user's.  The answer returned always
    # passed the KKT check at kkt_tol -- re-solved strictly if need be.
    # (Capping the iterations of early rounds instead was measured to ruin the
    # ranking: an unconverged ADMM iterate is a poor F.)
    prov = {**opts, "kkt_tol": max(kkt_tol, ROUND0_KKT_TOL), "max_passes": 2, "strict": False}
    if not final:
        opts = dict(prov)  # ranking only: every round provisional
    # A refinement round only shapes the next working set; on an ill-conditioned
    # set (large nu and large importance weights) ADMM can stall, and five
    # passes of max_iter were measured to take 40 s at 1000 points.  Two passes
    # of at most LENIENT_MAX_ITER bound that; the last round is still solved
    # strictly below.
    lenient = {**opts, "strict": False, "max_passes": 2,
               "max_iter": min(int(opts.get("max_iter", LENIENT_MAX_ITER)), LENIENT_MAX_ITER)}
    # One random key per point for the whole fit: when candidates must be
    # subsampled, each round keeps those with the smallest keys, so successive
    # rounds keep the same points where they can and the rounds settle.
    key = rng.random(n)
    cfg = _Rounds(S, d, c, sigma, max_points, key, bias_scale, opts, lenient, kkt_tol, rounds,
                  extra_rounds, slack, near_fraction, final)
    if start == "nystroem":
        return _fit_from_nystroem(cfg, nus, rng)
    ws0 = select_working_set(S, d, sigma, max(min(ROUND0_SIZE, int(max_points) // 2), 10), rng)
    K0 = gaussian_kernel(S[ws0.index], S[ws0.index], sigma)
    out: list[DualFit] = []
    w0_prev, nu_prev = None, None
    for nu in nus:
        init = None if w0_prev is None else w0_prev * (nu / nu_prev)
        sol = solve_lsvm_dual(K0, d[ws0.index], c[ws0.index] * ws0.multiplicity, nu,
                              bias_scale=bias_scale, initvals=init, **prov)
        w0_prev, nu_prev = sol.w, nu
        out.append(_rounds(cfg, nu, ws0, sol, 0))
    return out


@dataclass
class _Rounds:
    """What every working-set round of one fit shares."""

    S: np.ndarray
    d: np.ndarray
    c: np.ndarray
    sigma: float
    max_points: int
    key: np.ndarray
    bias_scale: float
    opts: dict
    lenient: dict
    kkt_tol: float
    rounds: int
    extra_rounds: int
    slack: float
    near_fraction: float
    final: bool


def _next_set(cfg: _Rounds, margin: np.ndarray, budget: int, slack: float) -> WorkingSet:
    """The next working set: the tight one (see TIGHT_SLACK) if it holds every candidate,
    else its candidates in cells (see COMPRESS), else a subsample with anchors."""
    tight = refine_working_set(margin, cfg.d, budget, cfg.key, min(TIGHT_SLACK, slack), 0.0,
                               cfg.near_fraction)
    if tight.exact:
        return tight
    if COMPRESS:
        cells = compress_candidates(cfg.S, cfg.d, cfg.c, margin, budget, cfg.sigma, cfg.key,
                                    min(TIGHT_SLACK, slack))
        if cells is not None:
            return cells
    return refine_working_set(margin, cfg.d, budget, cfg.key, slack, ANCHOR_FRACTION, cfg.near_fraction)


def _fit_from_nystroem(cfg: _Rounds, nus, rng) -> list[DualFit]:
    """Working-set rounds started from the Nystroem primal's margins (see ``start``)."""
    S, d, c = cfg.S, cfg.d, cfg.c
    P = NystroemMap.fit(S, cfg.sigma, rng, bias_scale=cfg.bias_scale).features(S)
    # Newton from theta = 0 starts with every point inside the margin; at a large nu
    # it then takes many steps (38 at nu = 1000 on the paper data) -- a path up
    # by decades takes fewer in all (26), so a fit at one nu climbs to it.
    ladder = [nus[0] / 10.0**k for k in range(NU_LADDER, 0, -1)]
    thetas = l2svm_path(P, d, c, ladder + list(nus))[len(ladder):]
    out = []
    for nu, theta in zip(nus, thetas):
        m = d * (P @ theta)
        ws = _next_set(cfg, m, int(cfg.max_points), NYSTROEM_SLACK)
        # the squared hinge's primal-dual relation, w_k = nu c_k xi_k (per kept point)
        init = nu * c[ws.index] * ws.multiplicity * np.maximum(0.0, 1.0 - m[ws.index])
        Kw = gaussian_kernel(S[ws.index], S[ws.index], cfg.sigma)
        sol = solve_lsvm_dual(Kw, d[ws.index], c[ws.index] * ws.multiplicity, nu,
                              bias_scale=cfg.bias_scale, initvals=init, **cfg.lenient)
        out.append(_rounds(cfg, nu, ws, sol, 1))
    return out


def _rounds(cfg: _Rounds, nu: float, ws: WorkingSet, sol, r: int) -> DualFit:
    """Refinement rounds from working set ``ws`` and its solve ``sol`` (round ``r``) to the answer."""
    S, d, c, sigma, n = cfg.S, cfg.d, cfg.c, cfg.sigma, len(cfg.d)
    bias_scale, kkt_tol, final, opts, lenient = cfg.bias_scale, cfg.kkt_tol, cfg.final, cfg.opts, cfg.lenient
    rounds, extra_rounds, slack, key = cfg.rounds, cfg.extra_rounds, cfg.slack, cfg.key
    near_fraction, max_points = cfg.near_fraction, cfg.max_points
    w = sol.w
    while True:
        sup, coef, offset = _expansion(ws, d, w, bias_scale)
        m = margins(S, d, S[sup], coef, sigma, offset)
        outside = np.ones(n, bool)
        outside[ws.index] = False
        viol = np.maximum(0.0, 1.0 - m[outside])
        n_viol = int(np.sum(viol > kkt_tol))
        # Anchors stand for many points; the answer is the full QP's only if
        # they are all inactive (then their weight is irrelevant, KKT of III.9).
        wtol = _SUPPORT_RTOL * max(float(w.max()) if w.size else 0.0, np.finfo(float).tiny)
        anchors_idle = ws.anchor is None or not np.any(w[ws.anchor] > wtol)
        certified = bool(r >= 1 and ws.exact and anchors_idle and n_viol == 0)
        good = r >= 1 and (sol.is_optimal(kkt_tol) or not final)
        # While every candidate fits and only left-out violators stand between
        # this round and a certificate, more rounds converge to the full QP
        # (with few support vectors and large nu, two rounds often end a few
        # dozen violators short, which cost 0.5-3 points of accuracy).
        limit = rounds + (extra_rounds if ws.exact and n_viol > 0 else 0)
        if good and (certified or r >= limit):
            break
        if r >= limit:  # the last round missed the tolerance: solve it strictly
            Kw = gaussian_kernel(S[ws.index], S[ws.index], sigma)
            sol = solve_lsvm_dual(Kw, d[ws.index], c[ws.index] * ws.multiplicity, nu,
                                  bias_scale=bias_scale, initvals=w, **opts)
            w = sol.w
            continue  # sol now passes is_optimal (or solve raised)
        budget = int(max_points)
        ws_new = _next_set(cfg, m, budget, slack)
        if good and _settled(ws, ws_new):
            break  # settled: the next QP would be (almost) the same one
        while True:
            Kw = gaussian_kernel(S[ws_new.index], S[ws_new.index], sigma)
            sol = solve_lsvm_dual(Kw, d[ws_new.index], c[ws_new.index] * ws_new.multiplicity,
                                  nu, bias_scale=bias_scale,
                                  initvals=_transfer(ws, w, ws_new), **lenient)
            # A stalled round (ADMM out of iterations: large nu on a large,
            # importance-weighted set) gives an F that would pick a poor next
            # set; retry it on half the points, which are better conditioned.
            if sol.status == "solved" or budget // 2 < 2 * ROUND0_SIZE or ws_new.exact:
                break
            budget //= 2
            ws_new = refine_working_set(m, d, budget, key, slack, ANCHOR_FRACTION,
                                        near_fraction)
        ws, w = ws_new, sol.w
        r += 1
    return DualFit(sup, coef, offset, sol, ws, w, rounds=r + 1,
                   certified=certified, left_out_violating=n_viol,
                   left_out_max_violation=float(viol.max()) if viol.size else 0.0)


def margins(S: np.ndarray, d: np.ndarray, A: np.ndarray, coef: np.ndarray, sigma: float,
            intercept: float) -> np.ndarray:
    """d_k F(s_k) for many points (the KKT quantity of III.9: w_k > 0 iff < 1)."""
    return d * kernel_expansion(S, A, coef, sigma, intercept)
