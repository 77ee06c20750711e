"""The ground-truth feasibility oracle on hand-checked cases (issue 12), and against DART."""
import json
import math

import numpy as np
import pytest

from planshift.world.feasibility import GENEROUS_ANGLE, Q_STEP, Feasibility
from planshift.world.oracle import forward, inverse
from planshift.world.scene import PAPER_SCENE, parse_scene
from planshift.world.simulator import World
from planshift.world.workspace import Workspace
from truth import TrueReach

# The paper scene by hand: base (0, 0.5), links 0.8 + 0.65, elbow at most −0.1, so the hand
# centre reaches at most RHO from the base.  The box (0.4 x 0.3) is pushed up the rail from its
# lower face (hand centre x = q − 0.25, |y| ≤ 0.15) or its rounded upper corner (hand centre
# (q − 0.2 − 0.05 cos ψ, 0.15 + 0.05 sin ψ), the push within 60° of the rail).  The corner
# is nearer the base, so it reaches farthest: q_max = max_ψ 0.2 + 0.05 cos ψ + sqrt(RHO² −
# (0.35 − 0.05 sin ψ)²).  The disc (r 0.1) rides in front: q2 = q1 + 0.3.
RHO = math.sqrt(0.8**2 + 0.65**2 + 2 * 0.8 * 0.65 * math.cos(0.1))


def _face_max(half_width, half_height, rho=RHO, drop=0.5, r=0.05):
    psi = np.linspace(0, math.radians(60), 20001)
    return float(np.max(half_width + r * np.cos(psi) + np.sqrt(rho**2 - (drop - half_height - r * np.sin(psi))**2)))


BOX_MAX = _face_max(0.2, 0.15)


@pytest.fixture(scope="module")
def oracle(paper):
    return Feasibility(paper)


@pytest.mark.parametrize("box", [0.6, 0.75, 0.9])
def test_disc_at_1_6_cannot_be_touched_by_the_hand(oracle, box):
    assert not oracle.can_touch(1, [box, 1.6], angle=GENEROUS_ANGLE)
    assert oracle.can_touch(0, [box, 1.6])


@pytest.mark.parametrize("box", [0.6, 0.9])
def test_disc_reaches_1_9_through_the_box_and_no_further_than_the_hand_follows(oracle, box):
    iv = oracle.interval(1, [box, 1.6])
    assert iv.pusher_hi == 0  # the box is the tool
    assert BOX_MAX + 0.3 - 2 * Q_STEP <= iv.hi <= BOX_MAX + 0.3 + 1e-6
    assert iv.lo == 1.6  # nothing reaches the disc's upper side: it never moves down
    assert oracle.object_target(1, 1.9, [box, 1.6]).feasible
    v = oracle.object_target(1, 1.3, [box, 1.6])
    assert v.kind == "push_chain" and "nothing can push object2 toward lower q" in v.reason
    box_iv = oracle.interval(0, [box, 1.6])
    assert BOX_MAX - 2 * Q_STEP <= box_iv.hi <= BOX_MAX + 1e-6
    assert "cannot follow object1" in box_iv.hi_why
    assert box_iv.lo == 0.0 and "rail limit" in box_iv.lo_why  # the hand pushes it down to the rail's end


def test_paper_tasks_are_feasible_and_the_unreachable_ones_are_not(oracle):
    y = [0.5, 0.3, 0.75, 1.6]  # hand, box, disc (true order)
    assert oracle.target({0: 1.3, 1: 0.6}, y).feasible          # Task 1
    assert oracle.target({2: 0.5}, y).feasible                  # Task 2
    assert oracle.target({3: 1.9}, y).feasible                  # Task 3
    v = oracle.target({3: 3.0}, y)
    assert v.kind == "rail_limit" and "[1, 2.6]" in v.reason
    v = oracle.target({0: 3.0, 1: 3.0}, y)
    assert v.kind == "arm_reach" and v.detail["distance"] > 2.0
    assert oracle.target({2: -1.0}, y).kind == "rail_limit"
    # within the box's rail, past where the hand can follow it
    assert oracle.target({2: BOX_MAX + 0.01}, y).kind == "push_chain"
    assert oracle.target({0: 0.75, 1: 0.0}, y).kind == "inside_object"
    assert oracle.target({0: 0.75, 1: -0.3}, y).feasible        # below the rail: around the box


def test_workspace_is_exact_for_two_joints(paper):
    ws = Workspace(paper)
    base = np.array(paper.arm.base)
    for angle in np.linspace(-1.0, 1.0, 9):
        u = np.array([math.cos(angle), math.sin(angle)])
        if ws.contains(base + (RHO - 1e-3) * u):
            assert not ws.contains(base + (RHO + 1e-3) * u)
    assert ws.contains(base + (RHO - 1e-3) * np.array([1.0, 0.0]))


def _arm(links, limits):
    data = json.loads(json.dumps(PAPER_SCENE))
    data["arm"].update(links=links, joint_limits=limits, initial_postures=[[(a + b) / 2 for a, b in limits]])
    return parse_scene(data)


@pytest.mark.parametrize("links, limits", [
    ([0.6, 0.5, 0.4], [[-1.2, 1.6], [-2.0, 0.5], [-2.5, 0.3]]),
    ([0.5, 0.4, 0.4, 0.3], [[-1.0, 1.4], [-2.0, 0.5], [-1.5, 0.8], [-2.2, 0.2]]),
])
def test_workspace_of_longer_arms_agrees_with_the_true_kinematics(links, limits):
    scene = _arm(links, limits)
    ws = Workspace(scene)
    rng = np.random.default_rng(0)
    lo, hi = np.array(limits).T
    hands = forward(scene, rng.uniform(lo, hi, size=(5000, len(links))))
    assert ws.contains(hands).mean() > 0.998  # a miss is a boundary cell
    # the ground truth of a point: the true IK started from the nearest of many sampled hands
    truth = TrueReach(scene, seed=1, samples=100_000)
    pts = ws.base + rng.uniform(-ws.reach, ws.reach, size=(150, 2))
    inside = ws.contains(pts)
    for p, c, res in zip(pts, inside, truth.residuals(pts)):
        if not c:
            assert res > 1e-6, f"{p} is reachable but the workspace says not"
        elif res > 1e-4:  # only a point on the boundary may be misjudged
            assert not ws.contains(p + 0.01 * rng.standard_normal((8, 2))).all(), f"{p}: inside but unreachable"
    assert inside.sum() > 20


def _chain(limits2=(0.5, 3.0)):
    """Box, box, disc on the paper's arm: the hand pushes box 1, which pushes box 2, which pushes the disc."""
    data = json.loads(json.dumps(PAPER_SCENE))
    rail = {"origin": [0.0, 0.0], "direction": [1.0, 0.0]}
    data["objects"] = [
        {"name": "a", "shape": {"kind": "box", "width": 0.2, "height": 0.2}, "rail": {**rail, "limits": [0.0, 3.0]}, "initial": 0.7},
        {"name": "b", "shape": {"kind": "box", "width": 0.3, "height": 0.4}, "rail": {**rail, "limits": list(limits2)}, "initial": 1.0},
        {"name": "c", "shape": {"kind": "disc", "radius": 0.1}, "rail": {**rail, "limits": [1.0, 3.0]}, "initial": 1.6},
    ]
    return parse_scene(data)


def test_push_chain_intervals_by_hand():
    scene = _chain()
    f = Feasibility(scene)
    q0 = [0.7, 1.0, 1.6]
    # box a (0.2 x 0.2) pushed from its lower face or its upper corner, as for the paper's box
    a_max = _face_max(0.1, 0.1)
    iv = f.interval(0, q0)
    assert a_max - 2 * Q_STEP <= iv.hi <= a_max + 1e-6
    # c rides on a + (0.1 + 0.15) + (0.15 + 0.1); box b can also be pushed directly, from the gap
    # between a and b, but the hand reaches less far that way
    iv_c = f.interval(2, q0)
    assert iv_c.pusher_hi == 0
    assert a_max + 0.5 - 2 * Q_STEP <= iv_c.hi <= a_max + 0.5 + 1e-6
    assert f.interval(1, q0).pusher_hi == 0
    # the 0.05 gap between a and the taller b is narrower than the hand: a cannot be pushed down
    # by the hand itself, only by pushing b down onto it
    assert not f.can_touch(0, q0, sign=-1) and f.can_touch(0, q0, sign=1)
    assert f.interval(0, q0).pusher_lo == 1 and f.interval(0, q0).lo < 0.7 - 0.1
    # b's rail ends at 1.4: the chain stops there and takes c to 1.4 + 0.15 + 0.1 at most
    f2 = Feasibility(_chain(limits2=(0.5, 1.4)))
    iv_c = f2.interval(2, q0)
    assert iv_c.hi == pytest.approx(1.65) and "b reaches its rail limit" in iv_c.hi_why
    v = f2.object_target(2, 1.7, q0)
    assert v.kind == "push_chain" and "b reaches its rail limit" in v.reason


def test_objects_that_wall_off_the_workspace(paper):
    data = json.loads(json.dumps(PAPER_SCENE))
    data["objects"][0]["shape"] = {"kind": "box", "width": 0.2, "height": 4.0}  # a wall across the workspace
    data["objects"][0]["initial"] = 0.8
    f = Feasibility(parse_scene(data))
    hand = forward(paper, np.array([1.6, -0.5]))
    assert hand[0] < 0.7
    v = f.hand_target([1.2, 0.4], hand, [0.8, 1.6])
    assert v.kind == "walled_off"
    assert f.hand_target([0.3, 0.4], hand, [0.8, 1.6]).feasible


def _push_in_dart(scene, world, obs, contact_y, goal_x, obj=0, side=-1):
    """The true IK drives the hand along y = contact_y toward +x from the object's face (ground truth)."""
    o = scene.objects[obj]
    x = obs.y_true[2 + obj] + side * (o.half_extent_along_rail + scene.arm.hand_radius + 0.01)
    theta = obs.theta
    for target in [np.array([x, contact_y + 0.3]), np.array([x, contact_y])]:  # approach from above
        for _ in range(60):
            th, _ = inverse(scene, target, theta)
            obs = world.step(th - obs.theta)
            theta = obs.theta
    while x < goal_x:
        x = min(x + 0.01, goal_x)
        th, _ = inverse(scene, [x, contact_y], obs.theta)
        obs = world.step(th - obs.theta)
    for _ in range(5):
        th, _ = inverse(scene, [goal_x, contact_y], obs.theta)
        obs = world.step(th - obs.theta)
    return obs


def test_the_oracles_far_ends_are_reached_in_dart(paper, oracle):
    """A scripted push with the true kinematics gets the box (and through it the disc) to within a
    step of the oracle's far end, so the oracle does not call the reachable unreachable."""
    world = World(paper)
    obs = world.reset(options={"posture": [-0.072, -2.421], "objects": [0.75, 1.6]})
    iv = oracle.interval(1, [0.75, 1.6])
    # the hand's centre x at the box's far end is BOX_MAX − 0.25, on y = 0.15 (the face's top)
    obs = _push_in_dart(paper, world, obs, 0.14, BOX_MAX - 0.25 - 0.003)
    assert obs.y_true[2] > BOX_MAX - 0.01
    assert obs.y_true[3] > iv.hi - 0.01
