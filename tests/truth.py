"""Test-side ground truth of the arm: can the true arm put its hand centre at a point?

Damped least squares within the joint limits, as :func:`planshift.world.oracle.inverse` (same
damping, same clipping), batched over many points and many starts at once: started from the
nearest of many sampled hands, it decides reachability independently of the oracle's workspace
raster (:mod:`planshift.world.workspace`), which the tests check against it.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from planshift.world.oracle import forward


class TrueReach:
    """``residuals(points)``: per point, the least distance the true arm's hand gets to it."""

    def __init__(self, scene, seed=0, samples=40_000, starts=3, iters=300):
        self.lo, self.hi = np.array(scene.arm.joint_limits).T
        self.links = np.array(scene.arm.links)
        self.scene, self.starts, self.iters = scene, starts, iters
        self.thetas = np.random.default_rng(seed).uniform(self.lo, self.hi, size=(samples, len(self.lo)))
        self.tree = cKDTree(forward(scene, self.thetas))

    def residuals(self, points) -> np.ndarray:
        p = np.asarray(points, float).reshape(-1, 2)
        near = self.tree.query(p, k=self.starts)[1].reshape(len(p), self.starts)
        goal = np.repeat(p, self.starts, axis=0)
        th = self.thetas[near.ravel()].copy()
        live = np.arange(len(th))  # rows still moving; a row that has stopped keeps its angles
        for _ in range(self.iters):
            t = th[live]
            cum = np.cumsum(t, axis=1)
            err = goal[live] - forward(self.scene, t)
            sx, cx = self.links * np.sin(cum), self.links * np.cos(cum)
            j = np.stack([-np.cumsum(sx[:, ::-1], axis=1)[:, ::-1], np.cumsum(cx[:, ::-1], axis=1)[:, ::-1]], axis=1)
            jjt = j @ np.transpose(j, (0, 2, 1)) + 1e-4 * np.eye(2)
            step = np.einsum("nij,nj->ni", np.transpose(j, (0, 2, 1)), np.linalg.solve(jjt, err[:, :, None])[:, :, 0])
            new = np.clip(t + step, self.lo, self.hi)
            th[live] = new
            live = live[np.max(np.abs(new - t), axis=1) >= 1e-12]  # converged, or held by the limits
            if not len(live):
                break
        res = np.linalg.norm(goal - forward(self.scene, th), axis=1).reshape(len(p), self.starts)
        return res.min(axis=1)

    def residual(self, points) -> float:
        """The least residual over the points (0: one of them is reached)."""
        return float(self.residuals(points).min())
