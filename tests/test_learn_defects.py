"""Issue 12: learns that went wrong must still finish, and the planner must say why it refuses.

Scene 27 of the random family (2 joints, one object, σ = 0.002) crashed its learn on main in
two ways: mode discovery took hand.y alone for the robot's group Y1 (its activity rule at this
noise), and the boundary SVM "between" hand.y and hand.x then did not converge.  Both are
reproduced here on the real babbling of that scene, with joint angles withheld from discovery
for the first steps, so that Y1 is formed by the activity rule as it was then.
"""
from __future__ import annotations

import numpy as np
import pytest

import planshift
from planshift.learning import protocol
from planshift.learning.frontier import sweep_joints
from planshift.learning.model import Settings
from planshift.modes.discovery import ModeDiscovery
from planshift.world.babble import babble
from planshift.world.family import random_scene
from planshift.world.simulator import World

SCENE = 27


def _learn_start(theta_from: int):
    """Step 1 of the protocol on scene 27 (its own seed stream), θ given from step ``theta_from``."""
    scene = random_scene(SCENE)
    rng = np.random.default_rng(SCENE)
    world = World(scene)
    log = babble(scene, 3000, int(rng.integers(2**31)), world=world)
    disc = ModeDiscovery().calibrate(log.calibration_y)
    for t in range(len(log.y)):
        disc.observe(log.y[t], theta=None if t < theta_from else log.theta[t],
                     new_episode=bool(t == 0 or log.episode[t] != log.episode[t - 1]))
    return scene, world, rng, log, disc


def _hand_labels(scene, disc):
    labels = scene.observation_labels()
    return sorted(labels[i] for i in disc.groups_[0])


def test_y1_is_what_theta_determines_under_noise():
    scene, _, _, _, disc = _learn_start(theta_from=0)
    assert _hand_labels(scene, disc) == ["hand.x", "hand.y"]
    assert [[scene.observation_labels()[i] for i in g] for g in disc.groups_[1:]] == [["object1.q"]]
    assert protocol.hand_defect(disc) is None


def test_wrong_hand_group_learn_finishes_and_plans_refuse_with_the_reason():
    scene, _, _, _, disc = _learn_start(theta_from=2000)  # θ late: Y1 by the activity rule
    assert _hand_labels(scene, disc) != ["hand.x", "hand.y"]  # the mis-identification of main
    reason = protocol.hand_defect(disc)
    assert reason is not None and "Y1" in reason
    model = protocol._refusing_model(scene, SCENE, Settings(), disc, reason)
    # the model goes through its file format, and every target is refused with the reason
    model = planshift.Model.from_bytes(model.to_bytes())
    obs = World(scene).reset(seed=1)
    for target in ({scene.observation_labels().index("hand.x"): 0.5,
                    scene.observation_labels().index("hand.y"): 0.5},
                   {scene.observation_labels().index("object1.q"): 0.3}):
        with pytest.raises(planshift.UnreachableTargetError) as exc:
            planshift.plan(model, observation=obs.y, joints=obs.theta, target=target)
        assert exc.value.reason == reason and exc.value.kind == "unexplored"


class _CappedSVM(protocol.BoundarySVM):
    """The real SVM and OSQP, with 20 ADMM iterations on B_12's dual (and so no fallback, which
    needs more than 50): OSQP's certified fallback (issue 13) now solves that 808-point dual, so the test
    sets a limit it cannot meet to reach the path a dual that does not converge takes."""

    def fit(self, X, y, **kw):
        if 700 < len(X) < 1000:  # B_12's 808 points; B_01's 1797 are left to converge
            self.max_iter = 20
        return super().fit(X, y, **kw)


@pytest.mark.slow
def test_boundary_svm_that_does_not_converge_is_skipped_with_its_reason(monkeypatch):
    # Y1 formed without θ (hand.y alone), the sweep of step 1, then step 2's fit: the SVM of
    # the "boundary" hand.y | hand.x (808 points) stops at OSQP's iteration limit
    scene, world, rng, _, disc = _learn_start(theta_from=500)
    sweep_joints(world, disc, rng)
    monkeypatch.setattr(protocol, "BoundarySVM", _CappedSVM)
    model = protocol._fit(scene, SCENE, Settings(), disc, None)
    failed = model.stats["defects"]["boundaries"]
    assert set(failed) == {"1-2"} and "OSQP" in failed["1-2"]
    assert (1, 2) not in model.boundaries and (0, 1) in model.boundaries
    # the model plans (or refuses) without crashing; the recorded reason survives the file format
    model = planshift.Model.from_bytes(model.to_bytes())
    assert model.stats["defects"]["boundaries"] == failed
    obs = World(scene).reset(seed=1)
    col = disc.groups_[2][0]
    with pytest.raises(planshift.UnreachableTargetError):
        planshift.plan(model, observation=obs.y, joints=obs.theta, target={col: float(obs.y[col]) + 0.1})
