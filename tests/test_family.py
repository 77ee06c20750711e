"""The random scene family (issue 12): every scene well formed, checked independently of how it was made.

The checks use the true kinematics (forward / damped-least-squares IK started from the nearest of
many sampled hands) and the DART world, not the workspace raster or the oracle the family uses.
"""
import functools
import json
import math
import subprocess
import sys

import numpy as np
import pytest

import planshift
from planshift.errors import InvalidInputError
from planshift.world.babble import babble
from planshift.world.family import MIN_TRAVEL, NOISE_LEVELS, POSTURE_CLEARANCE, initial_corners, random_scene
from planshift.world.oracle import forward
from planshift.world.scene import Box, parse_scene
from planshift.world.simulator import World
from truth import TrueReach

FAST_SEEDS = list(range(9))   # every (joints, objects) pair once
MANY_SEEDS = list(range(40))  # every scene bench/generalisation.py runs by default


def _ends(o):
    return (o.initial, o.initial) if isinstance(o.initial, float) else tuple(o.initial)


def _surface_distance(scene, k, hand, q):
    """Hand centre to object k's surface at q (negative inside), for a rail along +x through the origin."""
    o = scene.objects[k]
    dx, dy = hand[0] - q, hand[1]
    if isinstance(o.shape, Box):
        ex, ey = abs(dx) - o.shape.width / 2, abs(dy) - o.shape.height / 2
        return math.hypot(max(ex, 0), max(ey, 0)) + min(max(ex, ey), 0)
    return math.hypot(dx, dy) - o.shape.radius


def _contacts(scene, k, q, lower_face_only=False, n=25):
    """Hand-centre points that push object k at q along the rail: from its lower side only (within
    60° of the rail, the pushes the family promises), or from either side (any push, up to 89°)."""
    o, r = scene.objects[k], scene.arm.hand_radius
    angle = math.radians(60 if lower_face_only else 89)
    sides = (-1,) if lower_face_only else (-1, 1)
    pts = []
    for sx in sides:
        if isinstance(o.shape, Box):
            e, h = o.shape.width / 2, o.shape.height / 2
            pts += [(q + sx * (e + r), y) for y in np.linspace(-h, h, n)]
            pts += [(q + sx * (e + r * math.cos(a)), sy * (h + r * math.sin(a)))
                    for a in np.linspace(0, angle, n) for sy in (-1, 1)]
        else:
            rr = o.shape.radius + r
            pts += [(q + sx * rr * math.cos(a), rr * math.sin(a)) for a in np.linspace(-angle, angle, 2 * n)]
    return np.array(pts)


@functools.lru_cache(maxsize=None)
def _check_seed(seed):
    return _check_scene(_scene(seed))


@functools.lru_cache(maxsize=None)
def _scene(seed):
    """random_scene(seed), drawn once per seed here (each draw builds the oracle's workspace: seconds)."""
    return random_scene(seed)


def _check_scene(scene):
    """Every promise of planshift.world.family, by independent means; returns whether it is a tool scene."""
    assert parse_scene(json.loads(json.dumps(scene.model_dump()))) == scene
    assert 2 <= scene.arm.n_joints <= 4 and 1 <= len(scene.objects) <= 3
    assert scene.observation.noise_sigma in NOISE_LEVELS
    assert sorted(scene.observation.permutation) == list(range(scene.n_observations))
    rails = {(tuple(o.rail.origin), tuple(o.rail.direction)) for o in scene.objects}
    assert len(rails) == 1, "one rail line"
    # ordered and apart over the whole initial ranges
    for a, b in zip(scene.objects, scene.objects[1:]):
        assert _ends(a)[1] + a.half_extent_along_rail < _ends(b)[0] - b.half_extent_along_rail
    # postures: clear of every object at every initial position, and so in DART
    world = World(scene)
    for posture in scene.arm.initial_postures:
        hand = forward(scene, np.array(posture))
        for k, o in enumerate(scene.objects):
            for q in np.linspace(*_ends(o), 7):
                assert _surface_distance(scene, k, hand, q) - scene.arm.hand_radius >= POSTURE_CLEARANCE - 1e-3
        for corner in initial_corners(scene):
            obs = world.reset(options={"posture": posture, "objects": corner})
            obs = world.step(np.zeros(scene.arm.n_joints))
            assert np.allclose(obs.y_true[2:], corner, atol=1e-6), "an initial posture starts in contact"
            assert np.allclose(obs.y_true[:2], hand, atol=1e-3)
    # babbling starts from a posture on the first object's lower side (so it pushes it up the rail)
    lo0 = _ends(scene.objects[0])[0]
    assert any(forward(scene, np.array(p))[0] < lo0 for p in scene.arm.initial_postures)
    reach = TrueReach(scene)
    # the hand touches the first object's lower face wherever it starts, and MIN_TRAVEL further on
    for corner in initial_corners(scene):
        for q in (corner[0], corner[0] + MIN_TRAVEL - 0.01):
            pts = [p for p in _contacts(scene, 0, q, lower_face_only=True)
                   if all(_surface_distance(scene, i, p, corner[i]) >= scene.arm.hand_radius - 1e-9
                          for i in range(1, len(scene.objects)))]
            assert reach.residual(pts) < 1e-6, f"the hand cannot push object1 at {q}"
    # the last object: out of the hand's reach (a tool scene) or touchable where it starts
    if len(scene.objects) < 2:
        return False
    k = len(scene.objects) - 1
    res = [reach.residual(_contacts(scene, k, c[k])) for c in initial_corners(scene)]
    if all(r > 1e-3 for r in res):
        return True
    assert all(r < 1e-6 for r in res), f"the last object is touchable from some starts only: {res}"
    return False


@pytest.mark.parametrize("seed", FAST_SEEDS)
def test_family_scenes_are_well_formed(seed):
    _check_seed(seed)


@pytest.mark.slow
def test_many_family_scenes_are_well_formed_and_some_need_a_tool():
    tools, kinds = [], set()
    for seed in MANY_SEEDS:
        s = _scene(seed)
        tools.append(_check_seed(seed))
        kinds.add((s.arm.n_joints, len(s.objects), tuple(o.shape.kind for o in s.objects)))
    multi = [t for t, seed in zip(tools, MANY_SEEDS) if len(_scene(seed).objects) >= 2]
    assert 0.25 * len(multi) <= sum(multi) <= 0.75 * len(multi), "tool and non-tool scenes both occur"
    assert len(kinds) >= 20


def test_the_tool_property_occurs_and_does_not_always_occur():
    from planshift.world.family import is_tool_scene

    flags = {seed: is_tool_scene(_scene(seed)) for seed in range(3, 9)}  # 2 or 3 objects each
    assert any(flags.values()) and not all(flags.values())
    for seed, tool in flags.items():
        assert _check_seed(seed) == tool


def test_the_family_is_deterministic_and_varied():
    assert random_scene(7) == random_scene(7)
    scenes = [_scene(s) for s in range(6)]
    assert len({json.dumps(s.model_dump()) for s in scenes}) == 6
    assert {s.arm.n_joints for s in scenes} == {2, 3, 4}
    assert {len(s.objects) for s in scenes} == {1, 2}
    assert planshift.random_scene is random_scene


@pytest.mark.parametrize("bad", [-1, 1.5, True, "3"])
def test_bad_seeds_are_refused(bad):
    with pytest.raises(InvalidInputError):
        random_scene(bad)


def test_cli_scene_random_prints_the_scene():
    out = subprocess.run([sys.executable, "-m", "planshift", "scene", "random", "--seed", "4"],
                         capture_output=True, text=True, check=True)
    assert parse_scene(json.loads(out.stdout)) == _scene(4)
    bad = subprocess.run([sys.executable, "-m", "planshift", "scene", "random", "--seed", "-2"],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and bad.stdout == "" and len(bad.stderr.strip().splitlines()) == 1
    assert "Traceback" not in bad.stderr


@pytest.mark.slow
def test_babbling_a_family_scene_pushes_the_first_object_about_as_often_as_on_the_paper_scene():
    def moved(scene, index):
        log = babble(scene, 3000, seed=0)
        return int(log.moved[:, index].sum())

    paper = moved("paper", 2)
    assert paper > 30
    for seed in FAST_SEEDS:
        s = _scene(seed)
        count = moved(s, s.observation_labels().index("object1.q"))
        assert count >= paper / 3, f"scene {seed}: object1 moved in {count} steps, the paper's box in {paper}"


def test_the_checks_reject_a_scene_whose_first_object_is_out_of_reach():
    """The independent checks above do fail on a scene that breaks a promise."""
    data = random_scene(0).model_dump()
    obj = data["objects"][0]
    shift = sum(data["arm"]["links"])  # past anything the arm reaches
    obj["initial"] = [v + shift for v in obj["initial"]] if isinstance(obj["initial"], list) else obj["initial"] + shift
    obj["rail"]["limits"] = [v + shift for v in obj["rail"]["limits"]]
    with pytest.raises(AssertionError, match="cannot push object1"):
        _check_scene(parse_scene(data))
