"""Synthetic boundary data sets for tests and benchmarks of the boundary SVM.

Two generators, both seeded and deterministic:

* :func:`paper_like_boundary_data` -- a stand-in for B_12 of the paper's
  Section IV scene until the real one (``tests/data/paper_boundary_12.npz``,
  generated from the DART world) exists: features x = [hand x, hand y, box q];
  d = -1 (mode 2) when the hand disc touches the left or right face of the box,
  i.e. is pushing it along its rail; d = +1 (mode 1) when the hand moves alone --
  anywhere outside the box, including touching the top/bottom faces (pushing
  across the rail does not move the box) and just off the left/right faces
  (moving away).  Mode 2 is a few percent of the points, as in babbling data.
* :func:`circle_data` -- two classes split by a known circle (for the
  "zero set of F within 0.05 of the circle" check).
* :func:`shell_data` -- a generic 3-D, unbalanced, noisy set for benchmarks
  at 1,000 / 3,000 / 10,000 points.
"""
from __future__ import annotations

import numpy as np

BOX_WIDTH = 0.4
BOX_HEIGHT = 0.3
HAND_RADIUS = 0.05


def paper_like_boundary_data(n: int, seed: int = 0, *, mode2_fraction: float = 0.04,
                             q_range=(0.4, 0.9), near_fraction: float = 0.4,
                             contact_noise: float = 0.002) -> tuple[np.ndarray, np.ndarray]:
    """Mode-1/mode-2 boundary data of a disc hand and a box on the x-axis rail.

    Parameters
    ----------
    n : int
        Number of points.
    seed : int
    mode2_fraction : float
        Share of mode-2 (pushing) points.
    q_range : (float, float)
        Range of the box position q on its rail.
    near_fraction : float
        Share of mode-1 points sampled close to the box (babbling near objects).
    contact_noise : float
        Std of the hand-face gap in contact (simulator penetration/slack).

    Returns
    -------
    X : (n, 3) array [hand x, hand y, box q]
    d : (n,) array, +1 mode 1, -1 mode 2

    Examples
    --------
    >>> X, d = paper_like_boundary_data(500, seed=1)
    >>> X.shape, int(np.sum(d == -1))
    ((500, 3), 20)
    """
    rng = np.random.default_rng(seed)
    w2, h2, r = BOX_WIDTH / 2, BOX_HEIGHT / 2, HAND_RADIUS
    n2 = int(round(mode2_fraction * n))
    n1 = n - n2
    # mode 2: hand centre at the contact distance from a side face
    q2 = rng.uniform(*q_range, n2)
    side = rng.choice([-1.0, 1.0], n2)
    hx2 = q2 + side * (w2 + r + rng.normal(0.0, contact_noise, n2))
    hy2 = rng.uniform(-h2 - 0.3 * r, h2 + 0.3 * r, n2)
    # mode 1: hand anywhere outside the box dilated by the hand radius
    parts, have = [], 0
    while have < n1:
        m = 4 * (n1 - have) + 16
        q = rng.uniform(*q_range, m)
        near = rng.random(m) < near_fraction
        rx = rng.uniform(-0.6, 0.6, m)
        ry = rng.uniform(-0.45, 0.45, m)
        off = rng.exponential(0.02, m)
        face = rng.integers(0, 4, m)
        bx = np.where(face < 2, np.where(face == 0, -1.0, 1.0) * (w2 + r + off), rng.uniform(-w2, w2, m))
        by = np.where(face >= 2, np.where(face == 2, -1.0, 1.0) * (h2 + r + off), rng.uniform(-h2, h2, m))
        rx = np.where(near, bx, rx)
        ry = np.where(near, by, ry)
        gap = np.hypot(np.maximum(np.abs(rx) - w2, 0.0), np.maximum(np.abs(ry) - h2, 0.0))
        ok = gap >= r - contact_noise
        chunk = np.c_[q[ok] + rx[ok], ry[ok], q[ok]]
        parts.append(chunk)
        have += len(chunk)
    X1 = np.concatenate(parts)[:n1]
    X = np.r_[X1, np.c_[hx2, hy2, q2]]
    d = np.r_[np.ones(n1), -np.ones(n2)]
    perm = rng.permutation(n)
    return X[perm], d[perm]


def circle_data(n: int, seed: int = 0, *, center=(0.1, -0.1), radius: float = 0.5,
                half_width: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Uniform points in a square; d = -1 inside the circle, +1 outside.

    Examples
    --------
    >>> X, d = circle_data(100)
    >>> X.shape, set(np.unique(d).tolist()) == {-1.0, 1.0}
    ((100, 2), True)
    """
    rng = np.random.default_rng(seed)
    X = rng.uniform(-half_width, half_width, size=(n, 2))
    inside = np.hypot(X[:, 0] - center[0], X[:, 1] - center[1]) < radius
    return X, np.where(inside, -1.0, 1.0)


def shell_data(n: int, seed: int = 0, *, minority_fraction: float = 0.1,
               flip_band: float = 0.05, flip_prob: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
    """3-D, unbalanced, noisy two-class data with a curved (wavy-sphere) boundary.

    d = -1 inside r(x) < R(x) where R is a wavy sphere radius chosen so that about
    ``minority_fraction`` of the points are inside; labels within ``flip_band`` of
    the boundary are flipped with probability ``flip_prob`` (boundary noise).

    Examples
    --------
    >>> X, d = shell_data(1000, seed=0)
    >>> 0.05 < float(np.mean(d == -1)) < 0.15
    True
    """
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1.0, 1.0, size=(n, 3))
    ang = np.arctan2(X[:, 1], X[:, 0])
    wav = 1.0 + 0.15 * np.sin(3.0 * ang) + 0.1 * np.cos(2.0 * np.pi * X[:, 2])
    # volume fraction of a ball of radius R0 in the cube [-1,1]^3 is pi R0^3 / 6
    r0 = (6.0 * minority_fraction / np.pi) ** (1.0 / 3.0)
    rad = np.linalg.norm(X, axis=1) / wav
    d = np.where(rad < r0, -1.0, 1.0)
    flip = (np.abs(rad - r0) < flip_band) & (rng.random(n) < flip_prob)
    d[flip] *= -1.0
    return X, d
