"""Candidates merged into weighted cells (issue 13, ``working_set.compress_candidates``): real OSQP.

When the points that can carry dual weight do not fit the working-set budget, the fit keeps
each small cell of same-mode candidates as one point weighted by the cell's loss weight.  For
exact duplicates that is the same squared-hinge QP (III.9): k equal points with weight c are
one point with weight k c.  So a data set of duplicated points, fitted with a budget below its
candidates but above its distinct points, must give the full QP's F.
"""
from __future__ import annotations

import numpy as np

from planshift.boundary.svm.core import class_weights, fit_dual_path, margins
from planshift.boundary.svm.kernel import kernel_expansion
from planshift.boundary.svm.synth import paper_like_boundary_data
from planshift.boundary.svm.working_set import compress_candidates


def _duplicated(n_distinct: int, copies: np.ndarray, seed: int):
    X, d = paper_like_boundary_data(n_distinct, seed=seed)
    S = (X - X.mean(0)) / X.std(0)
    return np.repeat(S, copies, axis=0), np.repeat(d, copies)


def test_duplicates_merge_into_one_point_of_their_total_weight():
    S = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [3.0, 3.0], [3.0, 3.0], [6.0, 6.0]])
    d = np.array([1.0, 1.0, 1.0, 1.0, -1.0, -1.0])
    c = np.array([1.0, 1.0, 1.0, 1.0, 2.0, 2.0])
    ws = compress_candidates(S, d, c, np.zeros(6), 4, 1.0, np.linspace(0, 1, 6), 0.0)
    # one point per (mode, cell): the triple, the +1 and the -1 at (3, 3), the -1 at (6, 6)
    assert len(ws.index) == 4 and not ws.exact and not ws.anchor.any()
    assert sorted(ws.multiplicity.tolist()) == [1.0, 1.0, 1.0, 3.0]
    assert ws.index[0] == 0  # the smallest key among equal distances to the mean
    # a budget below the number of distinct (mode, place) pairs cannot be met by any cell up to sigma / 4
    assert compress_candidates(S, d, c, np.zeros(6), 2, 1.0, np.linspace(0, 1, 6), 0.0) is None


def test_a_fit_on_duplicated_points_is_the_full_qp():
    rng = np.random.default_rng(3)
    copies = rng.integers(1, 6, size=300)
    S, d = _duplicated(300, copies, seed=7)
    c = class_weights(d, "balanced")
    sigma, nu = 0.5, 1.0
    full = fit_dual_path(S, d, c, sigma, [nu], max_points=None, rng=np.random.default_rng(0))[0]
    # candidates (margin < 1) of the full QP's F: more than the budget, fewer distinct ones
    m = margins(S, d, S[full.support], full.coef, sigma, full.intercept)
    budget = 300
    assert np.sum(m < 1.0) > budget and len(np.unique(S[m < 1.02], axis=0)) < budget
    ours = fit_dual_path(S, d, c, sigma, [nu], max_points=budget, rng=np.random.default_rng(0))[0]
    ws = ours.working_set
    assert not ws.exact and ws.multiplicity.max() > 1 and len(ws.index) <= budget
    # every kept point stands for all the copies of itself, and only those
    assert np.array_equal(ws.multiplicity, [np.sum(np.all(S == S[i], axis=1)) for i in ws.index])
    F_full = kernel_expansion(S, S[full.support], full.coef, sigma, full.intercept)
    F_ours = kernel_expansion(S, S[ours.support], ours.coef, sigma, ours.intercept)
    assert np.abs(F_ours - F_full).max() < 1e-3 * np.abs(F_full).max()
