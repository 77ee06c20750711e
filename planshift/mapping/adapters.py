"""The mappings as the controller uses them: thin adapters over :mod:`planshift.mapping.mappings`.

:class:`planshift.mapping.mappings.KinematicMap` (θ → hand, exact trigonometric basis,
Gauss–Newton inverse) and :class:`planshift.mapping.mappings.PushMap` (the contact
Jacobian Δy(j) = P(x)Δy(i), robust to partial-contact steps, inverted as
III.11's minimum-norm Δy(i) = P⁺Δy(j)) do the learning; these adapters give
them the two calls the chain motion makes and keep their file format.
"""
from __future__ import annotations

import numpy as np

from planshift.mapping.fitting import damped_pinv_solve
from planshift.mapping.kinematic import KinematicMap
from planshift.mapping.push import PushMap
from planshift.validation import finite_vector

MIN_SUPPORT = 5.0  # effective number of nearby pushing steps below which the global fit is used


class Kinematics(KinematicMap):
    """θ → hand, with ``dtheta(theta, dhand)``: the joint step realising a hand step (III.11 to U)."""

    def dtheta(self, theta, dhand, max_step: float | None = None) -> np.ndarray:
        # bounding the step here keeps its direction; the world would clip each joint apart.
        # Within the joint range seen in training: a joint at its limit is held there and the
        # others realise the step (a redundant arm still can), where the unbounded step would
        # be clipped by the world into a motion in another direction
        return self.inverse_step(theta, dhand, max_step=max_step, bounds="data")


class GroupMap(PushMap):
    """Pushed group j → pusher i: ``dlower`` is III.11 at the current x = [y(i); y(j)].

    ``dfollow`` is how a contact moves with the pushed group (ours): along the pushed
    group's own line of motion (its rail), seen in the pusher's space.  P⁺ is the pusher's
    step that *makes* a push, along the average contact normal; for a box pushed on a face
    the two agree, but for a disc pushed off-centre the normal is not the rail and a contact
    carried along P⁺ drifts off.  Two models of the pushing steps' pusher positions p at
    pushed values q: flat faces (``n·(p − P⁺q)`` constant per push direction) or a circle
    about a centre moving along a line ρ (``|p − ρq − c| = R``, robust least squares).  When
    the circle explains the contacts at least twice as well (median residual), ρ is the
    line; otherwise — faces, a 1-D pusher, too few pushes — P⁺ is.
    """

    def fit(self, x, du, dv, *, bandwidth: float | None = None) -> "GroupMap":
        super().fit(x, du, dv, bandwidth=bandwidth)
        X, dv = np.asarray(x, float), np.asarray(dv, float)
        self.follow_ = np.linalg.pinv(self.P_global_)  # P⁺: the fallback
        if self.d_j_ == 1 and self.d_i_ == 2 and len(X) >= 20 and float(np.ptp(X[:, 2])) > 0.05:
            p, q, rho0 = X[:, :2], X[:, 2], self.follow_[:, 0]
            n = rho0 / (np.linalg.norm(rho0) + 1e-12)
            along, side = (p - q[:, None] * rho0) @ n, np.sign(dv[:, 0])
            faces = np.concatenate([np.abs(along[side == s] - np.median(along[side == s]))
                                    for s in (1.0, -1.0) if np.any(side == s)])
            circle = _circle_line(p, q, rho0)
            if circle is not None and circle[1] < 0.5 * float(np.median(faces)):
                self.follow_ = circle[0][:, None]
        return self

    def dfollow(self, dy_up) -> np.ndarray:
        """The displacement of a contact carried along while the pushed group moves by ``dy_up``."""
        return self.follow_ @ np.asarray(dy_up, float).reshape(-1)

    def fit_steps(self, y_low_prev, y_low, y_up_prev, y_up) -> "GroupMap":
        """Fit from consecutive observations of the mode in which i pushes j."""
        y_low_prev, y_up_prev = np.asarray(y_low_prev, float), np.asarray(y_up_prev, float)
        x = np.hstack([y_low_prev, y_up_prev])
        return self.fit(x, np.asarray(y_low) - y_low_prev, np.asarray(y_up) - y_up_prev)

    def dlower(self, y_low, y_up, dy_up) -> np.ndarray:
        x = np.concatenate([np.ravel(y_low), np.ravel(y_up)])
        P, support = self.local_one(x, min_support=MIN_SUPPORT)
        if P is None:  # few pushes seen here (support < MIN_SUPPORT): the local fit is a guess
            return self.dlower_global(dy_up)
        return damped_pinv_solve(P, finite_vector(dy_up, self.d_j_, "dy"), self.damping)  # transform's

    def dlower_global(self, dy_up) -> np.ndarray:
        """The global robust fit's inverse: for moving a contact far (no local extrapolation)."""
        return damped_pinv_solve(self.P_global_, np.asarray(dy_up, float).reshape(-1), self.damping)


def _circle_line(p: np.ndarray, q: np.ndarray, rho0: np.ndarray):
    """(ρ, median |residual|) of points p (N, 2) on a circle whose centre moves along ρ with q (N,), or None."""
    from scipy.optimize import least_squares

    c0 = np.median(p - q[:, None] * rho0, axis=0)
    r0 = float(np.median(np.linalg.norm(p - q[:, None] * rho0 - c0, axis=1)))
    if r0 < 1e-3:
        return None

    def res(z):
        return np.linalg.norm(p - q[:, None] * z[:2] - z[2:4], axis=1) - z[4]

    sol = least_squares(res, np.r_[rho0, c0, r0], loss="soft_l1", f_scale=0.01 * r0, max_nfev=200)
    if not sol.success or sol.x[4] <= 0:
        return None
    # the arc must be seen over an angle, or the centre and the line trade off
    d = p - q[:, None] * sol.x[:2] - sol.x[2:4]
    ang = np.sort(np.arctan2(d[:, 1], d[:, 0]))
    gaps = np.diff(np.r_[ang, ang[0] + 2 * np.pi])
    if 2 * np.pi - float(np.max(gaps)) < 0.5:
        return None
    return sol.x[:2], float(np.median(np.abs(res(sol.x))))
