"""The plan path's rewritten arithmetic (issue 13, branch issue13m) is numpy's, bit for bit.

Each rewrite drops numpy's per-call dispatch or a Python overhead on the few-row arrays a plan
works on, keeping the operations on every element and their order, so a plan is the same to the
last bit.  Each is checked against the expression it replaced, on random inputs:

* the SVM's F on few rows with the support vectors stored by feature (``kernel_expansion_cols``),
  and ``Boundary.F_rows`` keeping that copy only for the fit it was made from;
* ``linspace`` (the projection's fine grid, the candidates' lateral grid) and ``path_points``;
* the local fit's kernel weights summed column by column (``PushMap.local_one``);
* the scalar two-joint map evaluation (``_eval_2j``) with its weights unpacked;
* the reach cells' distances with their concatenation kept (``_nearest_in_cells``), following a
  cell the reach database grows.
"""
from __future__ import annotations

import math

import numpy as np

from planshift.boundary.learned import Boundary
from planshift.boundary.svm.estimator import BoundarySVM
from planshift.boundary.svm.kernel import kernel_expansion, kernel_expansion_cols
from planshift.learning.reach_chain import HandReach, _eval_2j
from planshift.mapping.push import PushMap
from planshift.planning.projection import linspace


def test_f_on_few_rows_by_feature_is_kernel_expansion_bit_for_bit():
    rng = np.random.default_rng(11)
    for _ in range(300):
        p, m, k = int(rng.integers(1, 5)), int(rng.integers(1, 60)), int(rng.integers(1, 800))
        S, A = rng.normal(size=(m, p)), rng.normal(size=(k, p))
        coef, sigma = rng.normal(size=k), float(rng.uniform(0.2, 3.0))
        want = kernel_expansion(S, A, coef, sigma, 0.3)
        assert np.array_equal(kernel_expansion_cols(S, np.ascontiguousarray(A.T), coef, sigma, 0.3), want)


def test_f_rows_keeps_the_support_vectors_by_feature_only_for_their_fit():
    rng = np.random.default_rng(12)
    X = rng.uniform(-1, 1, (300, 3))
    d = np.where(X[:, 0] > 0.1, -1, 1)
    b = Boundary(lower=0, upper=1, pusher=0, pushed=1, pusher_cols=[0, 1], pushed_cols=[2],
                 svm=BoundarySVM(sigma=0.7, nu=50.0).fit(X, d), f_range=1.0, bin_width=0.1)
    Q = rng.uniform(-1, 1, (41, 3))
    assert np.array_equal(b.F_rows(Q), b.svm.decision_function(Q))
    b.svm.fit(X, np.where(X[:, 1] > -0.2, -1, 1))  # refitted in place: new support vectors
    assert np.array_equal(b.F_rows(Q), b.svm.decision_function(Q))


def test_linspace_and_path_points_are_numpys_bit_for_bit():
    rng = np.random.default_rng(13)
    for _ in range(3000):
        a, c = (rng.normal(size=2) * 10.0 ** rng.uniform(-6, 2)).tolist()
        n = int(rng.integers(2, 60))
        if rng.random() < 0.05:
            c = a  # a zero step: numpy's own special case
        assert np.array_equal(linspace(a, c, n), np.linspace(a, c, n))
    for want in range(2, 300):  # every path length up to 300 points (1/(n − 1) · (n − 1) is not 1 for all n)
        a, u = rng.normal(size=2), rng.normal(size=2)
        spacing = float(rng.uniform(0.01, 0.5))
        b = a + u / np.linalg.norm(u) * spacing * max(want - 1.5, 0.5)
        n = max(2, int(np.ceil(np.linalg.norm(b - a) / spacing)) + 1)
        got = HandReach.path_points(a, b, spacing)
        assert len(got) == n == want and np.array_equal(got, a + np.linspace(0.0, 1.0, n)[:, None] * (b - a))


def test_the_local_fits_kernel_weights_are_the_support_bit_for_bit():
    """local_one's weights sum the squared distance column by column (numpy's order below 8 columns,
    its pairwise sum from 8 on): its support is support()'s, for maps of 2 to 10 columns."""
    rng = np.random.default_rng(14)
    for d_i, d_j in ((1, 1), (2, 1), (1, 2), (2, 2), (4, 3), (4, 4), (5, 5)):
        X = rng.normal(size=(120, d_i + d_j))
        du = rng.normal(size=(120, d_i))
        dv = du[:, :1].repeat(d_j, axis=1) * 0.8 + 0.01 * rng.normal(size=(120, d_j))
        pm = PushMap(bandwidths=(0.8,)).fit(X, du, dv)
        for x in rng.normal(size=(20, d_i + d_j)):
            assert pm.local_one(x)[1] == pm.support(x)


def _eval_2j_reference(wx, wy, t0, t1):
    """The two-joint evaluation as it was written before its weights were unpacked (issue13f)."""
    c0, s0, c1, s1 = math.cos(t0), math.sin(t0), math.cos(t1), math.sin(t1)
    out = []
    for w in (wx, wy):
        g1, g2 = w[1] + c0 * w[4] + s0 * w[7], w[2] + c0 * w[5] + s0 * w[8]
        out += (w[0] + c0 * w[3] + s0 * w[6] + c1 * g1 + s1 * g2,
                c0 * w[6] - s0 * w[3] + c1 * (c0 * w[7] - s0 * w[4]) + s1 * (c0 * w[8] - s0 * w[5]),
                c1 * g2 - s1 * g1)
    return out[0], out[3], out[1], out[2], out[4], out[5]


def test_the_scalar_two_joint_evaluation_is_its_reference_bit_for_bit():
    rng = np.random.default_rng(15)
    for _ in range(20):
        wx, wy = tuple(rng.normal(size=9).tolist()), tuple(rng.normal(size=9).tolist())
        for t0, t1 in rng.uniform(-4, 4, (200, 2)).tolist():
            assert _eval_2j(wx, wy, t0, t1) == _eval_2j_reference(wx, wy, t0, t1)


def test_the_reach_cells_distances_follow_a_grown_cell():
    """The cells' concatenation is kept per tuple of the cells' ids: a cell the reach database grows
    is a new array, so the next plan's distances are the grown cell's."""
    from planshift.learning.reach import ReachDatabase
    from planshift.planning.planner import _nearest_in_cells

    db = ReachDatabase(radius={1: 0.05})
    tau, g = (0, 1), (("c0:0", "0"),)
    for y in ([0.0, 0.0], [1.0, 0.0], [0.0, 1.0]):
        db.add(tau, g, 1, np.array(y))
    db.add(tau, (("c0:0", "1"),), 1, np.array([3.0, 3.5]))
    goal = np.array([2.0, 2.0])

    def now():
        cells = [pts for _, pts in db.cells_of(tau)]
        return _nearest_in_cells(cells, goal), [float(np.min(np.linalg.norm(c - goal, axis=1))) for c in cells]

    got, want = now()
    assert got == want
    db.add(tau, g, 1, np.array([1.9, 2.0]))  # grows the cell (a new view of its buffer)
    got2, want2 = now()
    assert got2 == want2 and got2[0] < got[0]


def test_the_kept_contact_offsets_are_computed_afresh_and_follow_new_contacts():
    """_pusher_ends' contact offset per sign pattern is kept on the boundary for its contact arrays:
    the same numbers as computed afresh, and a boundary given new contacts gets new ones."""
    from planshift.planning.chain_limits import MIN_FACE, _contact_offset
    from planshift.quantile import median, percentiles

    rng = np.random.default_rng(16)
    b = Boundary(lower=1, upper=2, pusher=1, pushed=2, pusher_cols=[0], pushed_cols=[1],
                 svm=BoundarySVM(), f_range=1.0, bin_width=0.1)

    def fresh(way):
        off = b.contact_x[:, 1] - b.contact_x[:, 0]
        o = off[np.all(np.sign(b.contact_dv) == way, axis=1)]
        if len(o) < MIN_FACE:
            return None
        p90, p10 = percentiles(o, (90, 10))
        return median(o), float(p90 - p10)

    for trial in range(3):
        y_prev = rng.normal(size=(60, 2))
        b.set_contacts(y_prev, y_prev + rng.normal(0, 0.01, (60, 2)) + [0.0, 0.2 * (trial - 1)])
        for way in (np.array([1.0]), np.array([-1.0])):
            for _ in range(2):  # the second call is the kept one
                assert _contact_offset(b, way) == fresh(way)


def test_the_local_fit_at_an_infinite_width_is_solved_once_per_fit_bit_for_bit():
    """At an infinite kernel width every step weighs 1 wherever x is, so local_one keeps one fit: it is
    the four reweightings on unit weights bit for bit at every query, and a refit on other data, a new
    prior or a support below the one asked for is not answered from the kept one."""
    rng = np.random.default_rng(16)
    X = rng.normal(size=(90, 2))
    du = rng.normal(size=(90, 1))
    dv = 0.7 * du + 0.02 * rng.normal(size=(90, 1))
    pm = PushMap(bandwidths=(np.inf,)).fit(X, du, dv)
    lam = pm.prior * pm.u2_
    want = pm._solve_P_one(np.ones(90), lam)
    for x in rng.normal(size=(5, 2)):
        P, sup = pm.local_one(x)
        assert sup == 90.0 and np.array_equal(P, want)
        P[...] = 0.0  # the caller's copy: the kept fit is not changed through it
    assert np.array_equal(pm.local_one(X[0])[0], want)
    assert pm.local_one(X[0], min_support=91.0)[0] is None
    pm.prior = 3.0  # another prior: solved again
    assert np.array_equal(pm.local_one(X[0])[0], pm._solve_P_one(np.ones(90), pm.prior * pm.u2_))
    dv2 = -0.4 * du + 0.02 * rng.normal(size=(90, 1))
    pm.fit(X, du, dv2)  # a refit on other data: solved again
    again = pm.local_one(X[0])[0]
    assert np.array_equal(again, pm._solve_P_one(np.ones(90), pm.prior * pm.u2_)) and again[0, 0] < 0


def test_f_along_a_line_is_f_rows_bit_for_bit():
    """Boundary.F_line (the projection's F on p0 + t·n with the pushed group fixed) gives F_rows' numbers
    on the assembled rows, for pushers and pushed groups of 1 and 2 dimensions."""
    rng = np.random.default_rng(17)
    for d_i, d_j in ((1, 1), (2, 1), (2, 2), (1, 2)):
        X = rng.uniform(-0.3, 0.3, (160, d_i + d_j))
        d = np.where(X[:, 0] + 0.5 * X[:, -1] > 0.02, 1, -1)
        svm = BoundarySVM(sigma=0.4, nu=50.0).fit(X, d)
        b = Boundary(lower=0, upper=1, pusher=0, pushed=1, pusher_cols=list(range(d_i)),
                     pushed_cols=list(range(d_i, d_i + d_j)), svm=svm, f_range=1.0, bin_width=0.1)
        for _ in range(10):
            p0, n, rest = rng.uniform(-0.3, 0.3, d_i), rng.normal(size=d_i), rng.uniform(-0.3, 0.3, d_j)
            t = np.sort(rng.uniform(-0.1, 0.1, int(rng.integers(1, 42))))
            rows = np.column_stack([p0[None, :] + t[:, None] * n[None, :], np.tile(rest, (len(t), 1))])
            assert np.array_equal(b.F_line(p0, n, rest)(t), b.F_rows(rows)), (d_i, d_j)
