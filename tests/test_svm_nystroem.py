"""The Nystroem stand-in of the boundary SVM (issue 13): real OSQP, no mocks.

What is checked: with every point a landmark the stand-in is the LSVM primal exactly, so
its margins are the OSQP dual's; the grid it ranks picks a boundary as good as the
exact search's; and an exact fit started from its margins is still the full QP's
certified optimum.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from planshift.boundary.svm.core import class_weights, fit_dual_path, margins
from planshift.boundary.svm.estimator import BoundarySVM
from planshift.boundary.svm.kernel import FeatureScaler
from planshift.boundary.svm.nystrom import NystroemMap, l2svm_path
from planshift.boundary.svm.selection import balanced_accuracy, stratified_split
from planshift.boundary.svm.synth import circle_data, paper_like_boundary_data
from planshift.errors import InvalidInputError

PAPER_NPZ = Path(__file__).resolve().parent / "data" / "paper_boundary_12.npz"


@pytest.mark.parametrize("sigma, nu", [(0.7, 10.0), (1.0, 1000.0)])
def test_every_point_a_landmark_gives_the_dual_margins(sigma, nu):
    """K = Z Z^T exactly when L is all points: the primal's minimiser is the dual's F (III.9)."""
    X, d = paper_like_boundary_data(150, seed=2, mode2_fraction=0.15)
    S = FeatureScaler.fit(X, "isotropic").transform(X)
    c = class_weights(d, "balanced")
    exact = fit_dual_path(S, d, c, sigma, [nu], max_points=None, rng=np.random.default_rng(0),
                          solver_options={"eps": 1e-7, "kkt_tol": 1e-6})[0]
    m_exact = margins(S, d, S[exact.support], exact.coef, sigma, exact.intercept)
    nmap = NystroemMap.fit(S, sigma, np.random.default_rng(1), m=len(S))
    P = nmap.features(S)
    theta = l2svm_path(P, d, c, [1.0, nu], settle=0.0)[-1]
    m_primal = d * (P @ theta)
    assert np.max(np.abs(m_primal - m_exact)) < 1e-3
    # and the primal-dual relation w_k = nu c_k xi_k that starts the exact fit
    w = np.zeros(len(d))
    w[exact.support] = exact.coef * d[exact.support]
    assert np.allclose(w, nu * c * np.maximum(0.0, 1.0 - m_primal), atol=1e-3 * max(1.0, w.max()))


def test_the_ranked_grid_chooses_as_well_as_the_exact_search():
    """On the paper's B_12 (from the DART world), where the choice matters: 2 landmarks lose 0.7 points."""
    with np.load(PAPER_NPZ) as z:
        X, d = np.asarray(z["X"], float), np.asarray(z["d"], float)
    tr, te = stratified_split(d, 0.6, np.random.default_rng(12))
    bacc = {}
    for search in ("nystroem", "exact"):
        svm = BoundarySVM(search=search, random_state=0).fit(X[tr], d[tr])
        bacc[search] = balanced_accuracy(d[te], svm.predict(X[te]))
        assert svm.selection_.method == "validation"
    assert bacc["nystroem"] >= bacc["exact"] - 0.005, bacc


def test_a_fit_started_from_the_stand_in_is_the_certified_full_qp():
    X, d = circle_data(1500, seed=3)
    S = FeatureScaler.fit(X, "isotropic").transform(X)
    c = class_weights(d, "balanced")
    opts = {"eps": 1e-6, "kkt_tol": 1e-4}
    fits = {start: fit_dual_path(S, d, c, 0.5, [100.0], max_points=400, rng=np.random.default_rng(0),
                                 solver_options=opts, start=start)[0] for start in ("nystroem", "sample")}
    assert all(f.certified and f.left_out_violating == 0 for f in fits.values())
    F = {k: margins(S, d, S[f.support], f.coef, 0.5, f.intercept) for k, f in fits.items()}
    assert np.max(np.abs(F["nystroem"] - F["sample"])) < 1e-2
    # below max_points the start is used too, and the certificate makes it the paper's QP on all points
    small = fit_dual_path(S[:300], d[:300], class_weights(d[:300], "balanced"), 0.5, [100.0],
                          max_points=400, rng=np.random.default_rng(0), solver_options=opts)[0]
    full = fit_dual_path(S[:300], d[:300], class_weights(d[:300], "balanced"), 0.5, [100.0],
                         max_points=None, rng=np.random.default_rng(0), solver_options=opts)[0]
    assert small.certified
    m_small = margins(S[:300], d[:300], S[small.support], small.coef, 0.5, small.intercept)
    m_full = margins(S[:300], d[:300], S[full.support], full.coef, 0.5, full.intercept)
    assert np.max(np.abs(m_small - m_full)) < 1e-2


def test_unknown_search_is_a_named_error():
    X, d = circle_data(200, seed=1)
    with pytest.raises(InvalidInputError, match="search"):
        BoundarySVM(search="grid").fit(X, d)
