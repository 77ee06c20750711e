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
    """Pushed group j → pusher i: ``dlower`` is III.11 at the current x = [y(i); y(j)]."""

    def fit_steps(self, y_low_prev, y_low, y_up_prev, y_up) -> "GroupMap":
        """Fit from consecutive observations of the mode in which i pushes j."""
        y_low_prev, y_up_prev = np.asarray(y_low_prev, float), np.asarray(y_up_prev, float)
        x = np.hstack([y_low_prev, y_up_prev])
        return self.fit(x, np.asarray(y_low) - y_low_prev, np.asarray(y_up) - y_up_prev)

    def dlower(self, y_low, y_up, dy_up) -> np.ndarray:
        x = np.concatenate([np.ravel(y_low), np.ravel(y_up)])
        if self.support(x) < MIN_SUPPORT:  # few pushes seen here: the local fit is a guess
            return self.dlower_global(dy_up)
        return self.transform(x, np.ravel(dy_up))

    def dlower_global(self, dy_up) -> np.ndarray:
        """The global robust fit's inverse: for moving a contact far (no local extrapolation)."""
        return damped_pinv_solve(self.P_global_, np.asarray(dy_up, float).reshape(-1), self.damping)
