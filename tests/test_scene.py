"""The scene format and the three geometric facts of the `paper` preset (issue 2)."""
import json

import numpy as np
import pytest

from planshift.errors import SceneError
from planshift.world.oracle import forward, inverse, reachable_hand_samples
from planshift.world.scene import PAPER_SCENE, load_scene, parse_scene


def test_paper_preset_matches_the_paper(paper):
    assert paper.arm.n_joints == 2
    assert paper.objects[0].shape.kind == "box" and paper.objects[0].initial == [0.6, 0.9]
    assert paper.objects[1].shape.kind == "disc" and paper.objects[1].initial == 1.6
    assert paper.episode_length == 100
    assert paper.observation_labels() == ["hand.x", "hand.y", "object1.q", "object2.q"]


def test_fact_disc_at_1_6_cannot_be_touched_by_the_hand(paper):
    hands = reachable_hand_samples(paper, per_joint=600)
    disc = np.array([1.6, 0.0])
    clearance = np.min(np.linalg.norm(hands - disc, axis=1)) - paper.arm.hand_radius - paper.objects[1].shape.radius
    assert clearance > 0.05


def test_fact_disc_can_reach_1_9_by_pushing_the_box(paper):
    box = paper.objects[0]
    # box touching the disc at 1.9; the hand touches the box's left face
    q_box = 1.9 - paper.objects[1].shape.radius - box.shape.width / 2
    contact_x = q_box - box.shape.width / 2 - paper.arm.hand_radius
    best = min(inverse(paper, [contact_x, y], [0.0, -0.5])[1] for y in np.linspace(-0.14, 0.14, 15))
    assert best < 1e-6


def test_fact_task1_and_task2_reachable(paper):
    _, res = inverse(paper, [1.3, 0.6], [0.5, -1.0])
    assert res < 1e-6
    box = paper.objects[0]
    contact_x = 0.5 + box.shape.width / 2 + paper.arm.hand_radius  # right face of the box at 0.5
    _, res = inverse(paper, [contact_x, 0.0], [0.0, -1.5])
    assert res < 1e-6


def test_true_kinematics_agree_with_reach(paper):
    theta = np.array([0.3, -1.0])
    h = forward(paper, theta)
    th2, res = inverse(paper, h, [0.0, -0.5])
    assert res < 1e-6 and np.allclose(forward(paper, th2), h)


@pytest.mark.parametrize(
    "patch, field",
    [
        ({"arm": {**PAPER_SCENE["arm"], "links": [0.8]}}, "arm.links"),
        ({"arm": {**PAPER_SCENE["arm"], "links": [0.8, -1.0]}}, "arm.links"),
        ({"arm": {**PAPER_SCENE["arm"], "hand_radius": float("nan")}}, "arm.hand_radius"),
        ({"arm": {**PAPER_SCENE["arm"], "initial_postures": [[0.0, 5.0]]}}, "initial_postures"),
        ({"episode_length": 0}, "episode_length"),
        ({"max_joint_step": True}, "max_joint_step"),
        ({"observation": {"permutation": [0, 0, 1, 2], "noise_sigma": 0.0}}, "permutation"),
        ({"objects": [{**PAPER_SCENE["objects"][0], "shape": {"kind": "triangle"}}]}, "objects.0.shape"),
        ({"objects": [{**PAPER_SCENE["objects"][0], "initial": 5.0}]}, "objects.0"),
        ({"unknown": 1}, "unknown"),
    ],
)
def test_invalid_scenes_name_the_field(patch, field):
    with pytest.raises(SceneError) as err:
        parse_scene({**PAPER_SCENE, **patch})
    assert field in str(err.value)


def test_scene_files_and_round_trip(tmp_path, paper):
    path = tmp_path / "s.json"
    path.write_text(json.dumps(paper.model_dump()))
    assert load_scene(str(path)) == paper
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(SceneError):
        load_scene(str(tmp_path / "bad.json"))
    with pytest.raises(SceneError):
        load_scene(str(tmp_path / "missing.json"))


def test_overrides_permute_and_noise(paper):
    s = paper.with_overrides(permute=3, noise=0.001)
    assert sorted(s.observation.permutation) == [0, 1, 2, 3]
    assert s.observation.noise_sigma == 0.001
    assert sorted(s.observation_labels()) == sorted(paper.observation_labels())
    assert paper.with_overrides(permute=3).observation.permutation == s.observation.permutation


def test_any_number_of_joints_and_objects():
    data = json.loads(json.dumps(PAPER_SCENE))
    data["arm"]["links"] = [0.5, 0.5, 0.45]
    data["arm"]["joint_limits"] = [[-1.2, 1.6], [-2.9, 0.0], [-2.0, 2.0]]
    data["arm"]["initial_postures"] = [[0.0, -1.0, -0.5]]
    data["objects"].append({"name": "object3", "shape": {"kind": "disc", "radius": 0.1},
                            "rail": {"origin": [0, 0], "direction": [1, 0], "limits": [1.9, 3.0]}, "initial": 2.1})
    s = parse_scene(data)
    assert s.arm.n_joints == 3 and s.n_observations == 5
