"""Boundary curves of paper III-E: fitting with real IPOPT, geometry, storage."""
from __future__ import annotations

import io
import json

import casadi as ca
import numpy as np
import pytest

from planshift.boundary.fit import (
    BoundaryCurve,
    BoundaryPoint,
    boundary_from_arrays,
    boundary_stats,
    fit_boundary,
    segment_coefficients,
)
from planshift.errors import InvalidInputError, ModelFormatError, SolverError

R = 0.15  # circle radius (hand radius + object radius, say)
Q = 0.5  # upper-group value: the object's position on its rail


def circle_F(kind: str = "quadratic") -> ca.Function:
    """F > 0 inside a circle of radius R centred at (q, 0); x = [hx, hy, q]."""
    x = ca.SX.sym("x", 3)
    d2 = (x[0] - x[2]) ** 2 + x[1] ** 2
    if kind == "quadratic":
        f = R**2 - d2
    else:  # saturating, like a Gaussian-kernel SVM; zero set is the same circle
        sigma2 = R**2 / (2.0 * np.log(2.0))
        f = ca.exp(-d2 / (2.0 * sigma2)) - 0.5
    return ca.Function("F", [x], [f])


def circle_np(X: np.ndarray) -> np.ndarray:
    return R**2 - (X[:, 0] - Q) ** 2 - X[:, 1] ** 2


def arc(a0: float, a1: float, n: int, noise: float = 0.0, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    a = np.linspace(a0, a1, n)
    r = R + rng.uniform(-noise, noise, n)
    return np.c_[Q + r * np.cos(a), r * np.sin(a)]


def radial_error(nodes: np.ndarray) -> np.ndarray:
    return np.abs(np.linalg.norm(nodes - [Q, 0.0], axis=1) - R)


@pytest.mark.parametrize("kind", ["quadratic", "gaussian"])
def test_circle_nodes_lie_on_the_circle(kind):
    data = arc(-1.2, 1.2, 25, noise=0.003, seed=1)
    [c] = fit_boundary(circle_F(kind), Q, data)
    assert isinstance(c, BoundaryCurve)
    assert c.nodes.shape == (9, 2) and c.n_segments == 8
    # Interior nodes are free: on the circle to within ~1 % of the radius.
    assert radial_error(c.nodes[1:-1]).max() < 2e-3
    # The curve between nodes stays close too (quadratic segments, not chords).
    assert radial_error(c.z(np.linspace(0.0, 8.0, 161))).max() < 3e-3
    assert c.ok and c.rel_F_max < 0.05
    # node_F is |F| at the nodes, from the same F.
    np.testing.assert_allclose(c.node_F, np.abs(np.array(circle_F(kind).map(9)(
        np.vstack([c.nodes.T, np.full((1, 9), Q)]))).ravel()), atol=1e-12)
    # Nodes spread evenly along the arc (E_int penalises uneven spacing too).
    ang = np.arctan2(c.nodes[:, 1], c.nodes[:, 0] - Q)
    steps = np.diff(ang)
    assert steps.min() > 0.7 * steps.mean()


def test_end_nodes_are_the_extreme_observed_data():
    data = arc(-1.0, 1.0, 21, noise=0.004, seed=2)
    rng = np.random.default_rng(3)
    shuffled = data[rng.permutation(len(data))]
    [c] = fit_boundary(circle_F(), Q, shuffled)
    ends = {tuple(c.nodes[0]), tuple(c.nodes[-1])}
    assert ends == {tuple(data[0]), tuple(data[-1])}  # the arc's two extremes
    # Orientation: mode i (F > 0, inside) lies left of increasing s, so this
    # right-hand arc runs counter-clockwise, from the bottom end to the top.
    np.testing.assert_array_equal(c.nodes[0], data[0])
    t = c.dz(4.0)
    inward = np.array([Q, 0.0]) - c.z(4.0)
    assert t[0] * inward[1] - t[1] * inward[0] > 0.0
    # Input order does not matter.
    [c2] = fit_boundary(circle_F(), Q, data)
    np.testing.assert_array_equal(c.nodes, c2.nodes)


def test_end_node_off_the_learned_boundary_is_projected():
    # The outermost datum sits 0.02 outside the circle: F there is ~8 % of its
    # range.  Keeping it as an end node would fail the check, so the end node
    # becomes the nearest point of F = 0 instead; the other end stays a datum.
    data = arc(-1.0, 1.0, 21)
    a = 1.0 + 0.04
    data = np.vstack([data, [Q + (R + 0.02) * np.cos(a), (R + 0.02) * np.sin(a)]])
    [c] = fit_boundary(circle_F(), Q, data)
    np.testing.assert_array_equal(c.nodes[0], data[0])
    assert radial_error(c.nodes[-1:])[0] < 1e-9
    np.testing.assert_allclose(np.arctan2(c.nodes[-1, 1], c.nodes[-1, 0] - Q), a, atol=1e-6)
    assert c.ok


def test_solvers_are_reused_but_never_mixed_up():
    # Same shapes, different F objects: each fit must use its own F.
    data = arc(-1.0, 1.0, 15)
    [c1] = fit_boundary(circle_F(), Q, data)
    x = ca.SX.sym("x", 3)
    shifted = ca.Function("F", [x], [R**2 - (x[0] - x[2] - 0.01) ** 2 - x[1] ** 2])
    [c2] = fit_boundary(shifted, Q, data + [0.01, 0.0])
    np.testing.assert_allclose(c2.nodes, c1.nodes + [0.01, 0.0], atol=1e-6)


def test_two_arcs_give_two_curves():
    # The object's right face region pushes left, its left face pushes right.
    data = np.vstack([arc(-1.0, 1.0, 20), arc(np.pi - 1.0, np.pi + 1.0, 20)])
    parts = fit_boundary(circle_F(), Q, data)
    assert [type(p) for p in parts] == [BoundaryCurve, BoundaryCurve]
    left, right = parts  # ordered by centroid
    assert left.nodes[:, 0].mean() < Q < right.nodes[:, 0].mean()
    for p in parts:
        assert radial_error(p.nodes).max() < 2e-3
    stats = boundary_stats(parts)
    assert stats["n_components"] == 2 and stats["ok"]


def test_close_faces_split_by_midpoint_F():
    # Two parallel faces only 5 data spacings apart: the gap rule alone would
    # join them; F at the midpoint (inside the object) tells them apart.
    x = ca.SX.sym("x", 3)
    F = ca.Function("F", [x], [(x[0] - x[2]) ** 2 - 0.05**2])
    y = np.linspace(-0.1, 0.1, 11)
    data = np.vstack([np.c_[np.full(11, Q - 0.05), y], np.c_[np.full(11, Q + 0.05), y]])
    parts = fit_boundary(F, Q, data)
    assert len(parts) == 2
    for p, xface in zip(parts, (Q - 0.05, Q + 0.05)):
        np.testing.assert_allclose(p.nodes[:, 0], xface, atol=1e-6)
        assert p.E_int < 1e-10  # a straight, evenly spaced curve does not bend
        assert p.length == pytest.approx(0.2, rel=1e-6)
    # An explicit gap overrides the default; one below the data spacing
    # leaves only single-point components, which are too few to fit.
    assert len(fit_boundary(F, Q, data, gap=0.5)) == 2
    with pytest.raises(InvalidInputError, match="too few"):
        fit_boundary(F, Q, data, gap=0.001)


def test_upper_value_moves_the_boundary():
    data = arc(-1.0, 1.0, 15) + [0.2, 0.0]
    [c] = fit_boundary(circle_F(), Q + 0.2, data)
    np.testing.assert_allclose(c.upper_value, [Q + 0.2])
    assert np.abs(np.linalg.norm(c.nodes - [Q + 0.2, 0.0], axis=1) - R).max() < 2e-3


def test_c0_c1_continuity_and_minimum_norm():
    [c] = fit_boundary(circle_F(), Q, arc(-1.2, 1.2, 25, noise=0.003))
    L = c.n_segments
    v1, v2 = c.v1, c.v2
    # III.14: z^(k)(1) = q_{k+1};  III.15: v1_k + 2 v2_k = v1_{k+1}.
    np.testing.assert_allclose(c.nodes[:-1] + v1 + v2, c.nodes[1:], atol=1e-13)
    np.testing.assert_allclose(v1[:-1] + 2 * v2[:-1], v1[1:], atol=1e-13)
    # Numerically, from both sides of every interior node.
    eps = 1e-9
    k = np.arange(1, L, dtype=float)
    np.testing.assert_allclose(c.z(k - eps), c.z(k + eps), atol=1e-8)
    np.testing.assert_allclose(c.dz(k - eps), c.dz(k + eps), atol=1e-8)
    np.testing.assert_allclose(c.z(np.arange(L + 1.0)), c.nodes, atol=1e-13)
    # V = A†Q is the minimum-norm solution: adding the one-parameter family
    # of other C1 solutions (per coordinate) only increases ‖V‖.
    base = np.sum(c.V**2)
    for delta in (1e-3, -1e-3):
        w1, w2 = v1.copy(), v2.copy()
        w1[0] += delta
        w2[0] -= delta
        for j in range(1, L):  # propagate III.14/III.15
            w1[j] = w1[j - 1] + 2 * w2[j - 1]
            w2[j] = c.nodes[j + 1] - c.nodes[j] - w1[j]
        np.testing.assert_allclose(c.nodes[:-1] + w1 + w2, c.nodes[1:], atol=1e-12)
        assert np.sum(w1**2) + np.sum(w2**2) > base


def test_geometry_helpers():
    [c] = fit_boundary(circle_F(), Q, arc(-1.2, 1.2, 25))
    # length ≈ the arc between the end nodes (2.4 rad × R).
    assert c.length == pytest.approx(2.4 * R, rel=5e-3)
    # E_int matches its definition 4 Σ‖v2‖² and III.22's integral of ‖z''‖².
    s = np.linspace(0.0, c.n_segments, 8001)
    integral = np.trapezoid(np.sum(c.ddz(s) ** 2, axis=1), s)
    assert c.E_int == pytest.approx(integral, rel=1e-3)
    # closest_s: points on the curve and pushed off along the normal.
    s0 = np.array([0.0, 0.37, 2.5, 4.0, 7.9, 8.0])
    np.testing.assert_allclose(c.closest_s(c.z(s0)), s0, atol=1e-9)
    t = c.dz(s0)
    nrm = np.c_[-t[:, 1], t[:, 0]] / np.linalg.norm(t, axis=1)[:, None]
    np.testing.assert_allclose(c.closest_s(c.z(s0[1:-1]) + 0.01 * nrm[1:-1]), s0[1:-1], atol=1e-7)
    assert isinstance(c.closest_s(c.z(3.3)), float)
    with pytest.raises(InvalidInputError):
        c.z(c.n_segments + 0.5)


def test_z_casadi_matches_numpy():
    [c] = fit_boundary(circle_F(), Q, arc(-1.2, 1.2, 25, noise=0.003))
    for sym in (ca.SX.sym, ca.MX.sym):
        s = sym("s")
        f = ca.Function("z", [s], [c.z_casadi(s), c.dz_casadi(s)])
        for sv in (0.0, 0.5, 1.0, 3.7, 7.99, 8.0):
            zv, dzv = f(sv)
            np.testing.assert_allclose(np.array(zv).ravel(), c.z(sv), atol=1e-14)
            np.testing.assert_allclose(np.array(dzv).ravel(), c.dz(sv), atol=1e-14)
    # Usable inside an NLP: the curve point nearest to a target.
    s = ca.MX.sym("s")
    target = np.array([Q + 0.3, 0.05])
    solver = ca.nlpsol("v", "ipopt", {"x": s, "f": ca.sumsqr(c.z_casadi(s) - target)},
                       {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes"})
    sol = float(solver(x0=4.0, lbx=0.0, ubx=c.n_segments)["x"])
    assert sol == pytest.approx(c.closest_s(target), abs=1e-6)


def test_point_boundary_on_a_line():
    # Lower group 1-D (box q), upper group the disc q: contact at |Δ| = 0.05.
    x = ca.SX.sym("x", 2)
    F = ca.Function("F", [x], [0.05**2 - (x[0] - x[1]) ** 2])
    [p] = fit_boundary(F, Q, np.array([0.44, 0.445, 0.452, 0.456]))
    assert isinstance(p, BoundaryPoint)
    assert p.point[0] == pytest.approx(Q - 0.05, abs=1e-8)
    assert p.ok and p.length == 0.0 and p.E_int == 0.0 and p.n_segments == 0
    np.testing.assert_allclose(p.z(0.0), [Q - 0.05], atol=1e-8)
    assert p.z(np.zeros(3)).shape == (3, 1)
    assert p.closest_s([0.3]) == 0.0
    np.testing.assert_allclose(np.array(p.z_casadi(ca.SX.sym("s"))).ravel(), p.point)
    # Both sides observed → two points, left one first.
    both = fit_boundary(F, Q, np.array([[0.449], [0.451], [0.548], [0.552], [0.55]]))
    np.testing.assert_allclose([b.point[0] for b in both], [Q - 0.05, Q + 0.05], atol=1e-8)
    assert boundary_stats(both)["kinds"] == ["point", "point"]


def test_smoothness_is_reported():
    noisy = fit_boundary(circle_F(), Q, arc(-1.2, 1.2, 25, noise=0.003))
    stats = boundary_stats(noisy)
    assert set(stats) >= {"n_components", "max_rel_F", "E_int", "E_int_total", "length", "ok"}
    json.dumps(stats)  # JSON-serialisable for the learn summary
    # Near the bending energy of the exact circle through evenly spaced nodes.
    a = np.linspace(-1.2, 1.2, 9)
    exact = BoundaryCurve(np.c_[Q + R * np.cos(a), R * np.sin(a)], [Q], np.zeros(9), 1.0)
    assert stats["E_int"][0] == pytest.approx(exact.E_int, rel=0.25)
    # More weight on E_int → smoother (less bending), still within the check.
    [stiff] = fit_boundary(circle_F(), Q, arc(-1.2, 1.2, 25, noise=0.003), alpha_int=1.0)
    assert stiff.E_int < noisy[0].E_int


def test_deterministic():
    data = arc(-1.2, 1.2, 25, noise=0.003, seed=5)
    a = fit_boundary(circle_F("gaussian"), Q, data)
    b = fit_boundary(circle_F("gaussian"), Q, data)
    np.testing.assert_array_equal(a[0].nodes, b[0].nodes)


def test_serialisation_roundtrip_without_pickle():
    parts = fit_boundary(circle_F(), Q, arc(-1.2, 1.2, 25, noise=0.003))
    x = ca.SX.sym("x", 2)
    parts += fit_boundary(ca.Function("F", [x], [0.05**2 - (x[0] - x[1]) ** 2]), Q, [0.44, 0.45])
    for part in parts:
        buf = io.BytesIO()
        np.savez(buf, **part.to_arrays())
        buf.seek(0)
        with np.load(buf, allow_pickle=False) as z:
            back = boundary_from_arrays(dict(z))
        as_json = json.loads(json.dumps({k: v.tolist() for k, v in part.to_arrays().items()}))
        back_json = boundary_from_arrays(as_json)
        for b in (back, back_json):
            assert type(b) is type(part)
            np.testing.assert_array_equal(b.nodes, part.nodes)
            np.testing.assert_array_equal(b.V, part.V)
            assert b.summary() == part.summary()
    bad = parts[0].to_arrays()
    bad["node_F"] = bad["node_F"][:-1]
    with pytest.raises(ModelFormatError):
        boundary_from_arrays(bad)
    bad = parts[0].to_arrays()
    bad["nodes"] = bad["nodes"].copy()
    bad["nodes"][2, 0] = np.nan
    with pytest.raises(ModelFormatError):
        boundary_from_arrays(bad)
    with pytest.raises(ModelFormatError):
        boundary_from_arrays({**parts[0].to_arrays(), "kind": np.array("spline")})
    with pytest.raises(ModelFormatError):
        BoundaryPoint.from_arrays(parts[0].to_arrays())


def test_segment_coefficients_straight_line():
    line = np.c_[np.arange(5.0), np.zeros(5)]  # L = 4 segments
    v1, v2 = segment_coefficients(line)
    np.testing.assert_allclose(v1, [[1.0, 0.0]] * 4, atol=1e-14)
    np.testing.assert_allclose(v2, 0.0, atol=1e-14)
    # Paper quirk of the minimum-norm V = A†Q: with an odd number of segments
    # the evenly spaced straight line is not its own minimum-norm curve (the
    # speed alternates), which is why n_nodes defaults to 9 (L = 8).
    v1, v2 = segment_coefficients(line[:4])  # L = 3
    np.testing.assert_allclose(v1[:, 0], [5 / 6, 7 / 6, 5 / 6], atol=1e-12)
    np.testing.assert_allclose(v2[:, 1], 0.0, atol=1e-14)  # still on the line


@pytest.mark.parametrize(
    "kwargs, data, match",
    [
        ({}, np.array([[Q + R, 0.0], [np.nan, 0.1], [Q, R]]), "NaN"),
        ({}, np.array([[Q + R, 0.0], [Q, R]]), "at least"),
        ({}, np.array([[Q + R, 0.0], [Q + R, 0.0], [Q + R, 0.0], [Q, R]]), "at least"),
        ({}, np.zeros((5, 3)), "shape|inputs"),
        ({}, np.zeros((0, 2)), "empty|too few"),
        ({"n_nodes": 2}, arc(-1, 1, 10), "n_nodes"),
        ({"alpha_int": -1.0}, arc(-1, 1, 10), "alpha_int"),
        ({"gap": float("nan")}, arc(-1, 1, 10), "gap"),
        ({"f_range": 0.0}, arc(-1, 1, 10), "f_range"),
        ({"alpha_ext": "big"}, arc(-1, 1, 10), "alpha_ext"),
        ({"min_points": 1}, arc(-1, 1, 10), "min_points"),
    ],
)
def test_bad_input_raises(kwargs, data, match):
    with pytest.raises(InvalidInputError, match=match):
        fit_boundary(circle_F(), Q, data, **kwargs)


def test_bad_F_and_upper_value():
    data = arc(-1, 1, 10)
    with pytest.raises(InvalidInputError, match="casadi.Function"):
        fit_boundary(circle_np, Q, data)
    with pytest.raises(InvalidInputError, match="NaN"):
        fit_boundary(circle_F(), float("nan"), data)
    with pytest.raises(InvalidInputError):
        fit_boundary(circle_F(), [Q, 0.0], data)  # F takes 3 inputs, not 4
    x = ca.SX.sym("x", 3)
    flat = ca.Function("F", [x], [ca.SX(1.0) + 0 * x[0]])
    with pytest.raises(InvalidInputError, match="constant"):
        fit_boundary(flat, Q, data)
    nan_F = ca.Function("F", [x], [ca.sqrt(x[0] - 10.0)])
    with pytest.raises(InvalidInputError, match="finite"):
        fit_boundary(nan_F, Q, data)
    with pytest.raises(InvalidInputError, match="finite"):
        fit_boundary(nan_F, Q, data, f_range=1.0)


def test_ipopt_failure_is_a_solver_error():
    with pytest.raises(SolverError) as info:
        fit_boundary(circle_F(), Q, arc(-1.2, 1.2, 25, noise=0.003), ipopt_options={"max_iter": 1})
    assert info.value.solver == "ipopt"
    assert info.value.status == "Maximum_Iterations_Exceeded"


def test_push_normal_memo_follows_the_map_and_returns_fresh_arrays():
    # push_normal is memoised on the sign of dv and on the map's global fit (issue 13): a
    # refit map must give its own normal, and a caller mutating the answer must not
    # change the next one.
    from planshift.boundary.learned import Boundary
    from planshift.mapping.adapters import GroupMap

    rng = np.random.default_rng(5)
    x = np.column_stack([rng.uniform(0.5, 1.5, 200), rng.uniform(-0.2, 0.2, 200), rng.uniform(0.3, 1.2, 200)])
    du = rng.normal(0, 0.01, (200, 2))
    b = Boundary(lower=0, upper=1, pusher=0, pushed=1, pusher_cols=[0, 1], pushed_cols=[2],
                 svm=None, f_range=1.0, bin_width=0.1)
    gm = GroupMap().fit(x, du, du[:, :1])
    for dv in (np.array([0.3]), np.array([-0.01]), np.array([0.0])):
        want = -gm.dlower_global(np.sign(dv))
        want = want / (np.linalg.norm(want) + 1e-12)
        for _ in range(3):  # computed, then memoised twice
            got = b.push_normal(gm, dv)
            assert np.array_equal(got, want)
            got += 7.0  # the caller owns what it got
    gm.fit(x, du, du[:, 1:2])  # the same object refit: another push relation
    want = -gm.dlower_global(np.array([1.0]))
    assert np.array_equal(b.push_normal(gm, np.array([0.3])), want / (np.linalg.norm(want) + 1e-12))


def test_closest_s_per_curve_matches_a_dense_search():
    # closest_s keeps its coarse sample per curve (issue 13): every curve must use its own,
    # and the nearest point must be the one a fine brute-force search finds.
    rng = np.random.default_rng(11)
    curves = [BoundaryCurve(np.cumsum(rng.normal(size=(n, 2)), 0), np.zeros(1), np.zeros(n), 1.0)
              for n in (9, 9, 5)]
    Y = rng.normal(scale=2.0, size=(12, 2))
    for _ in range(2):  # the second pass uses the kept samples
        for c in curves:
            fine = np.linspace(0.0, c.n_segments, 40001)
            d2 = np.sum((Y[:, None, :] - c.z(fine)[None]) ** 2, axis=2)
            got = np.sum((c.z(c.closest_s(Y)) - Y) ** 2, axis=1)
            assert np.all(got <= d2.min(axis=1) + 1e-9)
