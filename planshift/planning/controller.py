"""Closed-loop control through the planned modes (paper Alg. II step 4; DESIGN point 11).

Each step reads y and θ, decides a displacement in the current planning
space — the β-normalised step toward the current subgoal (Alg. II (c)-i) —
and turns it into Δθ down the chain (III.11) with mode keeping (Algorithm I
with the direction given).  Subgoals: the via point of the next transition
(approached from outside and around the objects, :mod:`planshift.planning.approach`),
then "into" the boundary until the next group moves, and in the target mode the target.

What moved is judged with mode discovery's noise model, and the target group's value
is filtered (:mod:`planshift.planning.monitor`), so that a push slower than the noise is
not taken for a lost contact and a noisy reading does not push past the target.  A mode
whose moving groups include the planned chain counts as the planned mode (a box that
pushes the disc along still moves the box).

Recovery (ours; DESIGN 11).  When a transition does not happen where planned — the
contact slipped, the hand bumped an object on the way, progress stalled — the controller
backs off (the hand moves out along the contact normal, or back the way it came) and
re-plans from the current observation, which approaches again from outside and around
the objects.  There is no fixed number of re-plans: it gives up, with the reason, when
the step budget is spent or when several recoveries in a row brought the target no closer.

Braking (ours).  Near the target a push slows down in proportion to the distance left and
to what the object is seen to make of the commanded push, the hand's catch-up capped
(:mod:`planshift.planning.braking`): a one-way push past its target is final.

Going around in joint space (ours).  A straight hand step through III.11 can stall where a
joint sits at the end of its observed range: the hand is then held in a corner of the joint
range although the waypoint is reachable in another posture.  When a commanded hand step is
blocked so (the learned kinematics of the exact joint angles says the hand would hardly
follow it), the controller moves the joints straight toward a posture that puts the hand on
the waypoint (:class:`planshift.learning.reach_chain.HandReach` over the observed range),
provided the hand's predicted path on the way keeps out of the objects' polygons.
"""
from __future__ import annotations

import numpy as np

from planshift.planning.approach import obstacles, route, staging_point
from planshift.planning.braking import PushBrake
from planshift.errors import UnreachableTargetError
from planshift.mapping.chain import ChainMotion
from planshift.planning.monitor import MotionMonitor, TargetFilter
from planshift.planning.planner import Plan, plan as make_plan

STAGING = 0.05
BACKOFF = 0.06      # how far the hand backs off before it re-plans
MAX_FUTILE = 4      # recoveries in a row that bring the target no closer, before giving up
TOUCH_TRAVEL = 0.15  # the hand moves at most this far past the via point waiting for the object to move
BLOCKED = 0.25      # a hand step realising less than this share of the commanded one is blocked


class Controller:
    """Stateful closed loop for one plan.  ``step(observation, joints)`` returns the next Δθ.

    Parameters
    ----------
    model, plan : the learned model and a plan from :func:`planshift.planning.planner.plan`.
    tol : success when every target variable's estimate is within ``tol``.
    max_steps : give-up bound on control steps.
    max_replans : an optional fixed bound on re-plans (None: recoveries end when futile).
    speed : factor on the steps β of the model's settings (learning's frontier pushes go faster).
    brake : slow a push down near its target (:mod:`planshift.planning.braking`).  Default: unless ``speed`` > 1 —
        learning's frontier pushes aim past the data, where an overshoot is no harm.
    """

    def __init__(self, model, plan: Plan, *, tol: float = 0.004, max_steps: int = 600,
                 max_replans: int | None = None, speed: float = 1.0, brake: bool | None = None) -> None:
        self.model, self.plan = model, plan
        self.brake = speed <= 1.0 if brake is None else bool(brake)
        self.tol, self.max_steps, self.max_replans = tol, max_steps, max_replans
        st = model.settings
        self.hand_step, self.object_step = speed * st.hand_step, speed * st.object_step
        self.motion = ChainMotion(model)
        self.monitor = MotionMonitor(model)
        self.steps = 0
        self.replans = 0
        self.modes_seen: list[list[int]] = []
        self._filter: TargetFilter | None = None
        self._cmd = None          # displacement of the target group commanded last step
        self._hand_prev = None
        self._futile, self._best_error = 0, np.inf
        self._jgoal = None        # (waypoint, posture): going around in joint space toward it
        self.detours = 0          # joint-space detours begun
        self.push = PushBrake(model, self.object_step)
        self._reset_stage()

    # -- state -----------------------------------------------------------------------------
    def _reset_stage(self) -> None:
        self.k = 0                 # index into the chain: groups chain[0..k] are moving
        self.chain = list(self.plan.chain) or self.model.chain(self.plan.group)
        self.sub = "route"         # route → touch → (next k) … → target; backoff before a re-plan
        self.ways = None
        self.anchors: dict = {}
        self.best, self.since, self.unseen, self.touch_travel = np.inf, 0, 0, 0.0
        self._jgoal = None
        self.push.reset()
        if len(self.chain) == 1:
            self.sub = "target"

    def _recover(self, y, why: str, away=None) -> dict | None:
        """Back off (the hand moves ``away``, or back the way it came), then re-plan — or give up."""
        err = self.error()
        if err < self._best_error - 0.002:
            self._best_error, self._futile = err, 0
        else:
            self._futile += 1
        if self.max_replans is not None and self.replans >= self.max_replans:  # counts the re-plans made
            return {"done": True, "success": False, "reason": f"gave up after {self.max_replans} re-plans ({why})"}
        if self._futile > MAX_FUTILE:
            return {"done": True, "success": False,
                    "reason": f"gave up: the target came no closer over the last {MAX_FUTILE} recoveries ({why})"}
        self.replans += 1
        hand = y[self.model.groups[0]]
        if away is None and self._hand_prev is not None:
            away = self._hand_prev - hand
        self._why = why
        if away is None or float(np.linalg.norm(away)) < 1e-9:
            return self._replan(y)
        self.sub, self._back = "backoff", 0
        self.ways = [hand + BACKOFF * np.asarray(away, float) / float(np.linalg.norm(away))]
        return None

    def _replan(self, y) -> dict | None:
        try:
            self.plan = make_plan(self.model, observation=y, joints=self._theta, target=self.plan.target)
        except UnreachableTargetError as exc:
            return {"done": True, "success": False, "reason": f"re-plan refused: {exc.reason}"}
        self._reset_stage()
        return None

    def error(self, y=None) -> float:
        """Largest distance of the target variables from the target (their filtered estimate)."""
        if self._filter is None:
            if y is None:
                return np.inf
            return float(max(abs(y[i] - v) for i, v in self.plan.target.items()))
        return float(np.max(np.abs(self._filter.x - self._goal)))

    # -- state, to continue elsewhere ----------------------------------------------------------------
    def to_state(self) -> dict:
        """Everything that changes while stepping, as JSON-safe values (floats kept exactly).

        With the model and the plan it started from, :meth:`from_state` rebuilds a controller whose
        next steps are exactly this one's: the service stores it after every step, so that any
        replica can take the next one.
        """
        def arr(v):
            return None if v is None else [float(x) for x in np.ravel(v)]

        def num(v):
            return None if v is None or not np.isfinite(v) else float(v)

        f = self._filter
        return {
            "plan": _plain(self.plan.to_dict()) if self.replans > 0 else None,
            "steps": self.steps, "replans": self.replans, "modes_seen": self.modes_seen,
            "k": self.k, "sub": self.sub,
            "ways": None if self.ways is None else [arr(w) for w in self.ways],
            "anchors": [[int(g), arr(a), arr(b)] for g, (a, b) in self.anchors.items()],
            "best": num(self.best), "since": self.since, "unseen": self.unseen,
            "touch_travel": float(self.touch_travel), "touch_from": num(getattr(self, "_touch_from", None)),
            "touch_n": arr(getattr(self, "_touch_n", None)), "back": getattr(self, "_back", 0),
            "why": getattr(self, "_why", None),
            "monitor": {"prev": arr(self.monitor._prev), "rest": [[float(v) for v in r] for r in self.monitor._rest]},
            "filter": None if f is None else {"x": arr(f.x), "p": arr(f.p)},
            "cmd": arr(self._cmd), "hand_prev": arr(self._hand_prev),
            "futile": self._futile, "best_error": num(self._best_error),
            "jgoal": None if self._jgoal is None else [arr(self._jgoal[0]), arr(self._jgoal[1])],
            "detours": self.detours,
            "push": self.push.to_state(),
        }

    @classmethod
    def from_state(cls, model, plan: Plan, state: dict, **kwargs) -> "Controller":
        """The controller :meth:`to_state` described; ``plan`` is the one it was first made with."""
        def arr(v):
            return None if v is None else np.asarray(v, float)

        start = Plan.from_dict(state["plan"]) if state.get("plan") else plan
        ctl = cls(model, start, **kwargs)
        ctl.steps, ctl.replans = int(state["steps"]), int(state["replans"])
        ctl.modes_seen = [list(m) for m in state["modes_seen"]]
        ctl.k, ctl.sub = int(state["k"]), str(state["sub"])
        ctl.ways = None if state["ways"] is None else [arr(w) for w in state["ways"]]
        ctl.anchors = {int(g): (arr(a), arr(b)) for g, a, b in state["anchors"]}
        ctl.best = np.inf if state["best"] is None else float(state["best"])
        ctl.since, ctl.unseen = int(state["since"]), int(state["unseen"])
        ctl.touch_travel = float(state["touch_travel"])
        if state.get("touch_from") is not None:
            ctl._touch_from = float(state["touch_from"])
        if state.get("touch_n") is not None:
            ctl._touch_n = arr(state["touch_n"])
        ctl._back = int(state.get("back", 0))
        if state.get("why") is not None:
            ctl._why = str(state["why"])
        mon = state["monitor"]
        ctl.monitor._prev = arr(mon["prev"])
        ctl.monitor._rest = [list(map(float, r)) for r in mon["rest"]]
        if state["filter"] is not None:
            idx = model.groups[ctl.plan.group]
            ctl._goal = np.array([ctl.plan.target[i] for i in idx])
            ctl._filter = TargetFilter(model.discovery.noise_[idx], state["filter"]["x"])
            ctl._filter.p = arr(state["filter"]["p"])
        ctl._cmd, ctl._hand_prev = arr(state["cmd"]), arr(state["hand_prev"])
        ctl._futile = int(state["futile"])
        ctl._best_error = np.inf if state["best_error"] is None else float(state["best_error"])
        ctl.detours = int(state.get("detours", 0))
        ctl.push.load_state(state.get("push"))
        if state.get("jgoal") is not None:
            ctl._jgoal = (arr(state["jgoal"][0]), arr(state["jgoal"][1]))
        return ctl

    # -- one step ------------------------------------------------------------------------------
    def step(self, observation, joints) -> dict:
        m = self.model
        y = np.asarray(observation, float)
        theta = np.asarray(joints, float)
        self._theta = theta
        mode = self.monitor.update(y)
        idx = m.groups[self.plan.group]
        if self._filter is None:
            self._goal = np.array([self.plan.target[i] for i in idx])
            self._filter = TargetFilter(m.discovery.noise_[idx], y[idx])
        else:
            moved_alone = self._cmd is None and mode is not None and self.plan.group in m.mode_groups(mode)
            if moved_alone:  # moved although not driven (pushed along, bumped): follow the readings
                self._filter = TargetFilter(m.discovery.noise_[idx], y[idx])
            else:
                self._filter.update(y[idx], self._cmd)
        self._cmd = None
        if mode is not None and (not self.modes_seen or self.modes_seen[-1] != m.mode_groups(mode)):
            self.modes_seen.append(m.mode_groups(mode))
        out = {"mode": m.mode_groups(mode) if mode is not None else None, "stage": self.sub, "replans": self.replans}
        if self.error() <= self.tol and self.sub == "target":
            return {**out, "dtheta": [0.0] * len(theta), "done": True, "success": True}
        self.steps += 1
        if self.steps > self.max_steps:
            return {**out, "dtheta": [0.0] * len(theta), "done": True, "success": False,
                    "reason": f"target not reached within {self.max_steps} steps"}
        verdict = self._advance(y, theta, mode)
        out["replans"] = self.replans  # a re-plan may have happened just now
        if verdict is not None:
            return {**out, "dtheta": [0.0] * len(theta), **verdict}
        dtheta = self._act(y, theta)
        self._hand_prev = y[m.groups[0]].copy()
        return {**out, "stage": self.sub, "dtheta": [float(v) for v in dtheta], "done": False}

    def _wrong_way(self, y, k: int, depth: int) -> bool:
        """Did a group that started moving go against its planned push (the wrong face was touched)?"""
        m = self.model
        for j in range(k, depth):
            v = self.plan.via_points[j] if j < len(self.plan.via_points) else None
            if v is None or not any(v.get("direction", [])):
                continue
            moved = y[m.groups[self.chain[j + 1]]] - np.asarray(v["pushed_at_plan"], float)
            if float(moved @ np.asarray(v["direction"], float)) < 0:
                return True
        return False

    def _depth(self, mode) -> int:
        """The deepest k such that the chain's groups 0..k all move in ``mode`` (−1: not even the hand)."""
        gs = set(self.model.mode_groups(mode))
        k = -1
        while k + 1 < len(self.chain) and self.chain[k + 1] in gs:
            k += 1
        return k

    def _advance(self, y, theta, mode) -> dict | None:
        m = self.model
        chain, k = self.chain, self.k
        if self.sub == "backoff":
            self._back += 1
            if np.linalg.norm(y[m.groups[0]] - self.ways[0]) < 0.01 or self._back > 8:
                return self._replan(y)
            return None
        depth = self._depth(mode) if mode is not None else None
        outside = mode is not None and not set(m.mode_groups(mode)) <= set(chain)
        if self.sub in ("route", "touch"):
            # the planned transition happened — possibly straight into a deeper mode of the
            # chain (the object was already touching the next one): skip to that stage
            if depth is not None and depth > k and not self._wrong_way(y, k, depth):
                for j in range(k, depth):
                    lower, nxt = chain[j], chain[j + 1]
                    self.anchors[lower] = (y[m.groups[lower]].copy(), y[m.groups[nxt]].copy())
                self.k = depth
                self.sub = "target" if self.k == len(chain) - 1 else "route"
                self.ways, self.best, self.since, self.unseen, self.touch_travel = None, np.inf, 0, 0, 0.0
                return None
            if outside or (depth is not None and depth > k):  # touched the wrong group, or the wrong face
                return self._recover(y, "an unplanned transition happened on the way")
            if self.sub == "touch" and self.touch_travel > TOUCH_TRAVEL + self._touch_from:
                return self._recover(y, "the planned transition did not happen", away=self._touch_n)
        if (self.sub == "target" and len(chain) > 1) or (self.sub in ("route", "touch") and k > 0):
            # pushing: the chain up to the tip must be seen moving; a slow push may go unseen
            # a few steps under noise (MotionMonitor.patience)
            need = len(chain) - 1 if self.sub == "target" else k
            if depth is not None and depth >= need:
                self.unseen = 0
            else:
                self.unseen += 1
                # a braked push near the target is slower, so it may go unseen longer
                if self.unseen >= self.monitor.patience(min(self.object_step, self.push.size)):
                    n = self.plan.via_points[0]["normal"] if self.plan.via_points else None
                    return self._recover(y, "the planned mode was lost", away=n)
        # progress watchdog
        d = self._distance(y)
        if d < self.best - 0.002:
            self.best, self.since = d, 0
        else:
            self.since += 1
            if self.since > 25:
                return self._recover(y, "no progress")
        return None

    def _distance(self, y) -> float:
        if self._jgoal is not None:  # going around in joint space: the posture is what comes closer
            return float(np.max(np.abs(self._jgoal[1] - self._theta)))
        if self.sub == "target":
            return self.error()
        if self.sub == "route" and self.ways:
            return float(np.linalg.norm(y[self.model.groups[self.chain[self.k]]] - self.ways[0]))
        return -self.touch_travel  # touch: moving into the face is progress; TOUCH_TRAVEL bounds it

    def _act(self, y, theta) -> np.ndarray:
        m, st = self.model, self.model.settings
        chain, k = self.chain, self.k
        tip = chain[k]
        ytip = y[m.groups[tip]]
        beta = self.hand_step if tip == 0 else self.object_step
        if self.sub == "backoff":
            d = self.ways[0] - y[m.groups[0]]
            dist = float(np.linalg.norm(d))
            return self.motion.step(y, theta, 0, d / max(dist, 1e-12) * min(self.hand_step, dist), keep=False).dtheta
        if self.sub == "target":
            if tip == self.plan.group:
                ytip = self._filter.x.copy()  # the estimate, not the noisy reading
            d = np.array([self.plan.target[i] for i in m.groups[tip]]) - ytip
            dist = float(np.linalg.norm(d))
            if tip == 0 and self.ways is None:  # the hand alone: around the objects it could touch
                self.ways = self._hand_route(y, ytip + d)
            if tip == 0 and self.ways:
                w = self.ways[0]
                if np.linalg.norm(w - ytip) < 0.01 and len(self.ways) > 1:
                    self.ways = self.ways[1:]
                d = self.ways[0] - ytip
                dist = float(np.linalg.norm(d))
            size = min(beta, dist)  # Alg. II (c)-i
            if tip != 0 and tip == self.plan.group and self.brake:
                size = self.push.length(dist, beta, finish=2 * self.tol)
            step = d / max(dist, 1e-12) * size
            if tip == 0 and self._jgoal is not None:
                dth = self._around(y, theta, ytip + d, step, None)
                if dth is not None:  # the filter's motion model: where the kinematics puts the hand
                    self._cmd = m.kin.predict(theta + dth) - m.kin.predict(theta)
                    return dth
            r = self.motion.step(y, theta, tip, step, anchors=self.anchors, chain=self.chain,
                                 allow_touch=self._in_the_way(y, tip, ytip + d) if tip != 0 else frozenset())
            if tip != 0 and tip == self.plan.group and self.brake and size < beta:
                r = self.push.cap(self.chain, theta, r, step)
            if tip == 0:
                dth = self._around(y, theta, ytip + d, step, r.dtheta)
                if dth is not None:
                    self._cmd = m.kin.predict(theta + dth) - m.kin.predict(theta)
                    return dth
            if tip == self.plan.group:
                self._cmd = r.dy[tip] * (self.push.gain() if self.brake else 1.0)  # what the push is seen to make of it
                if tip != 0 and self.brake:
                    u = d / max(dist, 1e-12)
                    self.push.record(float(r.dy[tip] @ u), y[m.groups[tip]], u)
            return r.dtheta
        v = self.plan.via_points[k]
        b = m.boundary_between(tip, chain[k + 1])
        # Alg. II (b): the via point moves with the object it is on (k† from the current y)
        point = np.asarray(v["point"]) + self._object_shift(b, y, v)
        n = np.asarray(v["normal"])
        if self.sub == "route":
            if self.ways is None:
                if tip == 0:
                    self.ways = route(m, ytip, staging_point(m, b, y, point, n, STAGING), obstacles(m, y))
                else:
                    self.ways = [point + STAGING * n]
            d = self.ways[0] - ytip
            dist = float(np.linalg.norm(d))
            # an object cannot be pulled back: one that passed its staging point is there
            passed = tip != 0 and len(self.ways) == 1 and float(d @ n) >= 0
            if dist < (0.01 if tip == 0 else 0.003) or passed:
                self.ways = self.ways[1:]
                self.best, self.since = np.inf, 0
                if not self.ways:
                    self.sub = "touch"
                    self._touch_n = n
                    self._touch_from = float(np.linalg.norm(ytip - point))  # the staging point's distance
            step = d / max(dist, 1e-12) * min(beta, dist)
            if tip == 0 and self.ways:
                dth = self._around(y, theta, self.ways[0], step, None)
                if dth is not None:
                    return dth
            dth = self.motion.step(y, theta, tip, step, keep=tip != 0, anchors=self.anchors, chain=self.chain).dtheta
            if tip == 0 and self.ways:
                return self._around(y, theta, self.ways[0], step, dth, fallback=dth)
            return dth
        # touch: into the boundary until the next group moves
        self.touch_travel += 0.5 * beta
        return self.motion.step(y, theta, tip, -0.5 * beta * self._touch_n, chain=self.chain,
                                allow_touch=frozenset({chain[k + 1]}), anchors=self.anchors).dtheta

    def _around(self, y, theta, way, step, dtheta, *, fallback=None):
        """The joint step going around toward ``way`` in joint space, or ``fallback``.

        With ``dtheta`` None: continue a detour already begun toward this waypoint.  Otherwise
        ``dtheta`` is the III.11 step for the hand step ``step``; a detour begins when the learned
        kinematics says the hand would follow less than BLOCKED of it (a joint at the end of its
        observed range holds it) and a posture on the waypoint can be reached without the hand's
        predicted path entering an object.
        """
        m = self.model
        way = np.asarray(way, float)
        if dtheta is None:
            if self._jgoal is None or not np.allclose(self._jgoal[0], way):
                self._end_detour()
                return fallback
            return self._joint_step(theta)
        self._jgoal = None
        size = float(np.linalg.norm(step))
        if size < 0.25 * self.hand_step:
            return fallback
        done = m.kin.predict(theta + np.asarray(dtheta, float)) - m.kin.predict(theta)
        if float(done @ step) / size >= BLOCKED * size:
            return fallback
        goal = self._posture_for(y, theta, way)
        if goal is None:
            return fallback
        self._jgoal = (way.copy(), goal)
        self.detours += 1
        self.best, self.since = np.inf, 0
        return self._joint_step(theta)

    def _posture_for(self, y, theta, way):
        """Joint angles in the observed range putting the hand on ``way``, reached by a straight
        joint-space move whose predicted hand path keeps out of every object's polygon (or None)."""
        from planshift.learning.reach_chain import HAND_TOL, hand_reach
        from planshift.planning.approach import _inside, segment_hits

        m = self.model
        goal, miss = hand_reach(m).solve(way)
        if miss > HAND_TOL:
            return None
        path = m.kin.predict(theta[None, :] + np.linspace(0.0, 1.0, 25)[:, None] * (goal - theta)[None, :])
        hand = y[m.groups[0]]
        for poly in obstacles(m, y):
            if _inside(hand, poly):  # touching it now: leaving is not entering
                continue
            if any(segment_hits(a, b, poly) for a, b in zip(path[:-1], path[1:])):
                return None
        return goal

    def _end_detour(self) -> None:
        if self._jgoal is not None:  # progress is measured in the hand's space again
            self._jgoal = None
            self.best, self.since = np.inf, 0

    def _joint_step(self, theta) -> np.ndarray:
        """One step of at most the scene's joint step straight toward the detour's posture."""
        d = self._jgoal[1] - theta
        top = float(np.max(np.abs(d)))
        lim = float(self.model.scene.max_joint_step)
        if top < 1e-3:
            self._end_detour()
        return d * min(1.0, lim / max(top, 1e-12))

    def _in_the_way(self, y, tip, goal) -> frozenset:
        """The groups the tip must push along to reach ``goal``: those whose observed contact
        with the tip, at their present position, lies between the tip and the goal."""
        m = self.model
        out = set()
        now = y[m.groups[tip]]
        for h in m.pushed_by(tip):
            b = m.boundary_between(tip, h)
            if b is None or m.map_between(tip, h) is None or b.contact_x is None or not len(b.contact_x):
                continue
            c = np.median(b.contacts_now(y[b.pushed_cols], m.map_between(tip, h)), axis=0)
            if float((c - now) @ (np.asarray(goal) - c)) > 0:
                out.add(h)
        return frozenset(out)

    def _object_shift(self, b, y, v) -> np.ndarray:
        """How far the via point moved since planning because its object moved (III.11)."""
        at_plan = np.asarray(v["pushed_at_plan"], float)
        delta = y[b.pushed_cols] - at_plan
        if not np.any(delta):
            return np.zeros(len(b.pusher_cols))
        return self.model.map_between(b.pusher, b.pushed).dfollow(delta)

    def _hand_route(self, y, goal):
        return route(self.model, y[self.model.groups[0]], goal, obstacles(self.model, y), margin=0.06)


def rollout(model, *, target, seed: int, scene=None, max_steps: int = 600) -> dict:
    """Plan and execute in the DART world from the scene's initial state drawn with ``seed``.

    Returns the result of ``planshift run``: success, final_error, steps, mode_sequence,
    replans, the plan, the trajectory of (true) observations, and per step the joint angles
    (``joint_trajectory``) and the mode the controller classified (``mode_trajectory``: the
    groups that moved into that step, None for the start and still steps) — what the HTML replay
    (:func:`planshift.figures.replay.replay_html`) animates.

    Raises
    ------
    UnreachableTargetError : the planner refuses the target (no motion is made).
    """
    from planshift.world.simulator import World

    world = World(scene if scene is not None else model.scene)
    obs = world.reset(seed=seed)
    p = make_plan(model, observation=obs.y, joints=obs.theta, target=target)
    ctl = Controller(model, p, max_steps=max_steps)
    perm = np.array(world.scene.observation.permutation or list(range(world.scene.n_observations)))
    traj = [obs.y_true[perm].tolist()]
    joints = [obs.theta.tolist()]
    modes: list = [None]
    result = None
    while True:
        r = ctl.step(obs.y, obs.theta)
        if len(modes) < len(traj):  # the mode of the step that led to the current observation
            modes.append(r.get("mode"))
        if r["done"]:
            result = r
            break
        obs = world.step(r["dtheta"])
        traj.append(obs.y_true[perm].tolist())
        joints.append(obs.theta.tolist())
    y_true = obs.y_true[perm]
    err = float(max(abs(y_true[i] - v) for i, v in ctl.plan.target.items()))
    return {
        "success": bool(result.get("success")) and err <= 0.01,
        "final_error": err,
        "steps": ctl.steps,
        "mode_sequence": ctl.modes_seen,
        "planned_mode_sequence": p.mode_sequence,
        "replans": ctl.replans,
        "reason": result.get("reason"),
        "plan": p.to_dict(),
        "trajectory": traj,
        "joint_trajectory": joints,
        "mode_trajectory": modes,
    }


def _plain(v):
    """``v`` with numpy arrays and scalars as lists and Python numbers, tuples as lists."""
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if hasattr(v, "tolist"):
        return _plain(v.tolist())
    return v
