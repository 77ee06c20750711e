"""Ground truth of a scene: the true arm kinematics and an oracle that knows the geometry.

Nothing here is given to the learner.  Tests use it to prove the preset's
geometric facts; ``bench/tasks.py`` uses :func:`oracle_path_length` as the
yardstick for executed hand paths.
"""
from __future__ import annotations

import numpy as np

from planshift.world.scene import Box, Scene


def forward(scene: Scene, theta: np.ndarray) -> np.ndarray:
    """Hand centre for joint angles ``theta`` (..., n) -> (..., 2)."""
    theta = np.asarray(theta, float)
    cum = np.cumsum(theta, axis=-1)
    links = np.asarray(scene.arm.links)
    x = scene.arm.base[0] + np.sum(links * np.cos(cum), axis=-1)
    y = scene.arm.base[1] + np.sum(links * np.sin(cum), axis=-1)
    return np.stack([x, y], axis=-1)


def jacobian(scene: Scene, theta: np.ndarray) -> np.ndarray:
    """d(hand)/dθ, shape (2, n)."""
    cum = np.cumsum(theta)
    links = np.asarray(scene.arm.links)
    sx = links * np.sin(cum)
    cx = links * np.cos(cum)
    # joint i moves every link from i on
    jx = -np.cumsum(sx[::-1])[::-1]
    jy = np.cumsum(cx[::-1])[::-1]
    return np.stack([jx, jy])


def inverse(scene: Scene, target, theta0, *, iters: int = 200, tol: float = 1e-6):
    """Joint angles within the limits putting the hand at ``target`` (damped least squares).

    Returns ``(theta, residual)``; residual > 0 means the target is out of reach.
    """
    lo = np.array([lim[0] for lim in scene.arm.joint_limits])
    hi = np.array([lim[1] for lim in scene.arm.joint_limits])
    theta = np.clip(np.asarray(theta0, float), lo, hi)
    target = np.asarray(target, float)
    for _ in range(iters):
        err = target - forward(scene, theta)
        if np.linalg.norm(err) < tol:
            break
        j = jacobian(scene, theta)
        step = j.T @ np.linalg.solve(j @ j.T + 1e-4 * np.eye(2), err)
        theta = np.clip(theta + step, lo, hi)
    return theta, float(np.linalg.norm(target - forward(scene, theta)))


def reachable_hand_samples(scene: Scene, per_joint: int = 400) -> np.ndarray:
    """Hand centres over a dense grid of the joint box (2-joint arms: the full workspace)."""
    grids = [np.linspace(lo, hi, per_joint) for lo, hi in scene.arm.joint_limits]
    mesh = np.stack(np.meshgrid(*grids, indexing="ij"), axis=-1).reshape(-1, len(grids))
    return forward(scene, mesh)


def contact_hand_x(scene: Scene, obj_index: int, q: float, side: int) -> float:
    """Hand-centre coordinate along a horizontal rail that touches an object's face.

    ``side`` = -1 for the face toward lower q, +1 for the other.
    """
    obj = scene.objects[obj_index]
    return q + side * (obj.half_extent_along_rail + scene.arm.hand_radius)


def oracle_path_length(scene: Scene, hand0, target: dict[int, float], objects0) -> float:
    """Length of the shortest hand path an agent knowing the geometry would take.

    For a hand target: the straight line.  For pushing the object chain along a
    horizontal rail: straight to the contact point on the right face, then the
    push distance.  Observation indices are the scene's true (unpermuted) order.
    """
    hand0 = np.asarray(hand0, float)
    if set(target) == {0, 1}:
        return float(np.hypot(target[0] - hand0[0], target[1] - hand0[1]))
    (idx, value), = target.items()
    k = idx - 2  # object index in the chain
    q = np.asarray(objects0, float)
    # push the first object; it pushes the next one of the chain when they touch
    if k == 0:
        delta = value - q[0]
    else:
        gap = q[k] - q[k - 1] - scene.objects[k].half_extent_along_rail - scene.objects[k - 1].half_extent_along_rail
        delta = value - q[k] + np.sign(value - q[k]) * gap
    side = -1 if delta > 0 else 1
    obj = scene.objects[0]
    hh = obj.shape.height / 2 if isinstance(obj.shape, Box) else 0.0
    cx = contact_hand_x(scene, 0, q[0], side)
    cy = obj.rail.origin[1] + np.clip(hand0[1] - obj.rail.origin[1], -hh, hh)
    return float(np.hypot(cx - hand0[0], cy - hand0[1]) + abs(delta))
