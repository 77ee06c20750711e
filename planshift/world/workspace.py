"""Ground truth: the set of hand positions the true arm reaches within its joint limits.

Not part of the learner (paper II: the agent does not know its kinematics); the
feasibility oracle (:mod:`planshift.world.feasibility`) and the scene family
(:mod:`planshift.world.family`) use it to decide from the true geometry what a
target needs.

How the workspace W is computed
-------------------------------
A planar serial arm's reachable set obeys a recursion: the set R_i reached by
the sub-chain from joint i (joint i at the origin, the incoming link along +x)
is the union over θ_i ∈ [lo_i, hi_i] of Rot(θ_i)·((l_i, 0) + R_{i+1}).  In polar
coordinates about joint i a rotation is a shift of the angle, so

* the last two joints are solved in closed form (two-link inverse kinematics,
  both elbow branches, every angle checked against its limits): exact;
* every earlier joint is one resampling of R_{i+1} onto a polar grid about
  joint i followed by a sliding-window OR along the angle (the rotation range).

For 2-joint arms membership is the closed form itself (exact).  For 3–4 joints
it is a nearest-cell lookup in the polar raster of R_1 (radial step
``RHO_STEP``, ``N_ALPHA`` angle cells); each resampling may misplace the
boundary by about one cell, i.e. W is known to within roughly
``len(links) * max(RHO_STEP, rho * 2π / N_ALPHA)`` ≈ 0.003–0.008 of its true
boundary.  Callers that need a verdict stay that far from the boundary.
"""
from __future__ import annotations

import math

import numpy as np

from planshift.world.scene import Scene

RHO_STEP = 0.0025
N_ALPHA = 4096
CELL = 0.005  # Cartesian raster used for connectivity and distances


def in_range(angle: np.ndarray, lim, tol: float = 1e-9) -> np.ndarray:
    """True where ``angle`` (mod 2π) lies in the closed interval ``lim``."""
    lo, hi = lim
    out = np.zeros(np.shape(angle), bool)
    for k in (-2, -1, 0, 1, 2):
        a = angle + 2 * math.pi * k
        out |= (a >= lo - tol) & (a <= hi + tol)
    return out


def two_link(px: np.ndarray, py: np.ndarray, a: float, b: float, lim_a, lim_b) -> np.ndarray:
    """Exact reachability for a two-link chain at the origin whose incoming direction is +x.

    Joint A (angle relative to +x, limits ``lim_a``), link ``a``, joint B (relative,
    ``lim_b``), link ``b``.  A point is reachable iff one of the two elbow branches
    γ = ±acos((d² − a² − b²) / 2ab) has γ ∈ lim_b and the matching shoulder angle
    ψ = atan2(p) − atan2(b sin γ, a + b cos γ) has ψ ∈ lim_a.
    """
    d2 = px * px + py * py
    c = (d2 - a * a - b * b) / (2 * a * b)
    ok = np.abs(c) <= 1 + 1e-12
    g = np.arccos(np.clip(c, -1.0, 1.0))
    base = np.arctan2(py, px)
    out = np.zeros(np.shape(px), bool)
    for gam in (g, -g):
        psi = base - np.arctan2(b * np.sin(gam), a + b * np.cos(gam))
        out |= ok & in_range(gam, lim_b) & in_range(psi, lim_a)
    return out


class Workspace:
    """The true arm's hand workspace W (hand-centre positions), with a Cartesian raster.

    Parameters
    ----------
    scene : the scene whose arm is used (objects are ignored here).

    Attributes
    ----------
    base : (2,) the first joint.
    reach : Σ links, an upper bound of |hand − base|.
    """

    def __init__(self, scene: Scene) -> None:
        arm = scene.arm
        self.base = np.asarray(arm.base, float)
        self.links = [float(v) for v in arm.links]
        self.limits = [tuple(float(x) for x in lim) for lim in arm.joint_limits]
        self.reach = float(sum(self.links))
        self._polar = None if len(self.links) == 2 else self._build_polar()
        self._grid = None

    # -- membership -------------------------------------------------------------------
    def contains(self, points) -> np.ndarray:
        """Boolean mask: which hand-centre points (..., 2) the arm reaches."""
        p = np.asarray(points, float)
        rel = p - self.base
        if self._polar is None:
            a, b = self.links
            return two_link(rel[..., 0], rel[..., 1], a, b, self.limits[0], self.limits[1])
        rho = np.hypot(rel[..., 0], rel[..., 1])
        alpha = np.arctan2(rel[..., 1], rel[..., 0])
        return self._lookup(self._polar, rho, alpha)

    def _lookup(self, raster: np.ndarray, rho: np.ndarray, alpha: np.ndarray) -> np.ndarray:
        n_rho = raster.shape[0]
        i = np.floor(rho / RHO_STEP).astype(np.int64)
        j = np.floor((alpha + math.pi) / (2 * math.pi) * N_ALPHA).astype(np.int64) % N_ALPHA
        inside = (i >= 0) & (i < n_rho)
        out = np.zeros(np.shape(rho), bool)
        out[inside] = raster[i[inside], j[inside]]
        return out

    def _build_polar(self) -> np.ndarray:
        """Polar raster of R_1 by the recursion of the module docstring."""
        links, limits = self.links, self.limits
        n = len(links)
        alpha = -math.pi + (np.arange(N_ALPHA) + 0.5) * (2 * math.pi / N_ALPHA)

        def grid(extent):
            rho = (np.arange(int(math.ceil(extent / RHO_STEP)) + 1) + 0.5) * RHO_STEP
            return rho[:, None] * np.cos(alpha)[None, :], rho[:, None] * np.sin(alpha)[None, :]

        # the last two joints, exactly, about joint n-2 (0-based)
        x, y = grid(links[-2] + links[-1])
        raster = two_link(x, y, links[-2], links[-1], limits[-2], limits[-1])
        for i in range(n - 3, -1, -1):
            x, y = grid(sum(links[i:]))
            # the point relative to joint i+1 (at (l_i, 0), incoming direction +x when θ_i = 0)
            t = self._lookup(raster, np.hypot(x - links[i], y), np.arctan2(y, x - links[i]))
            raster = _rotate_union(t, limits[i])
        return raster

    # -- Cartesian raster: connectivity and distances -------------------------------------
    def grid(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(xs, ys, mask) of W on a Cartesian raster of step ``CELL`` around the base."""
        if self._grid is None:
            half = self.reach + 0.4
            xs = self.base[0] + np.arange(-half, half + CELL / 2, CELL)
            ys = self.base[1] + np.arange(-half, half + CELL / 2, CELL)
            gx, gy = np.meshgrid(xs, ys, indexing="ij")
            self._grid = (xs, ys, self.contains(np.stack([gx, gy], axis=-1)))
        return self._grid

    def cell_of(self, points) -> tuple[np.ndarray, np.ndarray]:
        xs, ys, _ = self.grid()
        p = np.asarray(points, float)
        i = np.clip(np.rint((p[..., 0] - xs[0]) / CELL).astype(np.int64), 0, len(xs) - 1)
        j = np.clip(np.rint((p[..., 1] - ys[0]) / CELL).astype(np.int64), 0, len(ys) - 1)
        return i, j

    def distance_outside(self, points) -> np.ndarray:
        """Distance from each point to W (0 inside), from the Cartesian raster (± ``CELL``)."""
        from scipy.ndimage import distance_transform_edt

        xs, ys, mask = self.grid()
        if not hasattr(self, "_dist"):
            self._dist = distance_transform_edt(~mask) * CELL
        p = np.asarray(points, float)
        i, j = self.cell_of(p)
        d = self._dist[i, j]
        # beyond the raster: at least the distance past the raster's edge
        far = np.hypot(*(p - self.base).T) - self.reach if p.ndim > 1 else np.hypot(*(p - self.base)) - self.reach
        return np.maximum(d, np.maximum(far, 0.0))


def _rotate_union(t: np.ndarray, lim) -> np.ndarray:
    """out[:, j] = OR over θ ∈ lim of t[:, j − θ/Δα] (a rotation range is an angle shift)."""
    lo, hi = lim
    step = 2 * math.pi / N_ALPHA
    if hi - lo >= 2 * math.pi:
        return np.repeat(t.any(axis=1, keepdims=True), N_ALPHA, axis=1)
    s0, s1 = int(math.floor(lo / step)), int(math.ceil(hi / step))
    width = s1 - s0 + 1
    # out[j] = any(t[j - s] for s in s0..s1) = any(t[k] for k in j-s1 .. j-s0)
    ext = np.concatenate([t[:, -(width - 1):] if width > 1 else t[:, :0], t], axis=1).astype(np.int32)
    c = np.concatenate([np.zeros((t.shape[0], 1), np.int32), np.cumsum(ext, axis=1)], axis=1)
    window = c[:, width:] - c[:, :-width]  # window[:, j] sums t[j-width+1 .. j] (circular)
    return np.roll(window > 0, s0, axis=1)
