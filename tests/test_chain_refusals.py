"""What the planner and the object polygon must not miss along a chain (issue 12, family give-ups).

* a "−" face at the "+" face is a few spurious push labels: the object's polygon keeps its depth
  instead of shrinking to a sliver a route cuts through (:func:`planshift.planning.approach.object_polygon`;
  family scene 35, where the hand stalled on top of the box);
* pushing the tip where its pusher would have to go past the end of its rail is refused, and says
  so (family scene 7, target 7019, executed and failed before);
* a target inside an R-ball but past every observation of the push, where the hand cannot follow,
  is refused (family scene 38, target 38009);
* the hand's reach covers the arm's stated joint limits, not only the joint range babbling saw
  (family scene 24, hand targets refused).

All on copies of the shared paper model, changed where the case needs it.
"""
from __future__ import annotations

import numpy as np
import pytest

from conftest import copy_model
from planshift.errors import UnreachableTargetError
from planshift.learning.reach_chain import HAND_TOL, hand_reach
from planshift.planning.approach import object_polygon
from planshift.planning.planner import plan

pytestmark = pytest.mark.slow

BOX, DISC = 2, 3  # the paper scene's box and disc positions in y (no permutation)


def _depth(m, b, y):
    poly = object_polygon(m, b, y)
    ax = m.map_between(0, 1).follow_[:, 0]
    return float(np.ptp(poly @ (ax / np.linalg.norm(ax))))


def test_a_few_opposite_push_labels_at_a_face_do_not_shrink_the_polygon(paper_model, paper_start):
    """The box's pushes to the right only, then 3 pushes labelled "to the left" at the same face
    (what noise makes of the last steps of a push): the polygon is as deep as without them."""
    m, y = copy_model(paper_model), paper_start.y
    b = m.boundary_between(0, 1)
    right = np.flatnonzero(b.contact_dv[:, 0] > 0)
    b.contact_x, b.contact_du, b.contact_dv = b.contact_x[right], b.contact_du[right], b.contact_dv[right]
    clean = _depth(m, b, y)
    assert clean > 0.15, clean  # the box grown by the hand
    odd = np.arange(3)  # three of the face's contacts, labelled the other way
    b.contact_x = np.vstack([b.contact_x, b.contact_x[odd]])
    b.contact_du = np.vstack([b.contact_du, -b.contact_du[odd]])
    b.contact_dv = np.vstack([b.contact_dv, -b.contact_dv[odd]])
    got = _depth(m, b, y)
    assert got > 0.8 * clean, (got, clean)


def test_a_pusher_past_the_end_of_its_rail_is_refused(paper_model, paper_start):
    """The disc 0.3 up its rail needs the box about 0.3 up too: with the box's rail ending 0.1
    above where it is, the target is refused before any motion, naming the box's rail (object1)."""
    y = paper_start.y
    target = {DISC: float(y[DISC]) + 0.3}
    plan(paper_model, observation=y, joints=paper_start.theta, target=target)  # plannable as the scene is
    m = copy_model(paper_model)
    sc = m.scene
    box = sc.objects[0]
    short = box.model_copy(update={"rail": box.rail.model_copy(update={"limits": [0.0, float(y[BOX]) + 0.1]})})
    m.scene = sc.model_copy(update={"objects": [short, *sc.objects[1:]]})
    with pytest.raises(UnreachableTargetError, match=r"needs group 1 at .*beyond the end of object1's rail"):
        plan(m, observation=y, joints=paper_start.theta, target=target)


def test_a_push_past_the_data_the_hand_cannot_follow_is_refused_inside_an_r_ball(paper_model, paper_start):
    """The disc pushed with the box 0.12 past the farthest it was seen, with R_r = 0.2 so that an
    R-ball holds the target: past every observation the hand must still follow the push, and
    there it cannot (the disc is out of the hand's reach beyond about 1.98), so it is refused."""
    m, y = copy_model(paper_model), paper_start.y
    m.reach.radius[2] = 0.2
    pts = np.concatenate([p for _, p in m.reach.cells_of(m.chain_modes(m.chain(2)))])[:, 0]
    far = float(pts.max()) + 0.12
    assert far - float(pts.max()) < m.reach.radius[2]  # inside the R-ball of the farthest push
    near = float(pts.max()) - 0.05
    plan(m, observation=y, joints=paper_start.theta, target={DISC: near})  # within the data: planned
    with pytest.raises(UnreachableTargetError, match="needs the hand .* beyond what the learned kinematics"):
        plan(m, observation=y, joints=paper_start.theta, target={DISC: far})


def test_the_hand_reaches_over_the_stated_joint_limits_not_only_the_observed_range(paper_model):
    """The kinematic map with its observed range cut to the middle half of the first joint's: a
    point only the rest of the range reaches is reachable, as the arm's limits say."""
    m = copy_model(paper_model)
    lim = np.asarray(m.scene.arm.joint_limits, float)
    lo, hi = lim[:, 0].copy(), lim[:, 1].copy()
    span = hi[0] - lo[0]
    m.kin.theta_min_ = np.array([lo[0] + 0.25 * span, *lo[1:]])
    m.kin.theta_max_ = np.array([hi[0] - 0.25 * span, *hi[1:]])
    m._hand_reach = None  # the reach the load built was over the uncut range
    corner = m.kin.predict(np.array([[lo[0] + 0.05 * span, 0.5 * (lo[1] + hi[1])]]))[0]
    assert hand_reach(m).residual(corner) <= HAND_TOL
