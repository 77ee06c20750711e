"""Automatic choice of the kernel width sigma and the LSVM parameter nu.

The paper fixes sigma and nu by hand.  We choose them by validation on
held-out points: a seeded, stratified split (``validation_fraction`` of each
mode held out; or k-fold cross-validation with ``cv_folds`` >= 2), a fit for
every grid point on the rest, and the pair with the best balanced accuracy on
the held-out points wins.  Balanced accuracy (mean
of the two per-mode recalls) is the score because mode-j points are a few
percent of B_ij: plain accuracy would reward "always mode i".  Ties -- common,
since a few dozen held-out mode-j points give a coarse score -- are broken by
the class-balanced mean squared hinge loss on the held-out points (the loss
the LSVM primal itself uses), then by the larger sigma and the smaller nu (the
smoother boundary).

sigma is in *scaled* units (:mod:`planshift.boundary.svm.kernel`), where the data has
unit RMS spread per feature, so one grid fits data of any size.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from planshift.errors import InvalidInputError, SolverError
from planshift.boundary.svm.core import class_weights, fit_dual_path, margins
from planshift.boundary.svm.nystrom import NystroemMap, l2svm_path
from planshift.boundary.svm.working_set import NEAR_FRACTION

SIGMA_GRID = (0.25, 0.35, 0.5, 0.7, 1.0, 1.4)
NU_GRID = (1.0, 10.0, 100.0, 1000.0)
# Below this many points in the smaller class on either side of the split, a
# held-out score means nothing; the defaults are used instead (and reported).
MIN_VALIDATION_POINTS = 4
DEFAULT_SIGMA = 0.7
DEFAULT_NU = 100.0
# Working-set rounds and budget per grid point: ranking the grid needs less
# than the final fit (which uses planshift.boundary.svm.core.ROUNDS and max_points).
SEARCH_ROUNDS = 1
SEARCH_MAX_POINTS = 400
# How the grid is ranked: "nystroem" (default; ours, issue 13) scores each
# (sigma, nu) with the low-rank primal of planshift.boundary.svm.nystrom -- the
# same loss and regulariser as the QP -- and "exact" with working-set OSQP fits.
# Measured (bench/README.md): the same or a better choice on the paper and
# learned boundaries at a tenth of the cost.
SEARCHES = ("nystroem", "exact")
# One-standard-error rule (the smoothest model within one SE of the best):
# measured both better and worse than plain best-score on our data sets, so off.
ONE_SE_RULE = False


def balanced_accuracy(d_true: np.ndarray, d_pred: np.ndarray) -> float:
    """Mean of the per-class recalls for labels +1/-1.

    Examples
    --------
    >>> balanced_accuracy(np.array([1, 1, 1, -1]), np.array([1, 1, 1, 1]))
    0.5
    """
    recalls = [float(np.mean(d_pred[d_true == c] == c)) for c in (1, -1) if np.any(d_true == c)]
    return float(np.mean(recalls))


def stratified_split(d: np.ndarray, fraction: float, rng: np.random.Generator
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Indices (train, held_out) with ``fraction`` of each class held out.

    Examples
    --------
    >>> tr, va = stratified_split(np.array([1] * 8 + [-1] * 4), 0.25, np.random.default_rng(0))
    >>> len(tr), len(va)
    (9, 3)
    """
    train, held = [], []
    for c in (1, -1):
        idx = rng.permutation(np.flatnonzero(d == c))
        k = int(round(fraction * len(idx)))
        held.append(idx[:k])
        train.append(idx[k:])
    return np.sort(np.concatenate(train)), np.sort(np.concatenate(held))


@dataclass
class Selection:
    """Outcome of the hyperparameter search.

    Attributes
    ----------
    sigma, nu : float
        The chosen pair.
    method : str
        ``"validation"``, ``"fixed"`` (both given by the user) or ``"default"``
        (too few points to validate).
    scores : list of dict
        One row per grid point: sigma, nu, bacc, se (its standard error), hinge,
        n_support -- or error (the OSQP status) when that point failed.
    """

    sigma: float
    nu: float
    method: str
    scores: list = field(default_factory=list)


def stratified_folds(d: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """Fold number (0..k-1) of every point, each class dealt round-robin after a shuffle.

    Examples
    --------
    >>> f = stratified_folds(np.array([1] * 6 + [-1] * 3), 3, np.random.default_rng(0))
    >>> sorted(np.bincount(f[:6]).tolist()), sorted(np.bincount(f[6:]).tolist())
    ([2, 2, 2], [1, 1, 1])
    """
    fold = np.empty(len(d), dtype=int)
    for c in (1, -1):
        idx = rng.permutation(np.flatnonzero(d == c))
        fold[idx] = (np.arange(len(idx)) + int(rng.integers(k))) % k
    return fold


def select_hyperparameters(S: np.ndarray, d: np.ndarray, *, sigma=None, nu=None,
                           sigma_grid=None, nu_grid=None, class_weight="balanced",
                           cv_folds: int = 1, validation_fraction: float = 0.25,
                           max_points=None, bias_scale: float = 1.0, solver_options=None,
                           rng: np.random.Generator,
                           near_fraction: float = NEAR_FRACTION, progress=None,
                           search: str = "nystroem") -> Selection:
    """Pick (sigma, nu) by held-out balanced accuracy (see the module docstring).

    With ``cv_folds`` = 1 (default) one stratified ``validation_fraction``
    split is held out.  With ``cv_folds`` >= 2 every point is held out once
    (stratified k-fold) and the score is the balanced accuracy of the pooled
    out-of-fold predictions.  With mode-j points a few percent of B_ij either
    score is noisy (a few dozen held-out mode-j points); 3-fold CV was measured
    to cost 3x the time without choosing better on our data sets (bench/README.md).  A
    user-given ``sigma`` or ``nu`` is kept fixed and only the other is searched.

    Parameters
    ----------
    S : (n, p) scaled features
    d : (n,) labels +1/-1
    sigma, nu : float or None
    sigma_grid, nu_grid : sequences or None (defaults ``SIGMA_GRID``, ``NU_GRID``)
    class_weight : see :func:`planshift.boundary.svm.core.class_weights`
    cv_folds : int >= 1
    validation_fraction : float in (0, 1), for ``cv_folds`` = 1
    max_points, bias_scale, solver_options, near_fraction : as for the final fit
    rng : numpy Generator
    search : "nystroem" or "exact" (see ``SEARCHES``)
    progress : callable(fraction) or None; told after each fold of each sigma, where the final fit (one more
        "sigma") is the rest

    Returns
    -------
    Selection

    Raises
    ------
    SolverError
        When every grid point failed to solve (the last failure is re-raised).

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> S = rng.normal(size=(200, 2)); d = np.where(np.hypot(*S.T) < 1.0, -1.0, 1.0)
    >>> sel = select_hyperparameters(S, d, nu_grid=[10.0], sigma_grid=[0.5, 1.0], rng=rng)
    >>> sel.method, sel.sigma in (0.5, 1.0)
    ('validation', True)
    """
    if search not in SEARCHES:
        raise InvalidInputError(f"search must be one of {SEARCHES}, got {search!r}")
    if sigma is not None and nu is not None:
        return Selection(float(sigma), float(nu), "fixed")
    sigmas = [float(sigma)] if sigma is not None else [float(s) for s in (sigma_grid or SIGMA_GRID)]
    nus = sorted([float(nu)] if nu is not None else [float(v) for v in (nu_grid or NU_GRID)])
    k = max(1, int(cv_folds))
    if k == 1:
        tr, va = stratified_split(d, validation_fraction, rng)
        fold = np.full(len(d), -1)
        fold[va] = 0
        n_min = min(min(np.sum(d[tr] == c), np.sum(d[va] == c)) for c in (1, -1))
    else:
        fold = stratified_folds(d, k, rng)
        n_min = min(int(np.sum(d == c)) // k for c in (1, -1))
    if n_min < MIN_VALIDATION_POINTS:
        return Selection(float(sigma) if sigma is not None else DEFAULT_SIGMA,
                         float(nu) if nu is not None else DEFAULT_NU, "default")
    held = fold >= 0
    search_points = None if max_points is None else min(int(max_points), SEARCH_MAX_POINTS)
    c_va = class_weights(d[held], "balanced")  # the score weighs the modes equally
    n_va = {c: int(np.sum(d[held] == c)) for c in (1, -1)}
    seed = int(rng.integers(2**63 - 1))
    rows, last_error = [], None
    for i_s, s in enumerate(sigmas):
        if progress is not None and i_s:
            progress(i_s / (len(sigmas) + 1))
        oof = np.zeros((len(nus), len(d)))  # out-of-fold margins d_k F(a_k)
        n_sup = np.zeros(len(nus), dtype=int)
        try:
            for f in range(k if k > 1 else 1):
                tr, va = fold != f, fold == f
                c_tr = class_weights(d[tr], class_weight)
                if search == "nystroem":
                    # the same seed per fold for every sigma: the landmarks do not move
                    nmap = NystroemMap.fit(S[tr], s, np.random.default_rng(seed + f),
                                           bias_scale=bias_scale)
                    P, Pva = nmap.features(S[tr]), nmap.features(S[va])
                    for j, th in enumerate(l2svm_path(P, d[tr], c_tr, nus)):
                        oof[j, va] = d[va] * (Pva @ th)
                        n_sup[j] += int(np.sum(d[tr] * (P @ th) < 1.0))
                else:
                    fits = fit_dual_path(S[tr], d[tr], c_tr, s, nus,
                                         max_points=search_points, rng=np.random.default_rng(seed + f),
                                         bias_scale=bias_scale, solver_options=solver_options,
                                         rounds=SEARCH_ROUNDS, near_fraction=near_fraction,
                                         extra_rounds=0, final=False, start="sample")
                    for j, fit in enumerate(fits):
                        oof[j, va] = margins(S[va], d[va], S[tr][fit.support], fit.coef, s, fit.intercept)
                        n_sup[j] += len(fit.support)
                if progress is not None:  # per fold too: a refit searches only 3 sigmas (issue 13)
                    progress((i_s + (f + 1) / max(k, 1)) / (len(sigmas) + 1))
        except SolverError as exc:
            # One bad grid point must not sink the search; it is recorded.
            last_error = exc
            rows.extend({"sigma": s, "nu": v, "error": exc.status} for v in nus)
            continue
        for j, v in enumerate(nus):
            m, dh = oof[j, held], d[held]
            pred = np.where(m >= 0, dh, -dh)
            recall = {c: float(np.mean(pred[dh == c] == c)) for c in (1, -1)}
            bacc = 0.5 * (recall[1] + recall[-1])
            # standard error of the balanced accuracy (binomial per class)
            se = 0.5 * float(np.sqrt(sum(recall[c] * (1 - recall[c]) / n_va[c] for c in (1, -1))))
            hinge = float(np.sum(c_va * np.maximum(0.0, 1.0 - m) ** 2) / np.sum(c_va))
            rows.append({"sigma": s, "nu": v, "bacc": bacc, "se": se, "hinge": hinge,
                         "n_support": int(round(n_sup[j] / max(k, 1)))})
    if progress is not None:
        progress(len(sigmas) / (len(sigmas) + 1))
    scored = [r for r in rows if "bacc" in r]
    if not scored:
        raise last_error
    best = max(scored, key=lambda r: (round(r["bacc"], 12), -r["hinge"], r["sigma"], -r["nu"]))
    if ONE_SE_RULE:
        # one-standard-error rule: the smoothest model (smallest nu, then largest
        # sigma) whose score is within one standard error of the best
        near = [r for r in scored if r["bacc"] >= best["bacc"] - best["se"]]
        best = min(near, key=lambda r: (r["nu"], -r["sigma"], -r["bacc"]))
    return Selection(best["sigma"], best["nu"], "validation", rows)
