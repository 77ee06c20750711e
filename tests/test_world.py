"""The DART world: quasi-static pushing, no pass-through, determinism, observation options (issue 2)."""
import numpy as np
import pytest

from conftest import push_hand_along
from planshift.errors import InvalidInputError
from planshift.world.oracle import inverse
from planshift.world.simulator import World


def _start(world, scene, hand, objects):
    theta, res = inverse(scene, hand, [0.0, -1.5])
    assert res < 1e-6
    return world.reset(options={"posture": theta, "objects": objects})


def test_unpushed_objects_do_not_move(paper):
    w = World(paper)
    obs = _start(w, paper, [0.75, 0.45], [0.75, 1.6])
    rng = np.random.default_rng(0)
    for _ in range(50):  # the hand moves well above the box
        obs = w.step(rng.uniform(-0.01, 0.01, 2))
        assert obs.y_true[1] > 0.25
    assert obs.y_true[2] == 0.75 and obs.y_true[3] == 1.6


def test_pushed_box_follows_the_hand_and_stops_dead(paper):
    w = World(paper)
    obs = _start(w, paper, [0.3, 0.05], [0.7, 1.6])  # hand just left of the box's left face (0.5)
    obs = push_hand_along(w, paper, obs, [1, 0], 0.3)
    gap = (obs.y_true[2] - 0.2) - (obs.y_true[0] + 0.05)
    assert obs.y_true[2] == pytest.approx(0.7 + 0.3 - 0.15, abs=3e-3)  # moved by push length minus the approach
    assert -1e-3 < gap < 1e-3
    q = obs.y_true.copy()
    steps = []
    for _ in range(5):
        prev = obs.y_true
        obs = w.step(np.zeros(2))
        steps.append(np.abs(obs.y_true - prev).max())
    # quasi-static: no coasting.  What remains is DART's contact error reduction
    # relaxing the sub-millimetre residual penetration: < 0.1 mm per step, < 1 mm in all.
    assert max(steps) < 1e-4 and np.abs(obs.y_true - q).max() < 1e-3


def test_box_pushes_disc(paper):
    w = World(paper)
    obs = _start(w, paper, [0.85, 0.05], [1.1, 1.6])  # box right face at 1.3, disc left face at 1.5
    obs = push_hand_along(w, paper, obs, [1, 0], 0.45)
    assert obs.y_true[3] > 1.6 + 0.2
    assert obs.y_true[3] - obs.y_true[2] == pytest.approx(0.3, abs=2e-3)  # box half width + disc radius


def test_hand_cannot_pass_through_a_blocked_object(paper):
    w = World(paper)
    obs = _start(w, paper, [0.5, 0.05], [0.2, 1.6])  # box's left face at its rail lower limit (0.0)
    penetration = []
    for _ in range(40):
        obs = push_hand_along(w, paper, obs, [-1, 0], 0.01)
        penetration.append((obs.y_true[2] + 0.2) - (obs.y_true[0] - 0.05))
    assert obs.y_true[2] == pytest.approx(0.0, abs=1e-4)
    assert max(penetration[-10:]) < 1e-3  # steady state below 1 mm


def test_steps_are_clipped(paper):
    w = World(paper)
    obs = w.reset(seed=0, options={"posture": [0.658, -2.048]})
    obs2 = w.step([1.0, -1.0])
    assert np.allclose(obs2.theta - obs.theta, [paper.max_joint_step, -paper.max_joint_step], atol=1e-6)
    for _ in range(100):
        obs2 = w.step([0.0, 0.05])
    assert obs2.theta[1] <= paper.arm.joint_limits[1][1] + 1e-6


def test_bad_actions_are_refused(paper):
    w = World(paper)
    w.reset(seed=0)
    for bad in ([0.0], [np.nan, 0.0], [np.inf, 0.0], "ab"):
        with pytest.raises(InvalidInputError):
            w.step(bad)
    with pytest.raises(InvalidInputError):
        w.reset(options={"posture": [0.0, np.nan]})


def test_deterministic_for_a_seed(paper):
    def run(seed):
        w = World(paper.with_overrides(noise=0.01))
        obs = [w.reset(seed=seed).y]
        rng = np.random.default_rng(seed)
        obs += [w.step(rng.uniform(-0.05, 0.05, 2)).y for _ in range(30)]
        return np.array(obs)

    assert np.array_equal(run(4), run(4))
    assert not np.array_equal(run(4), run(5))


def test_permutation_and_noise(paper):
    scene = paper.with_overrides(permute=1, noise=0.001)
    w = World(scene)
    obs = w.reset(seed=0)
    perm = scene.observation.permutation
    assert np.allclose(obs.y, obs.y_true[perm], atol=0.01)
    assert not np.array_equal(obs.y, obs.y_true[perm])
    assert w.observation_labels == [paper.true_labels()[k] for k in perm]
