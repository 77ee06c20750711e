"""Reach beyond the data, transition sequences under noise, and the closed loop's noise model (issue 12).

Fast tests of the parts on their own: the hand's reach from the learned kinematics
(:mod:`planshift.learning.reach_chain`), the transition tracker skipping steps that
contradict the chain, the stops a reach database keeps, and the controller's motion
monitor and target filter (:mod:`planshift.planning.monitor`).  The end-to-end promises
(a hand target babbling never visited is reached, a box pushed past the explored pushes,
a rail end learned and refused past) are in ``tests/test_learn_plan.py``.
"""
from types import SimpleNamespace

import numpy as np
import pytest

from planshift.errors import InvalidInputError, UnreachableTargetError
from planshift.learning.reach import ReachDatabase, TransitionTracker
from planshift.learning.reach_chain import HAND_TOL, HandReach
from planshift.mapping.kinematic import KinematicMap
from planshift.modes.discovery import ModeDiscovery
from planshift.planning.monitor import MotionMonitor, TargetFilter
from planshift.world.oracle import forward
from planshift.world.scene import load_scene


@pytest.fixture(scope="module")
def paper_kin():
    scene = load_scene("paper")
    lo = np.array([a for a, _ in scene.arm.joint_limits])
    hi = np.array([b for _, b in scene.arm.joint_limits])
    th = np.random.default_rng(0).uniform(lo, hi, (600, 2))
    return scene, KinematicMap().fit(th, forward(scene, th))


def test_hand_reach_covers_the_joint_range_not_only_the_visited_points(paper_kin):
    scene, kin = paper_kin
    hr = HandReach(kin)
    lo, hi = kin.theta_min_, kin.theta_max_
    rng = np.random.default_rng(1)
    # points the true arm reaches, inside the observed joint range (a little margin: the map
    # is fitted on noise-free data but the range's edges are where the inverse is least sure)
    th = rng.uniform(lo + 0.02 * (hi - lo), hi - 0.02 * (hi - lo), (300, 2))
    _, r = hr.solve_many(forward(scene, th))
    assert np.all(r < HAND_TOL)
    # beyond the longest reach (links 0.8 + 0.65 with the elbow bent at least 0.1): refused
    far = np.array(scene.arm.base) + 1.6 * np.array([[np.cos(a), np.sin(a)] for a in np.linspace(0, 6, 12)])
    assert np.all(hr.solve_many(far)[1] > 0.1)
    # inside the annulus of link lengths but behind the base: the shoulder's limits forbid it
    assert hr.residual([-0.6, 0.5]) > HAND_TOL


def test_hand_reach_follows_the_observed_joint_range(paper_kin):
    """The range is what learning saw: a map fitted on half the elbow's range reaches less."""
    scene, kin = paper_kin
    lo = np.array([a for a, _ in scene.arm.joint_limits])
    hi = np.array([b for _, b in scene.arm.joint_limits])
    th = np.random.default_rng(2).uniform(lo, [hi[0], -1.5], (600, 2))
    narrow = HandReach(KinematicMap().fit(th, forward(scene, th)))
    straight = forward(scene, np.array([0.3, -0.2]))  # elbow nearly straight: outside the half
    assert HandReach(kin).residual(straight) < HAND_TOL
    assert narrow.residual(straight) > HAND_TOL


def _tracker(consistent=None):
    db = ReachDatabase(radius={0: 0.05, 1: 0.05})
    # modes: 0 = hand, 1 = hand + box, 2 = "box alone" (against the chain: its pusher still)
    tip = {0: 0, 1: 1, 2: 1}
    sizes = {0: 2, 1: 3, 2: 1}
    tr = TransitionTracker(db, tip_group=tip, group_values=lambda g, y: y[[0, 1]] if g == 0 else y[[2]],
                           sizes=sizes, label_transition=lambda i, j, y: ("c0:0", "5"), base_mode=0,
                           consistent=consistent)
    return db, tr


def test_a_step_against_the_chain_does_not_end_the_transition_sequence():
    y = np.array([0.4, 0.1, 0.6])
    db, tr = _tracker(consistent=lambda m: m != 2)
    for mode in (0, 1, 2, 1, 1):
        tr.observe(mode, y)
        y = y + [0.01, 0.0, 0.01]
    assert tr.tau == (0, 1)
    assert db.transitions == {(0,), (0, 1)}
    # without the chain's check the spurious step restarts τ from "box alone"
    db, tr = _tracker()
    for mode in (0, 1, 2, 1, 1):
        tr.observe(mode, y)
    assert tr.tau == (2, 1) and (2, 1) in db.transitions


def test_stops_are_kept_by_direction_survive_the_file_format_and_reject_nan():
    db = ReachDatabase(radius={1: 0.05})
    db.add_stops([(1, +1.0, 1.20), (1, +1.0, 1.22), (1, +1.0, 1.21), (1, -1.0, 0.30)])
    assert db.stop(1, +1) == pytest.approx(1.21) and db.stop(1, -1) == pytest.approx(0.30)
    assert db.stop(2, +1) is None
    meta, arrays = db.to_arrays()
    again = ReachDatabase.from_arrays(meta, arrays)
    assert again.stops == db.stops
    with pytest.raises(InvalidInputError):
        db.add_stops([(1, 1.0, float("nan"))])


def test_refusals_name_their_kind():
    assert UnreachableTargetError("x").kind == "infeasible"
    assert UnreachableTargetError("x", kind="unexplored").kind == "unexplored"
    with pytest.raises(ValueError):
        UnreachableTargetError("x", kind="maybe")


# -- the closed loop's noise model -------------------------------------------------------------
def _learned_structure(sigma: float):
    """A real discovery of hand [0, 1] pushing a box [2], as the controller's monitor sees it."""
    rng = np.random.default_rng(3)
    md = ModeDiscovery(noise_sigma=sigma, warmup=40)
    y = np.array([0.2, 0.3, 1.0])
    for t in range(400):
        push = t % 40 >= 30
        step = np.array([0.03, 0.0, 0.03]) if push else np.array([0.03 * np.cos(t), 0.03 * np.sin(t), 0.0])
        y = y + step
        md.observe(y + rng.normal(0, sigma, 3), new_episode=t % 40 == 0)
    assert md.groups_ == [[0, 1], [2]]
    return SimpleNamespace(discovery=md, groups=md.groups_, pusher_of=lambda g: md.pushers_[g])


def test_a_push_slower_than_the_noise_is_seen_by_the_rest_level_test():
    sigma = 0.002
    model = _learned_structure(sigma)
    push = model.discovery.mode_of_groups([0, 1])
    mon = MotionMonitor(model)
    rng = np.random.default_rng(4)
    y = np.array([0.5, 0.3, 1.0])
    mon.reset(y)
    seen, gaps, since = [], [], 0
    for _ in range(60):  # 1 cm per step: below the per-step threshold 6·√2·σ = 1.7 cm
        y = y + [0.01, 0.0, 0.01]
        mode = mon.update(y + rng.normal(0, sigma, 3))
        seen.append(mode == push)
        since = 0 if mode == push else since + 1
        gaps.append(since)
    per_step = np.abs(0.01 + rng.normal(0, sigma * np.sqrt(2), 60)) > model.discovery.thresholds_[2]
    assert per_step.mean() < 0.2            # the step test alone almost never sees it
    assert np.mean(seen) > 0.3              # the rest-level test does, every few steps
    assert max(gaps) < mon.patience(0.01)   # never longer than the controller waits


def test_a_still_object_is_not_seen_moving_and_the_filter_averages_the_noise():
    sigma = 0.002
    model = _learned_structure(sigma)
    mon = MotionMonitor(model)
    rng = np.random.default_rng(5)
    y = np.array([0.5, 0.3, 1.0])
    mon.reset(y)
    modes = [mon.update(y + rng.normal(0, sigma, 3)) for _ in range(300)]
    assert all(m is None for m in modes)
    f = TargetFilter([sigma], [1.0 + rng.normal(0, sigma)])
    for _ in range(99):
        est = f.update([1.0 + rng.normal(0, sigma)])
    assert abs(est[0] - 1.0) < 3 * sigma / np.sqrt(100)
    # a commanded motion is followed at once, without the lag of a plain average
    for _ in range(10):
        est = f.update([est[0] + 0.015 + rng.normal(0, sigma)], [0.015])
    assert abs(est[0] - 1.15) < 0.01
    exact = TargetFilter([0.0], [0.3])
    assert exact.update([0.31])[0] == 0.31


# -- direct pushes beside the chain ------------------------------------------------------------
def _push_stream(direct: bool, sigma: float = 0.002, seed: int = 0) -> ModeDiscovery:
    """Hand [0, 1] pushes a box [2] that pushes a disc [3]; later the hand pushes the disc with
    the box still (``direct``), or pushes box and disc on by 8 mm a step — under the noise
    threshold, so some steps show the disc moving and not the box."""
    rng = np.random.default_rng(seed)
    md = ModeDiscovery(noise_sigma=sigma, warmup=60)
    y = np.array([0.0, 0.0, 1.0, 2.0])
    for ep in range(60):
        for k in range(40):
            ang = rng.uniform(0, 2 * np.pi)
            step = np.r_[0.03 * np.cos(ang), 0.03 * np.sin(ang), 0.0, 0.0]
            if 10 <= k < 30:
                if ep % 4 == 1:
                    step = np.array([0.02, 0.0, 0.02, 0.0])
                elif ep % 4 == 2:
                    step = np.array([0.02, 0.0, 0.02, 0.02])
                elif ep % 4 == 3 and ep > 20:
                    step = np.array([0.02, 0.0, 0.0, 0.02]) if direct else np.array([0.02, 0.0, 0.008, 0.008])
            y = y + step
            md.observe(y + rng.normal(0, sigma, 4), new_episode=k == 0)
    assert md.groups_ == [[0, 1], [2], [3]] and md.pushers_ == [None, 0, 1]
    return md


def test_a_direct_push_beside_the_chain_is_a_link_and_a_hidden_push_through_it_is_not():
    from planshift.learning.links import direct_links

    md = _push_stream(direct=True)
    links = direct_links(md)
    assert [(q, h) for q, h, _ in links] == [(0, 2)]
    assert md.mode_groups_[links[0][2]] == [0, 2]
    hidden = _push_stream(direct=False)
    assert [0, 2] in hidden.mode_groups_  # the set against the chain is there ...
    assert direct_links(hidden) == []      # ... but the box moved as far as the disc: not a link
