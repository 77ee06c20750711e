"""Every way the controller and the planner stop, forced on purpose, each with its reason (issue 16).

Controller (Alg. II step 4 and our re-planning, ``planshift.planning.controller``):
* a push the world blocks gives up when backing off and re-planning stops helping (or at an
  explicit re-plan bound);
* an object moved away from the hand mid-push makes it re-plan, and it still succeeds;
* an object moved past its target mid-push makes the re-plan refuse (nothing can pull it back).

Planner refusals (``planshift.planning.planner``): a mode sequence never observed, no push in the
needed direction, no boundary learned; targets just past the edge of a reachable region plan
through the chain (issue 12), far past it are refused.

All on the shared paper model (``paper_model`` in conftest: learn seed 0, whose transitions are hand,
hand+box and hand+box+disc).  A model is changed only as a copy.
"""
from __future__ import annotations

import json

import pytest

from planshift.errors import UnreachableTargetError
from planshift.learning.model import Model
from planshift.planning.controller import Controller, rollout
from planshift.planning.planner import plan
from planshift.world.scene import PAPER_SCENE, parse_scene
from planshift.world.simulator import World

pytestmark = pytest.mark.slow

BOX, DISC = 2, 3          # observation indices of the paper scene (no permutation)
TASK2 = {BOX: 0.5}


def copy_of(model) -> Model:
    return Model.from_bytes(model.to_bytes())


def drive(model, world, obs, p, *, disturb=None, **kw):
    """The closed loop of ``rollout``; ``disturb(step, obs, result)`` may move the world's objects."""
    ctl = Controller(model, p, **kw)
    n = 0
    while True:
        r = ctl.step(obs.y, obs.theta)
        if r["done"]:
            return ctl, r, obs
        obs = world.step(r["dtheta"])
        n += 1
        if disturb is not None:
            obs = disturb(n, obs, r)


def move_objects(world, obs, **shift):
    """Someone else moves objects: the arm stays, object k (1-based) goes by ``shift[f"q{k}"]``."""
    q = obs.y_true[2:].copy()
    for k, d in shift.items():
        q[int(k[1:]) - 1] += d
    return world.reset(options={"posture": obs.theta, "objects": q})


@pytest.fixture(scope="module")
def start():
    return World("paper").reset(seed=0)


# ------------------------------------------------------------------------------------ controller
def test_a_blocked_push_gives_up_when_recoveries_stop_helping(paper_model):
    """The box's rail ends 0.01 left of where it starts: Task 2 pushes it left and cannot.  There is
    no fixed number of re-plans (issue 12): it backs off and tries again until that stops helping."""
    data = json.loads(json.dumps(PAPER_SCENE))
    data["objects"][0]["rail"]["limits"] = [0.74, 1.8]
    data["objects"][0]["initial"] = 0.75
    blocked = parse_scene(data)
    r = rollout(paper_model, target=TASK2, seed=0, scene=blocked)
    assert not r["success"]
    assert r["reason"].startswith("gave up: the target came no closer over the last"), r["reason"]
    assert r["replans"] >= 1  # it did try again
    assert r["steps"] < 600  # futility stopped it, not the step bound
    assert r["plan"]["mode_sequence"] == [[0], [0, 1]]
    assert min(row[BOX] for row in r["trajectory"]) >= 0.74 - 1e-6


def test_an_object_moved_away_mid_push_makes_it_replan_and_still_succeed(paper_model):
    """Three steps into the push of Task 2 the box is moved 0.08 further left, away from the hand."""
    world = World("paper")
    obs = world.reset(seed=0)
    p = plan(paper_model, observation=obs.y, joints=obs.theta, target=TASK2)
    pushes = []

    def disturb(n, obs, r):
        if r["mode"] == [0, 1]:
            pushes.append(n)
            if len(pushes) == 3:
                return move_objects(world, obs, q1=-0.08)
        return obs

    ctl, r, obs = drive(paper_model, world, obs, p, disturb=disturb)
    assert len(pushes) >= 3, "the push never started"
    assert ctl.replans >= 1  # the hand pushed air: the planned mode was lost
    assert r["replans"] == ctl.replans
    assert r["success"] and abs(obs.y_true[BOX] - 0.5) <= 0.01
    assert ctl.modes_seen[:3] == [[0], [0, 1], [0]]  # pushing, the box gone, ...
    assert ctl.modes_seen[-1] == [0, 1]  # ... and pushing again after the re-plan


def test_an_object_moved_past_its_target_makes_the_replan_refuse(paper_model):
    """Disc to 1.7: once it moves, it is moved on by 0.15, past 1.7.  Only pushes to the right
    were ever seen (the box is left of the disc), so nothing can bring it back."""
    world = World("paper")
    obs = world.reset(seed=0)
    p = plan(paper_model, observation=obs.y, joints=obs.theta, target={DISC: 1.7})
    assert p.mode_sequence == [[0], [0, 1], [0, 1, 2]]
    moved = []

    def disturb(n, obs, r):
        if r["mode"] == [0, 1, 2] and not moved:
            moved.append(n)
            return move_objects(world, obs, q2=0.15)
        return obs

    ctl, r, obs = drive(paper_model, world, obs, p, disturb=disturb)
    assert moved, "the disc never moved"
    assert not r["success"]
    assert r["reason"].startswith("re-plan refused: target y[3] = 1.700 lies behind where pushing can take group 2"), r["reason"]
    assert r["replans"] == ctl.replans == 1  # the one that was refused
    assert obs.y_true[DISC] > 1.7 + 0.05  # left past the target: nothing was tried that cannot work


def test_replans_are_bounded_by_max_replans(paper_model):
    """The bound is the controller's parameter: with max_replans=2 the blocked push stops after 2."""
    data = json.loads(json.dumps(PAPER_SCENE))
    data["objects"][0]["rail"]["limits"] = [0.74, 1.8]
    data["objects"][0]["initial"] = 0.75
    world = World(parse_scene(data))
    obs = world.reset(seed=0)
    p = plan(paper_model, observation=obs.y, joints=obs.theta, target=TASK2)
    ctl, r, _ = drive(paper_model, world, obs, p, max_replans=2)
    assert not r["success"] and r["reason"].startswith("gave up after 2 re-plans ("), r["reason"]
    assert r["replans"] == ctl.replans == 2  # the third was not attempted


# ------------------------------------------------------------------------------------ planner
def test_a_mode_sequence_never_observed_is_refused(paper_model, start):
    """τ need not be in T as a whole when each of its transitions was seen (issue 12: a mode seen
    a few times still counts when consistent with the chain); without the box–disc contacts it is
    refused as unexplored."""
    m = copy_of(paper_model)
    tau = tuple(m.tip_mode(g) for g in m.chain(2))  # hand -> hand+box -> hand+box+disc
    assert tau in m.reach.transitions
    m.reach.transitions.discard(tau)
    plan(m, observation=start.y, joints=start.theta, target={DISC: 1.9})  # its transitions were observed
    b = m.boundaries[(1, 2)]
    b.contact_x = b.contact_x[:0]
    with pytest.raises(UnreachableTargetError, match="the mode sequence to move group 2 was never observed") as err:
        plan(m, observation=start.y, joints=start.theta, target={DISC: 1.9})
    assert err.value.kind == "unexplored"
    plan(m, observation=start.y, joints=start.theta, target=TASK2)  # the box's sequence is still known


def test_a_missing_boundary_is_refused(paper_model, start):
    m = copy_of(paper_model)
    assert m.boundaries.pop((1, 2)) is not None  # box | disc
    with pytest.raises(UnreachableTargetError, match="no boundary was learned between groups 1 and 2"):
        plan(m, observation=start.y, joints=start.theta, target={DISC: 1.9})
    plan(m, observation=start.y, joints=start.theta, target=TASK2)


def test_no_push_in_the_needed_direction_is_refused(paper_model, start):
    """The disc was only ever pushed right (the box is left of it): a target left of its start,
    inside the reachable region, needs a push nobody has seen."""
    m = paper_model
    tau = tuple(m.tip_mode(g) for g in m.chain(2))
    lowest = min(float(pts.min()) for _, pts in m.reach.cells_of(tau))
    target = lowest - 0.5 * m.reach.radius[2]
    assert target < start.y[DISC]
    with pytest.raises(UnreachableTargetError, match="behind where pushing can take"):
        plan(m, observation=start.y, joints=start.theta, target={DISC: target})


def test_the_box_pushed_only_one_way_refuses_the_other(paper_model, start):
    """A model that has seen the box pushed only to the right refuses Task 2 (box left, to 0.5)."""
    m = copy_of(paper_model)
    b = m.boundaries[(0, 1)]
    right = b.contact_dv[:, 0] > 0
    assert 0 < right.sum() < len(right)
    b.contact_x, b.contact_du, b.contact_dv = b.contact_x[right], b.contact_du[right], b.contact_dv[right]
    with pytest.raises(UnreachableTargetError, match="behind where pushing can take"):
        plan(m, observation=start.y, joints=start.theta, target=TASK2)
    plan(m, observation=start.y, joints=start.theta, target={BOX: 1.0})  # to the right: still planned


@pytest.mark.parametrize("group, index", [(1, BOX), (2, DISC)])
def test_targets_just_past_the_reachable_region_are_planned_through_the_chain(paper_model, start, group, index):
    """R_τ(g) of III.30 is the observed positions inflated by R_r: 1 mm inside its edge plans from
    the data; 1 mm outside plans too, extrapolated through the chain — the hand can follow the push
    on (issue 12, DESIGN 12) — and far past where the hand can follow is refused as infeasible."""
    m = paper_model
    tau = tuple(m.tip_mode(g) for g in m.chain(group))
    edge = max(float(pts.max()) for _, pts in m.reach.cells_of(tau)) + m.reach.radius[group]
    inside = plan(m, observation=start.y, joints=start.theta, target={index: edge - 1e-3})
    assert inside.mode_sequence == [m.mode_groups(t) for t in tau] and not inside.reach_extrapolated
    outside = plan(m, observation=start.y, joints=start.theta, target={index: edge + 1e-3})
    assert outside.reach_extrapolated and outside.mode_sequence == inside.mode_sequence
    # far past it, but inside its rail (the rail's end is a refusal of its own): the hand cannot follow
    # — or, for the disc, the box pushing it would have to go past the end of its own rail first
    far = min(edge + 1.0, m.scene.objects[group - 1].rail.limits[1] - 0.01)
    with pytest.raises(UnreachableTargetError,
                       match="beyond what the learned kinematics reaches|beyond the end of object1's rail") as err:
        plan(m, observation=start.y, joints=start.theta, target={index: far})
    assert err.value.kind == "infeasible"
