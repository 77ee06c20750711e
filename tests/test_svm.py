"""Boundary SVM (paper III-C): real OSQP and CasADi, no mocks.

What is checked: the zero set of F on a known circle, F against a brute-force
evaluation of III.12, the KKT conditions of the dual III.9 against an
independently built Q, dF against finite differences, the CasADi F against the
NumPy F, the model file round trip, the error cases (one mode, too few points,
non-finite values, bad labels, the solver not reaching its tolerance), and
balanced accuracy against scikit-learn's SVC (libsvm) with the same kernel
width and C on the paper's boundary data.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from scipy.optimize import brentq

from planshift.errors import (InvalidInputError, ModelFormatError, NotFittedError,
                              SolverError)
from planshift.boundary.svm.estimator import BoundarySVM
from planshift.boundary.svm.core import class_weights
from planshift.boundary.svm.working_set import NEAR_FRACTION, refine_working_set
from planshift.boundary.svm.selection import balanced_accuracy, stratified_split
from planshift.boundary.svm.synth import circle_data, paper_like_boundary_data, shell_data

PAPER_NPZ = Path(__file__).resolve().parent / "data" / "paper_boundary_12.npz"


@pytest.fixture(scope="module")
def circle():
    """Auto-tuned fit on 1500 points split by a circle (centre (0.1, -0.1), R 0.5)."""
    X, d = circle_data(1500, seed=3)
    return BoundarySVM(random_state=0).fit(X, d), X, d


@pytest.fixture(scope="module")
def small():
    """Exact path (n <= max_points): the QP of III.9 on all points."""
    X, d = paper_like_boundary_data(300, seed=5, mode2_fraction=0.1)
    return BoundarySVM(sigma=0.7, nu=30.0, max_points=400).fit(X, d), X, d


@pytest.fixture(scope="module")
def reduced():
    """Working-set path (n > max_points)."""
    X, d = shell_data(1500, seed=4)
    return BoundarySVM(sigma=0.7, nu=10.0, max_points=300).fit(X, d), X, d


def brute_force_F(svm: BoundarySVM, x: np.ndarray) -> float:
    """III.12 plus offset, one term at a time, from the stored model arrays."""
    arr = svm.to_arrays()
    s = (np.asarray(x, float) - arr["scale_mean"]) / arr["scale_scale"]
    total = arr["intercept"]
    for a, c in zip(arr["support_vectors_scaled"], arr["dual_coef"]):
        total += c * math.exp(-float(np.sum((s - a) ** 2)) / arr["sigma"] ** 2)
    return total


# ----------------------------------------------------------------------- geometry
def test_zero_set_of_F_lies_on_the_known_circle(circle):
    svm, _, _ = circle
    centre, radius = np.array([0.1, -0.1]), 0.5
    errors = []
    for phi in np.linspace(0.0, 2.0 * np.pi, 48, endpoint=False):
        u = np.array([np.cos(phi), np.sin(phi)])
        f = lambda r: float(svm.decision_function(centre + r * u)[0])  # noqa: E731
        assert f(0.2) < 0.0 < f(0.8)  # inside mode j (-1), outside mode i (+1)
        errors.append(abs(brentq(f, 0.2, 0.8, xtol=1e-6) - radius))
    assert max(errors) < 0.05, f"zero set off the circle by up to {max(errors):.3f}"


def test_F_matches_brute_force_evaluation(small, reduced):
    for svm, X, _ in (small, reduced):
        rng = np.random.default_rng(7)
        Q = X[rng.choice(len(X), 8, replace=False)] + rng.normal(0, 0.05, (8, X.shape[1]))
        F = svm.decision_function(Q)
        for q, f in zip(Q, F):
            assert f == pytest.approx(brute_force_F(svm, q), rel=1e-12, abs=1e-12)
    svm = small[0]
    one = svm.decision_function(small[1][0])  # a single point as a 1-D array
    assert one.shape == (1,)


def test_dual_solution_satisfies_KKT_of_III9(small):
    """Rebuild Q = I/(nu c) + D(K + e e^T)D independently and check the optimality conditions."""
    svm, X, d = small
    assert svm.reduction_["certified"] and not svm.reduction_["subsampled"]
    S = (X - svm.scaler_.mean) / svm.scaler_.scale
    K = np.exp(-((S[:, None, :] - S[None, :, :]) ** 2).sum(-1) / svm.sigma_**2)
    c = class_weights(d, "balanced")
    Q = np.diag(1.0 / (svm.nu_ * c)) + d[:, None] * (K + 1.0) * d[None, :]
    w = np.zeros(len(d))
    w[svm.support_] = d[svm.support_] * svm.dual_coef_
    g = Q @ w - 1.0
    assert np.all(w >= 0.0)
    assert np.max(np.abs(np.minimum(w, g))) < 1e-3  # natural residual
    # F = K D w + e^T D w and the margin rule w_k > 0 <=> d_k F < 1
    F = svm.decision_function(X)
    assert np.allclose(d * F, g + 1.0 - w / (svm.nu_ * c), atol=1e-9)
    assert svm.status_.is_optimal(1e-3) and svm.status_.status == "solved"
    assert set(svm.status_.kkt()) == {"primal", "dual", "complementarity", "natural"}


def test_reduced_fit_reports_its_working_set(reduced):
    svm, X, d = reduced
    rep = svm.reduction_
    assert rep["n_points"] == len(d) and rep["n_working"] <= 300
    assert rep["n_support"] == len(svm.dual_coef_) > 0
    assert svm.status_.is_optimal(svm.kkt_tol)
    # few support vectors (~110 of 1500): the rounds go on until the full QP is certified
    assert rep["certified"] and rep["left_out_violating"] == 0, rep
    # support vectors are training rows, in original units
    assert np.array_equal(svm.support_vectors_, X[svm.support_])


def test_subsampled_working_set_keeps_the_points_nearest_the_zero_set():
    rng = np.random.default_rng(7)
    n = 2000
    d = np.where(rng.random(n) < 0.2, -1.0, 1.0)
    margin = rng.uniform(-2.0, 3.0, n)           # about 60 % are candidates (< 1.1)
    ws = refine_working_set(margin, d, 300, rng.random(n), slack=0.1, anchor_fraction=0.1)
    assert not ws.exact and len(ws.index) <= 300
    for c in (1.0, -1.0):
        cand = np.flatnonzero((margin < 1.1) & (d == c))
        kept = np.intersect1d(ws.index[~ws.anchor], cand)
        exact = kept[ws.multiplicity[np.searchsorted(ws.index, kept)] == 1.0]
        # the exactly kept ones are the nearest to F = 0 of their class ...
        assert len(exact) >= int(NEAR_FRACTION * len(kept))
        assert np.abs(margin[exact]).max() <= np.sort(np.abs(margin[cand]))[len(exact) - 1] + 1e-12
        # ... and the weights still stand for every candidate (unbiased loss)
        assert ws.multiplicity[np.searchsorted(ws.index, kept)].sum() == pytest.approx(len(cand))


@pytest.mark.parametrize("sigma, nu, certified", [
    (0.35, 1.0, False),   # ~2000 support vectors: the working set is a nearest-first sample
    (0.7, 1.0, False),
    (0.5, 100.0, True),   # few support vectors: rounds continue until the full QP is certified
])
def test_working_set_fit_is_as_accurate_as_libsvm(sigma, nu, certified):
    """3000 shell points, working sets of at most 400: balanced accuracy >= libsvm's - 0.5 points."""
    from sklearn import svm as sklearn_svm  # a declared test dependency: missing fails, never skips

    X, d = shell_data(3000, seed=3000)
    Xt, dt = shell_data(20000, seed=3001)
    ours = BoundarySVM(sigma=sigma, nu=nu, max_points=400, random_state=0).fit(X, d)
    assert ours.reduction_["certified"] is certified and ours.reduction_["n_working"] <= 400
    if certified:
        assert ours.reduction_["left_out_violating"] == 0
    lib = sklearn_svm.SVC(kernel="rbf", gamma=1.0 / sigma**2, C=nu,
                          class_weight="balanced").fit(ours.scaler_.transform(X), d)
    ours_bacc = balanced_accuracy(dt, ours.predict(Xt))
    lib_bacc = balanced_accuracy(dt, lib.predict(ours.scaler_.transform(Xt)).astype(int))
    assert ours_bacc >= lib_bacc - 0.005, (ours_bacc, lib_bacc)


# ----------------------------------------------------------------------- derivatives
def test_gradient_matches_finite_differences(small, circle):
    for svm, X, _ in (small, circle):
        rng = np.random.default_rng(11)
        P = X[rng.choice(len(X), 6, replace=False)] + rng.normal(0, 0.02, (6, X.shape[1]))
        G = svm.gradient(P)
        h = 1e-6
        for p, g in zip(P, G):
            fd = np.array([(svm.decision_function(p + h * e)[0] - svm.decision_function(p - h * e)[0]) / (2 * h)
                           for e in np.eye(len(p))])
            assert np.allclose(g, fd, rtol=1e-5, atol=1e-6 * max(1.0, np.abs(fd).max()))


def test_casadi_function_matches_numpy(small, reduced):
    for svm, X, _ in (small, reduced):
        rng = np.random.default_rng(2)
        P = X[rng.choice(len(X), 20, replace=False)] + rng.normal(0, 0.05, (20, X.shape[1]))
        F = svm.decision_function(P)
        G = svm.gradient(P)
        for kind in ("SX", "MX"):
            f = svm.casadi_function(symbolic=kind)
            assert f.size1_out(0) == 1 and f.size2_out(0) == 1
            got = np.array([float(f(p)) for p in P])
            assert np.max(np.abs(got - F)) < 1e-9
        x = ca.SX.sym("x", X.shape[1])
        jac = ca.Function("J", [x], [ca.jacobian(svm.casadi_expression(x), x)])
        for p, g in zip(P[:5], G[:5]):
            assert np.allclose(np.asarray(jac(p)).ravel(), g, rtol=1e-9, atol=1e-9)
    with pytest.raises(InvalidInputError):
        small[0].casadi_expression(ca.SX.sym("x", 2))


# ----------------------------------------------------------------------- serialisation
def test_to_arrays_round_trip_npz_and_json(small, tmp_path):
    svm, X, _ = small
    arrays = svm.to_arrays()
    path = tmp_path / "svm.npz"
    np.savez(path, **arrays)
    with np.load(path, allow_pickle=False) as z:
        back = BoundarySVM.from_arrays(dict(z))
    assert np.array_equal(back.decision_function(X), svm.decision_function(X))
    text = json.dumps({k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in arrays.items()})
    again = BoundarySVM.from_arrays(json.loads(text))
    assert np.allclose(again.decision_function(X), svm.decision_function(X), rtol=0, atol=1e-12)
    assert back.status_ is None and back.sigma_ == svm.sigma_
    bad = dict(arrays, version=99)
    with pytest.raises(ModelFormatError):
        BoundarySVM.from_arrays(bad)
    with pytest.raises(ModelFormatError):
        BoundarySVM.from_arrays(dict(arrays, dual_coef=arrays["dual_coef"][:-1]))
    with pytest.raises(ModelFormatError):
        BoundarySVM.from_arrays({k: v for k, v in arrays.items() if k != "sigma"})
    nan = arrays["support_vectors_scaled"].copy()
    nan[0, 0] = np.nan
    with pytest.raises(ModelFormatError):
        BoundarySVM.from_arrays(dict(arrays, support_vectors_scaled=nan))


def test_fit_is_deterministic_for_a_seed(reduced):
    svm, X, d = reduced
    again = BoundarySVM(**svm.get_params()).fit(X, d)
    assert np.array_equal(again.dual_coef_, svm.dual_coef_)
    assert np.array_equal(again.support_, svm.support_)


# ----------------------------------------------------------------------- errors
def test_error_cases_are_named_exceptions():
    X, d = paper_like_boundary_data(200, seed=1, mode2_fraction=0.1)
    with pytest.raises(InvalidInputError, match="only one mode"):
        BoundarySVM(sigma=1.0, nu=1.0).fit(X, np.ones(len(d)))
    few = d.copy()
    few[few < 0] = 1.0
    few[:3] = -1.0
    with pytest.raises(InvalidInputError, match="too few points"):
        BoundarySVM(sigma=1.0, nu=1.0).fit(X, few)
    for bad in (np.nan, np.inf, -np.inf):
        Xb = X.copy()
        Xb[17, 1] = bad
        with pytest.raises(InvalidInputError, match="non-finite.*row 17, column 1"):
            BoundarySVM(sigma=1.0, nu=1.0).fit(Xb, d)
    db = d.copy()
    db[0] = 0.0
    with pytest.raises(InvalidInputError, match=r"\+1"):
        BoundarySVM(sigma=1.0, nu=1.0).fit(X, db)
    with pytest.raises(InvalidInputError):
        BoundarySVM(sigma=1.0, nu=1.0).fit(X, d > 0)  # booleans are not labels
    with pytest.raises(InvalidInputError):
        BoundarySVM(sigma=1.0, nu=1.0).fit(X[:, 0], d)  # 1-D X
    with pytest.raises(InvalidInputError):
        BoundarySVM(sigma=1.0, nu=1.0).fit(X, d[:-1])
    with pytest.raises(InvalidInputError):
        BoundarySVM(sigma=-1.0).fit(X, d)
    with pytest.raises(InvalidInputError):
        BoundarySVM(class_weight="weird").fit(X, d)
    for bad in (1.5, -0.1, np.nan, "half"):
        with pytest.raises(InvalidInputError, match="near_fraction"):
            BoundarySVM(sigma=1.0, nu=1.0, near_fraction=bad).fit(X, d)
    with pytest.raises(NotFittedError):
        BoundarySVM().decision_function(X)
    svm = BoundarySVM(sigma=1.0, nu=10.0).fit(X, d)
    with pytest.raises(InvalidInputError):
        svm.decision_function(X[:, :2])
    Xq = X[:3].copy()
    Xq[1, 2] = np.nan
    with pytest.raises(InvalidInputError, match="non-finite"):
        svm.gradient(Xq)


def test_solver_not_reaching_tolerance_raises_with_osqp_status():
    X, d = paper_like_boundary_data(200, seed=1, mode2_fraction=0.1)
    with pytest.raises(SolverError) as info:
        BoundarySVM(sigma=0.5, nu=1000.0, max_iter=2).fit(X, d)
    assert info.value.solver == "osqp"
    assert info.value.status == "maximum iterations reached"
    assert "III.9" in str(info.value)


def test_an_osqp_workspace_is_factorised_once_at_the_requested_rho():
    """Issue 13: osqp-python's setup(..., rho=r) factorises at r and then again in update_rho(r);
    the dual's workspace is set up at r with no update (OSQP's update_time stays 0), and its answer
    is the one a workspace set up at the default rho and moved to r gives."""
    from planshift.boundary.svm.kernel import FeatureScaler, gaussian_kernel
    from planshift.boundary.svm.qp import _osqp_workspace, _run, lsvm_hessian
    X, d = paper_like_boundary_data(120, seed=2)
    S = FeatureScaler.fit(X, "isotropic").transform(X)
    Q = lsvm_hessian(gaussian_kernel(S, S, 1.0), d, np.ones(len(d)), 100.0)
    settings = {"rho": 0.37, "verbose": False, "scaling": 0, "eps_abs": 1e-6, "eps_rel": 1e-6}
    solver = _osqp_workspace(Q, settings)
    assert solver.settings.rho == 0.37 and solver._solver.info.update_time == 0.0
    assert settings["rho"] == 0.37  # the caller's settings are not consumed
    moved = _osqp_workspace(Q, {k: v for k, v in settings.items() if k != "rho"})
    moved.update_settings(rho=0.37)
    assert moved._solver.info.update_time > 0.0  # what the set-up no longer pays
    assert np.array_equal(_run(solver)[1], _run(moved)[1])


def test_hard_dual_gets_a_certified_osqp_fallback_not_an_error():
    """Issue 13: ADMM out of iterations on an ill-conditioned dual (nu = 1000, mode-j weight 20)
    is no error when OSQP's restart (Ruiz scaling, fresh rho, warm start) certifies the answer."""
    from planshift.boundary.svm.kernel import FeatureScaler, gaussian_kernel
    from planshift.boundary.svm.qp import FALLBACK_KKT_TOL, solve_lsvm_dual
    X, d = paper_like_boundary_data(300, seed=1, mode2_fraction=0.1)
    S = FeatureScaler.fit(X, "isotropic").transform(X)
    K, c = gaussian_kernel(S, S, 1.4), np.where(d > 0, 1.0, 20.0)
    exact = solve_lsvm_dual(K, d, c, 1000.0, max_iter=100000)
    with pytest.raises(SolverError) as info:  # the strict passes alone stall at 800 iterations
        solve_lsvm_dual(K, d, c, 1000.0, max_iter=800, fallback=False)
    assert info.value.status == "maximum iterations reached"
    sol = solve_lsvm_dual(K, d, c, 1000.0, max_iter=800)
    assert sol.status == "solved" and sol.fallback in ("working-set restart", "restart", "looser certificate")
    assert sol.natural_residual <= FALLBACK_KKT_TOL and sol.primal_residual <= FALLBACK_KKT_TOL
    F = lambda w: K @ (d * w) + d @ w  # noqa: E731  (III.12 with offset, on the training points)
    assert np.array_equal(np.sign(F(sol.w)), np.sign(F(exact.w)))


def test_real_hard_dual_is_certified_by_a_working_set_restart():
    """Issue 13: the final dual of `planshift learn --seed 0 --permute 0 --noise 0.001` (202 points,
    nu = 1000, 6 support vectors; tests/data/hard_dual_202.npz holds K, d, c, nu) stalls ADMM at
    "solved inaccurate" after max_iter; OSQP on its support and KKT violators certifies it."""
    from planshift.boundary.svm.qp import solve_lsvm_dual
    with np.load(Path(__file__).parent / "data" / "hard_dual_202.npz") as z:
        K, d, c, nu = z["K"], z["d"], z["c"], float(z["nu"])
    with pytest.raises(SolverError) as info:
        solve_lsvm_dual(K, d, c, nu, fallback=False)
    assert info.value.status == "solved inaccurate"
    sol = solve_lsvm_dual(K, d, c, nu)
    assert sol.fallback == "working-set restart" and sol.is_optimal(1e-3)
    assert int(np.sum(sol.w > 1e-9 * sol.w.max())) == 6


def test_a_working_set_that_holds_every_candidate_is_tight_and_certified():
    """Issue 13: once the candidates fit, a round keeps only points with margin < 1 + TIGHT_SLACK
    (no slack band, no anchors: ADMM's cost is finding the w_k at the bound 0), and the rounds
    still end certified with the full QP's F.  paper-like data, nu = 1000, working sets of 200."""
    from planshift.boundary.svm.core import TIGHT_SLACK
    X, d = paper_like_boundary_data(700, seed=11)
    ours = BoundarySVM(sigma=0.7, nu=1000.0, max_points=200, random_state=0).fit(X, d)
    full = BoundarySVM(sigma=0.7, nu=1000.0, max_points=None, random_state=0).fit(X, d)
    rep = ours.reduction_
    assert rep["certified"] and not rep["subsampled"] and rep["left_out_violating"] == 0, rep
    margin = d * ours.decision_function(X)
    # the final set: the support vectors and the few points within TIGHT_SLACK of the margin
    assert rep["n_support"] <= rep["n_working"] <= int(np.sum(margin < 1.0 + TIGHT_SLACK)), rep
    assert np.abs(ours.decision_function(X) - full.decision_function(X)).max() < 1e-6


# ----------------------------------------------------------------------- vs libsvm
def test_balanced_accuracy_not_below_libsvm_on_paper_data():
    from sklearn import svm as sklearn_svm  # a declared test dependency: missing fails, never skips

    # B_12 from the DART world, in the repository: a missing file fails the run (no synthetic stand-in)
    assert PAPER_NPZ.is_file(), f"{PAPER_NPZ} is missing (it is part of the repository)"
    with np.load(PAPER_NPZ) as z:
        X, d = np.asarray(z["X"], float), np.asarray(z["d"], float)
    tr, te = stratified_split(d, 0.3, np.random.default_rng(12))
    X, d, Xt, dt = X[tr], d[tr], X[te], d[te]
    ours = BoundarySVM(random_state=0).fit(X, d)
    S, St = ours.scaler_.transform(X), ours.scaler_.transform(Xt)
    lib = sklearn_svm.SVC(kernel="rbf", gamma=1.0 / ours.sigma_**2, C=ours.nu_,
                          class_weight="balanced").fit(S, d)
    ours_bacc = balanced_accuracy(dt, ours.predict(Xt))
    lib_bacc = balanced_accuracy(dt, lib.predict(St).astype(int))
    assert ours.selection_.method == "validation"
    assert ours_bacc >= lib_bacc - 0.005, (ours_bacc, lib_bacc, ours.sigma_, ours.nu_)


def test_a_refit_searches_the_grid_next_to_the_previous_choice():
    """Issue 13: step 4's refit of a boundary searches the 3 x 3 grid points around step 2's sigma, nu."""
    from planshift.boundary.svm.selection import NU_GRID, SIGMA_GRID
    from planshift.learning.protocol import _near
    assert _near(SIGMA_GRID, 0.5) == [0.35, 0.5, 0.7]
    assert _near(SIGMA_GRID, 1.4) == [1.0, 1.4]  # an edge of the grid: its one neighbour
    assert _near(NU_GRID, 1.0) == [1.0, 10.0]
    assert _near(NU_GRID, 120.0) == [10.0, 100.0, 1000.0]  # nearest in log scale
