"""A push that slows down near its target (ours; issue 12, the recovering controller).

Alg. II (c)-i moves the target group by a step of β toward the target.  An object can only be
pushed, and once past the target it must be pushed back from its far face — often out of the
hand's reach, and the recoveries then bump it further (family scenes 20, 30, 36 gave up so).
Three things carried pushes past: the learned mappings realise a commanded push by more than
asked near the edge of the arm's reach (1.3–2 times), the object keeps moving a little when
the push slows (the simulated rail damps it to rest over a step or two), and III.11's contact
keeping adds to the hand's step whatever reaches the learned contact — where the object ran
ahead, a catch-up of centimetres at full speed.  So :class:`PushBrake`

* measures the push's gain, what the object made of the commanded push over GAIN_WINDOW steps;
* near the target asks for a BRAKE-th of the distance left, over that gain;
* caps the hand's step there at CATCH_UP times what the push needs.
"""
from __future__ import annotations

import numpy as np

BRAKE = 3.0         # near the target a push step is at most 1/BRAKE of the distance left
CATCH_UP = 1.5      # a braked push moves the hand at most this many times the push's own need
GAIN_WINDOW = 3     # push steps over which the realised share of the commanded push is measured


class PushBrake:
    """The push's measured gain and the braked step length, for one stage of a plan.

    Parameters
    ----------
    model : the learned model (its mappings and kinematics, for :meth:`cap`).
    object_step : β of the pushed group: the longest push step, and the shortest window
        worth measuring the gain over.
    """

    def __init__(self, model, object_step: float) -> None:
        self.model, self.object_step = model, float(object_step)
        self.reset()

    def reset(self) -> None:
        self.log: list = []        # (commanded push along the target, reading, direction) per push step
        self.gain_ = 1.0           # the realised share of the commanded push (:meth:`gain`)
        self.size = self.object_step  # the length of the last push step asked for (:meth:`length`)

    def record(self, asked: float, reading, direction) -> None:
        """One push step: ``asked`` along ``direction``, from the group's ``reading`` before it."""
        self.log = (self.log + [(float(asked), np.asarray(reading, float).copy(),
                                 np.asarray(direction, float))])[-GAIN_WINDOW - 1:]

    def gain(self) -> float:
        """How much of the commanded push the pushed group was seen to make over the last
        GAIN_WINDOW push steps (>= 1; 1 until measured).

        Measured only over a push long enough to stand out of the noise (at least β asked in
        the window), then kept: the braked steps near the target are too short to measure it.
        """
        log = self.log
        if len(log) == GAIN_WINDOW + 1:
            asked = sum(c for c, _, _ in log[:-1])
            if asked >= self.object_step:
                made = float((log[-1][1] - log[0][1]) @ log[-1][2])
                self.gain_ = float(np.clip(made / asked, 1.0, 4.0))
        return self.gain_

    def length(self, dist: float, beta: float, finish: float = 0.0) -> float:
        """The length of the next push step toward a target ``dist`` away: β, but near the
        target a BRAKE-th of the distance left over the gain — and within ``finish`` of it the
        whole distance left over the gain.

        Slowing down in proportion to the distance left keeps the coast a fraction of it; from
        β·BRAKE out it costs ~log(β·BRAKE/tol)/log(BRAKE/(BRAKE−1)) steps more (about 7).  The
        last step is taken whole: braked all the way, a push crawls up to the controller's
        tolerance and stops just inside it (paper T2's median final error went from 2e-5 to
        0.0038 of a 0.004 tolerance); a step this short coasts a fraction of itself.
        """
        g = self.gain()
        self.size = float(min(beta, dist / g if dist <= finish else dist / (BRAKE * g)))
        return self.size

    def cap(self, chain, theta, r, step):
        """The braked push step ``r`` (a :class:`planshift.mapping.chain.StepResult` for the
        tip's ``step``) with the hand's motion at most CATCH_UP times what the mappings' global
        fits carry the push down ``chain`` to — the whole Δθ shrunk so, its direction kept."""
        m = self.model
        need = np.asarray(step, float)
        for lower, upper in zip(chain[-2::-1], chain[:0:-1]):
            need = m.map_between(lower, upper).dlower_global(need)
        dth = np.asarray(r.dtheta, float)
        moved = float(np.linalg.norm(m.kin.predict(theta + dth) - m.kin.predict(theta)))
        cap = CATCH_UP * float(np.linalg.norm(need))
        if moved <= cap or moved < 1e-12:
            return r
        f = cap / moved
        return type(r)(dtheta=dth * f, dy={g: np.asarray(v) * f for g, v in r.dy.items()}, kept=r.kept)

    def to_state(self) -> dict:
        return {"log": [[c, [float(x) for x in v], [float(x) for x in u]] for c, v, u in self.log],
                "gain": self.gain_, "size": self.size}

    def load_state(self, state: dict | None) -> None:
        state = state or {}
        self.log = [(float(c), np.asarray(v, float), np.asarray(u, float)) for c, v, u in state.get("log", [])]
        self.gain_ = float(state.get("gain", 1.0))
        self.size = float(state.get("size", self.object_step))
