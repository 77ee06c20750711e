"""Motion mappings θ → Y1 and pushed → pusher, and the displacement transform III.11 (issue 3).

Synthetic 2- and 3-link arms first (exact kinematics known), then the DART
``paper`` scene: on held-out states, a hand displacement of the babbling step
size commanded through the learned inverse, and a box displacement commanded
through the learned box → hand mapping, are each realised with median error
below 10 % of their length.
"""

import numpy as np
import pytest

from planshift.errors import InvalidInputError, ModelFormatError, NotFittedError
from planshift.mapping import KinematicMap, MotionMappings, PushMap
from planshift.modes.discovery import ModeDiscovery

BASE = np.array([0.0, 0.5])


def fk(links, theta):
    """True hand position of a planar arm (..., n) -> (..., 2)."""
    c = np.cumsum(theta, axis=-1)
    links = np.asarray(links)
    return BASE + np.stack([np.sum(links * np.cos(c), -1), np.sum(links * np.sin(c), -1)], -1)


def fk_jac(links, theta):
    c = np.cumsum(theta)
    links = np.asarray(links)
    sx, cx = links * np.sin(c), links * np.cos(c)
    return np.stack([-np.cumsum(sx[::-1])[::-1], np.cumsum(cx[::-1])[::-1]])


def arm_data(links, n, seed, noise=1e-3):
    rng = np.random.default_rng(seed)
    theta = rng.uniform(-1.0, 1.0, (n, len(links))) + np.array([0.0] + [-1.2] * (len(links) - 1))
    return theta, fk(links, theta) + noise * rng.standard_normal((n, 2))


# ----------------------------------------------------------------------------- θ → Y1
@pytest.mark.parametrize("links", [[0.8, 0.65], [0.6, 0.5, 0.4]])
def test_forward_model_is_exact_up_to_noise(links):
    theta, y = arm_data(links, 3000, seed=0)
    km = KinematicMap().fit(theta, y)
    assert km.basis_ == "trig" and km.W_.shape == (3 ** len(links), 2)
    th_test, _ = arm_data(links, 500, seed=1)
    err = np.linalg.norm(km.predict(th_test) - fk(links, th_test), axis=1)
    assert np.median(err) < 2e-4                     # noise is 1e-3 per sample
    # analytic Jacobian = true Jacobian (and = finite differences of the model)
    for th in th_test[:5]:
        J = km.jacobian(th)
        assert np.allclose(J, fk_jac(links, th), atol=2e-3)
        h = 1e-6
        fd = np.stack([(km.predict(th + h * e) - km.predict(th - h * e)) / (2 * h) for e in np.eye(len(th))], 1)
        assert np.allclose(J, fd, atol=1e-6)


@pytest.mark.parametrize("links", [[0.8, 0.65], [0.6, 0.5, 0.4]])
def test_inverse_step_realises_the_displacement(links):
    theta, y = arm_data(links, 3000, seed=2)
    km = KinematicMap().fit(theta, y)
    rng = np.random.default_rng(3)
    errs = []
    for th in arm_data(links, 200, seed=4)[0]:
        d = rng.normal(size=2)
        d *= 0.03 / np.linalg.norm(d)                # the babbling step size
        dth = km.inverse_step(th, d)
        errs.append(np.linalg.norm(fk(links, th + dth) - fk(links, th) - d) / 0.03)
    assert np.median(errs) < 0.01


def test_redundant_arm_minimum_norm_null_space_and_bounds():
    links = [0.6, 0.5, 0.4]
    km = KinematicMap().fit(*arm_data(links, 3000, seed=5))
    th = np.array([0.2, -1.0, -0.8])
    d = np.array([0.01, -0.02])
    dth = km.inverse_step(th, d, iterations=1)
    J = fk_jac(links, th)
    assert np.allclose(dth, np.linalg.pinv(J) @ d, atol=5e-4)          # minimum norm
    z = np.array([0.0, 0.0, 0.05])                                     # secondary motion
    dz = km.inverse_step(th, d, null_space=z)
    assert np.linalg.norm(fk(links, th + dz) - fk(links, th) - d) < 1e-3
    assert abs((dz - km.inverse_step(th, d))[2]) > 0.01                # it did move the wrist
    lo, hi = np.array([-1.2, -2.9, -2.9]), np.array([1.6, -0.1, th[2] + 1e-3])
    db = km.inverse_step(th, np.array([0.0, 0.03]), bounds=(lo, hi))   # joint 3 may not rise
    assert th[2] + db[2] <= hi[2] + 1e-12
    assert np.linalg.norm(fk(links, th + db) - fk(links, th) - [0.0, 0.03]) < 1e-3
    big = km.inverse_step(th, np.array([0.3, 0.0]), max_step=0.05)
    assert np.max(np.abs(big)) <= 0.05 + 1e-12


def test_random_fourier_features_basis():
    links = [0.8, 0.65]
    theta, y = arm_data(links, 2000, seed=6)
    km = KinematicMap(basis="rff", n_features=250, seed=0).fit(theta, y)
    th_test, _ = arm_data(links, 200, seed=7)
    assert np.median(np.linalg.norm(km.predict(th_test) - fk(links, th_test), axis=1)) < 5e-3
    km2 = KinematicMap(basis="rff", n_features=250, seed=0).fit(theta, y)
    assert np.array_equal(km.W_, km2.W_)                                # seeded: deterministic


# ----------------------------------------------------------------------------- pushed → pusher
def test_push_map_is_robust_to_partial_contacts_and_learns_local_geometry():
    rng = np.random.default_rng(8)
    n = 800
    x = np.column_stack([rng.uniform(-0.3, 0.3, n), rng.uniform(-0.2, 0.2, n), rng.uniform(0.5, 1.0, n)])
    du = rng.normal(0, 0.02, (n, 2))
    corner = x[:, 1] > 0.1                          # above y = 0.1 the contact normal tilts
    P = np.where(corner[:, None], [[1.0, 0.5]], [[1.0, 0.0]])
    dv = np.sum(P * du, axis=1, keepdims=True) + 1e-3 * rng.standard_normal((n, 1))
    partial = rng.random(n) < 0.15                  # contact made/lost part-way: box moved less
    dv[partial] *= rng.uniform(0.0, 0.6, (partial.sum(), 1))
    pm = PushMap().fit(x, du, dv)
    assert np.allclose(pm.P_global_, [[1.0, 0.0]], atol=0.1)     # partial contacts ignored
    assert np.allclose(pm.jacobian([0.0, -0.1, 0.7]), [[1.0, 0.0]], atol=0.05)
    corner_P = pm.jacobian([0.0, 0.18, 0.7])                     # the local fit tilts there
    assert abs(corner_P[0, 0] - 1.0) < 0.05 and 0.15 < corner_P[0, 1] < 0.6
    dh = pm.transform([0.0, -0.1, 0.7], [0.02])    # III.11: the minimum-norm pusher step
    assert np.allclose(dh, [0.02, 0.0], atol=1.5e-3)
    assert np.allclose(pm.forward([0.0, -0.1, 0.7], dh), [0.02], atol=1e-3)
    assert pm.support([0.0, -0.1, 0.7]) > pm.support([5.0, 5.0, 5.0])


def test_a_push_maps_training_error_is_computed_when_asked_and_follows_a_refit():
    """rmse_ is the local fit's RMS error at every pushing step; it is computed on first use (an
    O(N²) pass nothing in the library reads), so a refit must not keep the old fit's value."""
    rng = np.random.default_rng(5)
    x = rng.uniform(-0.2, 0.2, (150, 3))
    du = rng.normal(0.0, 0.02, (150, 2))
    pm = PushMap()
    for noise in (1e-3, 2e-2):
        dv = du[:, :1] + noise * rng.standard_normal((150, 1))
        pm.fit(x, du, dv)
        res = dv - np.einsum("nji,ni->nj", pm.jacobian(x), du)
        assert pm.rmse_ == pytest.approx(float(np.sqrt(np.mean(res**2))), rel=1e-12)
        assert 0.5 * noise < pm.rmse_ < 2.0 * noise
    with pytest.raises(NotFittedError):
        PushMap().rmse_


def test_a_push_map_fitted_on_strided_views_reloads_bit_for_bit():
    """The learner fits on column slices of its data; a model file stores contiguous copies and refits
    on load.  Both must give the same bits, or a saved model is not the model that was learned."""
    rng = np.random.default_rng(3)
    data = rng.normal(0.0, 0.02, (400, 7))   # [x (3) | du (2) | dv (1) | unused]: slices are strided views
    data[:, 5] = data[:, 3] + 1e-3 * rng.standard_normal(400)
    pm = PushMap().fit(data[:, :3], data[:, 3:5], data[:, 5:6])
    back = PushMap.from_arrays(pm.to_arrays())
    for name, a in pm.to_arrays().items():
        assert a.tobytes() == back.to_arrays()[name].tobytes(), name


def test_motion_mappings_chain_down_to_joint_angles():
    """III.11 down a synthetic chain hand → object 1 → object 2, then to Δθ of a 2-link arm."""
    from test_modes import chain_stream

    log = chain_stream(n_objects=2, steps=3000, seed=1, permute=4)      # many pushes
    md = ModeDiscovery().fit(log)
    assert md.groups_ == log.truth
    mm = MotionMappings().fit(md)
    assert mm.kin_ is None and set(mm.push_) == {(0, 1), (1, 2)}
    hand, o1, o2 = md.groups_
    ix = hand.index(int(np.argsort(log.perm)[0]))                       # where hand.x sits in Y1
    y = np.zeros(4)
    y[hand[ix]], y[hand[1 - ix]] = 0.5, 0.0                             # hand at (0.5, 0)
    y[o1], y[o2] = 0.65, 0.85                                           # touching: 0.5 + R + W, + 2W
    assert mm.transform(2, [0.02], y, to_group=1) == pytest.approx([0.02], abs=2e-3)
    dh = mm.transform(2, [0.02], y)                                     # object 2 → 1 → hand
    assert dh[ix] == pytest.approx(0.02, abs=2e-3) and abs(dh[1 - ix]) < 2e-3
    with pytest.raises(InvalidInputError):
        mm.transform(0, [0.0, 0.0], y, to_group=2)                      # not below in the chain
    with pytest.raises(NotFittedError):
        mm.to_theta(1, [0.01], y, [0.0, 0.0])                           # no joint angles logged

    arm = chain_stream(n_objects=1, steps=3000, seed=3, permute=4, links=[0.8, 0.65], drift=0.0)
    md = ModeDiscovery().fit(arm)
    mm = MotionMappings().fit(md)
    hand, box = md.groups_
    t = int(np.flatnonzero(md.step_modes_ == md.tip_mode(1))[5])       # a state in contact
    dth = mm.to_theta(1, [0.01], arm.y[t], arm.theta[t])
    th = arm.theta[t]
    real = (fk([0.8, 0.65], th + dth) - fk([0.8, 0.65], th))
    assert np.allclose(real[arm.perm[hand]], mm.transform(1, [0.01], arm.y[t]), atol=1e-3)
    assert abs(real[0]) == pytest.approx(0.01, abs=2e-3)               # pushing along the rail


def test_mappings_serialise_without_pickle_and_are_deterministic(tmp_path):
    from test_modes import chain_stream

    log = chain_stream(n_objects=1, steps=2000, seed=2, links=[0.8, 0.65], drift=0.0)
    md = ModeDiscovery().fit(log)
    a, b = MotionMappings().fit(md), MotionMappings().fit(md)
    arr_a, arr_b = a.to_arrays(), b.to_arrays()
    assert arr_a.keys() == arr_b.keys() and all(np.array_equal(arr_a[k], arr_b[k]) for k in arr_a)
    np.savez(tmp_path / "mm.npz", **arr_a)
    with np.load(tmp_path / "mm.npz", allow_pickle=False) as z:
        c = MotionMappings.from_arrays({k: z[k] for k in z.files})
    y = log.y[500]
    assert np.allclose(c.transform(1, [0.01], y), a.transform(1, [0.01], y))
    assert np.allclose(c.to_theta(1, [0.01], y, log.theta[500]), a.to_theta(1, [0.01], y, log.theta[500]))
    broken = dict(arr_a)
    broken["kin.W"] = broken["kin.W"][:3]
    with pytest.raises(ModelFormatError):
        MotionMappings.from_arrays(broken)


def test_bad_input_is_refused():
    with pytest.raises(NotFittedError):
        KinematicMap().predict([0.0, 0.0])
    with pytest.raises(NotFittedError):
        PushMap().jacobian([0.0, 0.0, 0.0])
    km = KinematicMap().fit(*arm_data([0.8, 0.65], 100, seed=9))
    with pytest.raises(InvalidInputError):
        km.inverse_step([0.0, np.nan], [0.01, 0.0])
    with pytest.raises(InvalidInputError):
        km.inverse_step([0.0, 0.0], [0.01])
    with pytest.raises(InvalidInputError):
        KinematicMap().fit(np.full((20, 2), np.inf), np.zeros((20, 2)))
    with pytest.raises(InvalidInputError):
        KinematicMap(basis="nn")
    with pytest.raises(InvalidInputError):
        PushMap().fit(np.zeros((2, 3)), np.zeros((2, 2)), np.zeros((2, 1)))
    with pytest.raises(NotFittedError):
        MotionMappings().transform(0, [0.0, 0.0], [0.0, 0.0])


# ----------------------------------------------------------------------------- the paper scene
@pytest.fixture(scope="module")
def paper_learned(paper):
    """Discovery + mappings from a 3000-step babbling log (permuted, σ = 1e-3), and held-out data."""
    from planshift.world.babble import babble

    scene = paper.with_overrides(permute=3, noise=0.001)
    md = ModeDiscovery().fit(babble(scene, 3000, 0))
    mm = MotionMappings().fit(md)
    held_noisy = babble(scene, 3000, 100)                        # what the agent sees
    held_true = babble(scene.with_overrides(noise=0.0), 3000, 100)  # same run, noise-free
    return scene, md, mm, held_noisy, held_true


def _reset_to(world, scene, log, t):
    perm = np.array(scene.observation.permutation)
    q = log.y[t][np.argsort(perm)][2:]                  # noise-free log: true object positions
    return world.reset(options={"posture": log.theta[t], "objects": q})


def test_paper_hand_displacement_through_the_learned_inverse(paper_learned):
    from planshift.world.simulator import World

    scene, md, mm, noisy, true = paper_learned
    hand = md.groups_[0]
    perm = np.array(scene.observation.permutation)
    ok = true.episode[1:] == true.episode[:-1]
    step = float(np.median(np.linalg.norm(np.diff(true.y[:, hand], axis=0)[ok], axis=1)))
    world = World(scene.with_overrides(noise=0.0))
    rng = np.random.default_rng(0)
    errs = []
    for t in rng.choice(len(true.y), 150, replace=False):
        obs = _reset_to(world, scene, true, t)
        d = rng.normal(size=2)
        d *= step / np.linalg.norm(d)
        dth = mm.to_theta(0, d, noisy.y[t], obs.theta)      # from the noisy observation
        new = world.step(dth)
        real = (new.y_true[perm] - obs.y_true[perm])[hand]
        errs.append(np.linalg.norm(real - d) / step)
    # the median is ~2e-4; the tail is babbling postures at a joint limit (the world clips)
    assert np.median(errs) < 0.10
    assert np.median(errs) < 0.01


def test_paper_box_displacement_through_the_box_to_hand_mapping(paper_learned):
    from planshift.world.simulator import World

    scene, md, mm, noisy, true = paper_learned
    hand, box = md.groups_[0], md.groups_[1]
    perm = np.array(scene.observation.permutation)
    world = World(scene.with_overrides(noise=0.0))
    qc = box[0]
    # held-out steps inside a push: the box moved in this step and in the one before
    steps = [t for t in range(2, len(true.y))
             if true.episode[t] == true.episode[t - 2] and true.moved[t, qc] and true.moved[t - 1, qc]
             and abs(true.y[t, qc] - true.y[t - 1, qc]) > 0.005]
    assert len(steps) >= 30
    errs = []
    for t in steps:
        dq = true.y[t, qc] - true.y[t - 1, qc]
        obs = _reset_to(world, scene, true, t - 1)
        dth = mm.to_theta(1, [dq], noisy.y[t - 1], obs.theta)
        new = world.step(dth)
        errs.append(abs((new.y_true[perm] - obs.y_true[perm])[qc] - dq) / abs(dq))
    assert np.median(errs) < 0.10
