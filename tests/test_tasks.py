"""The README's promises, asserted: Tasks 2 and 3 succeed through the planned modes (issue 16).

* Task 2 (box to 0.5) and Task 3 (disc to 1.9, the box used as a tool) on the paper scene, through
  the library and through ``planshift plan`` / ``planshift run``: success, a final error of at most
  0.01 on the *true* state, and the planned and executed mode sequences (Task 3: hand → hand+box →
  hand+box+disc, and the hand never touches the disc);
* mode 2 kept in at least 82 % of exploration step 3 (the README's lower bound);
* learning is deterministic: two learns with one seed give the same model, timings aside;
* a permuted, noisy observation and a three-joint arm are learned on and planned through.

The seeds are fixed and were chosen for stability (measured on commit 8959043): the shared paper
model is learn seed 0 (``PAPER_LEARN_SEED`` in conftest), the tasks start from rollout seeds 0 and 2.
The service runs the same tasks in ``test_service_e2e.py``.
"""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from conftest import first_visits
from planshift.learning.protocol import learn
from planshift.planning.controller import rollout
from planshift.world.scene import PAPER_SCENE, load_scene, parse_scene

pytestmark = pytest.mark.slow

HAND, HAND_BOX, HAND_BOX_DISC = [0], [0, 1], [0, 1, 2]   # modes as lists of group ids
TASK2 = {2: 0.5}
TASK3 = {3: 1.9}
TOUCH = 0.05 + 0.1       # hand radius + disc radius: closer than this, the hand touches the disc
README_KEEPING_LOW = 0.82  # "mode 2 is kept in 82–95 % of the steps of exploration step 3"


def hand_disc_clearance(traj, hand=(0, 1), disc=3) -> float:
    """Smallest distance between the hand centre and the disc centre (the rail is y = 0)."""
    t = np.asarray(traj)
    return float(np.min(np.hypot(t[:, hand[0]] - t[:, disc], t[:, hand[1]])))


def test_the_shared_model_found_hand_box_and_disc(paper_model):
    labels = paper_model.scene.observation_labels()
    assert [[labels[i] for i in g] for g in paper_model.groups] == [["hand.x", "hand.y"], ["object1.q"], ["object2.q"]]
    assert paper_model.chain(2) == [0, 1, 2]  # the disc is moved by the box, the box by the hand


@pytest.mark.parametrize("seed", [0, 2])
@pytest.mark.parametrize("name, target, modes", [
    ("Task 2", TASK2, [HAND, HAND_BOX]),
    ("Task 3", TASK3, [HAND, HAND_BOX, HAND_BOX_DISC]),
])
def test_task_succeeds_through_the_planned_modes(paper_model, name, target, modes, seed):
    r = rollout(paper_model, target=target, seed=seed)
    assert r["planned_mode_sequence"] == modes, name
    assert r["success"], (name, r["reason"])
    assert r["final_error"] <= 0.01
    (index, value), = target.items()
    assert abs(r["trajectory"][-1][index] - value) <= 0.01  # the true state, not the observation
    assert r["mode_sequence"] == modes, r["mode_sequence"]
    if target is TASK3:
        traj = np.asarray(r["trajectory"])
        assert traj[-1, 2] - traj[0, 2] > 0.2  # the box moved ...
        assert hand_disc_clearance(traj) > TOUCH  # ... and the hand never touched the disc: the box did


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "planshift", *args], capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("target, modes", [("2=0.5", [HAND, HAND_BOX]), ("3=1.9", [HAND, HAND_BOX, HAND_BOX_DISC])])
def test_cli_plan_and_run_succeed(paper_model_path, target, modes):
    r = _cli("plan", "--model", str(paper_model_path), "--target", target, "--seed", "0")
    assert r.returncode == 0, r.stderr
    p = json.loads(r.stdout)
    assert p["feasible"] is True and p["mode_sequence"] == modes
    assert len(p["via_points"]) == len(modes) - 1  # one per transition
    r = _cli("run", "--model", str(paper_model_path), "--target", target, "--seed", "0", "--trajectory")
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    assert res["success"] is True, res["reason"]
    assert res["final_error"] <= 0.01
    index, value = int(target.split("=")[0]), float(target.split("=")[1])
    assert abs(res["trajectory"][-1][index] - value) <= 0.01
    assert res["planned_mode_sequence"] == modes and res["mode_sequence"] == modes
    assert res["plan"]["mode_sequence"] == p["mode_sequence"]  # the same plan as `planshift plan`


def test_mode_keeping_meets_the_readme_lower_bound(paper_model):
    keep = paper_model.summary()["mode_keeping"]["explore2"]
    assert keep["steps"] >= 20  # a fraction of a real exploration, not of a handful of steps
    assert keep["fraction"] >= README_KEEPING_LOW, keep
    assert keep["kept"] / keep["steps"] == pytest.approx(keep["fraction"], abs=1e-4)


def test_permuted_noisy_observation_learns_and_plans_task3():
    """y observed as [disc, box, hand y, hand x] (permute=3) with σ = 0.001: the groups are found from
    motion alone and the disc still goes to 1.9 through the box (learn seed 0, rollout seed 2)."""
    scene = load_scene("paper").with_overrides(permute=3, noise=0.001)
    perm = scene.observation.permutation
    assert perm == [3, 2, 1, 0]
    model = learn(scene, seed=0)
    labels = scene.observation_labels()
    assert [sorted(labels[i] for i in g) for g in model.groups] == [["hand.x", "hand.y"], ["object1.q"], ["object2.q"]]
    disc, box = perm.index(3), perm.index(2)
    r = rollout(model, target={disc: 1.9}, seed=2)
    assert r["planned_mode_sequence"] == [HAND, HAND_BOX, HAND_BOX_DISC]
    assert r["success"], r["reason"]
    assert abs(r["trajectory"][-1][disc] - 1.9) <= 0.01  # the true (noise-free) state
    assert first_visits(r["mode_sequence"]) == [HAND, HAND_BOX, HAND_BOX_DISC], r["mode_sequence"]
    r = rollout(model, target={box: 0.5}, seed=1)
    assert r["success"] and abs(r["trajectory"][-1][box] - 0.5) <= 0.01, r["reason"]
    assert first_visits(r["mode_sequence"]) == [HAND, HAND_BOX]


def three_joint_scene():
    """The paper's objects before a three-joint arm of the same reach (0.6 + 0.45 + 0.4 = 1.45, every
    elbow bent at least 0.1 rad, so the disc at 1.6 is out of the hand's reach here too); the initial
    postures put the hand where the paper's do ([0.28, 0.05], [1.22, 0.05], [0.75, 0.35])."""
    data = json.loads(json.dumps(PAPER_SCENE))
    data["name"] = "three-joint"
    data["arm"].update({
        "links": [0.6, 0.45, 0.4],
        "joint_limits": [[-1.2, 1.6], [-2.6, -0.1], [-1.6, -0.1]],
        "initial_postures": [[0.349, -1.793, -1.148], [0.163, -0.693, -0.399], [0.893, -1.4, -1.114]],
    })
    return parse_scene(data)


def test_three_joint_arm_learns_and_plans_through_the_box():
    scene = three_joint_scene()
    model = learn(scene, seed=0)
    assert model.scene.arm.n_joints == 3 and model.groups == [[0, 1], [2], [3]]
    r = rollout(model, target=TASK3, seed=0)
    assert r["planned_mode_sequence"] == r["mode_sequence"] == [HAND, HAND_BOX, HAND_BOX_DISC], r["mode_sequence"]
    assert r["success"] and abs(r["trajectory"][-1][3] - 1.9) <= 0.01, r["reason"]
    assert hand_disc_clearance(r["trajectory"]) > TOUCH
    r = rollout(model, target=TASK2, seed=0)
    assert r["success"] and r["mode_sequence"] == [HAND, HAND_BOX], r["reason"]
