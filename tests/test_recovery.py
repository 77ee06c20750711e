"""How the closed loop gets to a contact it failed to reach (issue 12, the recovering controller).

* the staging point of a via point already outside the object's polygon is the via point moved
  out by the staging distance, not past every side the normal faces
  (:func:`planshift.planning.approach.staging_point`);
* a face is made of at least ``MIN_FACE`` straight contacts: one spurious straight push label does
  not place the via point alone (:func:`planshift.planning.planner.via_point`);
* a route whose staging point lies in another object's polygon still goes around the box, and
  a staging point in a gap between two objects comes in closer rather than lie in the other;
* a hand held in a corner of the observed joint range goes around in joint space
  (:class:`planshift.planning.controller.Controller`), on family scene 16 where it gave up;
* a via point whose SVM boundary lies out of the hand's reach, where the contacts do not, stays on
  the contacts (family scene 33, where it gave up).

The first three use the shared paper model (a copy where it is changed); the rest learn family scene
16 (or 33) once, where these targets gave up before (the gap cases need the staging and route rules).
"""
from __future__ import annotations

import numpy as np
import pytest

from conftest import copy_model, drive_to
from planshift.planning.approach import _halfplanes, object_polygon, staging_point
from planshift.planning.planner import MIN_FACE, via_point
from planshift.world.simulator import World

pytestmark = pytest.mark.slow

BOX = 2  # the paper scene's box position in y (no permutation)


def test_a_via_point_outside_the_polygon_stages_just_outside_it(paper_model, paper_start):
    """A point beside the box's upper-left corner, normal up-left (both the left and the top side
    face it): the point is outside already, so the staging point is STAGING out along the normal."""
    m, y = paper_model, paper_start.y
    b = m.boundary_between(0, 1)
    poly = object_polygon(m, b, y)
    n, c = _halfplanes(poly)
    top = float(np.max(poly[:, 1]))
    point = np.array([float(np.min(poly[:, 0])) - 0.01, top - 0.05])  # left of the box, below its top
    assert not np.all(n @ point <= c), "the probe must lie outside the polygon"
    normal = np.array([-1.0, 1.0]) / np.sqrt(2.0)
    assert np.count_nonzero(n @ normal > 0.3) >= 2, poly  # two sides face the normal
    got = staging_point(m, b, y, point, normal, 0.05)
    out = float((got - point) @ normal)
    assert np.allclose(got - point, out * normal)
    assert 0.004 <= out <= 0.05 + 1e-9, out  # the staging distance (or less, near the reach's edge)


def test_one_straight_contact_does_not_make_a_face(paper_model, paper_start):
    """The box's pushes to the right with every pusher step turned 60° off the push (none straight),
    and one straight contact 0.2 to the left of the face (a spurious label): the via point is on the
    face the many contacts show, not on the one."""
    m = copy_model(paper_model)
    y = paper_start.y
    b = m.boundary_between(0, 1)
    gmap = m.map_between(0, 1)
    right = np.flatnonzero(b.contact_dv[:, 0] > 0)
    assert len(right) >= 2 * MIN_FACE
    x, du, dv = b.contact_x[right].copy(), b.contact_du[right].copy(), b.contact_dv[right].copy()
    n_out = b.push_normal(gmap, np.ones(1))
    turn = np.array([[0.5, -np.sqrt(0.75)], [np.sqrt(0.75), 0.5]])  # 60°: |cos| = 0.5 < 0.9
    du = np.linalg.norm(du, axis=1, keepdims=True) * (turn @ -n_out)[None, :]
    odd = x[0].copy()
    odd[:2] = odd[:2] + 0.2 * n_out  # 0.2 outside the face, pushed straight
    b.contact_x = np.vstack([x, odd])
    b.contact_du = np.vstack([du, -0.02 * n_out])
    b.contact_dv = np.vstack([dv, dv[:1]])
    point, info = via_point(m, b, y, "c0:0", y[b.pusher_cols], np.ones(1))
    moved = b.contacts_now(y[b.pushed_cols], gmap)
    assert info["contacts"] == len(right) + 1  # every push to the right: no face of straight ones
    face = float(np.median(moved[:-1] @ n_out))
    assert abs(float(point @ n_out) - face) < 0.1, (point, face)  # the odd one is 0.2 out


def test_a_route_to_a_staging_point_inside_another_polygon_still_goes_around_the_box(paper_model, paper_start):
    """A staging point right of the box that lies in another object's polygon (a gap narrower than
    the polygons say): no leg into it is clear of that polygon, and the route used to go straight
    on — through the box.  That polygon no longer binds; the path goes around the box."""
    from planshift.planning.approach import route, segment_hits

    m, y = paper_model, paper_start.y
    box = object_polygon(m, m.boundary_between(0, 1), y)
    lo, hi = box.min(axis=0), box.max(axis=0)
    hand = np.array([lo[0] - 0.1, 0.5 * (lo[1] + hi[1])])  # left of the box, at its height
    staging = np.array([hi[0] + 0.03, 0.5 * (lo[1] + hi[1])])  # right of it
    other = staging + 0.05 * np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]])  # CCW square around it
    path = [hand, *route(m, hand, staging, [box, other])]
    assert len(path) > 2, "went straight on"
    assert not any(segment_hits(a, b, box) for a, b in zip(path[:-1], path[1:]))


@pytest.fixture(scope="module")
def scene16():
    """Family scene 16 (3 joints, a box and two discs, noise 0.001) learned with seed 16."""
    import planshift

    scene = planshift.random_scene(16)
    return scene, planshift.learn(scene, seed=16)


def test_a_hand_held_by_its_joint_range_goes_around_in_joint_space(scene16):
    """Pushing object1 to the far third of its interval from episode 16007, the hand stalled above the
    box with two joints at the ends of their observed range ('no progress' until it gave up, issue 12).
    Going around in joint space it reaches the target."""
    ctl, r, err = drive_to(*scene16, 16007, 2, 1.5141)
    assert ctl.detours >= 1, "the hand never went around in joint space"
    assert r["success"] and err <= 0.01, r.get("reason")


@pytest.mark.parametrize("episode, true_index, q", [(16005, 2, 1.0637), (16015, 4, 1.7532)])
def test_targets_behind_a_gap_between_two_objects_are_reached(scene16, episode, true_index, q):
    """Object1 back to 1.064 (its right face is 0.12 from object2's left: the staging point lay in
    object2's polygon, and the route went straight through the box), and object3 through the direct
    push of object2 (its staging point lay in object1's polygon): both gave up on unplanned
    transitions (issue 12)."""
    ctl, r, err = drive_to(*scene16, episode, true_index, q)
    assert r["success"] and err <= 0.01, r.get("reason")


@pytest.fixture(scope="module")
def scene33():
    """Family scene 33 (2 joints, two discs and a box, noise 0) learned with seed 33."""
    import planshift

    scene = planshift.random_scene(33)
    return scene, planshift.learn(scene, seed=33)


def test_a_via_point_whose_boundary_lies_out_of_reach_keeps_the_contact(scene33):
    """Episode 33005, object1 (a disc) pushed back 0.07: the SVM's F = 0 along the push normal lay 0.08
    past the contacts' face — out of the hand's reach and inside object2, 1 mm past the gap — and the
    hand bumped object2 on every approach until it gave up.  The via point stays on the contacts."""
    import planshift
    from planshift.learning.reach_chain import HAND_TOL, hand_reach

    scene, model = scene33
    obs = World(scene).reset(seed=33005)
    perm = list(scene.observation.permutation)
    p = planshift.plan(model, observation=obs.y, joints=obs.theta, target={perm.index(2): 1.0821})
    point = np.asarray(p.via_points[0]["point"])
    assert hand_reach(model).residual(point) <= HAND_TOL, point
    ctl, r, err = drive_to(scene, model, 33005, 2, 1.0821)
    assert r["success"] and err <= 0.01, r.get("reason")
