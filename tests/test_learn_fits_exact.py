"""The learn's cheaper fits and replays (issue 13, branch issue13o) give the old answers, bit for bit.

Each rewritten piece runs beside the formula it replaced (kept here, as it was), or beside the
whole computation it shortcuts: the push map's bandwidth choice, its weighted median, the reuse
of a mapping fitted on the same steps, and the reach replay resumed where an earlier one ended.
"""
from __future__ import annotations

import numpy as np
import pytest

from planshift.learning.model import Model
from planshift.learning.protocol import _group_map
from planshift.learning.replay import replay_reach
from planshift.mapping.adapters import GroupMap
from planshift.mapping.fitting import argsort_rows, weighted_median
from planshift.mapping.push import PushMap
from planshift.world.babble import babble


def _old_weighted_median(e, w):
    order = np.argsort(e, axis=1)
    es = np.take_along_axis(e, order, axis=1)
    cw = np.cumsum(np.take_along_axis(w, order, axis=1), axis=1)
    half = 0.5 * cw[:, -1:]
    idx = np.argmax(cw >= half, axis=1)
    return es[np.arange(len(e)), idx]


def _old_weights(pm, Zq, h):
    if np.isinf(h):
        return np.ones((len(Zq), len(pm.Z_)))
    d2 = ((Zq[:, None, :] - pm.Z_[None, :, :]) ** 2).sum(-1)
    return np.exp(-0.5 * d2 / h**2)


def _old_solve_P(pm, K):
    lam = pm.prior * pm.u2_
    du, dv = pm.du_, pm.dv_
    uu, uv = pm._outer_products()
    W, P = K, None
    for it in range(4):
        if it > 0:
            e = np.linalg.norm(dv[None] - np.einsum("qji,ni->qnj", P, du), axis=2)
            scale = np.maximum(1.4826 * _old_weighted_median(e, K), pm.scale_)
            W = K * np.clip(1.0 - (e / (4.685 * scale[:, None])) ** 2, 0.0, None) ** 2
        A = np.einsum("qn,nik->qik", W, uu) + lam * np.eye(pm.d_i_)[None]
        B = np.einsum("qn,nij->qij", W, uv) + lam * pm.P_global_.T[None]
        P = np.transpose(np.linalg.solve(A, B), (0, 2, 1))
    return P


def _push_data(rng, n, d_i, d_j, ties=False):
    x = rng.uniform(0, 1, (n, d_i + d_j))
    du = rng.normal(0, 0.02, (n, d_i))
    dv = du[:, :d_j] * (1.0 + 0.3 * x[:, :1]) + rng.normal(0, 0.002, (n, d_j))
    dv[rng.random(n) < 0.1] *= 0.2  # partial contacts: outliers of the relation
    if ties:  # repeated steps: equal residuals, where the sort's order among equals matters
        k = n // 3
        x[k:2 * k], du[k:2 * k], dv[k:2 * k] = x[:k], du[:k], dv[:k]
    return x, du, dv


def test_argsort_rows_is_numpys_argsort_ties_zeros_infinities_and_nan_included():
    rng = np.random.default_rng(5)
    kinds = set()
    for _ in range(3000):
        q, n = int(rng.integers(0, 12)), int(rng.integers(0, 120))
        e = rng.normal(0.0, 10.0 ** rng.integers(-8, 8), (q, n))
        kind = int(rng.integers(6))
        if e.size and kind == 1:    # ties: argsort's order among equals must be kept
            e = np.round(e / np.abs(e).max(), 1)
        elif e.size and kind == 2:  # signed zeros (equal to argsort) among negatives
            e[rng.random(e.shape) < 0.3] = 0.0
            e[rng.random(e.shape) < 0.3] = -0.0
        elif e.size and kind == 3:
            e.flat[rng.integers(e.size)] = np.inf
            e.flat[rng.integers(e.size)] = -np.inf
        elif e.size and kind == 4:
            e.flat[rng.integers(e.size)] = np.nan
        elif n > 1 and kind == 5:   # neighbours one ulp apart: the keys' value parts collide
            e[:, 1] = np.nextafter(e[:, 0], np.inf)
        kinds.add(kind)
        got, ref = argsort_rows(e), np.argsort(e, axis=1)
        assert got.dtype == ref.dtype and got.shape == ref.shape and np.array_equal(got, ref), kind
    assert kinds == set(range(6))
    wide = np.abs(rng.normal(size=(50, 900)))  # the bandwidth choice's shape: the integer path
    assert np.array_equal(argsort_rows(wide), np.argsort(wide, axis=1))


def test_weighted_median_equals_the_take_along_axis_version():
    rng = np.random.default_rng(0)
    for _ in range(300):
        q, n = int(rng.integers(1, 30)), int(rng.integers(1, 300))
        e = rng.normal(0, 1, (q, n))
        if rng.random() < 0.5:  # many ties
            e = np.round(e, int(rng.integers(0, 2)))
        w = rng.random((q, n)) * (rng.random((q, n)) < 0.8)
        if rng.random() < 0.3:  # strided views, as a caller may pass
            e2, w2 = np.empty((q, 2 * n)), np.empty((q, 2 * n))
            e2[:, ::2], w2[:, ::2] = e, w
            e, w = e2[:, ::2], w2[:, ::2]
        ref = _old_weighted_median(e, w)
        got = weighted_median(e, w)
        assert got.tobytes() == ref.tobytes()


@pytest.mark.parametrize("n,d_i,d_j,ties", [(30, 2, 1, False), (150, 2, 1, True), (260, 1, 1, False),
                                             (420, 2, 1, False), (180, 2, 2, True)])
def test_bandwidth_choice_weighs_and_fits_as_before(n, d_i, d_j, ties):
    """Every width's leave-one-out local fits (the distances shared, the norm and median rewritten)
    are the old ones bit for bit, so the choice and the fitted map are too."""
    rng = np.random.default_rng(n)
    pm = PushMap().fit(*_push_data(rng, n, d_i, d_j, ties))
    N = len(pm.Z_)
    idx = np.arange(N) if N <= 400 else np.linspace(0, N - 1, 400).astype(int)
    half = pm._half_sq_dist(pm.Z_[idx])
    best = (np.inf, pm.bandwidths[-1])
    for h in pm.bandwidths:
        W_old = _old_weights(pm, pm.Z_[idx], h)
        W = pm._weights(pm.Z_[idx], h, half)
        assert W.tobytes() == W_old.tobytes()
        W[np.arange(len(idx)), idx] = 0.0
        P_old = _old_solve_P(pm, W)
        assert pm._solve_P(W).tobytes() == P_old.tobytes()
        err = pm.dv_[idx] - np.einsum("nji,ni->nj", P_old, pm.du_[idx])
        score = float(np.median(np.sum(err**2, axis=1)))
        if score < best[0] * (1 - 1e-9):
            best = (score, h)
    assert pm.bandwidth_ == best[1]


def test_a_mapping_fitted_on_the_same_steps_is_reused_and_any_change_refits():
    rng = np.random.default_rng(3)
    x, du, dv = _push_data(rng, 120, 2, 1)
    y_low_prev, y_up_prev = x[:, :2], x[:, 2:]
    y_low, y_up = y_low_prev + du, y_up_prev + dv
    first = GroupMap().fit_steps(y_low_prev, y_low, y_up_prev, y_up)
    # the same numbers in other arrays (a refit's selection of the stored steps): the same map
    again = _group_map(first, y_low_prev.copy(), y_low.copy(), y_up_prev.copy(), y_up.copy())
    assert again is first
    # one step more, or one number changed in its last bit: a new fit, equal to a fresh one
    more = [np.vstack([a, a[:1]]) for a in (y_low_prev, y_low, y_up_prev, y_up)]
    changed = [a.copy() for a in (y_low_prev, y_low, y_up_prev, y_up)]
    changed[3][7, 0] = np.nextafter(changed[3][7, 0], 1.0)
    for args in (more, changed):
        gm = _group_map(first, *args)
        assert gm is not first
        fresh = GroupMap().fit_steps(*args)
        assert gm.bandwidth_ == fresh.bandwidth_
        assert all(gm.to_arrays()[k].tobytes() == fresh.to_arrays()[k].tobytes() for k in fresh.to_arrays())
        assert gm.follow_.tobytes() == fresh.follow_.tobytes()
    assert _group_map(None, y_low_prev, y_low, y_up_prev, y_up).bandwidth_ == first.bandwidth_


def _same_db(a, b, ordered=True):
    ma, aa = a.to_arrays()
    mb, ab = b.to_arrays()
    assert ma == mb
    if ordered:
        assert list(a.cells) == list(b.cells)  # and in the same (insertion) order
    else:
        assert sorted(a.cells) == sorted(b.cells)
    assert sorted(aa) == sorted(ab)
    assert all(aa[k].shape == ab[k].shape and aa[k].tobytes() == ab[k].tobytes() for k in aa)


def _observe_log(disc, log):
    for t in range(len(log.y)):
        disc.observe(log.y[t], theta=log.theta[t], new_episode=bool(t == 0 or log.episode[t] != log.episode[t - 1]))


def test_a_resumed_reach_replay_equals_the_whole_one(paper_model):
    model = Model.from_bytes(paper_model.to_bytes())  # a copy: its discovery takes more steps
    first_db, first = replay_reach(model)
    assert first.start == 0 and first.n == model.discovery.n_steps_
    if not paper_model.reach.stops:  # the learn's own database: this replay plus step 6's stops
        # (a worker of the suite that loaded the model from its file holds the cells in the file's
        # order, not in the replay's insertion order: the same cells and arrays)
        _same_db(first_db, paper_model.reach, ordered=False)
    _observe_log(model.discovery, babble("paper", 400, 11))
    assert model.discovery.n_steps_ > first.n
    whole, _ = replay_reach(model)
    resumed, state = replay_reach(model, resume=first)
    assert state.start == first.n  # it did resume ...
    _same_db(resumed, whole)       # ... to the same database
    assert first_db.cells.keys() <= resumed.cells.keys()
    # the earlier replay's database is not changed by the resumed one
    again, _ = replay_reach(Model.from_bytes(paper_model.to_bytes()))
    _same_db(first_db, again)


def test_a_replay_resumed_inside_an_episode_carries_the_transition_sequence_on(paper_model):
    """Resumed at every few hundred steps, in the middle of an episode (τ and g not at their
    reset values), the replay gives the whole one's database."""
    model = paper_model
    whole, _ = replay_reach(model)
    ep, modes = model.discovery.all_data()["episode"], model.discovery.all_data()["mode"]
    cuts = [k for k in range(200, len(ep) - 1, 250) if ep[k] == ep[k - 1] == ep[k + 1]]
    deep = 0
    for k in cuts:
        db_k, state = replay_reach(model, upto=k)
        deep += len(state.tau) > 1
        db, resumed = replay_reach(model, resume=state)
        assert resumed.start == k
        _same_db(db, whole)
    assert len(cuts) >= 5 and deep >= 1 and np.any(modes >= 0)


def test_a_reach_replay_with_another_boundary_or_other_steps_replays_all(paper_model):
    model = Model.from_bytes(paper_model.to_bytes())
    _, first = replay_reach(model)
    # a boundary refitted (another object, even with the same numbers): its labels may differ
    key = sorted(model.boundaries)[0]
    other = Model.from_bytes(model.to_bytes())
    model.boundaries[key] = other.boundaries[key]
    db, state = replay_reach(model, resume=first)
    assert state.start == 0
    whole, _ = replay_reach(model)
    _same_db(db, whole)
    # the stored steps' modes relabelled: the earlier replay's prefix no longer holds
    model = Model.from_bytes(paper_model.to_bytes())
    _, first = replay_reach(model)
    first.mode = first.mode.copy()
    first.mode[5] = -1 if first.mode[5] >= 0 else 0
    assert replay_reach(model, resume=first)[1].start == 0


def _old_straightness(b, gmap):
    """explore._choose's per-choice loop, as it was."""
    u = b.contact_du / (np.linalg.norm(b.contact_du, axis=1, keepdims=True) + 1e-12)
    inward, straight = {}, []
    for ui, dv, sg in zip(u, b.contact_dv, np.sign(b.contact_dv)):
        kk = sg.tobytes()
        n_in = inward.get(kk)
        if n_in is None:
            n_in = inward[kk] = -b.push_normal(gmap, dv)
        straight.append(abs(float(ui @ n_in)))
    return np.array(straight)


def test_the_explorers_contact_straightness_is_computed_once_per_boundary_and_map(paper_model):
    from planshift.learning.explore import Explorer
    from planshift.world.simulator import World

    model = Model.from_bytes(paper_model.to_bytes())
    ex = Explorer(World(model.scene), model, model.discovery, np.random.default_rng(0))
    for (p, h), b in sorted(model.boundaries.items()):
        gmap = model.map_between(p, h)
        if gmap is None or b.contact_du is None:
            continue
        s1 = ex._straightness(b, gmap)
        assert s1.tobytes() == _old_straightness(b, gmap).tobytes() and len(s1) == len(b.contact_du) > 0
        assert ex._straightness(b, gmap) is s1  # the second choice does not loop again
        # a refitted boundary (other contacts) or another map: computed anew, as the loop would
        other = Model.from_bytes(model.to_bytes()).boundaries[(p, h)]
        other.contact_du = b.contact_du + np.random.default_rng(1).normal(0.0, 0.01, b.contact_du.shape)
        s2 = ex._straightness(other, gmap)
        assert s2.tobytes() == _old_straightness(other, gmap).tobytes()
        if b.contact_du.shape[1] > 1:  # a 1-D pusher's steps are all straight
            assert s2.tobytes() != s1.tobytes()
        gmap2 = Model.from_bytes(model.to_bytes()).map_between(p, h)
        assert ex._straightness(other, gmap2) is not s2
        # the same boundary given other contacts (set_contacts replaces the arrays): anew too
        s1 = ex._straightness(b, gmap)  # cached again (one entry per pushed group)
        assert ex._straightness(b, gmap) is s1
        b.contact_du = other.contact_du
        assert ex._straightness(b, gmap).tobytes() == _old_straightness(b, gmap).tobytes()
        if b.contact_du.shape[1] > 1:
            assert ex._straightness(b, gmap).tobytes() != s1.tobytes()
