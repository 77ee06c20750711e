"""Reachable regions beyond the exploration data, through the learned chain (DESIGN 12; ours).

III.26–III.30 take a group's reachable region R_τ(g) from exploration data alone: the
R_r-balls around the observations of the group while it was at the tip of τ.  A target a
little past the farthest observed push — or a hand target babbling happened not to
visit — is then refused, although the learned mappings say it can be reached.  Here the
reach is extrapolated through the learned models, with the observed data as evidence:

* **the hand** reaches a point when the learned kinematic map θ → hand puts it there for
  some θ in the joint range seen while learning.  The map's model class is exact for a
  revolute arm (:mod:`planshift.mapping.kinematic`), so over the observed joint range it
  is as good as the data.  Solved by bounded Gauss–Newton from the nearest points of a
  dense sample of that range (:class:`HandReach`);
* **an object** reaches as far as its pusher can follow it in contact: an observed
  contact (pusher at u_c, object at q_c) that pushed the object the needed way, moved with
  the global contact mapping (III.11) to an object value v, puts the pusher at
  u_c + P⁺(v − q_c).  The push is possible when every point of the pusher's path, from
  that contact at the object's present value to the one at v, is reachable for the pusher
  — for the hand by :class:`HandReach`, for an object pusher by the same rule one link
  down (the planner's via-point chain does this, top down).

A hand point inside an object — within the region its observed contacts enclose, at
its present position (:func:`planshift.planning.approach.object_polygon`) — is not a
place the hand can be without pushing it (:func:`inside_object`).
"""
from __future__ import annotations

import math

import numpy as np

from planshift.planning.projection import linspace

#: residual of the kinematic inverse below which a hand point counts as reachable
HAND_TOL = 5e-3
_GRID_POINTS = 40_000  # size of the joint-range sample that seeds the inverse
#: solves of at most this many points on a two-joint trigonometric map run point by point in Python
#: floats (:func:`_gauss_newton_2j`): a plan's reach solves are mostly 1-21 points, where each of the
#: batch path's ~80 numpy calls per iteration costs more than a point's arithmetic (the two paths
#: cost the same at ~48 points, measured)
SCALAR_MAX_POINTS = 32


class HandReach:
    """Where the learned kinematics puts the hand over the observed joint range.

    Parameters
    ----------
    kin : a fitted :class:`planshift.mapping.kinematic.KinematicMap` (``theta_min_``,
        ``theta_max_`` are the observed joint range).
    limits : optional (n, 2) joint limits the arm states (scene input, like a rail's limits):
        the range becomes the union of the observed one and these.

    Examples
    --------
    >>> import numpy as np
    >>> from planshift.mapping.kinematic import KinematicMap
    >>> th = np.random.default_rng(0).uniform([-1, -2], [1, 0], (400, 2))
    >>> hand = np.stack([np.cos(th[:, 0]) + np.cos(th.sum(1)), np.sin(th[:, 0]) + np.sin(th.sum(1))], 1)
    >>> hr = HandReach(KinematicMap().fit(th, hand))
    >>> hr.residual([1.5, 0.5]) < 1e-3, hr.residual([3.0, 0.0]) > 0.9
    (True, True)
    """

    def __init__(self, kin, limits=None) -> None:
        from scipy.spatial import cKDTree

        self.kin = kin
        lo, hi = np.asarray(kin.theta_min_, float), np.asarray(kin.theta_max_, float)
        if limits is not None:  # the arm's stated joint limits widen the observed range
            lim = np.asarray(limits, float)
            lo, hi = np.minimum(lo, lim[:, 0]), np.maximum(hi, lim[:, 1])
        n = len(lo)
        per = max(2, int(round(_GRID_POINTS ** (1.0 / n))))
        grid = per ** n <= 1.5 * _GRID_POINTS
        if grid:  # a grid (deterministic, covers the corners)
            axes = [np.linspace(a, b, per) for a, b in zip(lo, hi)]
            theta = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, n)
        else:
            theta = lo + (hi - lo) * np.random.default_rng(0).random((_GRID_POINTS, n))
        self.theta = theta
        self.points = kin.predict(theta)
        self.tree = cKDTree(self.points)
        self.lo, self.hi = lo, hi
        #: how far the map's image of the range may lie from the sample's image (see :meth:`proven_outside`)
        self.sample_gap = _sample_gap(kin, theta, (hi - lo) / (per - 1)) if grid else math.inf
        self._gap_w = kin.W_  # a map refitted in place proves nothing outside (as the scalar path)
        self._w2 = None
        if getattr(kin, "basis_", None) == "trig" and n == 2 and kin.W_.shape == (9, 2):
            # the map's weights as Python floats for the scalar path; kept with the array they
            # came from, so a map refitted in place falls back to the batch path
            self._w2 = (kin.W_, tuple(float(v) for v in kin.W_[:, 0]), tuple(float(v) for v in kin.W_[:, 1]))

    def proven_outside(self, points) -> tuple[np.ndarray, np.ndarray]:
        """(outside (N,) bool, nearest sample (N,) indices) for hand points (N, 2): ``outside`` where
        the point is certainly farther than HAND_TOL from the map's image of the whole range, so
        :meth:`solve_many` would find a residual > HAND_TOL (it never gets below the true distance).

        Every θ of the range has a sample within half a grid step per joint, whose image is within
        ``sample_gap`` of f(θ); so the true distance is at least the distance to the nearest sample
        image less ``sample_gap``.  No Gauss–Newton: a reach *decision* on a far point costs one
        KD query, where solving it costs its restarts.  The indices are :meth:`solve_many`'s
        ``nearest`` (the same query).
        """
        P = np.atleast_2d(np.asarray(points, float))
        d, near = self.tree.query(P, k=1)
        if self._gap_w is not self.kin.W_:
            return np.zeros(len(P), bool), near
        return d - self.sample_gap > HAND_TOL, near

    def solve_many(self, points, iterations: int = 10, nearest=None) -> tuple[np.ndarray, np.ndarray]:
        """(θ (N, n), residual (N,)) for hand points (N, 2): projected damped Gauss–Newton
        on the learned map, started from the nearest sample of the joint range, and for
        the points left outside from the next nearest ones (a bound can stall one start).
        ``nearest``: the nearest samples' indices when the caller has queried them already
        (:meth:`proven_outside`)."""
        P = np.atleast_2d(np.asarray(points, float))
        first = self.tree.query(P, k=1)[1] if nearest is None else np.asarray(nearest)
        th, r, moving = self._gauss_newton(P, first, iterations)
        idx = None
        for k in range(1, 4):
            # a point left outside is started again only where a bound held it or it was still
            # improving: one that came to rest inside the range is at the nearest the map gets
            if not len(r) or float(r.max()) <= HAND_TOL:  # every point in reach (the usual case): nothing to restart
                break
            held = np.any((th <= self.lo + 1e-9) | (th >= self.hi - 1e-9), axis=1) | moving
            bad = np.flatnonzero((r > HAND_TOL) & held)
            if not len(bad):
                break
            if idx is None:  # the next nearest samples, asked for only when a point needs them
                idx = self.tree.query(P, k=4)[1]
            th2, r2, mv2 = self._gauss_newton(P[bad], idx[bad, k], iterations)
            better = r2 < r[bad]
            th[bad[better]], r[bad[better]], moving[bad[better]] = th2[better], r2[better], mv2[better]
        return th, r

    def _gauss_newton(self, P, start, iterations):
        """Projected damped Gauss–Newton, each point on its own: a point stops once it is on
        the map (residual < 1e-7), its step is below 1e-9 rad or its residual stops changing
        (a bound or the edge of the reach holds it), so one far point does not keep the
        others iterating.  The map and its Jacobian come from one evaluation of the basis
        per iteration; it starts at the samples ``start`` (indices).  Returns (θ, residual, still
        improving after ``iterations``)."""
        w2 = self._w2
        if w2 is not None and len(P) <= SCALAR_MAX_POINTS and w2[0] is self.kin.W_:
            return _gauss_newton_2j(w2[1], w2[2], P, self.theta[start], self.lo, self.hi, iterations)
        th = self.theta[start]  # fancy indexing: a copy
        f, J = self._eval(th)
        active = np.arange(len(P))
        for _ in range(iterations):
            e = P[active] - f[active]
            keep = _norms(e) >= 1e-7
            active, e = active[keep], e[keep]
            if not len(active):
                break
            Ja = J[active]                                             # (N, 2, n)
            A = Ja @ np.transpose(Ja, (0, 2, 1)) + 1e-6 * np.eye(Ja.shape[1])
            step = np.einsum("kdn,kd->kn", Ja, _solve_spd(A, e))
            new = np.minimum(np.maximum(th[active] + step, self.lo), self.hi)
            moved = np.max(np.abs(new - th[active]), axis=1) > 1e-9
            th[active] = new
            f_new, J[active] = self._eval(new)
            # a point whose residual no longer changes (by 1e-9) has converged off the map
            gained = np.abs(_norms(e) - _norms(P[active] - f_new)) > 1e-9
            f[active] = f_new
            active = active[moved & gained]
        still = np.zeros(len(P), bool)
        still[active] = True
        return th, _norms(P - f), still

    def _eval(self, th):
        """The kinematic map and its Jacobian (N, 2, n) at θ, without the public methods' input
        checks (θ here is always finite and in shape)."""
        phi, d = self.kin._features(th, deriv=True)
        return phi @ self.kin.W_, np.einsum("knp,pd->kdn", d, self.kin.W_)

    def residual(self, point) -> float:
        """How far ``point`` lies outside the hand's reach (below HAND_TOL: reachable)."""
        return float(self.solve_many(point)[1][0])

    def solve(self, point) -> tuple[np.ndarray, float]:
        """Joint angles in the observed range putting the hand nearest ``point``, and the distance left."""
        th, r = self.solve_many(point)
        return th[0], float(r[0])

    @staticmethod
    def path_points(a, b, spacing: float = 0.03) -> np.ndarray:
        """Points along the segment a → b (a push keeps the hand on it)."""
        a, b = np.asarray(a, float), np.asarray(b, float)
        n = max(2, int(np.ceil(np.linalg.norm(b - a) / spacing)) + 1)
        # np.linspace's numbers without its dispatch (every plan's reach check makes a path)
        return a + linspace(0.0, 1.0, n)[:, None] * (b - a)

    def path_residual(self, a, b, spacing: float = 0.03) -> float:
        """The largest residual along the segment a → b."""
        return float(np.max(self.solve_many(self.path_points(a, b, spacing))[1]))


def _sample_gap(kin, theta: np.ndarray, step: np.ndarray) -> float:
    """A bound on max over θ in the range of min over samples g of |f(θ) − f(θ_g)| for a grid
    sample ``theta`` of spacing ``step`` under the trigonometric basis (inf for any other basis).

    θ has a grid point θ_g within δ = |step / 2|; by Taylor with the integral remainder,
    |f(θ) − f(θ_g)| ≤ ‖J(θ_g)‖₂ δ + M δ² / 2, where M bounds |d²/dt² f(θ_g + t u)| for unit u.
    A feature ∏_k b_k(θ_k) (b_k ∈ {1, cos, sin}) with s non-constant factors has Hessian entries of
    magnitude ≤ 1 on those s joints only, so |uᵀHu| ≤ (Σ|u_k|)² ≤ s and M ≤ Σ_p ‖W_p‖₂ s_p.
    ‖J‖₂ is taken at every sample (exact there).  A relative 1e-9 covers the rounding.
    """
    if getattr(kin, "basis_", None) != "trig":
        return math.inf
    n = theta.shape[1]
    W = np.asarray(kin.W_, float)
    s = np.array([sum(1 for k in range(n) if (p // 3 ** k) % 3) for p in range(W.shape[0])])
    M = float(np.sum(np.linalg.norm(W, axis=1) * s))
    jmax = 0.0
    for i in range(0, len(theta), 4096):  # in chunks: the basis derivatives of 4 joints are 81 per joint
        _, d = kin._features(theta[i:i + 4096], deriv=True)
        J = np.einsum("knp,pd->kdn", d, W)
        if J.shape[1] == 2:  # ‖J‖₂² is the larger eigenvalue of the 2×2 JJᵀ, in closed form
            a, b, c = (np.einsum("kn,kn->k", J[:, i], J[:, j]) for i, j in ((0, 0), (0, 1), (1, 1)))
            top = 0.5 * (a + c) + np.sqrt(0.25 * (a - c) ** 2 + b * b)
            jmax = max(jmax, float(np.sqrt(np.max(top))))
        else:
            jmax = max(jmax, float(np.max(np.linalg.norm(J, ord=2, axis=(1, 2)))))
    delta = float(np.linalg.norm(step / 2))
    return (jmax * delta + M * delta * delta / 2) * (1 + 1e-9) + 1e-12


def _eval_2j(wx, wy, t0: float, t1: float):
    """The two-joint trigonometric map and its Jacobian at (θ0, θ1), in Python floats.

    The basis is [1, cos θ0, sin θ0] ⊗ [1, cos θ1, sin θ1] (feature 3i + j, as
    :func:`planshift.mapping.kinematic._trig_features` orders it), so with
    G_j = W_j + cos θ0 W_{3+j} + sin θ0 W_{6+j}:  f = G_0 + cos θ1 G_1 + sin θ1 G_2,
    ∂f/∂θ1 = −sin θ1 G_1 + cos θ1 G_2, and ∂f/∂θ0 the same sum over H_j = −sin θ0 W_{3+j} + cos θ0 W_{6+j}.
    Returns (fx, fy, ∂fx/∂θ0, ∂fx/∂θ1, ∂fy/∂θ0, ∂fy/∂θ1).
    """
    c0, s0, c1, s1 = math.cos(t0), math.sin(t0), math.cos(t1), math.sin(t1)
    # the weights unpacked into locals once (36 tuple subscripts were a third of a call), then
    # the same expressions, term for term, as before: the floats are the same bits
    u0, u1, u2, u3, u4, u5, u6, u7, u8 = wx
    v0, v1, v2, v3, v4, v5, v6, v7, v8 = wy
    g1, g2 = u1 + c0 * u4 + s0 * u7, u2 + c0 * u5 + s0 * u8
    h1, h2 = v1 + c0 * v4 + s0 * v7, v2 + c0 * v5 + s0 * v8
    return (u0 + c0 * u3 + s0 * u6 + c1 * g1 + s1 * g2,
            v0 + c0 * v3 + s0 * v6 + c1 * h1 + s1 * h2,
            c0 * u6 - s0 * u3 + c1 * (c0 * u7 - s0 * u4) + s1 * (c0 * u8 - s0 * u5),
            c1 * g2 - s1 * g1,
            c0 * v6 - s0 * v3 + c1 * (c0 * v7 - s0 * v4) + s1 * (c0 * v8 - s0 * v5),
            c1 * h2 - s1 * h1)


def _gauss_newton_2j(wx, wy, P, th0, lo, hi, iterations):
    """:meth:`HandReach._gauss_newton` for a two-joint trigonometric map, point by point in floats.

    The same iteration and the same stopping rules (on the map: residual < 1e-7; resting: step
    ≤ 1e-9 rad or residual change ≤ 1e-9; bounds by clipping), so it agrees with the batch path
    to rounding (the batch sums the basis through BLAS, in another order).
    """
    lo0, lo1, hi0, hi1 = float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])
    th, r, still = [], [], []  # Python lists, made arrays once (an item assignment a point cost more)
    for (px, py), (t0, t1) in zip(P.tolist(), th0.tolist()):
        fx, fy, a0, a1, b0, b1 = _eval_2j(wx, wy, t0, t1)
        for _ in range(iterations):
            ex, ey = px - fx, py - fy
            ne = math.sqrt(ex * ex + ey * ey)
            if ne < 1e-7:
                break
            # (J Jᵀ + 1e-6 I)⁻¹ e by Cramer's rule, then the step Jᵀ(·), as _solve_spd
            a, b, d = a0 * a0 + a1 * a1 + 1e-6, a0 * b0 + a1 * b1, b0 * b0 + b1 * b1 + 1e-6
            det = a * d - b * b
            x0, x1 = (d * ex - b * ey) / det, (a * ey - b * ex) / det
            # clipped to the range (np.minimum(np.maximum(·, lo), hi) for lo <= hi), without builtin calls
            n0, n1 = t0 + (a0 * x0 + b0 * x1), t1 + (a1 * x0 + b1 * x1)
            n0 = lo0 if n0 < lo0 else (hi0 if n0 > hi0 else n0)
            n1 = lo1 if n1 < lo1 else (hi1 if n1 > hi1 else n1)
            moved = abs(n0 - t0) > 1e-9 or abs(n1 - t1) > 1e-9
            t0, t1 = n0, n1
            fx, fy, a0, a1, b0, b1 = _eval_2j(wx, wy, t0, t1)
            ex, ey = px - fx, py - fy
            if not (moved and abs(ne - math.sqrt(ex * ex + ey * ey)) > 1e-9):
                break
        else:
            still.append(len(r))  # still improving after ``iterations``, as the batch path's ``active``
        th.append((t0, t1))
        r.append(math.sqrt((px - fx) ** 2 + (py - fy) ** 2))
    moving = np.zeros(len(r), bool)
    moving[still] = True
    return np.array(th, float).reshape(-1, 2), np.array(r, float), moving


def _norms(e: np.ndarray) -> np.ndarray:
    """Row norms of (N, d): ``np.linalg.norm(e, axis=1)``'s value without its dispatch."""
    return np.sqrt(np.einsum("nd,nd->n", e, e))


def _solve_spd(A: np.ndarray, e: np.ndarray) -> np.ndarray:
    """A_k⁻¹ e_k for a stack of small symmetric positive definite A (N, d, d) and e (N, d).

    The planar hand's d = 2 in closed form (Cramer's rule; A = JJᵀ + 1e-6·I is never singular):
    the Gauss–Newton steps of a plan are a few stacks of ~10 such systems, and LAPACK's batched
    solve spent most of its time on set-up.
    """
    if A.shape[1] == 2:
        a, b, d = A[:, 0, 0], A[:, 0, 1], A[:, 1, 1]
        det = a * d - b * b
        out = np.empty(e.shape)
        out[:, 0] = (d * e[:, 0] - b * e[:, 1]) / det
        out[:, 1] = (a * e[:, 1] - b * e[:, 0]) / det
        return out
    return np.linalg.solve(A, e[..., None])[..., 0]


def hand_reach(model) -> HandReach:
    """The model's :class:`HandReach` (built on first use; not stored in the model file).

    Over the observed joint range widened to the joint limits the scene states (ours, DESIGN 12):
    babbling may leave the corner of a joint's range unvisited (scene 24 of the family: joint 0
    seen down to -1.14 of its -1.54), yet the kinematic map's model class is exact for a
    revolute arm, so it predicts the hand there as well as inside (error < 1e-3 on that scene).
    """
    hr = getattr(model, "_hand_reach", None)
    if hr is None or hr.kin is not model.kin:
        arm = getattr(getattr(model, "scene", None), "arm", None)
        limits = getattr(arm, "joint_limits", None)
        if limits is not None and np.shape(limits) != (len(model.kin.theta_min_), 2):
            limits = None
        hr = HandReach(model.kin, limits)
        model._hand_reach = hr
    return hr


def inside_object(model, y: np.ndarray, point, margin: float = 0.01) -> int | None:
    """The group whose learned extent at its present value holds ``point`` (or None).

    The extent is :func:`planshift.planning.approach.object_polygon`: the hull of the
    observed contacts — hand centres touching the object, so the object grown by the hand
    — so a hand centre more than ``margin`` inside it would overlap the object.
    """
    from planshift.planning.approach import object_halfplanes

    p = np.asarray(point, float).reshape(-1)
    for h in model.pushed_by(0):
        b = model.boundary_between(0, h)
        if b is None or model.map_between(0, h) is None or b.contact_x is None or len(b.contact_x) < 4:
            continue
        n, c = object_halfplanes(model, b, y, certain=True)  # CCW: n·x <= c inside
        if float(np.max(n @ p - c)) < -margin:
            return h
    return None
