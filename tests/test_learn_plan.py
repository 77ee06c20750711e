"""The learning protocol, the model file, planning refusals and Task 1 on the real DART world (issues 5, 6).

Learning the default protocol takes ~10 s, so this module is marked slow; it uses the session's
shared paper model (``paper_model`` in conftest).
"""
import json
import subprocess
import sys

import numpy as np
import pytest

from conftest import read_header, with_header
from planshift.planning.controller import rollout
from planshift.errors import InvalidInputError, ModelFormatError, UnreachableTargetError
from planshift.learning.protocol import Budget, learn
from planshift.learning.model import Model
from planshift.planning.planner import plan
from planshift.world.scene import PAPER_SCENE, parse_scene
from planshift.world.simulator import World

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def model(paper_model):
    return paper_model


@pytest.fixture(scope="module")
def start(model):
    obs = World(model.scene).reset(seed=0)
    return obs


def test_learns_the_true_groups(model):
    s = model.summary()
    assert s["groups"][:2] == [[0, 1], [2]]
    assert s["groups"] in ([[0, 1], [2]], [[0, 1], [2], [3]])
    for key in ("modes", "transitions", "boundaries", "reach", "timings", "mode_keeping"):
        assert key in s
    assert s["timings"]["total_s"] > 0
    assert [0, 1] in s["transitions"]
    b = s["boundaries"][0]
    assert b["svm"]["n_support"] > 0 and b["curves"]["bins"] >= 2
    assert 0.0 <= s["mode_keeping"]["explore2"]["fraction"] <= 1.0


def test_model_round_trip_gives_identical_plans(tmp_path, model, start):
    path = tmp_path / "m.npz"
    model.save(path)
    again = Model.load(path)
    target = {0: 1.3, 1: 0.6}
    a = plan(model, observation=start.y, joints=start.theta, target=target).to_dict()
    b = plan(again, observation=start.y, joints=start.theta, target=target).to_dict()
    assert a == b
    assert again.summary()["groups"] == model.summary()["groups"]


def test_damaged_model_files_are_refused(tmp_path, model):
    data = bytearray(model.to_bytes())
    (tmp_path / "trunc.npz").write_bytes(bytes(data[: len(data) // 2]))
    with pytest.raises(ModelFormatError):
        Model.load(tmp_path / "trunc.npz")
    with pytest.raises(ModelFormatError):
        Model.load(tmp_path / "missing.npz")
    import io
    import zipfile

    # change one array inside a valid zip: the checksum must catch it
    src = zipfile.ZipFile(io.BytesIO(bytes(data)))
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as dst:
        for item in src.infolist():
            raw = src.read(item.filename)
            if item.filename.startswith("kin/") or item.filename.startswith("boundaries"):
                raw = raw[:-1] + bytes([raw[-1] ^ 1])
            dst.writestr(item, raw)
    with pytest.raises(ModelFormatError):
        Model.from_bytes(out.getvalue())


def test_wrong_version_is_refused(model):
    from planshift.learning import modelio

    data = model.to_bytes()
    header = read_header(data)
    header["version"] = modelio.VERSION + 1
    with pytest.raises(ModelFormatError, match="version"):
        Model.from_bytes(with_header(data, header))


def test_a_setting_edited_in_the_header_is_refused(model):
    """A model whose __meta__ says another β (settings.hand_step) is not the model that was learned."""
    data = model.to_bytes()
    header = read_header(data)
    assert header["tree"]["settings"]["hand_step"] == model.settings.hand_step
    header["tree"]["settings"]["hand_step"] = 2 * model.settings.hand_step
    with pytest.raises(ModelFormatError, match="checksum"):
        Model.from_bytes(with_header(data, header))
    assert Model.from_bytes(with_header(data, read_header(data))).settings == model.settings


@pytest.mark.parametrize("target, words", [
    ({3: 3.0}, r"y\[3\] = 3.000 is beyond the end of object2's rail"),  # the reasons give values (issue 15)
    ({0: 3.0, 1: 3.0}, r"\(y\[0\], y\[1\]\) = \(3.000, 3.000\) is .* beyond what the learned kinematics of group 0 \(the robot\)"),
    ({2: -1.0}, r"y\[2\] = -1.000 is beyond the end of object1's rail"),
    ({0: 1.0, 2: 0.5}, "different groups"),
    ({0: 1.0}, "part of group"),
])
def test_unreachable_targets_are_refused_with_a_reason(model, start, target, words):
    kind = "infeasible"
    if 3 in target and model.group_of(3) is None:
        words, kind = "never moved", "unexplored"
    with pytest.raises(UnreachableTargetError, match=words) as err:
        plan(model, observation=start.y, joints=start.theta, target=target)
    assert err.value.kind == kind


@pytest.mark.parametrize("target", [{9: 1.0}, {2: float("nan")}, {2: float("inf")}, {}, {"x": 1.0}, {2: True}])
def test_malformed_targets_are_invalid_input(model, start, target):
    with pytest.raises(InvalidInputError):
        plan(model, observation=start.y, joints=start.theta, target=target)


def test_bad_observation_is_invalid_input(model, start):
    with pytest.raises(InvalidInputError):
        plan(model, observation=[np.nan] * 4, joints=start.theta, target={0: 1.3, 1: 0.6})
    with pytest.raises(InvalidInputError):
        plan(model, observation=start.y[:3], joints=start.theta, target={0: 1.3, 1: 0.6})
    for k, bad in ((0, np.nan), (3, np.inf)):  # one bad number among good ones, in either vector
        y, th = np.array(start.y, float), np.array(start.theta, float)
        y[k] = bad
        with pytest.raises(InvalidInputError, match="observation must be finite"):
            plan(model, observation=y, joints=start.theta, target={0: 1.3, 1: 0.6})
        th[k % len(th)] = bad
        with pytest.raises(InvalidInputError, match="joints must be finite"):
            plan(model, observation=start.y, joints=th, target={0: 1.3, 1: 0.6})


def test_task1_hand_reaches_the_target_in_dart(model):
    r = rollout(model, target={0: 1.3, 1: 0.6}, seed=0)
    assert r["success"] and r["final_error"] <= 0.01
    assert r["mode_sequence"] == [[0]]


def test_budget_validation():
    with pytest.raises(InvalidInputError):
        Budget.parse({"babble_steps": 10**9})
    with pytest.raises(InvalidInputError):
        Budget.parse({"babble_steps": True})
    with pytest.raises(InvalidInputError):
        Budget.parse({"nope": 1})
    assert Budget.parse(None) == Budget()


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "planshift", *args], capture_output=True, text=True, timeout=300)


def test_cli_learn_inspect_plan_run(tmp_path):
    out = tmp_path / "m.npz"
    r = _cli("learn", "--scene", "paper", "--seed", "0", "--out", str(out), "--budget",
             '{"babble_steps": 300, "explore2_steps": 0, "explore3_steps": 0}')  # the smallest: a hand target
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["groups"][0] == [0, 1] and "timings" in s and "total_s" in s["timings"]
    assert "babble" in r.stderr  # progress lines for a person
    r = _cli("inspect", str(out))
    assert r.returncode == 0 and json.loads(r.stdout)["observation_labels"][:2] == ["hand.x", "hand.y"]
    r = _cli("plan", "--model", str(out), "--target", "0=1.3", "--target", "1=0.6", "--seed", "0")
    assert r.returncode == 0, r.stderr
    p = json.loads(r.stdout)
    assert p["feasible"] is True and p["mode_sequence"] == [[0]]
    r = _cli("plan", "--model", str(out), "--target", "3=3.0")
    assert r.returncode == 2 and json.loads(r.stdout)["feasible"] is False and "Traceback" not in r.stderr
    r = _cli("run", "--model", str(out), "--target", "0=1.3", "--target", "1=0.6", "--seed", "1")
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    for key in ("success", "final_error", "steps", "mode_sequence", "replans"):
        assert key in res
    assert res["success"] is True and res["final_error"] <= 0.01 and res["mode_sequence"] == [[0]], res
    r = _cli("plan", "--model", str(tmp_path / "nope.npz"), "--target", "0=1")
    assert r.returncode == 2 and "Traceback" not in r.stderr


@pytest.mark.parametrize("target", [{0: 1.3, 1: 0.6}, {2: 0.5}])
def test_controller_continues_exactly_from_its_stored_state(model, target):
    """The service stores Controller.to_state() as JSON after every step so that any replica takes the next
    one: a controller rebuilt from it at *every* step must move exactly as one that was never rebuilt."""
    from planshift.planning.controller import Controller
    from planshift.planning.planner import Plan

    world_a, world_b = World(model.scene), World(model.scene)
    obs_a, obs_b = world_a.reset(seed=0), world_b.reset(seed=0)
    p = plan(model, observation=obs_a.y, joints=obs_a.theta, target=target)
    stored = json.loads(json.dumps(p.to_dict(), default=lambda v: v.tolist()))
    one = Controller(model, p)
    state = None
    for _ in range(700):
        a = one.step(obs_a.y, obs_a.theta)
        ctl = Controller(model, Plan.from_dict(stored)) if state is None else \
            Controller.from_state(model, Plan.from_dict(stored), state)
        b = ctl.step(obs_b.y, obs_b.theta)
        state = json.loads(json.dumps(ctl.to_state(), allow_nan=False))  # what the database holds
        assert a == b
        if a["done"]:
            break
        obs_a, obs_b = world_a.step(a["dtheta"]), world_b.step(b["dtheta"])
    assert a["done"] and one.steps == ctl.steps and one.replans == ctl.replans


# -- reach beyond the exploration data (issue 12, DESIGN 12) ------------------------------------
def _hand_points(model):
    return np.vstack([pts for _, pts in model.reach.cells_of((model.tip_mode(0),))])


def test_a_hand_target_babbling_never_visited_is_reached(model, start):
    """The learned kinematics over the observed joint range, not the visited points, decide."""
    from planshift.world.oracle import forward

    seen = _hand_points(model)
    lo = np.array([a for a, _ in model.scene.arm.joint_limits])
    hi = np.array([b for _, b in model.scene.arm.joint_limits])
    rng = np.random.default_rng(5)
    far = None
    for th in rng.uniform(lo + 0.1 * (hi - lo), hi - 0.1 * (hi - lo), (400, 2)):
        p = forward(model.scene, th)
        if p[1] < -0.3 and np.min(np.linalg.norm(seen - p, axis=1)) > 3 * model.reach.radius[0]:
            far = p  # below the rail, well away from every visited point
            break
    assert far is not None
    target = {0: float(far[0]), 1: float(far[1])}
    p = plan(model, observation=start.y, joints=start.theta, target=target)
    assert p.reach_extrapolated and p.reach_distance > 3 * model.reach.radius[0]
    r = rollout(model, target=target, seed=0)
    assert r["success"], r["reason"]


def test_a_hand_target_inside_an_object_is_refused(model, start):
    box = start.y[2]
    with pytest.raises(UnreachableTargetError, match="inside group 1") as err:
        plan(model, observation=start.y, joints=start.theta, target={0: float(box), 1: 0.0})
    assert err.value.kind == "infeasible"


def test_a_box_target_past_the_explored_pushes_is_reached(model):
    """The box reaches as far as the hand can follow it in contact, not only where it was pushed."""
    tau = tuple(model.tip_mode(g) for g in model.chain(1))
    seen = max(float(np.max(pts[:, 0])) for _, pts in model.reach.cells_of(tau))
    value = seen + 2 * model.reach.radius[1]
    # the true hand reaches the box's left face up to a box centre of 1.65 (tests/test_scene.py)
    assert value < 1.6, "exploration already pushed the box to the end of its range"
    obs = World(model.scene).reset(seed=0)
    p = plan(model, observation=obs.y, joints=obs.theta, target={2: value})
    assert p.reach_extrapolated
    r = rollout(model, target={2: value}, seed=0)
    assert r["success"], r["reason"]


def test_where_a_push_is_blocked_is_learned_and_a_target_past_it_refused():
    """The disc's rail ends at 1.8, so the box, pushing it, can go no further right than 1.5 —
    inside the box's own rail and the hand's reach.  The frontier pushes of learning step 6 find
    the hand blocked there, and a box target past it is refused as infeasible; a target short of
    it is still reached (issue 12)."""
    data = json.loads(json.dumps(PAPER_SCENE))
    data["objects"][1]["rail"]["limits"] = [1.0, 1.8]
    scene = parse_scene(data)
    m = learn(scene, seed=0)
    stop = m.reach.stop(1, +1)
    assert stop is not None and abs(stop - 1.5) < 0.02, m.reach.stops
    obs = World(scene).reset(seed=0)
    with pytest.raises(UnreachableTargetError, match="seen stopped") as err:
        plan(m, observation=obs.y, joints=obs.theta, target={2: 1.56})
    assert err.value.kind == "infeasible"
    r = rollout(m, target={2: 1.45}, seed=0)
    assert r["success"], r["reason"]
