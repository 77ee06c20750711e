"""Ground truth: can a target be reached at all?  A feasibility oracle from the true geometry.

Nothing here is given to the learner.  ``bench/generalisation.py`` uses it to
draw targets across what the world allows (and beyond it), the scene family
uses it to check its scenes, and tests prove the ``paper`` preset's facts with it.

The oracle answers from the true arm, the true object shapes and the current
state, under the physics of paper II: objects lie on one rail line, move only
when pushed, stop at their rail limits, and the only contacts are hand–object
and object–object (the links pass over the objects).

* **Hand targets.**  Reachable iff the point is in the arm's workspace W
  (:class:`~planshift.world.workspace.Workspace`, joint limits included), the
  hand disc there does not overlap any object at its current position, and the
  point is connected to the hand's current position through W minus the objects.
* **Objects.**  Pushing object j toward higher q needs the hand on its lower
  face: a *contact offset* from the object's centre on the boundary of object ⊕
  hand disc whose normal is within ``contact_angle`` of the rail (flat box faces,
  the rounded box corners, a disc's near side).  The hand follows object j from
  its current q as long as *some* contact offset is in W and clear of the other
  objects; objects ahead are carried along when the chain closes up, and the
  push stops when any object of the chain reaches its rail limit.  The reachable
  interval of object k in the + direction is the farthest k gets over every
  pusher j ≤ k (j = k: the hand touches k itself); the − direction mirrors it.

Approximations (documented because a verdict near them is not trustworthy):

* W is exact for 2-joint arms and within a few millimetres for 3–4 joints
  (see :mod:`planshift.world.workspace`); connectivity uses a 5 mm raster.
* The push is marched in steps of ``Q_STEP`` (interval ends are conservative by
  up to one step) and the contact curve is sampled (``N_CONTACT`` offsets).
* One pusher per push: a strategy that alternates pushers (push object 2 from
  the gap, then object 1 behind it) is not searched; nor is pushing objects
  aside to open a way for the hand.
* The hand is assumed able to travel to any contact offset it can reach (it
  goes around the objects); only hand targets check connectivity.
* ``contact_angle`` bounds how oblique a push may be (default 60°: the rail
  takes at least half the contact force).  Physically a frictionless push works
  up to 90°; a caller that wants to call a target *infeasible* should use a
  larger angle (the bench uses 89°) and keep a margin.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from planshift.errors import InvalidInputError
from planshift.world.scene import Box, Scene
from planshift.world.workspace import CELL, Workspace

Q_STEP = 0.002
N_CONTACT = 25
DEFAULT_ANGLE = math.radians(60)
GENEROUS_ANGLE = math.radians(89)


@dataclass(frozen=True)
class Verdict:
    """Whether a target is reachable; ``kind`` and ``reason`` say why not.

    kind : None when feasible, else one of ``arm_reach`` (outside the arm's workspace),
        ``inside_object`` (the hand would overlap an object where it is now),
        ``walled_off`` (objects cut the hand's way), ``rail_limit`` (past the object's
        rail), ``push_chain`` (within the rail, beyond what any push chain does).
    """

    feasible: bool
    kind: str | None = None
    reason: str | None = None
    detail: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Interval:
    """Object k's reachable interval [lo, hi] from its current q, and what bounds each end."""

    lo: float
    hi: float
    lo_why: str
    hi_why: str
    pusher_lo: int | None = None  # which object the hand pushes for the − end (None: nothing moves it)
    pusher_hi: int | None = None


class Feasibility:
    """The oracle of one scene.

    Parameters
    ----------
    scene : a scene whose objects share one rail line (the paper's setting).
    workspace : the arm's :class:`Workspace` when already computed (same arm); else it is
        computed on first use.

    Raises
    ------
    InvalidInputError : objects on different rail lines.
    """

    def __init__(self, scene: Scene, *, workspace: Workspace | None = None) -> None:
        self._ws = workspace
        self.scene = scene
        self.r = float(scene.arm.hand_radius)
        objs = scene.objects
        if objs:
            o0 = objs[0].rail
            for o in objs[1:]:
                if not (np.allclose(o.rail.origin, o0.origin) and np.allclose(o.rail.direction, o0.direction)):
                    raise InvalidInputError("the feasibility oracle needs every object on one rail line")
            self.origin = np.asarray(o0.origin, float)
            self.d = np.asarray(o0.direction, float)
        else:
            self.origin, self.d = np.zeros(2), np.array([1.0, 0.0])
        self.n = np.array([-self.d[1], self.d[0]])
        self.half = np.array([o.half_extent_along_rail for o in objs], float)
        self.across = np.array([o.shape.height / 2 if isinstance(o.shape, Box) else o.shape.radius for o in objs])
        self.is_box = [isinstance(o.shape, Box) for o in objs]
        self.limits = np.array([o.rail.limits for o in objs], float).reshape(-1, 2)

    @property
    def ws(self) -> Workspace:
        """The arm's workspace, computed on first use (geometry-only questions never need it)."""
        if self._ws is None:
            self._ws = Workspace(self.scene)
        return self._ws

    # -- geometry ----------------------------------------------------------------------
    def world(self, s, t) -> np.ndarray:
        """Rail coordinates (s along, t across) -> world points (..., 2)."""
        s, t = np.asarray(s, float), np.asarray(t, float)
        return self.origin + s[..., None] * self.d + t[..., None] * self.n

    def rail(self, points) -> tuple[np.ndarray, np.ndarray]:
        p = np.asarray(points, float) - self.origin
        return p @ self.d, p @ self.n

    def clearance(self, k: int, s, t, q, sweep: float = 0.0) -> np.ndarray:
        """Distance from hand centres (rail coords) to object k's surface, minus the hand radius.

        ``sweep`` ≥ 0 extends the object along the rail by that much on its upper side
        (the shape swept over an initial range [q, q + sweep]).
        """
        s, t = np.asarray(s, float), np.asarray(t, float)
        ds = s - (q + sweep / 2)
        if self.is_box[k]:
            dx = np.abs(ds) - (self.half[k] + sweep / 2)
            dy = np.abs(t) - self.across[k]
            out = np.hypot(np.maximum(dx, 0), np.maximum(dy, 0)) + np.minimum(np.maximum(dx, dy), 0)
        else:  # a disc swept along the rail: a capsule
            dx = np.maximum(np.abs(ds) - sweep / 2, 0)
            out = np.hypot(dx, t) - self.half[k]
        return out - self.r

    def contact_offsets(self, k: int, sign: int, angle: float = DEFAULT_ANGLE) -> np.ndarray:
        """Hand-centre offsets (ds, dt) from object k's centre that push it toward ``sign``·q."""
        r, e, h = self.r, self.half[k], self.across[k]
        psi = np.linspace(-angle, angle, N_CONTACT)
        if self.is_box[k]:
            face = np.stack([np.full(N_CONTACT, -(e + r)), np.linspace(-h, h, N_CONTACT)], axis=1)
            a = np.linspace(0, angle, N_CONTACT // 2 + 1)[1:]
            corner = [np.stack([-(e + r * np.cos(a)), side * (h + r * np.sin(a))], axis=1) for side in (-1, 1)]
            off = np.concatenate([face, *corner])
        else:
            off = np.stack([-(e + r) * np.cos(psi), (e + r) * np.sin(psi)], axis=1)
        off[:, 0] *= sign
        return off

    def _valid_contacts(self, j: int, sign: int, qs: np.ndarray, angle: float) -> np.ndarray:
        """(steps, offsets) mask: the hand at that offset of object j is in W and clear of the others.

        ``qs`` is (steps, m): every object's q at each step of the push.
        """
        off = self.contact_offsets(j, sign, angle)
        s = qs[:, j, None] + off[None, :, 0]
        t = np.broadcast_to(off[None, :, 1], s.shape)
        ok = self.ws.contains(self.world(s, t))
        for i in range(len(self.half)):
            if i != j:
                ok &= self.clearance(i, s, t, qs[:, i, None]) > -1e-9
        return ok

    def can_touch(self, k: int, q, *, sign: int | None = None, angle: float = GENEROUS_ANGLE) -> bool:
        """Can the hand touch object k with every object at ``q`` (either face unless ``sign``)?"""
        qs = np.asarray(q, float)[None, :]
        signs = (sign,) if sign else (1, -1)
        return any(bool(self._valid_contacts(k, sg, qs, angle).any()) for sg in signs)

    # -- push chains ---------------------------------------------------------------------
    def push(self, j: int, sign: int, q0, angle: float = DEFAULT_ANGLE) -> tuple[np.ndarray, str]:
        """Push object j toward ``sign`` as far as the hand can follow; returns (final q of all, why it stops)."""
        q0 = np.asarray(q0, float)
        m = len(q0)
        ahead = list(range(j + 1, m)) if sign > 0 else list(range(j - 1, -1, -1))
        # the farthest q_j the rails allow: every object the chain would carry must stay on its rail
        end = self.limits[j, 1] if sign > 0 else self.limits[j, 0]
        off, blocker = 0.0, j
        prev = j
        for i in ahead:
            off += self.half[prev] + self.half[i]
            lim = self.limits[i, 1] - off if sign > 0 else self.limits[i, 0] + off
            if (sign > 0 and lim < end) or (sign < 0 and lim > end):
                end, blocker = lim, i
            prev = i
        span = max(sign * (end - q0[j]), 0.0)
        steps = np.append(np.arange(0.0, span, Q_STEP), span)
        qs = np.repeat(q0[None, :], len(steps), axis=0)
        qs[:, j] = q0[j] + sign * steps
        prev = j
        for i in ahead:  # carried along once the chain closes up
            gap = self.half[prev] + self.half[i]
            qs[:, i] = np.maximum(q0[i], qs[:, prev] + gap) if sign > 0 else np.minimum(q0[i], qs[:, prev] - gap)
            prev = i
        ok = self._valid_contacts(j, sign, qs, angle).any(axis=1)
        if not ok[0]:
            face = "lower" if sign > 0 else "upper"
            return q0, f"the hand cannot touch the {face}-q side of {self._name(j)} where it is"
        stop = len(ok) if ok.all() else int(np.argmin(ok))
        final = qs[stop - 1]
        if stop == len(ok):
            why = (f"{self._name(blocker)} reaches its rail limit" if span > 0 or blocker != j
                   else f"{self._name(j)} is at its rail limit")
        else:
            why = f"the hand cannot follow {self._name(j)} in contact past q = {final[j]:.3f}"
        return final, why

    def interval(self, k: int, q0, *, angle: float = DEFAULT_ANGLE) -> Interval:
        """Object k's reachable interval from the state ``q0`` (every object's q)."""
        q0 = np.asarray(q0, float)
        out = {}
        for sign in (1, -1):
            best, why, pusher = q0[k], f"nothing can push {self._name(k)} toward {'higher' if sign > 0 else 'lower'} q", None
            reasons = []
            for j in (range(k + 1) if sign > 0 else range(k, len(q0))):
                final, stop = self.push(j, sign, q0, angle)
                reasons.append(stop)
                if sign * (final[k] - best) > 1e-12:
                    best, why, pusher = final[k], stop, j
            if pusher is None and reasons:
                why += f" ({reasons[-1] if sign > 0 else reasons[0]})"
            out[sign] = (float(best), why, pusher)
        return Interval(lo=out[-1][0], hi=out[1][0], lo_why=out[-1][1], hi_why=out[1][1],
                        pusher_lo=out[-1][2], pusher_hi=out[1][2])

    # -- verdicts --------------------------------------------------------------------------
    def object_target(self, k: int, value: float, q0, *, angle: float = DEFAULT_ANGLE) -> Verdict:
        """Can object k be brought to q = ``value`` from the state ``q0``?"""
        lo, hi = self.limits[k]
        name = self._name(k)
        if not lo <= value <= hi:
            return Verdict(False, "rail_limit", f"{name} cannot reach q = {value:.3f}: its rail is [{lo:g}, {hi:g}]")
        iv = self.interval(k, q0, angle=angle)
        detail = {"interval": [iv.lo, iv.hi]}
        if value > iv.hi + 1e-12:
            return Verdict(False, "push_chain", f"{name} can be pushed up to q = {iv.hi:.3f} only: {iv.hi_why}", detail)
        if value < iv.lo - 1e-12:
            return Verdict(False, "push_chain", f"{name} can be pushed down to q = {iv.lo:.3f} only: {iv.lo_why}", detail)
        return Verdict(True, detail=detail)

    def hand_target(self, point, hand0, q0) -> Verdict:
        """Can the hand centre be brought to ``point`` from ``hand0`` with the objects at ``q0``?"""
        p = np.asarray(point, float)
        if not bool(self.ws.contains(p)):
            return Verdict(False, "arm_reach", f"the arm cannot put its hand at {_fmt(p)} within its joint limits",
                           {"distance": float(self.ws.distance_outside(p))})
        s, t = self.rail(p)
        for i, q in enumerate(np.asarray(q0, float)):
            if self.clearance(i, s, t, q) < 0:
                return Verdict(False, "inside_object", f"the hand at {_fmt(p)} would overlap {self._name(i)} where it is")
        if not self._connected(p, np.asarray(hand0, float), np.asarray(q0, float)):
            return Verdict(False, "walled_off", f"the objects cut the hand's way to {_fmt(p)}")
        return Verdict(True)

    def target(self, target: dict[int, float], y_true) -> Verdict:
        """A target by true (unpermuted) observation index: {0: x, 1: y} or {2 + k: q}."""
        y = np.asarray(y_true, float)
        keys = sorted(target)
        if keys == [0, 1]:
            return self.hand_target([target[0], target[1]], y[:2], y[2:])
        if len(keys) == 1 and 2 <= keys[0] < len(y):
            return self.object_target(keys[0] - 2, float(target[keys[0]]), y[2:])
        raise InvalidInputError("the oracle decides one group: the hand {0, 1} or one object {2 + k}")

    # -- helpers ------------------------------------------------------------------------------
    def free_mask(self, q0) -> np.ndarray:
        """The Cartesian raster of W minus the cells where the hand would overlap an object."""
        xs, ys, mask = self.ws.grid()
        gx, gy = np.meshgrid(xs, ys, indexing="ij")
        s, t = self.rail(np.stack([gx, gy], axis=-1))
        free = mask.copy()
        for i, q in enumerate(q0):
            free &= self.clearance(i, s, t, q) >= 0
        return free

    def _connected(self, p, h0, q0) -> bool:
        from scipy.ndimage import binary_dilation, label

        free = self.free_mask(q0)
        lab, _ = label(free)
        a = self._component(lab, p)
        b = self._component(lab, h0)
        if a == 0 or b == 0:  # a point on the raster's boundary: look one cell around
            lab = label(binary_dilation(free))[0]
            a, b = self._component(lab, p), self._component(lab, h0)
        return a != 0 and a == b

    def _component(self, lab, p) -> int:
        i, j = self.ws.cell_of(p)
        win = lab[max(i - 1, 0):i + 2, max(j - 1, 0):j + 2]
        vals = win[win > 0]
        return int(np.bincount(vals).argmax()) if vals.size else 0

    def _name(self, k: int) -> str:
        return self.scene.objects[k].name


def _fmt(p) -> str:
    return "[" + ", ".join(f"{v:.3f}" for v in np.ravel(p)) + "]"


__all__ = ["Feasibility", "Interval", "Verdict", "CELL", "DEFAULT_ANGLE", "GENEROUS_ANGLE"]
