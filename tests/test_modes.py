"""Mode discovery from motion synchronousness (issue 3; paper III-B, DESIGN points 3–4).

Synthetic streams with known structure first (a chain of up to three objects, a
permuted observation, noise, spikes, resets, a late group), then the DART
``paper`` scene: groups on seeds 0–9 with the observation permuted and noise
σ = 1e-3, and online discovery of object 2 in a later phase.
"""
import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from planshift.errors import InvalidInputError, ModelFormatError, NotFittedError
from planshift.modes.discovery import BoundaryData, ModeDiscovery, robust_noise_scale

OLD_FILE = Path(__file__).resolve().parent / "data" / "modes_v1.npz"
W, R, BAND = 0.1, 0.05, 0.15  # synthetic object half-width, hand radius, contact band |y|


def chain_stream(*, n_objects=2, steps=3000, seed=0, noise=1e-3, permute=None, episode=100,
                 links=None, drift=0.004, far_until=None):
    """A synthetic chain world with known structure.

    The hand (a Cartesian random walk drifting to +x, or the tip of a 2-link arm if
    ``links``) pushes object 1 along y = 0 when it meets a face (|y| < BAND); object k
    pushes object k+1 on contact.  ``far_until`` keeps objects 2.. out of reach before
    that step (they are first pushed in a later phase).  The observation [hand x, hand y,
    q_1..q_m] is permuted by seed ``permute`` and gets Gaussian noise.

    Returns a log-like namespace with ``y``, ``theta`` (or None), ``episode``,
    ``calibration_y``, ``truth`` (true groups as observed indices, chain order) and ``perm``.
    """
    rng = np.random.default_rng(seed)
    ell = 2 + n_objects
    perm = np.arange(ell) if permute is None else np.random.default_rng(permute).permutation(ell)
    Y = np.empty((steps, ell))
    TH = None if links is None else np.empty((steps, 2))
    EP = np.empty(steps, dtype=int)
    base = np.array([0.0, 0.5])
    links = None if links is None else np.asarray(links, float)

    def fk(th):
        c = np.cumsum(th)
        return base + np.array([np.sum(links * np.cos(c)), np.sum(links * np.sin(c))])

    for t in range(steps):
        if t % episode == 0:
            q = [rng.uniform(0.6, 0.9)]
            for _ in range(1, n_objects):
                q.append(q[-1] + 2 * W + rng.uniform(0.05, 0.3))
            q = np.array(q)
            if far_until is not None and t < far_until:
                q[1:] += 10.0
            if links is None:
                hand = np.array([q[0] - W - R - rng.uniform(0.05, 0.4), rng.uniform(-0.3, 0.3)])
            else:
                th = np.array([rng.uniform(-0.6, 0.0), rng.uniform(-2.4, -1.4)])
                hand = fk(th)
            v = np.zeros(2)
        else:
            old = hand.copy()
            if links is None:
                v = 0.9 * v + np.sqrt(1 - 0.81) * 0.02 * rng.standard_normal(2) + np.array([drift, 0.0])
                hand = hand + v
            else:
                v = 0.9 * v + np.sqrt(1 - 0.81) * 0.03 * rng.standard_normal(2)
                th = np.clip(th + v, [-1.2, -2.9], [1.6, -0.1])
                hand = fk(th)
            inside = abs(hand[1]) < BAND and abs(hand[0] - q[0]) < W + R
            if inside and old[0] <= q[0] - W - R + 1e-9:      # pushes the left face
                q[0] = hand[0] + R + W
                for k in range(n_objects - 1):
                    if q[k + 1] - W < q[k] + W:
                        q[k + 1] = q[k] + 2 * W
            elif inside and old[0] >= q[0] + W + R - 1e-9:    # pushes the right face
                q[0] = hand[0] - R - W
        true = np.concatenate([hand, q])
        Y[t] = true[perm] + noise * rng.standard_normal(ell)
        EP[t] = t // episode
        if TH is not None:
            TH[t] = th
    cal = np.concatenate([hand, q])[perm] + noise * rng.standard_normal((30, ell))
    inv = np.argsort(perm)
    truth = [sorted([int(inv[0]), int(inv[1])])] + [[int(inv[2 + k])] for k in range(n_objects)]
    return SimpleNamespace(y=Y, theta=TH, episode=EP, calibration_y=cal, truth=truth, perm=perm)


def _observe_all(md, log, start=0, stop=None):
    out = []
    stop = len(log.y) if stop is None else stop
    for t in range(start, stop):
        out.append(md.observe(log.y[t], theta=None if log.theta is None else log.theta[t],
                              new_episode=bool(t == 0 or log.episode[t] != log.episode[t - 1])))
    return out


# ----------------------------------------------------------------------------- noise model
def test_noise_scale_is_robust_and_pooled_only_when_compatible():
    rng = np.random.default_rng(0)
    still = 1e-3 * rng.standard_normal((30, 4)) + np.array([0.3, 1.0, -2.0, 0.5])
    sig = robust_noise_scale(still)
    assert np.ptp(sig) == 0 and 0.8e-3 < sig[0] < 1.2e-3          # pooled: one σ
    spiky = still.copy()
    spiky[10, 2] += 0.05                                            # an outlier sample
    assert robust_noise_scale(spiky)[2] < 1.3e-3
    mixed = still * np.array([1.0, 1.0, 1.0, 8.0])                  # one sensor 8x noisier
    s2 = robust_noise_scale(mixed)
    assert s2[3] > 5 * s2[0] and 0.7e-3 < s2[0] < 1.3e-3
    drift = still + np.linspace(0, 1e-3, 30)[:, None] * 5           # a resting object creeping
    assert robust_noise_scale(drift)[0] < 1.3e-3


def test_thresholds_from_calibration_and_floor_for_noise_free_data():
    md = ModeDiscovery(threshold_factor=6.0).calibrate(np.random.default_rng(1).normal(0, 1e-3, (40, 3)))
    assert np.all((md.thresholds_ > 6.5e-3) & (md.thresholds_ < 10.5e-3))   # 6·√2·σ
    md0 = ModeDiscovery(floor=1e-4).calibrate(np.zeros((10, 3)))
    assert md0.thresholds_.tolist() == [1e-4] * 3


def test_noise_alone_creates_no_group_and_no_mode():
    log = chain_stream(n_objects=2, seed=3, drift=-0.004)   # the hand drifts away: nothing is pushed
    clean = chain_stream(n_objects=2, seed=3, drift=-0.004, noise=0.0)  # same run without noise
    still_objs = [v for g in log.truth[1:] for v in g]
    for e in np.unique(clean.episode):
        assert np.ptp(clean.y[clean.episode == e][:, still_objs], axis=0).max() == 0
    md = ModeDiscovery().fit(log)
    assert md.groups_ == [log.truth[0]]
    assert md.modes_ == [log.truth[0]]
    assert md.summary()["never_moved"] == sorted(still_objs)


# ----------------------------------------------------------------------------- structure
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_chain_of_three_objects_with_a_permuted_noisy_observation(seed):
    log = chain_stream(n_objects=3, seed=seed, permute=seed + 5, noise=1e-3)
    md = ModeDiscovery().fit(log)
    assert md.groups_ == log.truth                         # hand, object 1, 2, 3 in that order
    assert md.chain_ == [(0, 1), (1, 2), (2, 3)]
    assert md.pushers_ == [None, 0, 1, 2]
    # every prefix of the chain is a mode, in discovery order
    assert md.mode_groups_[:4] == [[0], [0, 1], [0, 1, 2], [0, 1, 2, 3]]
    assert md.modes_[3] == sorted(v for g in log.truth for v in g)


def test_noise_free_and_single_object_streams():
    log = chain_stream(n_objects=1, seed=4, noise=0.0, permute=1)
    md = ModeDiscovery().fit(log)
    assert md.groups_ == log.truth and md.chain_ == [(0, 1)]
    assert md.thresholds_.tolist() == [md.floor] * 3


def test_noise_spikes_do_not_create_a_group():
    log = chain_stream(n_objects=2, seed=5, drift=-0.004)   # objects never pushed
    obj = log.truth[2][0]
    y = log.y.copy()
    for t in (500, 1750):                                    # two isolated 30-σ outliers (one at
        y[t, obj] += 0.03                                    # an episode's first sample) ...
    y[2550, obj] += 0.03                                     # ... and a two-sample burst
    y[2551, obj] += 0.03
    md = ModeDiscovery().fit(SimpleNamespace(y=y, episode=log.episode, calibration_y=log.calibration_y))
    assert md.group_of(obj) is None
    assert all(obj not in ind for ind in md.modes_)
    # the spikes are seen as motion (III.2) but are not evidence: they come back
    assert md.all_data()["y"].shape[0] == len(y) - 30


def test_empty_set_is_not_a_mode_and_resets_are_not_motion():
    log = chain_stream(n_objects=1, seed=6, drift=-0.004)
    y = log.y.copy()
    obj = log.truth[1][0]
    ep = log.episode
    y[:, obj] += 0.5 * ep                      # the object jumps at every reset, never in between
    still = slice(250, 270)                    # the hand holds still for 20 steps
    y[still, :] = y[249] + 1e-3 * np.random.default_rng(0).standard_normal((20, y.shape[1]))
    md = ModeDiscovery().calibrate(log.calibration_y)
    out = _observe_all(md, SimpleNamespace(y=y, theta=None, episode=ep))
    assert md.group_of(obj) is None            # Δy across a reset is ignored
    assert all(out[t] is None for t in range(251, 270))   # nothing moved: no mode
    assert all(out[t] is None for t in range(0, len(y), 100))  # first observation of an episode
    assert md.step_modes_[251:270].tolist() == [-1] * 19
    assert md.summary()["still_steps"] >= 19


def test_online_discovery_of_a_late_group_keeps_earlier_ids():
    log = chain_stream(n_objects=2, seed=7, steps=4000, far_until=2000, permute=3)
    md = ModeDiscovery().calibrate(log.calibration_y)
    first = _observe_all(md, log, 0, 2000)
    assert md.groups_ == log.truth[:2]               # object 2 has not moved yet
    modes_a = md.modes_
    late = _observe_all(md, log, 2000)
    assert md.groups_ == log.truth                   # ... and becomes group 2 when it does
    assert md.chain_ == [(0, 1), (1, 2)]
    assert md.modes_[: len(modes_a)] == modes_a      # ids given earlier still mean the same
    assert md.mode_groups_[len(modes_a)] == [0, 1, 2]
    ids = [m for m in first + late if m is not None]
    assert set(ids) <= set(range(len(md.modes_)))
    # the batch fit over the same stream finds the same structure
    assert ModeDiscovery().fit(log).groups_ == md.groups_


def test_databases_o_b_m_and_summary():
    log = chain_stream(n_objects=2, seed=0, permute=5)
    md = ModeDiscovery().fit(log)
    counts = md.mode_counts_
    O = md.O_
    for m, gs in enumerate(md.mode_groups_):
        for g in gs:
            assert O[(m, g)].shape == (counts[m], len(md.groups_[g]))
    B = md.B_
    assert set(B) == {(0, 1), (1, 2)}
    b = B[(0, 1)]
    assert isinstance(b, BoundaryData)
    assert b.columns == tuple(md.groups_[0] + md.groups_[1])   # [y(pusher); y(pushed)]
    assert b.x.shape == (counts[0] + counts[1], 3)
    assert b.n_lower == counts[0] and b.n_upper == counts[1]
    assert set(np.unique(b.d)) == {-1, 1} and b.at_transition.any()
    assert 1 in md.M_[0] and 0 in md.M_[1]
    s = md.summary()
    assert s["groups"] == md.groups_ and s["chain"] == [[0, 1], [1, 2]]
    assert [m["count"] for m in s["modes"]] == counts
    assert s["boundaries"][0]["n_upper"] == counts[1] and s["boundaries"][0]["n_transitions"] > 0
    d = md.mode_data(1)
    assert d["y"].shape == (counts[1], 4) and np.all(np.diff(d["step"]) > 0)


def test_fit_is_deterministic_and_serialises_without_pickle(tmp_path):
    log = chain_stream(n_objects=2, seed=1, permute=2, steps=2000, links=[0.8, 0.65], drift=0.0)
    a = ModeDiscovery().fit(log)
    b = ModeDiscovery().fit(log)
    assert a.summary() == b.summary()
    np.savez(tmp_path / "md.npz", **a.to_arrays())
    with np.load(tmp_path / "md.npz", allow_pickle=False) as z:
        c = ModeDiscovery.from_arrays({k: z[k] for k in z.files})
    assert c.summary() == a.summary()
    assert np.array_equal(c.step_modes_, a.step_modes_)
    assert np.array_equal(c.mode_data(0)["theta"], a.mode_data(0)["theta"])
    # online observing continues identically after the round trip
    more = chain_stream(n_objects=2, seed=9, permute=2, steps=300, links=[0.8, 0.65], drift=0.0)
    for t in range(300):
        kw = dict(theta=more.theta[t], new_episode=bool(t % 100 == 0))
        assert a.observe(more.y[t], **kw) == c.observe(more.y[t], **kw)
    assert a.summary() == c.summary()
    bad = a.to_arrays()
    bad["format_version"] = np.array(99)
    with pytest.raises(ModelFormatError):
        ModeDiscovery.from_arrays(bad)
    with pytest.raises(ModelFormatError):
        ModeDiscovery.from_arrays({k: v for k, v in a.to_arrays().items() if k != "Y"})


def test_a_discovery_written_before_the_split_loads_and_continues_unchanged():
    """tests/data/modes_v1.npz holds a ModeDiscovery (file format 1) saved by the code before
    it was split into parts (issue 11), with its summary, its next 300 answers and its state
    after them: it loads, reports the same, writes back the same arrays under the same names,
    and goes on alike.  Written at commit 8959043 by ``ModeDiscovery(warmup=50).fit(log)`` with
    ``log = chain_stream(n_objects=2, seed=1, permute=2, steps=700, links=[0.8, 0.65], drift=0.0)``,
    then ``observe`` of the stream below."""
    with np.load(OLD_FILE, allow_pickle=False) as z:
        stored = {k: z[k] for k in z.files}
    summary = json.loads(str(stored.pop("__summary__")))
    summary_after = json.loads(str(stored.pop("__summary_after__")))
    answers = stored.pop("__answers__").tolist()
    after = {k[len("__after_"):-2]: stored.pop(k) for k in list(stored) if k.startswith("__after_")}
    md = ModeDiscovery.from_arrays(stored)
    assert md.summary() == summary
    out = md.to_arrays()
    assert list(out) == list(stored)  # the same names, in the same order
    for k, v in stored.items():
        assert out[k].dtype == v.dtype and np.array_equal(out[k], v, equal_nan=v.dtype.kind == "f"), k
    more = chain_stream(n_objects=2, seed=9, permute=2, steps=300, links=[0.8, 0.65], drift=0.0)
    got = [md.observe(more.y[t], theta=more.theta[t], new_episode=t % 100 == 0) for t in range(300)]
    assert [-1 if a is None else a for a in got] == answers
    assert md.summary() == summary_after
    out = md.to_arrays()
    for k, v in after.items():
        assert np.array_equal(out[k], v), k


def test_bad_input_is_refused():
    with pytest.raises(NotFittedError):
        ModeDiscovery().observe([0.0, 1.0])
    md = ModeDiscovery().calibrate(np.zeros((5, 3)))
    with pytest.raises(InvalidInputError):
        md.observe([0.0, np.nan, 1.0])
    with pytest.raises(InvalidInputError):
        md.observe([0.0, 1.0])
    with pytest.raises(InvalidInputError):
        md.calibrate(np.full((5, 3), np.inf))
    with pytest.raises(InvalidInputError):
        md.calibrate(np.zeros((2, 3)))
    with pytest.raises(InvalidInputError):
        ModeDiscovery(threshold_factor=-1)
    with pytest.raises(InvalidInputError):
        ModeDiscovery(warmup=0)
    with pytest.raises(InvalidInputError):
        md.mode_data(0)
    with pytest.raises(InvalidInputError):
        ModeDiscovery().fit(SimpleNamespace(y=np.full((5, 2), np.nan), episode=np.zeros(5), calibration_y=None))


# ----------------------------------------------------------------------------- the paper scene
def _truth_groups(log):
    labs = log.labels
    hand = sorted(i for i, lab in enumerate(labs) if lab.startswith("hand"))
    out = [hand, [labs.index("object1.q")]]
    if log.moved[:, labs.index("object2.q")].any():
        out.append([labs.index("object2.q")])
    return out


def test_paper_scene_groups_on_seeds_0_to_9_permuted_with_noise(paper):
    from planshift.world.babble import babble

    found_object2 = 0
    for seed in range(10):
        scene = paper.with_overrides(permute=seed, noise=0.001)
        log = babble(scene, 3000, seed)
        md = ModeDiscovery().fit(log)
        truth = _truth_groups(log)
        assert md.groups_ == truth, (seed, log.labels, md.summary())
        assert md.chain_ == [(k, k + 1) for k in range(len(truth) - 1)]
        found_object2 += len(truth) == 3
    assert found_object2 >= 2   # seeds 2 and 4 push object 2 (once, by 7 mm, in seed 4)


def test_paper_scene_object2_found_online_in_a_later_phase(paper):
    """Babbling never moves object 2; a later scripted push of the box into it does."""
    from planshift.world.babble import babble
    from planshift.world.oracle import inverse
    from planshift.world.simulator import World

    scene = paper.with_overrides(permute=4, noise=0.001)
    log = babble(scene, 1000, 0)
    labs = log.labels
    assert not log.moved[:, labs.index("object2.q")].any()
    md = ModeDiscovery().fit(log)
    assert len(md.groups_) == 2
    modes_before = md.modes_
    world = World(scene)
    theta, _ = inverse(scene, [0.75, 0.05], [0.0, -1.5])
    obs = world.reset(seed=1, options={"posture": theta, "objects": [1.05, 1.6]})
    md.observe(obs.y, theta=obs.theta, new_episode=True)
    for k in range(1, 41):   # hand → box (left face at 0.85) → disc (left face at 1.5), 2 cm a step
        theta, _ = inverse(scene, [0.75 + 0.02 * k, 0.05], obs.theta)
        obs = world.step(theta - obs.theta)
        md.observe(obs.y, theta=obs.theta)
    assert md.groups_[2] == [labs.index("object2.q")]
    assert md.chain_ == [(0, 1), (1, 2)]
    assert md.modes_[: len(modes_before)] == modes_before


def test_statistics_without_scipy_stats_are_scipy_stats_bit_for_bit():
    """The mode statistics call scipy.special directly (importing scipy.stats costs each learning
    process ~1.5 s of CPU); they must be exactly what scipy.stats computes."""
    from scipy import stats

    from planshift.modes.groups import binomial_interval
    from planshift.modes.noise import chi2_threshold, levene_median_pvalue

    rng = np.random.default_rng(5)
    for _ in range(300):
        n = int(rng.integers(1, 2000))
        k = int(rng.integers(0, n + 1))
        lo, hi = binomial_interval(k, n, 0.99)
        a = (1.0 - 0.99) / 2.0
        assert lo == (0.0 if k == 0 else stats.beta.ppf(a, k, n - k + 1))
        assert hi == (1.0 if k == n else stats.beta.ppf(1.0 - a, k + 1, n - k))
        samples = [rng.normal(0.0, rng.uniform(0.5, 2.0), int(rng.integers(3, 300))) for _ in range(int(rng.integers(2, 5)))]
        assert levene_median_pvalue(samples) == stats.levene(*samples, center="median").pvalue
    for factor in (2.0, 3.0, 4.5):
        for d in (1, 2, 3):
            assert chi2_threshold(factor, d) == stats.chi2.isf(2.0 * stats.norm.sf(factor), d)
