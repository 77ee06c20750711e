import os
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)


@pytest.fixture(scope="session")
def paper():
    from planshift.world.scene import load_scene

    return load_scene("paper")


def push_hand_along(world, scene, obs, direction, length, step=0.01):
    """Drive the hand in a straight line with the true IK (ground truth helper for tests)."""
    from planshift.world.oracle import inverse

    direction = np.asarray(direction, float) / np.linalg.norm(direction)
    start = obs.y_true[:2].copy()
    for k in range(1, int(round(length / step)) + 1):
        goal = start + direction * step * k
        theta, _ = inverse(scene, goal, obs.theta)
        obs = world.step(theta - obs.theta)
    return obs
