"""The reach along a chain from the observed contacts, not only the mapping's follow slope (issue 12).

* a push that the planned follow slope puts past the hand's reach — a slope a few per cent off, as
  noisy learns give (paper T3 at noise 0.002, seeds 4 and 9: refused, "needs the hand 0.034 / 0.024
  beyond ...") — is planned when the contacts themselves say the hand can follow, and a target the
  hand truly cannot follow (the disc at 2.05: the box at ~1.75, the hand past the arm's 1.45) stays
  refused (:func:`planshift.planning.chain_limits._follow_contacts`);
* steps labelled as a push in which the pushed group moved below the learner's motion floor (2e-5:
  settling, without noise, the hand far away) do not place the via point (family scene 35, where
  they put the via point for pushing the box down on its lower face).

On copies of the shared paper model, changed where the case needs it.
"""
from __future__ import annotations

import numpy as np
import pytest

from conftest import copy_model
from planshift.errors import UnreachableTargetError
from planshift.learning.reach_chain import HAND_TOL
from planshift.planning.planner import plan

pytestmark = pytest.mark.slow

BOX, DISC = 2, 3  # the paper scene's box and disc positions in y (no permutation)


def test_a_push_the_follow_slope_overstates_is_planned_from_the_contacts(paper_model, paper_start):
    """The hand→box follow slope 10 % too steep and R_r of the disc 0 (every disc target is past the
    data): the planned push ends outside the reach, yet the disc to 1.9 (paper T3) is planned, as
    the contacts carried along the line they trace reach; the disc to 2.05 is still refused."""
    m, y = copy_model(paper_model), paper_start.y
    gm = m.map_between(0, 1)
    gm.follow_ = 1.1 * gm.follow_
    m.reach.radius[DISC - 1] = 0.0
    p = plan(m, observation=y, joints=paper_start.theta, target={DISC: 1.9})
    assert p.reach_extrapolated
    # the planned push alone would have refused it
    assert p.via_points[0]["end_outside_reach"] > HAND_TOL, p.via_points[0]["end_outside_reach"]
    with pytest.raises(UnreachableTargetError, match="needs the hand .* beyond what the learned kinematics"):
        plan(m, observation=y, joints=paper_start.theta, target={DISC: 2.05})


def test_steps_that_moved_the_object_below_the_motion_floor_do_not_place_the_via_point(paper_model, paper_start):
    """Twice as many lower-face contacts as real downward pushes, labelled as pushing the box down by
    2e-5: the via point to push the box down stays on its upper face (x above the box's centre)."""
    m, y = copy_model(paper_model), paper_start.y
    clean = plan(m, observation=y, joints=paper_start.theta, target={BOX: 0.5}).via_points[0]["point"]
    assert clean[0] > y[BOX]
    b = m.boundary_between(0, 1)
    up, down = np.flatnonzero(b.contact_dv[:, 0] > 0), np.flatnonzero(b.contact_dv[:, 0] < 0)
    odd = np.resize(up, 2 * len(down))
    b.contact_x = np.vstack([b.contact_x, b.contact_x[odd]])
    b.contact_du = np.vstack([b.contact_du, b.contact_du[np.resize(down, len(odd))]])
    b.contact_dv = np.vstack([b.contact_dv, np.full((len(odd), 1), -2e-5)])
    got = plan(m, observation=y, joints=paper_start.theta, target={BOX: 0.5}).via_points[0]["point"]
    assert got[0] > y[BOX], (got, clean)
    assert np.linalg.norm(np.subtract(got, clean)) < 0.02, (got, clean)
