"""One step of motion in a mode: the tip group's wish, down the chain to Δθ, with mode keeping.

Paper III-D and Alg. II (c)-ii: a displacement Δy of the group at the tip of
the current mode's chain is transformed into one of the group below with the
motion mapping (III.11), and so on down to the hand and Δθ.  Every link of the
chain must keep its contact (stay on the upper side of its boundary) and the
tip must not touch the next, resting group (stay below that boundary) unless
the plan is making that transition — Algorithm I with the corrected sign
(:mod:`planshift.mapping.keeping`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planshift.mapping.keeping import BoundaryCheck, KeepingConfig, keep_mode


@dataclass
class StepResult:
    dtheta: np.ndarray
    dy: dict[int, np.ndarray]   # displacement per group of the chain
    kept: bool                  # every boundary check holds after the correction


class ChainMotion:
    """Turns tip-group displacements into joint steps for a learned structure.

    Parameters
    ----------
    learned : has ``groups`` (index lists), ``pusher_of`` (group -> pusher group or None),
        ``pushed_by`` (group -> list of groups it pushes), ``boundary_between(pusher, pushed)``,
        optionally ``map_between(pusher, pushed)`` (the mapping of one link; else ``maps[pushed]``),
        (a :class:`planshift.boundary.learned.Boundary` or None), ``kin`` (θ → hand map with
        ``dtheta(theta, dhand)``) and ``maps`` (pushed group -> map with
        ``dlower(y_lower, y_upper, dy_upper)``).
    """

    def __init__(self, learned, cfg: KeepingConfig = KeepingConfig()) -> None:
        self.L = learned
        self.cfg = cfg

    def chain(self, tip: int) -> list[int]:
        """Groups from the hand (group 0) up to ``tip``."""
        out = [tip]
        while self.L.pusher_of(out[-1]) is not None:
            out.append(self.L.pusher_of(out[-1]))
        return out[::-1]

    def _map(self, lower: int, upper: int):
        between = getattr(self.L, "map_between", None)
        return between(lower, upper) if between is not None else self.L.maps[upper]

    def step(self, y: np.ndarray, theta: np.ndarray, tip: int, dy_tip: np.ndarray, *,
             allow_touch: frozenset = frozenset(), keep: bool = True, anchors: dict | None = None,
             chain: list[int] | None = None) -> StepResult:
        """Δθ realising ``dy_tip`` for the chain ending in ``tip``.

        ``allow_touch`` holds the groups the tip may touch this step (the next transition).
        ``anchors`` maps a pusher group to (its contact point, the pushed group's value then): the
        contact moves with the pushed group by the mapping (III.11), and the pusher is held on it
        across the push direction, so it does not slide off the face over a long push (ours).
        ``chain`` is the chain from the hand to ``tip`` to push along (default: the discovery's;
        another through a direct link, :meth:`planshift.learning.model.Model.chains`).
        """
        L = self.L
        chain = list(chain) if chain is not None else self.chain(tip)
        chain = chain[: chain.index(tip) + 1]
        g = {k: np.asarray(y[L.groups[k]], float) for k in chain}
        dy = {tip: np.asarray(dy_tip, float)}
        kept = True
        if keep:  # the tip must not touch a resting group it pushes (boundary above)
            checks = []
            for nxt in L.pushed_by(tip):
                b = L.boundary_between(tip, nxt)
                if b is None or nxt in allow_touch:
                    continue
                x = b.x_of(y)
                if not b.supported(x):  # far from every observed contact F extrapolates: it would
                    continue            # steer the step by a boundary that is not there
                n_lo = len(b.pusher_cols)
                sel = np.vstack([np.eye(n_lo), np.zeros((len(x) - n_lo, n_lo))])
                checks.append((BoundaryCheck(b.F, b.gradF, n_lo, +1, b.f_range, "lower"), x, sel))
            if checks:
                dy[tip], ok = keep_mode(x, dy[tip], checks, self.cfg)
                kept &= ok
        for upper, lower in zip(chain[::-1], chain[::-1][1:]):  # down the chain, III.11
            gmap = self._map(lower, upper)
            d_low = gmap.dlower(g[lower], g[upper], dy[upper])
            if anchors and lower in anchors:
                a, qa = anchors[lower]
                expected = a + gmap.dfollow(g[upper] + dy[upper] - qa)
                err = expected - g[lower] - d_low
                u = d_low / (np.linalg.norm(d_low) + 1e-12)
                d_low = d_low + 0.5 * (err - (err @ u) * u)
            # keep the contact of the tip's own link; its F was learned from mode j vs the mode
            # below, so it says nothing once a deeper group moves too (or is meant to)
            if keep and upper == tip and not allow_touch:
                b = L.boundary_between(lower, upper)
                if b is not None and b.supported(b.x_of(y)):
                    x = b.x_of(y)
                    n_lo = len(b.pusher_cols)
                    shift = np.concatenate([np.zeros(n_lo), dy[upper]])
                    sel = np.vstack([np.eye(n_lo), np.zeros((len(x) - n_lo, n_lo))])
                    chk = BoundaryCheck(b.F, b.gradF, n_lo, -1, b.f_range, "lower")
                    corrected, ok = keep_mode(x, d_low, [(chk, x + shift, sel)], self.cfg)
                    # a correction that turns the push around can never keep a push contact
                    # (F's gradient is wrong there): keep the wished step instead.  Nor may it
                    # push further than wished — the object would follow and overshoot: of the
                    # correction along the push only the part that does not add to it is kept
                    u = d_low / (np.linalg.norm(d_low) + 1e-12)
                    if float(corrected @ d_low) > 0:
                        along = min(float(corrected @ u), float(d_low @ u))
                        d_low = corrected - (float(corrected @ u) - along) * u
                    kept &= ok
            dy[lower] = d_low
        dtheta = L.kin.dtheta(theta, dy[chain[0]], max_step=L.scene.max_joint_step)
        return StepResult(dtheta=dtheta, dy=dy, kept=kept)
