"""What the plan path's speed-ups (issue 13) must keep: the same answers, computed more cheaply.

* the via-point projection (min t² s.t. F(p0 + t·n) = 0) is the root of F along the normal nearest
  p0, found by bracketing: it lands on F = 0 and picks the nearer of two roots;
* the hand's reach (Gauss–Newton per point, stopping early, restarting only where a bound held a
  point) gives the residuals of the plain iteration on every point, in reach and out of it;
* the via point's candidate search solves the middle candidate's push first and stops there when the
  hand can follow it, answering exactly what the full search over every candidate answers;
* a loaded model carries the planner's per-model caches (so its first plan builds nothing), and a
  push map read back from a file is the map that was written (its kernel width is not chosen again);
* an object's polygon, kept at q = 0 and moved with the object, is the polygon computed where the
  object is, and a refit of the contacts gives the new contacts' polygon.
"""
from __future__ import annotations

import numpy as np
import pytest

from planshift.boundary.learned import Boundary
from planshift.boundary.svm.estimator import BoundarySVM
from planshift.errors import ModelFormatError, SolverError, UnreachableTargetError
from planshift.learning.reach_chain import HAND_TOL, HandReach
from planshift.mapping.adapters import GroupMap
from planshift.mapping.kinematic import KinematicMap
from planshift.planning.projection import _project
from planshift.world.oracle import forward
from planshift.world.scene import load_scene


@pytest.fixture(scope="module")
def slab():
    """A boundary with two roots along x: mode j (d = −1) for −0.04 < x < 0.06, mode i outside."""
    rng = np.random.default_rng(0)
    X = np.column_stack([rng.uniform(-0.3, 0.3, 1500), rng.uniform(-0.1, 0.1, 1500), rng.uniform(0.4, 0.6, 1500)])
    d = np.where((X[:, 0] > -0.04) & (X[:, 0] < 0.06), -1, 1)
    svm = BoundarySVM(sigma=0.5, nu=100.0).fit(X, d)
    b = Boundary(lower=0, upper=1, pusher=0, pushed=1, pusher_cols=[0, 1], pushed_cols=[2], svm=svm,
                 f_range=float(np.ptp(svm.decision_function(X))), bin_width=0.1)
    return b


def test_the_via_point_is_the_root_of_f_nearest_the_contact(slab):
    n = np.array([1.0, 0.0])
    for p0, near in (([0.0, 0.0], -0.04), ([0.03, 0.02], 0.06)):
        p = _project(None, slab, np.array(p0), np.array([0.5]), n)
        assert abs(p[1] - p0[1]) < 1e-12  # moved along the normal only
        assert abs(slab.F(np.r_[p, 0.5])) < 1e-6 * slab.f_range  # on F = 0
        assert abs(p[0] - near) < 0.015  # the nearer root (the SVM's, a little off the data's)


def test_a_via_point_with_no_root_within_reach_is_a_solver_error(slab):
    with pytest.raises(SolverError) as exc:
        _project(None, slab, np.array([0.25, 0.0]), np.array([0.5]), np.array([1.0, 0.0]))
    assert exc.value.status == "no_root"


def _plain_solve(hr, P, iterations=10):
    """The reference: projected damped Gauss–Newton on every point for every iteration, from each
    of the 4 nearest samples of the joint range, keeping the best (what HandReach did before)."""
    _, idx = hr.tree.query(P, k=4)
    best_r = np.full(len(P), np.inf)
    for k in range(idx.shape[1]):
        th = hr.theta[idx[:, k]].copy()
        for _ in range(iterations):
            e = P - hr.kin.predict(th)
            J = hr.kin.jacobian(th)
            A = J @ np.transpose(J, (0, 2, 1)) + 1e-6 * np.eye(2)
            th = np.clip(th + np.einsum("kdn,kd->kn", J, np.linalg.solve(A, e[..., None])[..., 0]), hr.lo, hr.hi)
        best_r = np.minimum(best_r, np.linalg.norm(P - hr.kin.predict(th), axis=1))
    return best_r


def test_hand_reach_stopping_early_changes_no_residual():
    """Points in reach, and out of it (where the iteration stalls and only the stopping rules end it)."""
    scene = load_scene("paper")
    lo = np.array([a for a, _ in scene.arm.joint_limits])
    hi = np.array([b for _, b in scene.arm.joint_limits])
    th = np.random.default_rng(0).uniform(lo, hi, (600, 2))
    hr = HandReach(KinematicMap().fit(th, forward(scene, th)))
    base = np.array(scene.arm.base)
    far = base + np.array([[r * np.cos(a), r * np.sin(a)] for r in (1.5, 1.7) for a in np.linspace(-0.6, 2.0, 7)])
    near = forward(scene, np.random.default_rng(1).uniform(lo + 0.1, hi - 0.1, (20, 2)))
    P = np.vstack([far, near, [[-0.6, 0.5]]])  # the last: behind the base, the shoulder's limit holds it
    _, r = hr.solve_many(P)
    ref = _plain_solve(hr, P)
    assert np.all(r[len(far):len(far) + 20] < HAND_TOL)
    assert np.all(ref[: len(far)] > 0.05)  # out of reach
    # the early stops may end a stalled point slightly sooner or later: far below HAND_TOL
    assert np.all(np.abs(r - ref) < 1e-4), np.c_[r, ref]


def test_a_loaded_model_carries_the_planners_caches(paper_model):
    from planshift.learning.model import Model
    from planshift.planning.planner import _CELLS_CAT, _CELLS_CAT_MAX, _concatenated

    # a cache one short of full, as other models' plans leave it: the load's cells must all stay
    # (emptied when full, it lost those the load had made before it filled up: a CI failure)
    _CELLS_CAT.clear()
    for k in range(_CELLS_CAT_MAX - 1):
        _concatenated([np.full((2, 1), float(k))])
    assert len(_CELLS_CAT) == _CELLS_CAT_MAX - 1
    m = Model.from_bytes(paper_model.to_bytes())
    assert getattr(m, "_hand_reach", None) is not None and m._hand_reach.kin is m.kin
    for h in m.pushed_by(0):
        b = m.boundary_between(0, h)
        cached = getattr(b, "_free_hand", None)
        assert cached is not None and cached[0] is m.map_between(0, h)
        kept = b.__dict__.get("_polygon_at_zero", {})
        assert set(kept) == {False, True}  # object_polygon's, both kinds
        assert kept[True][2] is not None  # and the half-planes inside_object asks for
    from planshift.learning.reach import parse_key

    taus = {parse_key(k)[0] for k in m.reach.cells}
    assert len(taus) >= 2  # else the full cache above would test nothing
    for tau in taus:  # each τ's cells concatenated
        assert tuple(id(pts) for _, pts in m.reach.cells_of(tau)) in _CELLS_CAT, tau


def test_a_push_map_read_back_is_the_map_written():
    rng = np.random.default_rng(3)
    x = np.column_stack([rng.uniform(0.5, 1.5, 300), rng.uniform(-0.2, 0.2, 300), rng.uniform(0.3, 1.2, 300)])
    du = rng.normal(0, 0.01, (300, 2))
    dv = du[:, :1] * (1 + 0.5 * (x[:, 1:2] > 0))  # the push relation differs across the face: a local fit
    gm = GroupMap().fit(x, du, dv)
    back = GroupMap.from_arrays(gm.to_arrays())
    assert back.bandwidth_ == gm.bandwidth_
    q = x[:20]
    assert np.array_equal(back.jacobian(q), gm.jacobian(q))
    bad = gm.to_arrays()
    bad["params"] = bad["params"].copy()
    bad["params"][2] = np.nan
    with pytest.raises(ModelFormatError):
        GroupMap.from_arrays(bad)


def _full_search(hr, qs, shift):
    """The via point's candidate search as it was (issue 13b): every candidate's push end, then the
    whole paths of those whose end is reachable, in order; else the candidate ending nearest the reach."""
    ends = hr.solve_many(np.array([q + shift for q in qs]))[1]
    best = (qs[int(np.argmin(ends))], float(np.min(ends)))
    for k in [k for k in range(len(qs)) if ends[k] <= HAND_TOL]:
        miss = float(np.max(hr.solve_many(hr.path_points(qs[k], qs[k] + shift, spacing=0.05))[1]))
        if miss <= HAND_TOL:
            return qs[k], miss
    return best


def test_the_via_points_candidate_search_is_the_full_search_solving_only_the_middle_when_it_passes():
    from planshift.planning.planner import _followable

    scene = load_scene("paper")
    lo = np.array([a for a, _ in scene.arm.joint_limits])
    hi = np.array([b for _, b in scene.arm.joint_limits])
    th = np.random.default_rng(0).uniform(lo, hi, (600, 2))
    hr = HandReach(KinematicMap().fit(th, forward(scene, th)))
    solved = []
    real = hr.solve_many
    hr.solve_many = lambda P, *a, **k: (solved.append(len(np.atleast_2d(P))), real(P, *a, **k))[1]
    base = np.array(scene.arm.base)

    def at(r, a):
        return base + r * np.array([np.cos(a), np.sin(a)])

    radial = np.array([np.cos(-0.3), np.sin(-0.3)])
    cases = {
        "the middle passes": ([at(1.0, -0.3), at(1.0, -0.25), at(1.0, -0.35)], 0.2 * radial),
        "the middle's push ends out of reach": ([at(1.35, -0.3), at(1.1, -0.3), at(1.0, -0.3)], 0.2 * radial),
        # a chord of the ring the hand reaches (0.25 to 1.4 from the base): both ends in reach, its middle not
        "the middle's push passes out of reach": ([at(0.3, -1.5), at(0.9, -1.0)], at(0.3, 0.4) - at(0.3, -1.5)),
        "none passes": ([at(1.4, -0.3), at(1.35, -0.3)], 0.3 * radial),
    }
    for name, (qs, shift) in cases.items():
        solved.clear()
        got = _followable(hr, qs, shift)  # (candidate, residual, None)
        n_new = sum(solved)
        want = _full_search(hr, qs, shift)
        assert np.array_equal(got[0], want[0]) and got[1] == want[1], name
        if name == "the middle passes":
            assert got[1] <= HAND_TOL and n_new == len(hr.path_points(qs[0], qs[0] + shift, spacing=0.05))
        else:
            assert not np.array_equal(got[0], qs[0]) or got[1] > HAND_TOL, name


def test_the_nearest_point_of_each_reach_cell_is_the_per_cell_minimum():
    from planshift.planning.planner import _nearest_in_cells

    rng = np.random.default_rng(4)
    for dim in (1, 2):
        cells = [rng.normal(size=(int(n), dim)) for n in rng.integers(1, 30, 25)]
        goal = rng.normal(size=dim)
        want = [float(np.min(np.linalg.norm(pts - goal, axis=1))) for pts in cells]
        assert _nearest_in_cells(cells, goal) == want
    assert _nearest_in_cells([], np.zeros(2)) == []


# -- the one-query paths of issue 13's second plan-speed round ------------------------------------------
def test_a_one_query_local_fit_is_the_batch_fit_and_dlower_its_inverse():
    """PushMap's one-query fit (the planner's and controller's) computes what the batch fit computes."""
    from planshift.mapping.adapters import MIN_SUPPORT
    from planshift.mapping.fitting import damped_pinv_solve

    rng = np.random.default_rng(4)
    x = np.column_stack([rng.uniform(0.5, 1.5, 250), rng.uniform(-0.2, 0.2, 250), rng.uniform(0.3, 1.2, 250)])
    du = rng.normal(0, 0.01, (250, 2))
    dv = du[:, :1] * (1 + 0.5 * (x[:, 1:2] > 0)) + rng.normal(0, 0.002, (250, 1))  # outliers for the reweighting
    gm = GroupMap(bandwidths=(0.3,)).fit(x, du, dv)
    q = x[:20] + rng.normal(0, 0.05, (20, 3))
    Zq = (q - gm.x_mean_) / gm.x_scale_
    batch = gm._solve_P(gm._weights(np.vstack([Zq, Zq[:1]]), gm.bandwidth_))[:-1]  # Q > 1: the batch path
    for k in range(20):
        P, support = gm.local_one(q[k])
        assert np.max(np.abs(P - batch[k])) < 1e-12
        assert support == gm.support(q[k])
        dy = np.array([0.01])
        want = gm.dlower_global(dy) if support < MIN_SUPPORT else damped_pinv_solve(batch[k], dy, gm.damping)
        assert np.max(np.abs(gm.dlower(q[k, :2], q[k, 2:], dy) - want)) < 1e-12


def test_median_and_percentiles_are_numpys_bit_for_bit():
    from planshift.quantile import median, percentiles

    rng = np.random.default_rng(5)
    for n in list(range(1, 12)) + [100, 101, 257]:
        for _ in range(20):
            x = np.round(rng.normal(size=n), int(rng.integers(1, 6)))  # ties and exact halves
            assert median(x) == float(np.median(x))
            qs = (1, 5, 10, 50, 90, 95, 99)
            assert percentiles(x, qs) == [float(np.percentile(x, q)) for q in qs]


def _full_scan(b, p0, rest, n):
    """The via-point projection as it was: the whole 41-point grid, then 41 points in its bracket."""
    def F(t):
        return b.svm.decision_function(np.column_stack([p0[None, :] + t[:, None] * n[None, :], np.tile(rest, (len(t), 1))]))
    ts = np.linspace(-0.1, 0.1, 41)
    for scan in range(2):
        f = F(ts)
        at = np.flatnonzero(np.sign(f[:-1]) * np.sign(f[1:]) <= 0)
        if not len(at):
            return None
        k = int(at[np.argmin(np.maximum(0.0, np.maximum(ts[at], -ts[at + 1])))])
        if scan == 0:
            ts = np.linspace(ts[k], ts[k + 1], 41)
    f0, f1 = float(f[k]), float(f[k + 1])
    t = ts[k] if f0 == f1 else ts[k] + (ts[k + 1] - ts[k]) * f0 / (f0 - f1)
    return p0 + float(t) * n


def test_the_projection_scanning_the_middle_first_answers_as_the_full_scan(slab):
    """Roots near the contact (the middle of the grid decides) and far from it (the whole grid does)."""
    n = np.array([1.0, 0.0])
    for x0 in np.linspace(-0.2, 0.2, 41):
        p0 = np.array([x0, 0.01])
        ref = _full_scan(slab, p0, np.array([0.5]), n)
        if ref is None:
            with pytest.raises(SolverError):
                _project(None, slab, p0, np.array([0.5]), n)
        else:
            assert np.array_equal(_project(None, slab, p0, np.array([0.5]), n), ref), x0


def test_the_face_a_via_point_pushes_follows_a_refit_of_the_contacts(paper_model):
    from planshift.learning.model import Model
    from planshift.planning.planner import _face

    m = Model.from_bytes(paper_model.to_bytes())
    b, gm = m.boundary_between(0, 1), m.map_between(0, 1)
    way = np.sign(b.contact_dv[0])
    face, n_out = _face(m, b, gm, way)
    assert face.any() and np.all(np.sign(b.contact_dv[face]) == way)
    # the contacts refitted (set_contacts replaces the arrays): every push the other way now
    y_prev = np.zeros((len(b.contact_x), len(m.scene.observation_labels())))
    y = y_prev.copy()
    y[:, b.pusher_cols] = b.contact_x[:, :len(b.pusher_cols)]
    y[:, b.pushed_cols] = b.contact_x[:, len(b.pusher_cols):]
    y_prev[:, b.pusher_cols] = y[:, b.pusher_cols] - b.contact_du
    y_prev[:, b.pushed_cols] = y[:, b.pushed_cols] + np.abs(b.contact_dv) * way  # moved against `way`
    b.set_contacts(y_prev, y)
    with pytest.raises(UnreachableTargetError):
        _face(m, b, gm, way)


def test_the_scalar_two_joint_reach_agrees_with_the_batch_path(monkeypatch):
    """The few-point solves run point by point in floats (SCALAR_MAX_POINTS): on random sets of 1-16
    points, in reach and out of it, they give the batch path's angles and residuals to 1e-12 wherever
    the iteration settles, and the same verdict (residual against HAND_TOL) everywhere."""
    import planshift.learning.reach_chain as rc

    scene = load_scene("paper")
    lo = np.array([a for a, _ in scene.arm.joint_limits])
    hi = np.array([b for _, b in scene.arm.joint_limits])
    th = np.random.default_rng(2).uniform(lo, hi, (600, 2))
    hr = HandReach(KinematicMap().fit(th, forward(scene, th)))
    assert hr._w2 is not None  # the paper arm's two joints take the scalar path
    rng = np.random.default_rng(3)
    settled = 0
    for trial in range(120):
        n = int(rng.integers(1, rc.SCALAR_MAX_POINTS + 1))
        if trial % 2:
            P = hr.points[rng.integers(0, len(hr.points), n)] + rng.normal(0, 0.02, (n, 2))
        else:
            P = np.array(scene.arm.base) + rng.uniform(-2.0, 2.0, (n, 2))
        start = hr.tree.query(P, k=1)[1]
        a_th, a_r, a_still = hr._gauss_newton(P, start, 10)
        th_s, r_s = hr.solve_many(P)
        with monkeypatch.context() as mp:
            mp.setattr(rc, "SCALAR_MAX_POINTS", 0)
            b_th, b_r, b_still = hr._gauss_newton(P, start, 10)
            th_b, r_b = hr.solve_many(P)
        assert np.array_equal(a_still, b_still)
        ok = ~a_still  # settled: on the map, at a bound or at rest
        settled += int(ok.sum())
        assert np.all(np.abs(a_th - b_th)[ok] < 1e-12) and np.all(np.abs(a_r - b_r)[ok] < 1e-12)
        assert np.array_equal(r_s > HAND_TOL, r_b > HAND_TOL)
        assert np.all(np.abs(r_s - r_b) < 1e-8)
    assert settled > 500


def test_a_kinematic_map_refitted_in_place_leaves_the_scalar_reach_path():
    """The scalar path holds the weights as floats; a map refitted after the reach was built must not
    be solved with the old ones (the batch path reads the map's live weights)."""
    scene = load_scene("paper")
    lo = np.array([a for a, _ in scene.arm.joint_limits])
    hi = np.array([b for _, b in scene.arm.joint_limits])
    th = np.random.default_rng(4).uniform(lo, hi, (400, 2))
    km = KinematicMap().fit(th, forward(scene, th))
    hr = HandReach(km)
    P = forward(scene, th[:3])
    assert np.all(hr.solve_many(P)[1] < 1e-6)
    km.fit(th, forward(scene, th) + 0.3)  # every hand point moved by (0.3, 0.3)
    r = hr.solve_many(P + 0.3)[1]
    assert np.all(r < 1e-6)


def test_a_local_fit_below_the_support_it_needs_is_not_solved_and_dlower_uses_the_global_fit():
    """``local_one(x, min_support)`` skips the robust fit where the caller would throw it away: it
    returns None with the support, and the fit itself above it; dlower answers as before on both sides."""
    from planshift.mapping.adapters import MIN_SUPPORT
    from planshift.mapping.fitting import damped_pinv_solve

    rng = np.random.default_rng(5)
    x = np.column_stack([rng.uniform(0.5, 1.5, 200), rng.uniform(-0.2, 0.2, 200), rng.uniform(0.3, 1.2, 200)])
    du = rng.normal(0, 0.01, (200, 2))
    gm = GroupMap(bandwidths=(1.2,)).fit(x, du, du[:, :1] + rng.normal(0, 0.002, (200, 1)))
    dy = np.array([0.01])
    seen = {True: 0, False: 0}
    for q in np.vstack([x[:10], x[:10] + [0.6, 0.3, 0.5], x[:10] + [1.5, 0.6, 1.2]]):
        P, sup = gm.local_one(q, min_support=MIN_SUPPORT)
        full, sup_full = gm.local_one(q)
        assert sup == sup_full == gm.support(q)
        low = sup < MIN_SUPPORT
        seen[low] += 1
        assert (P is None) == low
        if not low:
            assert np.array_equal(P, full)
        want = gm.dlower_global(dy) if low else damped_pinv_solve(full, dy, gm.damping)
        assert np.array_equal(gm.dlower(q[:2], q[2:], dy), want)
    assert seen[True] >= 5 and seen[False] >= 5


def test_the_planners_unchecked_f_is_decision_functions_bit_for_bit(slab):
    """Boundary.F_rows (the via-point scans' F, without the input checks) computes what the SVM's
    decision_function computes, row by row, whatever rows share the call."""
    X = np.random.default_rng(6).uniform([-0.3, -0.1, 0.4], [0.3, 0.1, 0.6], (41, 3))
    ref = slab.svm.decision_function(X)
    assert np.array_equal(slab.F_rows(X), ref)
    assert np.array_equal(np.concatenate([slab.F_rows(X[:16]), slab.F_rows(X[16:])]), ref)
    empty = Boundary(lower=0, upper=1, pusher=0, pushed=1, pusher_cols=[0, 1], pushed_cols=[2],
                     svm=BoundarySVM(), f_range=1.0, bin_width=0.1)
    from planshift.errors import NotFittedError
    with pytest.raises(NotFittedError):  # an unfitted SVM still says so
        empty.F_rows(X)


def _restarted(hr, P, iterations=10):
    """The reference restart loop of HandReach.solve_many as it was before the all-in-reach exit."""
    _, first = hr.tree.query(P, k=1)
    th, r, moving = hr._gauss_newton(P, first, iterations)
    idx = hr.tree.query(P, k=4)[1]
    for k in range(1, 4):
        held = np.any((th <= hr.lo + 1e-9) | (th >= hr.hi - 1e-9), axis=1) | moving
        bad = np.flatnonzero((r > HAND_TOL) & held)
        if not len(bad):
            break
        th2, r2, mv2 = hr._gauss_newton(P[bad], idx[bad, k], iterations)
        better = r2 < r[bad]
        th[bad[better]], r[bad[better]], moving[bad[better]] = th2[better], r2[better], mv2[better]
    return th, r


def test_hand_reach_restarts_exactly_where_the_reference_loop_does():
    """solve_many leaves the restart loop at once when every point is in reach; a point just out of it
    (residual 0.005-0.5, where a restart from the next nearest sample still gains) is restarted as before."""
    scene = load_scene("paper")
    lo = np.array([a for a, _ in scene.arm.joint_limits])
    hi = np.array([b for _, b in scene.arm.joint_limits])
    th = np.random.default_rng(0).uniform(lo, hi, (600, 2))
    hr = HandReach(KinematicMap().fit(th, forward(scene, th)))
    rng = np.random.default_rng(1)
    P = np.array(scene.arm.base) + rng.uniform(-2, 2, (1500, 2))
    _, r1, _ = hr._gauss_newton(P, hr.tree.query(P, k=1)[1], 10)
    near = P[(r1 > HAND_TOL) & (r1 < 0.5)]
    inside = P[r1 < 1e-6]
    assert len(near) > 20 and len(inside) > 20
    gained = 0
    for S in [near[i:i + 1] for i in range(len(near))] + [inside[:5], np.vstack([inside[:5], near[:2]])]:
        th_a, r_a = hr.solve_many(S)
        th_b, r_b = _restarted(hr, S)
        assert np.array_equal(r_a, r_b) and np.array_equal(th_a, th_b)
        gained += int(len(S) == 1 and r_a[0] < hr._gauss_newton(S, hr.tree.query(S, k=1)[1], 10)[1][0])
    assert gained > 0  # some of them gain by a restart: the test sees one skipped


def test_solve_small_with_one_right_hand_side_is_the_general_2x2_path_bit_for_bit():
    """The (2, 1) right-hand side (a 1-D pushed group's local fit) in floats gives the array path's
    numbers exactly (that path's column for column), and LAPACK's to rounding."""
    from planshift.mapping.fitting import solve_small

    rng = np.random.default_rng(7)
    for _ in range(200):
        M = rng.normal(0, 1, (2, 2))
        A = M @ M.T + 0.1 * np.eye(2)
        B = rng.normal(0, 1, (2, 1))
        one = solve_small(A, B)
        two = solve_small(A, np.hstack([B, B]))  # the array path (two columns)
        assert one.shape == (2, 1) and np.array_equal(one[:, 0], two[:, 0])
        assert np.allclose(one, np.linalg.solve(A, B), rtol=1e-12, atol=1e-12)


def test_the_object_polygon_with_the_planners_quantiles_is_numpys(paper_model, monkeypatch):
    """object_polygon takes its medians and percentiles from planshift.quantile (one sort, no numpy
    argument handling): the polygon is the one numpy's own functions give, certain or not."""
    import planshift.planning.approach as approach
    from planshift.world.simulator import World

    y = World(paper_model.scene).reset(seed=3).y
    b = paper_model.boundary_between(0, 1)
    # the polygon itself, not object_polygon's cache of it (which would answer both calls)
    fast = [approach._object_polygon(paper_model, b, y, certain=c) for c in (True, False)]
    monkeypatch.setattr(approach, "median", lambda x: float(np.median(x)))
    monkeypatch.setattr(approach, "percentiles", lambda x, qs: [float(np.percentile(x, q)) for q in qs])
    slow = [approach._object_polygon(paper_model, b, y, certain=c) for c in (True, False)]
    assert all(np.array_equal(f, s) for f, s in zip(fast, slow))


def test_the_object_polygon_is_the_one_at_q_zero_moved_with_the_object(paper_model):
    """object_polygon keeps the polygon at q = 0 and moves it by follow_ @ q: the polygon computed
    at each q (contacts and free hand positions moved there), to rounding, certain or not."""
    import planshift.planning.approach as approach
    from planshift.learning.model import Model

    m = Model.from_bytes(paper_model.to_bytes())
    for h, b, y in _pushed_states(m, seed=5):
        for c in (True, False):
            moved, direct = approach.object_polygon(m, b, y, certain=c), approach._object_polygon(m, b, y, certain=c)
            assert np.max(np.abs(moved - direct)) < 1e-12, (h, y, c)


def _pushed_states(m, seed: int, n: int = 10):
    """(group, its boundary with the hand, y) for ``n`` positions of each object the hand pushes, over
    its contacts' range and 0.2 beyond (the other coordinates 0)."""
    rng = np.random.default_rng(seed)
    for h in m.pushed_by(0):
        b = m.boundary_between(0, h)
        lo, hi = np.min(b.contact_x[:, 2:], axis=0), np.max(b.contact_x[:, 2:], axis=0)
        for _ in range(n):
            y = np.zeros(4)
            y[b.pushed_cols] = rng.uniform(lo - 0.2, hi + 0.2)
            yield h, b, y


def test_the_object_half_planes_are_the_sides_of_the_polygon_where_the_object_is(paper_model):
    """object_halfplanes moves the sides kept at q = 0 with the object: the normals and offsets of the
    polygon computed at each q, to rounding; and inside_object answers what the polygon computed
    there answers, at points on both sides of every side."""
    import planshift.planning.approach as approach
    from planshift.learning.model import Model
    from planshift.learning.reach_chain import inside_object

    m = Model.from_bytes(paper_model.to_bytes())

    def reference(y, p, margin=0.01):  # inside_object as it was: the sides of the polygon computed at y
        for h in m.pushed_by(0):
            b = m.boundary_between(0, h)
            if b is None or m.map_between(0, h) is None or b.contact_x is None or len(b.contact_x) < 4:
                continue
            n, c = approach._halfplanes(approach._object_polygon(m, b, y, certain=True))
            worst = float(np.max(n @ p - c))
            if abs(worst + margin) < 1e-9:
                return "tie"
            if worst < -margin:
                return h
        return None

    checked = inside = 0
    for h, b, y in _pushed_states(m, seed=7):
        n, c = approach.object_halfplanes(m, b, y, certain=True)
        poly = approach._object_polygon(m, b, y, certain=True)
        n_direct, c_direct = approach._halfplanes(poly)
        assert np.max(np.abs(n - n_direct)) < 1e-12 and np.max(np.abs(c - c_direct)) < 1e-12, (h, y)
        centre = poly.mean(axis=0)
        for k in range(len(poly)):
            mid = 0.5 * (poly[k] + poly[(k + 1) % len(poly)])
            towards = (centre - mid) / np.linalg.norm(centre - mid)
            for depth in (-0.01, 0.005, 0.02):  # outside; inside by less than the margin; by more
                p = mid + depth * towards
                want = reference(y, p)
                if want != "tie":
                    checked += 1
                    inside += want is not None
                    assert inside_object(m, y, p) == want, (h, y, k, depth)
    assert checked > 50 and inside > 10  # both answers were asked for


def test_the_object_polygon_follows_a_refit_of_the_contacts(paper_model):
    """The kept polygon belongs to the arrays it was made from: contacts set anew (set_contacts makes
    new arrays) give the polygon of the new contacts."""
    import planshift.planning.approach as approach
    from planshift.learning.model import Model

    m = Model.from_bytes(paper_model.to_bytes())
    b = m.boundary_between(0, 1)
    y = np.zeros(4)
    y[b.pushed_cols] = np.median(b.contact_x[:, 2:], axis=0)
    before = approach.object_polygon(m, b, y, certain=True)
    # the same pushes seen 0.1 further along the hand's x: the object is wider by that on one side
    y_prev = np.zeros((len(b.contact_x), 4))
    y_now = y_prev.copy()
    y_now[:, b.pusher_cols] = b.contact_x[:, :2] + [0.1, 0.0]
    y_now[:, b.pushed_cols] = b.contact_x[:, 2:]
    y_prev[:, b.pusher_cols] = y_now[:, b.pusher_cols] - b.contact_du
    y_prev[:, b.pushed_cols] = y_now[:, b.pushed_cols] - b.contact_dv
    b.set_contacts(y_prev, y_now)
    after = approach.object_polygon(m, b, y, certain=True)
    assert np.max(np.abs(after - before)) > 0.01
    assert np.max(np.abs(after - approach._object_polygon(m, b, y, certain=True))) < 1e-12


def test_the_cells_of_a_transition_sequence_follow_new_and_grown_cells():
    """ReachDatabase.cells_of keeps its answer per τ: a point stored in a cell of τ, a new cell of τ or
    of another τ, each give the cells a scan of every key gives, in its order."""
    from planshift.learning.reach import ReachDatabase, parse_key

    db = ReachDatabase(radius={1: 0.05, 2: 0.05})

    def scan(tau):
        prefix = "-".join(map(str, tau)) + "|"
        return [(parse_key(k)[1], pts) for k, pts in db.cells.items() if k.startswith(prefix)]

    def same(tau):
        got, want = db.cells_of(tau), scan(tau)
        return len(got) == len(want) and all(g == w and a is b for (g, a), (w, b) in zip(got, want))

    tau, other = (0, 1), (0, 2)
    db.add(tau, (("c0:1", "3"),), 1, np.array([0.3]))
    assert same(tau)
    db.add(tau, (("c0:1", "3"),), 1, np.array([0.5]))  # the same cell, grown: a new array
    assert same(tau) and len(db.cells_of(tau)[0][1]) == 2
    db.add(other, (("c0:2", "1"),), 2, np.array([1.0]))  # another τ's cell: τ's answer is unchanged
    assert same(tau) and same(other)
    db.add(tau, (("c0:2", "4"),), 1, np.array([0.4]))  # a new cell of τ
    assert same(tau) and len(db.cells_of(tau)) == 2
    db.cells_of(tau).clear()  # the caller's list: the kept answer is not handed out
    assert same(tau)


def test_the_plans_structure_queries_answer_what_the_full_lists_say(paper_model):
    """Model.mode_groups(m) is mode_groups_[m] for every mode, and the planner's rail of a column is the
    rail observation_labels names there, in scenes with their observations permuted."""
    from planshift.planning.chain_limits import _rail_of
    from planshift.world.scene import load_scene

    d = paper_model.discovery
    assert [paper_model.mode_groups(m) for m in range(len(d.mode_groups_))] == d.mode_groups_
    for permute in (None, 3, 13):
        scene = load_scene("paper") if permute is None else load_scene("paper").with_overrides(permute=permute)
        for col, label in enumerate(scene.observation_labels()):
            name, _, var = label.partition(".")
            obj = next((o for o in scene.objects if o.name == name and var == "q"), None)
            want = None if obj is None else (obj.name, float(obj.rail.limits[0]), float(obj.rail.limits[1]))
            assert _rail_of(scene, col) == want, (permute, col)
