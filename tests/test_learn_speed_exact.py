"""The learn's per-step fast paths (issue 13) give the old formulas' answers, bit for bit.

Each rewritten piece is run beside the formula it replaced (kept here, as it was) on random
inputs; a learned model equal to main's, array for array, is what bench/README.md reports.
"""
from __future__ import annotations

import numpy as np
import pytest

from planshift.learning.reach import ReachDatabase, bin_label
from planshift.mapping.kinematic import KinematicMap, _trig_features
from planshift.modes.noise import MotionTest, rest_mean
from planshift.modes.records import StepRecords


def test_rest_mean_is_np_mean_bit_for_bit():
    rng = np.random.default_rng(0)
    for n in list(range(1, 40)) + [127, 128, 129, 500, 1000, 2001]:
        for _ in range(200 if n < 40 else 20):
            r = rng.normal(rng.normal(0.0, 1.0), 10.0 ** rng.integers(-6, 0), n).tolist()
            assert rest_mean(r) == float(np.mean(r)), n


def test_rest_shortcut_never_hides_a_move_at_the_threshold():
    """With the threshold one ulp below the exact deviation the exact test fires; the running
    mean (sequential sum) differs from np.mean's pairwise one, so only the round-off bound keeps
    the shortcut from calling the variable at rest."""
    rng = np.random.default_rng(1)
    mt = MotionTest(np.full(1, 1e-3), threshold_factor=6.0, floor=1e-4, persistence_factor=3.0,
                    persist_steps=3)
    differ = 0
    for _ in range(3000):
        n = int(rng.integers(50, 2000))
        rest = (0.4 + 1e-3 * rng.standard_normal(n)).tolist()
        exact = float(np.mean(rest))
        seq = 0.0
        for v in rest:
            seq += v
        differ += seq / n != exact
        y = exact + float(rng.choice([-1, 1])) * 0.006
        thr = float(np.nextafter(abs(y - exact), 0.0))
        mt._sums[0] = None
        assert not mt._surely_at_rest(0, rest, y, thr)
        # well inside the threshold the shortcut does answer (that is its point)
        assert mt._surely_at_rest(0, rest, exact + 0.001, 0.006)
    assert differ > 100  # the sums really do differ in the last bits


class _ExactMotionTest(MotionTest):
    """The motion test with the exact np.mean on every variable and step (the old path)."""

    def _surely_at_rest(self, j, rest, yj, rest_thr):
        return False


def _stream(rng, T=3000, ell=4):
    """Noisy observations with rests, slow pushes, jumps and spikes."""
    y = np.zeros(ell)
    out = []
    for t in range(T):
        kind = rng.random()
        if kind < 0.05:
            y = y + rng.normal(0.0, 0.02, ell)  # a jump
        elif kind < 0.25:
            y = y + 0.0015 * rng.standard_normal(ell)  # a slow push, below one step's noise test
        out.append(y + rng.normal(0.0, 1e-3, ell) + (0.05 if rng.random() < 0.01 else 0.0))
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_motion_test_fast_path_equals_the_exact_one(seed):
    rng = np.random.default_rng(seed)
    ys = _stream(rng)
    runs = []
    for cls in (MotionTest, _ExactMotionTest):
        rec = StepRecords(4)
        mt = cls(np.full(4, 1e-3), threshold_factor=6.0, floor=1e-4, persistence_factor=3.0,
                 persist_steps=3)
        groups, var_group = [[0, 1]], np.array([0, 0, -1, -1])
        for t, y in enumerate(ys):
            if t % 150 == 0:
                rec.start_episode(y, None)
                mt.start_episode(y, rec)
                continue
            yp = rec.prev_y
            r = rec.append(y, None, t)
            mt.step(rec, r, y, yp, groups, var_group)
        runs.append((rec.M.v.copy(), rec.C.v.copy(), mt.to_arrays()))
    (M1, C1, a1), (M2, C2, a2) = runs
    assert M1.any() and C1.any()
    assert np.array_equal(M1, M2) and np.array_equal(C1, C2)
    for k in a1:
        assert a1[k].tobytes() == a2[k].tobytes(), k


def _old_add(cells, k, y, r):
    pts = cells.get(k)
    if pts is None:
        cells[k] = y[None, :].copy()
        return True
    if np.min(np.linalg.norm(pts - y, axis=1)) <= r:
        return False
    cells[k] = np.vstack([pts, y])
    return True


def test_reach_add_equals_vstack_version():
    rng = np.random.default_rng(3)
    db = ReachDatabase(radius={0: 0.05, 1: 0.02})
    ref: dict[str, np.ndarray] = {}
    taus = [(0,), (0, 1), (0, 1, 2)]
    gs = [(), (("c0:1", "3"),), (("c0:1", "3"), ("c0:2", "1"))]
    tau, g = taus[0], gs[0]
    for i in range(3000):
        if rng.random() < 0.05:
            j = int(rng.integers(3))
            tau, g = taus[j], gs[j]  # new tuple objects: the key cache must notice
            tau, g = tuple(tau), tuple(g)
        grp = len(tau) % 2
        y = rng.uniform(-0.5, 0.5, 2)
        from planshift.learning.reach import key
        assert db.add(tau, g, grp, y) == _old_add(ref, key(tau, g), y, db.radius[grp])
    assert sorted(db.cells) == sorted(ref)
    for k in ref:
        assert db.cells[k].shape == ref[k].shape and db.cells[k].tobytes() == ref[k].tobytes()


def test_bin_label_equals_numpy_rounding():
    rng = np.random.default_rng(4)
    w = 0.02
    vals = np.concatenate([rng.uniform(-3, 3, (500, 2)), (rng.integers(-99, 99, (500, 2)) + 0.5) * w,
                           np.full((1, 2), -0.004)])
    for v in vals:
        old = ";".join(str(int(i)) for i in np.round(v / w).astype(int))
        assert bin_label(v, w) == old


def _old_trig(theta, deriv):
    N, n = theta.shape
    c, s = np.cos(theta), np.sin(theta)
    base = np.empty((N, n, 3))
    base[..., 0], base[..., 1], base[..., 2] = 1.0, c, s
    dbase = np.empty((N, n, 3))
    dbase[..., 0], dbase[..., 1], dbase[..., 2] = 0.0, -s, c
    phi = np.ones((N, 1))
    for k in range(n):
        phi = (phi[:, :, None] * base[:, k, None, :]).reshape(N, -1)
    if not deriv:
        return phi, None
    d = np.empty((N, n, 3**n))
    for j in range(n):
        f = np.ones((N, 1))
        for k in range(n):
            b = dbase[:, k] if k == j else base[:, k]
            f = (f[:, :, None] * b[:, None, :]).reshape(N, -1)
        d[:, j] = f
    return phi, d


@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_trig_features_bit_identical(n):
    rng = np.random.default_rng(n)
    for N in (1, 2, 7):
        th = rng.uniform(-4, 4, (N, n))
        p0, d0 = _old_trig(th, True)
        p1, d1 = _trig_features(th, True)
        assert p1.tobytes() == p0.tobytes() and d1.shape == d0.shape and d1.tobytes() == d0.tobytes()
        assert d1.flags.c_contiguous and p1.flags.c_contiguous
        assert _trig_features(th, False)[0].tobytes() == _old_trig(th, False)[0].tobytes()


def test_value_and_jacobian_is_predict_and_jacobian():
    rng = np.random.default_rng(5)
    th = rng.uniform(-2, 2, (80, 3))
    y = np.c_[np.cos(th).sum(1), np.sin(th).sum(1)]
    km = KinematicMap().fit(th, y)
    for t in rng.uniform(-2, 2, (30, 3)):
        f, J = km._value_and_jacobian(t)
        assert f.tobytes() == km.predict(t).tobytes() and J.tobytes() == km.jacobian(t).tobytes()


def test_key_of_equals_close_keys_on_one_record():
    """A noisy babble (σ = 3 mm) has records where an object moved and its pusher's step was
    under the strict test: the lenient closing must add the pusher as close_keys does."""
    import planshift
    from planshift.modes.discovery import ModeDiscovery

    sc = planshift.load_scene("paper").model_dump()
    sc["observation"]["noise_sigma"] = 0.003
    md = ModeDiscovery().fit(planshift.babble(sc, steps=3000, seed=1))
    L, S, R = md._labels, md._structure, md._records
    closed = 0
    for t in range(R.n):
        vg = S.var_group
        key = 0
        for g in np.unique(vg[R.M.a[t] & (vg >= 0)]):
            key |= 1 << int(g)
        old = int(L.close_keys(np.array([key], dtype=np.int64), np.array([t]))[0])
        closed += old != key
        assert L.key_of(t) == old, t
    assert closed > 0


def test_step_records_new_rows_hold_the_fill_across_growth():
    rec = StepRecords(3)
    rec.start_episode(np.zeros(3), None)
    for t in range(300):  # through four doublings of the 64-row buffers
        r = rec.append(np.full(3, float(t)), None, t)
        assert r == t
        if t % 7 == 0:
            rec.M.a[t, 1] = True
            rec.key.a[t] = 5
    arrays = rec.to_arrays()
    for k in ("Y", "Yp", "M", "C", "ep", "step", "key", "lab"):
        assert len(arrays[k]) == 300, k
    marked = np.arange(300) % 7 == 0
    assert np.array_equal(arrays["M"][:, 1], marked) and not arrays["M"][:, [0, 2]].any()
    assert not arrays["C"].any() and np.array_equal(arrays["key"], np.where(marked, 5, 0))
    assert (arrays["lab"] == -1).all()
