"""What moved, and where the target group is, for the closed loop under observation noise (ours).

Algorithm II (c) runs on the observed y and the current mode; DESIGN 11 adds that the
controller notices when a planned transition does not happen.  With observation noise σ
a controller step is often smaller than the motion threshold k·√2·σ of III.2 (at
σ = 0.002 a 1.5 cm push step is 1.5 cm against a 1.7 cm threshold), so the per-step test
sees a push as "nothing moved" or "the hand alone", and the controller would take the
mode as lost.  And near the target, a noisy reading decides when to stop — for an
object that can only be pushed one way, an overshoot is final.

* :class:`MotionMonitor` uses the test of mode discovery (:mod:`planshift.modes`): a
  variable moved when its step exceeds k·√2·σ *or* it left its rest level (the mean of
  its samples since it last moved) by k·σ·√(1 + 1/n), which catches a slow push after a
  few steps.  A moving object's pushers moved too (paper II: objects move only when
  pushed), so the set of moving groups is closed down the chain.
* :class:`TargetFilter` estimates the target group's value by a Kalman filter whose
  motion model is the displacement the controller asked the group for (III.11 makes it
  happen), with a process noise in proportion to that displacement; where nothing is
  commanded the value is the mean of the readings.  With σ = 0 it is the reading.
"""
from __future__ import annotations

import numpy as np


class MotionMonitor:
    """The moving groups at each step, by the step test or the rest-level test (III.2).

    Parameters
    ----------
    model : a learned model (its discovery's ``noise_``, ``threshold_factor``, ``floor``,
        its groups and chain).
    """

    def __init__(self, model) -> None:
        d = model.discovery
        self.model = model
        self.sig = np.asarray(d.noise_, float)
        self.k = float(d.threshold_factor)
        self.floor = float(d.floor)
        self._prev: np.ndarray | None = None
        self._rest: list[list[float]] = []

    def reset(self, y) -> None:
        y = np.asarray(y, float)
        self._prev = y.copy()
        self._rest = [[float(v)] for v in y]

    def update(self, y) -> int | None:
        """The mode of the step that led to ``y`` (None: nothing moved, or not a mode)."""
        y = np.asarray(y, float)
        if self._prev is None:
            self.reset(y)
            return None
        step_thr = np.maximum(self.k * np.sqrt(2.0) * self.sig, self.floor)
        moved = np.zeros(len(y), bool)
        for j, v in enumerate(y):
            rest = self._rest[j]
            n = len(rest)
            rest_thr = max(self.k * self.sig[j] * np.sqrt(1.0 + 1.0 / n), self.floor)
            if abs(v - self._prev[j]) > step_thr[j] or abs(v - float(np.mean(rest))) > rest_thr:
                moved[j] = True
                self._rest[j] = [float(v)]
            else:
                rest.append(float(v))
                if len(rest) > 200:
                    del rest[:100]
        self._prev = y.copy()
        m = self.model
        groups = {g for g, idx in enumerate(m.groups) if np.any(moved[idx])}
        pushers = getattr(m, "pushers", None)
        todo = list(groups)
        while todo:  # an object moves only when one of its pushers does (paper II)
            g = todo.pop()
            ps = pushers(g) if pushers is not None else [p for p in [m.pusher_of(g)] if p is not None]
            if ps and not any(p in groups for p in ps):
                groups.add(ps[0])  # the chain's pusher, whose step was lost in the noise
                todo.append(ps[0])
        if not groups:
            return None
        return m.discovery.mode_of_groups(sorted(groups))

    def patience(self, step: float) -> int:
        """Steps a push of ``step`` per step may go unseen before it counts as stopped."""
        thr = float(np.max(np.maximum(self.k * np.sqrt(2.0) * self.sig, self.floor)))
        return 3 + int(np.ceil(thr / max(step, 1e-9)))


class TargetFilter:
    """Kalman estimate of the target variables from the readings and the commanded motion.

    Parameters
    ----------
    sigma : (d,) observation noise of the variables.
    y0 : (d,) first reading.
    """

    def __init__(self, sigma, y0) -> None:
        self.r = np.maximum(np.asarray(sigma, float), 0.0) ** 2
        self.x = np.asarray(y0, float).copy()
        self.p = self.r.copy()

    def update(self, reading, commanded=None) -> np.ndarray:
        """Predict with the commanded displacement, correct with the reading; return the estimate."""
        z = np.asarray(reading, float)
        if not np.any(self.r > 0):
            self.x = z.copy()
            return self.x
        if commanded is not None:
            u = np.asarray(commanded, float)
            self.x = self.x + u
            # the mapping realises a commanded step only roughly: its error grows with the step
            self.p = self.p + (0.5 * u) ** 2 + 1e-8
        gain = self.p / (self.p + self.r)
        self.x = self.x + gain * (z - self.x)
        self.p = (1.0 - gain) * self.p
        return self.x
