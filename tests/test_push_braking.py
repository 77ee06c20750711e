"""A push that slows down near its target, so the object is not knocked past it (issue 12).

An object can only be pushed: once past the target it must be pushed back from its far face, often
out of the hand's reach, and the recoveries then bumped it further (family scenes 20, 30, 36: "gave up:
the target came no closer over the last 4 recoveries").  The controller (planning/controller.py)

* measures how much of the commanded push the object makes (the push's gain, >= 1),
* near the target commands a BRAKE-th of the distance left over that gain, and
* caps the hand's step there, which contact keeping would otherwise grow into a catch-up
(planning/braking.py).

The unit tests use the shared paper model; the last learns family scene 36 once (~11 s CPU), where
the target of episode 36007 was overshot by 0.013 before.
"""
from __future__ import annotations

import numpy as np
import pytest

from conftest import drive_to
from planshift.mapping.chain import StepResult
from planshift.planning.braking import BRAKE, CATCH_UP, GAIN_WINDOW
from planshift.planning.controller import Controller
from planshift.planning.planner import plan
from planshift.world.simulator import World

pytestmark = pytest.mark.slow

BOX = 2  # the paper scene's box position in y (no permutation)


@pytest.fixture(scope="module")
def box_push(paper_model):
    obs = World("paper").reset(seed=0)
    p = plan(paper_model, observation=obs.y, joints=obs.theta, target={BOX: float(obs.y[BOX]) + 0.3})
    return paper_model, p, obs


def test_a_push_slows_down_in_proportion_to_the_distance_left(box_push):
    m, p, _ = box_push
    ctl = Controller(m, p)
    beta = ctl.object_step
    assert ctl.push.length(10 * beta, beta) == pytest.approx(beta)  # far: Alg. II (c)-i's β
    assert ctl.push.length(0.02, beta) == pytest.approx(0.02 / BRAKE)
    ctl.push.gain_ = 2.0  # the object makes twice what is asked: ask half as much
    assert ctl.push.length(0.02, beta) == pytest.approx(0.02 / (2.0 * BRAKE))
    assert Controller(m, p, speed=1.6).brake is False  # learning's frontier pushes: no brake


def test_the_push_gain_is_what_the_object_made_of_what_was_asked(box_push):
    m, p, _ = box_push
    ctl = Controller(m, p)
    u = np.array([1.0])
    ask = ctl.object_step
    # GAIN_WINDOW steps of `ask` each, the object seen 1.5 times as far on
    ctl.push.log = [(ask, np.array([1.5 * ask * k]), u) for k in range(GAIN_WINDOW + 1)]
    assert ctl.push.gain() == pytest.approx(1.5)
    # steps too short to measure (the braked ones near the target) keep the gain measured before
    ctl.push.log = [(0.1 * ask, np.array([5.0 * ask * k]), u) for k in range(GAIN_WINDOW + 1)]
    assert ctl.push.gain() == pytest.approx(1.5)
    # an object that lags is not pushed harder: the gain is at least 1
    ctl.push.gain_ = 1.0
    ctl.push.log = [(ask, np.array([0.5 * ask * k]), u) for k in range(GAIN_WINDOW + 1)]
    assert ctl.push.gain() == pytest.approx(1.0)


def test_a_braked_push_caps_the_hand_catch_up(box_push):
    """A Δθ that moves the hand 4 cm for a 5 mm push is shrunk to CATCH_UP times the push's need."""
    m, p, obs = box_push
    ctl = Controller(m, p)
    step = np.array([0.005])
    need = m.map_between(0, 1).dlower_global(step)
    hand_dir = need / np.linalg.norm(need)
    big = m.kin.dtheta(obs.theta, 0.04 * hand_dir, max_step=1.0)
    r = ctl.push.cap(ctl.chain, obs.theta, StepResult(dtheta=big, dy={0: 0.04 * hand_dir, 1: step}, kept=True), step)
    moved = np.linalg.norm(m.kin.predict(obs.theta + r.dtheta) - m.kin.predict(obs.theta))
    assert moved == pytest.approx(CATCH_UP * np.linalg.norm(need), rel=0.05)
    assert np.allclose(r.dtheta / np.linalg.norm(r.dtheta), big / np.linalg.norm(big))  # direction kept
    small = m.kin.dtheta(obs.theta, 0.5 * need, max_step=1.0)
    r2 = ctl.push.cap(ctl.chain, obs.theta, StepResult(dtheta=small, dy={0: 0.5 * need, 1: step}, kept=True), step)
    assert np.array_equal(r2.dtheta, small)  # within the cap: untouched


@pytest.fixture(scope="module")
def scene36():
    """Family scene 36 (2 joints, one box, noise 0.003) learned with seed 36."""
    import planshift

    scene = planshift.random_scene(36)
    return scene, planshift.learn(scene, seed=36)


def test_a_far_push_under_noise_stops_on_its_target(scene36):
    """Episode 36007: the box pushed to 0.982 (the far third of its interval) at noise 0.003.  At full
    speed the hand ran 2 cm a step into the box and left it 0.013 past the target, out of tolerance."""
    ctl, r, err = drive_to(*scene36, 36007, 2, 0.9823)
    assert r["success"] and err <= 0.01, (r.get("reason"), err)
    assert ctl.push.gain_ > 1.0  # the push made more than was asked: that is what is braked for
