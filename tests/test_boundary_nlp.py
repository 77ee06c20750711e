"""The boundary NLPs built from a fitted BoundarySVM (issue 13): one MX graph of matrix
operations over every support vector, the curve NLP's Hessian by parts, solvers keyed by
the SVM's arrays.  Real SVM fits (OSQP), real IPOPT; the reference is an SX F written here
from the SVM's arrays one support vector at a time (the form the NLPs were expanded from)."""
from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from planshift.boundary import nlp
from planshift.boundary.fit import fit_boundary
from planshift.boundary.nlp import Discriminant, curve_solver, ipopt_options
from planshift.boundary.svm.estimator import BoundarySVM

R, Q = 0.15, 0.5  # mode i inside a circle of radius R around (q, 0); x = [hx, hy, q]


def disc_data(n: int, seed: int, centre: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    q = rng.uniform(Q - 0.05, Q + 0.05, n)
    h = np.c_[q + rng.uniform(-0.3, 0.3, n), rng.uniform(-0.3, 0.3, n)]
    d = np.where(np.hypot(h[:, 0] - q - centre, h[:, 1]) < R, 1, -1)
    return np.c_[h, q], d


@pytest.fixture(scope="module")
def svm() -> BoundarySVM:
    X, d = disc_data(400, 0)
    return BoundarySVM(sigma=0.4, nu=100.0, random_state=0).fit(X, d)


def reference_F(svm: BoundarySVM) -> ca.Function:
    """F (III.12) in SX, a sum over the support vectors of exp(-‖s - a_j‖² / σ²)."""
    x = ca.SX.sym("x", svm.n_features_in_)
    s = (x - svm.scaler_.mean) / svm.scaler_.scale
    f = svm.intercept_
    for a, c in zip(svm._A, svm.dual_coef_):
        f = f + c * ca.exp(-ca.sumsqr(s - a) / svm.sigma_**2)
    return ca.Function("F_ref", [x], [f])


def on_circle(n: int, a0: float = -1.3, a1: float = 1.3) -> np.ndarray:
    a = np.linspace(a0, a1, n)
    return np.c_[Q + R * np.cos(a), R * np.sin(a)]


def test_expression_is_per_column_and_its_graph_does_not_grow_with_the_support(svm):
    X, _ = disc_data(30, 5)
    xs = ca.MX.sym("x", 3, 30)
    F = ca.Function("F", [xs], [svm.casadi_expression(xs)])
    got = np.asarray(F(X.T)).ravel()
    assert np.max(np.abs(got - svm.decision_function(X))) < 1e-10
    sizes = {}
    for n in (60, 400):  # two SVMs of very different support
        Xn, dn = disc_data(n, 1)
        other = BoundarySVM(sigma=0.4, nu=100.0, random_state=0).fit(Xn, dn)
        x = ca.MX.sym("x", 3, 9)
        sizes[len(other.support_)] = ca.Function("F", [x], [other.casadi_expression(x)]).n_nodes()
    assert len(sizes) == 2 and len(set(sizes.values())) == 1, sizes


def test_svm_curve_matches_the_expanded_reference(svm):
    data = on_circle(25)
    [mine] = fit_boundary(svm, Q, data)
    [ref] = fit_boundary(reference_F(svm), Q, data)  # its own SX-expanded solver, exact Hessian
    assert mine.ok and ref.ok
    np.testing.assert_allclose(mine.nodes, ref.nodes, rtol=0, atol=1e-6)
    np.testing.assert_allclose(mine.node_F, ref.node_F, rtol=0, atol=1e-6 * mine.f_range)


def test_hessian_by_parts_is_the_hessian_of_the_lagrangian(svm):
    n_nodes, dim, m = 9, 2, 1
    opts = ipopt_options(None)
    mine = curve_solver(Discriminant.of_svm(svm), n_nodes, dim, m, opts).solver.get_function("nlp_hess_l")
    F = reference_F(svm)
    x = ca.MX.sym("x", 3)
    Fc = ca.Function("Fc", [x], [F(x)])
    ref = curve_solver(Discriminant.of_function(Fc, F), n_nodes, dim, m, opts).solver.get_function("nlp_hess_l")
    rng = np.random.default_rng(3)
    for _ in range(3):
        W = on_circle(n_nodes)[1:-1] + rng.normal(0, 0.02, (n_nodes - 2, dim))
        p = np.r_[on_circle(n_nodes)[0], on_circle(n_nodes)[-1], Q, 1 / 2.5, 1.0, 0.05 / 0.1**2]
        lam_f = rng.uniform(0.5, 2.0)
        a = np.asarray(ca.densify(mine(W.reshape(-1), p, lam_f, np.zeros(0))))
        b = np.asarray(ca.densify(ref(W.reshape(-1), p, lam_f, np.zeros(0))))
        assert a.shape == b.shape == (dim * (n_nodes - 2),) * 2
        assert np.max(np.abs(np.triu(a) - np.triu(b))) < 1e-8 * max(1.0, np.max(np.abs(b)))


def test_one_solver_per_svm_arrays_and_a_refit_in_place_is_a_new_one():
    X, d = disc_data(300, 2)
    svm = BoundarySVM(sigma=0.4, nu=100.0, random_state=0).fit(X, d)
    data = on_circle(20)
    fit_boundary(svm, Q, data)
    keys = set(nlp._cache)
    twin = BoundarySVM.from_arrays(svm.to_arrays())  # another boundary with the same F
    [c_twin] = fit_boundary(twin, Q, data)
    assert set(nlp._cache) == keys  # served by the same solvers
    # refit the same object on a disc moved by 0.04: its solvers must not be reused
    X2, d2 = disc_data(300, 2, centre=0.04)
    svm.fit(X2, d2)
    moved = on_circle(20) + [0.04, 0.0]
    [c] = fit_boundary(svm, Q, moved)
    assert set(nlp._cache) - keys
    assert c.ok and c.rel_F_max < 0.05
    assert c_twin.ok
    assert np.max(np.abs(np.hypot(c.nodes[:, 0] - Q - 0.04, c.nodes[:, 1]) - R)) < 0.02
