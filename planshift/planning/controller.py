"""Closed-loop control through the planned modes (paper Alg. II step 4; DESIGN point 11).

Each step reads y and θ, decides a displacement in the current planning
space — the β-normalised step toward the current subgoal (Alg. II (c)-i) —
and turns it into Δθ down the chain (III.11) with mode keeping (Algorithm I
with the direction given).  Subgoals: the via point of the next transition
(approached from outside, :mod:`planshift.planning.approach`), then "into" the
boundary until the next group moves, and in the target mode the target.
When the planned mode is lost (contact slipped) or progress stalls, the
controller re-plans from the current observation; it gives up with a reason
after a bounded number of steps or re-plans.
"""
from __future__ import annotations

import numpy as np

from planshift.planning.approach import contact_region, object_disc, route
from planshift.errors import UnreachableTargetError
from planshift.mapping.chain import ChainMotion
from planshift.planning.planner import Plan, plan as make_plan

STAGING = 0.05


class Controller:
    """Stateful closed loop for one plan.  ``step(observation, joints)`` returns the next Δθ.

    Parameters
    ----------
    model, plan : the learned model and a plan from :func:`planshift.planning.planner.plan`.
    tol : success when every target variable is within ``tol``.
    max_steps, max_replans : give-up bounds.
    """

    def __init__(self, model, plan: Plan, *, tol: float = 0.004, max_steps: int = 600, max_replans: int = 8) -> None:
        self.model, self.plan = model, plan
        self.tol, self.max_steps, self.max_replans = tol, max_steps, max_replans
        self.motion = ChainMotion(model)
        self.steps = 0
        self.replans = 0
        self.modes_seen: list[list[int]] = []
        self._y_prev = None
        self._reset_stage()

    # -- state -----------------------------------------------------------------------------
    def _reset_stage(self) -> None:
        self.k = 0                 # index into the chain: groups chain[0..k] are moving
        self.chain = self.model.chain(self.plan.group)
        self.sub = "route"         # route → touch → (next k) … → target
        self.ways = None
        self.anchors: dict = {}
        self.best, self.since, self.lost = np.inf, 0, 0
        if len(self.chain) == 1:
            self.sub = "target"

    def _replan(self, y, theta, why: str) -> dict | None:
        if self.replans >= self.max_replans:  # ``replans`` counts the re-plans made, never more
            return {"done": True, "success": False, "reason": f"gave up after {self.max_replans} re-plans ({why})"}
        self.replans += 1
        try:
            self.plan = make_plan(self.model, observation=y, joints=theta, target=self.plan.target)
        except UnreachableTargetError as exc:
            return {"done": True, "success": False, "reason": f"re-plan refused: {exc.reason}"}
        self._reset_stage()
        return None

    def error(self, y) -> float:
        return float(max(abs(y[i] - v) for i, v in self.plan.target.items()))

    # -- state, to continue elsewhere ----------------------------------------------------------------
    def to_state(self) -> dict:
        """Everything that changes while stepping, as JSON-safe values (floats kept exactly).

        With the model and the plan it started from, :meth:`from_state` rebuilds a controller whose
        next steps are exactly this one's: the service stores it after every step, so that any
        replica can take the next one.
        """
        def arr(v):
            return None if v is None else [float(x) for x in np.ravel(v)]

        replanned = self.replans > 0
        return {
            "plan": _plain(self.plan.to_dict()) if replanned else None,
            "steps": self.steps, "replans": self.replans, "modes_seen": self.modes_seen,
            "y_prev": arr(self._y_prev), "k": self.k, "sub": self.sub,
            "ways": None if self.ways is None else [arr(w) for w in self.ways],
            "anchors": [[int(g), arr(a), arr(b)] for g, (a, b) in self.anchors.items()],
            "best": None if not np.isfinite(self.best) else float(self.best),
            "since": self.since, "lost": self.lost,
            "touch_n": arr(getattr(self, "_touch_n", None)),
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
        ctl._y_prev = arr(state["y_prev"])
        ctl.k, ctl.sub = int(state["k"]), str(state["sub"])
        ctl.ways = None if state["ways"] is None else [arr(w) for w in state["ways"]]
        ctl.anchors = {int(g): (arr(a), arr(b)) for g, a, b in state["anchors"]}
        ctl.best = np.inf if state["best"] is None else float(state["best"])
        ctl.since, ctl.lost = int(state["since"]), int(state["lost"])
        if state.get("touch_n") is not None:
            ctl._touch_n = arr(state["touch_n"])
        return ctl

    # -- one step ------------------------------------------------------------------------------
    def step(self, observation, joints) -> dict:
        m = self.model
        y = np.asarray(observation, float)
        theta = np.asarray(joints, float)
        mode = m.classify(self._y_prev, y) if self._y_prev is not None else None
        self._y_prev = y.copy()
        if mode is not None and (not self.modes_seen or self.modes_seen[-1] != m.mode_groups(mode)):
            self.modes_seen.append(m.mode_groups(mode))
        out = {"mode": m.mode_groups(mode) if mode is not None else None, "stage": self.sub, "replans": self.replans}
        if self.error(y) <= self.tol and self.sub == "target":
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
        return {**out, "stage": self.sub, "dtheta": [float(v) for v in dtheta], "done": False}

    def _advance(self, y, theta, mode) -> dict | None:
        m = self.model
        chain, k = self.chain, self.k
        if self.sub in ("route", "touch"):
            # the planned transition happened — possibly straight into a deeper mode of the
            # chain (the object was already touching the next one): skip to that stage
            deeper = [j for j in range(k + 1, len(chain)) if mode is not None and mode == m.tip_mode(chain[j])]
            if deeper:
                for j in range(k, deeper[0]):
                    lower, nxt = chain[j], chain[j + 1]
                    self.anchors[lower] = (y[m.groups[lower]].copy(), y[m.groups[nxt]].copy())
                self.k = deeper[0]
                self.sub = "target" if self.k == len(chain) - 1 else "route"
                self.ways, self.best, self.since, self.lost = None, np.inf, 0, 0
                return None
            if mode is not None and mode != m.tip_mode(chain[k]) and self.sub == "route":
                return self._replan(y, theta, "an unplanned transition happened on the way")
        else:
            if mode is not None and mode != m.tip_mode(chain[-1]):
                self.lost += 1
                if self.lost >= 3:
                    return self._replan(y, theta, "the planned mode was lost")
            elif mode is not None:
                self.lost = 0
        # progress watchdog
        d = self._distance(y)
        if d < self.best - 0.002:
            self.best, self.since = d, 0
        else:
            self.since += 1
            if self.since > 25:
                return self._replan(y, theta, "no progress")
        return None

    def _distance(self, y) -> float:
        if self.sub == "target":
            return self.error(y)
        if self.sub == "route" and self.ways:
            return float(np.linalg.norm(y[self.model.groups[self.chain[self.k]]] - self.ways[0]))
        return float(self.steps)  # touch: progress is the step count; the watchdog bounds it

    def _act(self, y, theta) -> np.ndarray:
        m, st = self.model, self.model.settings
        chain, k = self.chain, self.k
        tip = chain[k]
        ytip = y[m.groups[tip]]
        beta = st.hand_step if tip == 0 else st.object_step
        if self.sub == "target":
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
            step = d / max(dist, 1e-12) * min(beta, dist)  # Alg. II (c)-i
            return self.motion.step(y, theta, tip, step, anchors=self.anchors).dtheta
        v = self.plan.via_points[k]
        b = m.boundary_between(tip, chain[k + 1])
        # Alg. II (b): the via point moves with the object it is on (k† from the current y)
        point = np.asarray(v["point"]) + self._object_shift(b, y, v)
        n = np.asarray(v["normal"])
        if self.sub == "route":
            if self.ways is None:
                if tip == 0:
                    self.ways = route(m, ytip, point + STAGING * n, object_disc(m, b, y),
                                      region=contact_region(m, b, y))
                else:
                    self.ways = [point + STAGING * n]
            d = self.ways[0] - ytip
            dist = float(np.linalg.norm(d))
            if dist < (0.01 if tip == 0 else 0.003):
                self.ways = self.ways[1:]
                self.best, self.since = np.inf, 0
                if not self.ways:
                    self.sub = "touch"
                    self._touch_n = n
            step = d / max(dist, 1e-12) * min(beta, dist)
            return self.motion.step(y, theta, tip, step, keep=tip != 0, anchors=self.anchors).dtheta
        # touch: into the boundary until the next group moves
        return self.motion.step(y, theta, tip, -0.5 * beta * self._touch_n,
                                allow_touch=frozenset({chain[k + 1]}), anchors=self.anchors).dtheta

    def _object_shift(self, b, y, v) -> np.ndarray:
        """How far the via point moved since planning because its object moved (III.11)."""
        at_plan = np.asarray(v["pushed_at_plan"], float)
        delta = y[b.pushed_cols] - at_plan
        if not np.any(delta):
            return np.zeros(len(b.pusher_cols))
        return self.model.maps[b.pushed].dlower_global(delta)

    def _hand_route(self, y, goal):
        m = self.model
        ways = [goal]
        for h in m.pushed_by(0):
            b = m.boundary_between(0, h)
            if b is None or h not in m.maps:
                continue
            ways = route(m, y[m.groups[0]], goal, object_disc(m, b, y), margin=0.06)
        return ways


def _plain(v):
    """``v`` with numpy arrays and scalars as lists and Python numbers, tuples as lists."""
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if hasattr(v, "tolist"):
        return _plain(v.tolist())
    return v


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
