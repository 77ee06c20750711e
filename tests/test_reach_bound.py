"""The reach sample's lower bound (issue 13): a point it proves out of the hand's reach is out of it.

:meth:`HandReach.proven_outside` says a point is farther than HAND_TOL from the map's image of the
whole joint range when its distance to the nearest sample image, less ``sample_gap``, exceeds
HAND_TOL; the via point's candidate search then does not solve it.  What must hold:

* ``sample_gap`` bounds how far the image of any θ in the range lies from the sample's image (a
  dense random θ sample never comes closer to the bound than the bound allows), for two and three
  joints;
* a point proven outside has a Gauss–Newton residual above HAND_TOL (so no reach decision changes),
  and the bound proves most points well outside;
* the candidate search solves no point the bound proves outside unless it must report the nearest
  miss (nor the middle's push end twice), and answers as the full search does.
"""
from __future__ import annotations

import numpy as np
import pytest

from planshift.learning.reach_chain import HAND_TOL, HandReach
from planshift.mapping.kinematic import KinematicMap
from planshift.world.family import random_scene
from planshift.world.oracle import forward
from planshift.world.scene import load_scene


def _reach(scene, seed=0):
    lo = np.array([a for a, _ in scene.arm.joint_limits])
    hi = np.array([b for _, b in scene.arm.joint_limits])
    th = np.random.default_rng(seed).uniform(lo, hi, (800, len(lo)))
    return HandReach(KinematicMap().fit(th, forward(scene, th)), scene.arm.joint_limits)


@pytest.mark.parametrize("scene, tight", [(load_scene("paper"), 0.3), (random_scene(1), 0.05)],
                         ids=["2 joints", "3 joints"])
def test_the_sample_gap_bounds_the_distance_of_every_image_point_to_the_sample(scene, tight):
    hr = _reach(scene)
    assert np.isfinite(hr.sample_gap) and hr.sample_gap > 0
    th = hr.lo + (hr.hi - hr.lo) * np.random.default_rng(1).random((100_000, len(hr.lo)))
    d, _ = hr.tree.query(hr.kin.predict(th), k=1)
    assert float(d.max()) <= hr.sample_gap
    assert float(d.max()) > tight * hr.sample_gap  # a bound, not a vacuous one (3 joints: a coarser grid)


def test_a_point_proven_outside_is_outside_and_most_far_points_are_proven():
    scene = load_scene("paper")
    hr = _reach(scene)
    rng = np.random.default_rng(2)
    # points around the image: on it, just off it and far off it
    th = hr.lo + (hr.hi - hr.lo) * rng.random((3000, 2))
    P = hr.kin.predict(th) + rng.normal(0, 0.05, (3000, 2)) * rng.choice([0.0, 0.1, 1.0, 4.0], (3000, 1))
    out, near = hr.proven_outside(P)
    assert np.array_equal(near, hr.tree.query(P, k=1)[1])
    r = hr.solve_many(P)[1]
    assert np.all(r[out] > HAND_TOL)
    # the true distance, from a dense image of the range, is above HAND_TOL too
    dense = hr.kin.predict(hr.lo + (hr.hi - hr.lo) * rng.random((400_000, 2)))
    from scipy.spatial import cKDTree
    true = cKDTree(dense).query(P[out], k=1)[0]
    assert np.all(true > HAND_TOL)
    far = r > 3 * hr.sample_gap + HAND_TOL
    assert out[far].mean() > 0.9 and out.sum() > 100


def test_a_map_refitted_in_place_proves_nothing_outside():
    hr = _reach(load_scene("paper"))
    far = np.array([[10.0, 10.0]])
    assert hr.proven_outside(far)[0][0]
    hr.kin.W_ = hr.kin.W_.copy()
    assert not hr.proven_outside(far)[0][0]


def test_the_candidate_search_solves_no_point_the_sample_proves_outside():
    from planshift.planning.planner import _followable
    from test_plan_speedups import _full_search

    scene = load_scene("paper")
    hr = _reach(scene)
    solved = []
    real = hr.solve_many

    def spy(P, *a, **k):
        solved.append(np.atleast_2d(P))
        return real(P, *a, **k)
    hr.solve_many = spy
    base = np.array(scene.arm.base)

    def at(r, a):
        return base + r * np.array([np.cos(a), np.sin(a)])

    radial = np.array([np.cos(-0.3), np.sin(-0.3)])
    cases = {  # (candidates, shift, does a push pass)
        "the middle's push ends far out of reach": ([at(1.35, -0.3), at(1.6, -0.3), at(1.0, -0.3)], 0.2 * radial, True),
        "the middle's push passes": ([at(1.0, -0.3), at(1.0, -0.25)], 0.2 * radial, True),
        "the middle's push fails, not proven out": ([at(1.35, -0.3), at(1.0, -0.3)], 0.1 * radial, True),
        "none passes": ([at(1.5, -0.3), at(1.45, -0.3), at(1.35, -0.3)], 0.3 * radial, False),
    }
    for name, (qs, shift, passes) in cases.items():
        solved.clear()
        got = _followable(hr, qs, shift, also=qs[0] + 0.01)
        pts = np.vstack(solved)
        want = _full_search(hr, qs, shift)
        assert np.array_equal(got[0], want[0]) and got[1] == want[1], name
        middle_out = np.any(hr.proven_outside(hr.path_points(qs[0], qs[0] + shift, spacing=0.05))[0])
        ends = np.array([q + shift for q in qs])
        was_solved = [any(np.array_equal(e, p) for p in pts) for e in ends]
        # the middle's end is solved once at most (with its path), not again among the other ends
        assert np.sum(np.all(np.abs(pts - ends[0]) < 1e-12, axis=1)) <= 1, name
        if middle_out:  # none of the middle's path was solved
            path = hr.path_points(qs[0], qs[0] + shift, spacing=0.05)
            assert not any(np.array_equal(e, p) for e in path[:-1] for p in pts), name
        if passes:  # an end proven outside is no candidate: never solved
            assert not any(s and o for s, o in zip(was_solved, hr.proven_outside(ends)[0])), name
        else:  # the nearest miss is every end's residual
            assert all(was_solved), name
    assert middle_out  # the last case's middle is proven out
    assert np.any(hr.proven_outside(np.array([q + 0.3 * radial for q in cases["none passes"][0]]))[0])


def _nearest(ts, f):
    """The reference: the bracket nearest 0 of F evaluated on the whole grid (None: no sign change)."""
    at = np.flatnonzero(np.sign(f[:-1]) * np.sign(f[1:]) <= 0)
    if not len(at):
        return None
    return int(at[np.argmin(np.maximum(0.0, np.maximum(ts[at], -ts[at + 1])))])


def _random_f(rng, lo, hi, trial):
    """F with 0-3 roots anywhere in [lo, hi], or 1-2 near one end (where a secant of the ends is far off)."""
    n_roots = int(rng.integers(0, 4))
    roots = rng.uniform(lo, hi, n_roots) if trial % 4 else lo + (hi - lo) * rng.uniform(0, 0.08, 1 + trial % 2)
    coef = rng.uniform(0.5, 2.0) * (1 if trial % 3 else -1)
    curve = rng.uniform(0, 30) if trial % 5 == 0 else 0.0  # a root-free bend: F far from linear

    def F(t):
        return coef * np.prod([t - r for r in roots], axis=0) * np.exp(curve * (t - lo)) + 0 * t
    return F


def test_the_fine_scan_evaluating_from_the_near_end_picks_the_full_scans_bracket():
    """Random F on fine grids left and right of t = 0 (and straddling it) with 0-3 sign changes
    anywhere: the bracket nearest 0 (and F at its ends) is the one the whole grid's evaluation gives;
    the ends are never evaluated again, and the rest of the grid only when the points up to the
    secant's root hold no sign change."""
    from planshift.planning.projection import _fine_scan

    rng = np.random.default_rng(5)
    rest_calls = short = 0
    for trial in range(600):
        a = rng.uniform(0.0, 0.095)
        ts = (np.linspace(a, a + 0.005, 41) if trial % 2 else np.linspace(-a - 0.005, -a, 41)) if trial % 7 \
            else np.linspace(-a * 0.05, 0.005 - a * 0.05, 41)
        F = _random_f(rng, ts[0], ts[-1], trial)
        full = F(ts)
        calls = []
        f = np.array(_fine_scan(lambda t: (calls.append(t.copy()), F(t))[1], ts, full[0], full[-1]))
        k, want = _nearest(ts, f), _nearest(ts, full)
        assert k == want, trial
        if k is not None:
            assert f[k] == full[k] and f[k + 1] == full[k + 1]
        asked = np.concatenate(calls) if calls else np.empty(0)
        assert len(asked) == len(set(asked.tolist())) <= 39 and ts[0] not in asked and ts[-1] not in asked
        rest_calls += len(calls) == 2
        short += len(asked) < 30
    assert 20 < rest_calls < 300 and short > 80


def test_the_coarse_scan_evaluating_out_from_the_middle_picks_the_full_scans_bracket():
    """Random F on the ±0.1 grid with 0-3 sign changes anywhere: the span out from the middle gives the
    whole grid's nearest bracket (and F at its ends), each point evaluated once at most."""
    from planshift.planning.projection import _SCAN_GRID, _coarse_scan

    rng = np.random.default_rng(6)
    ts = _SCAN_GRID
    sizes = []
    for trial in range(600):
        lo = rng.uniform(-0.1, 0.0) if trial % 4 else -0.1
        F = _random_f(rng, lo, lo + rng.uniform(0.02, 0.2), trial)
        full = F(ts)
        calls = []
        f = np.array(_coarse_scan(lambda t: (calls.append(t.copy()), F(t))[1], ts))
        k, want = _nearest(ts, f), _nearest(ts, full)
        assert k == want, trial
        if k is not None:
            assert f[k] == full[k] and f[k + 1] == full[k + 1]
        asked = np.concatenate(calls)
        assert len(asked) == len(set(asked.tolist())) <= 41
        sizes.append(len(calls))
    assert {1, 2, 3} <= set(sizes)
