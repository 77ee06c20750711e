"""Exploration aimed at the frontier of each group's reach, and where pushes stop (ours; issue 12).

Steps 3 and 5 of the protocol (IV) push where their random motion takes them, so a
group's observed reach ends where the data happened to stop, and a third object may
never be moved at all.  After step 5, for every object group g (in chain order) and both
directions, this phase *plans* a push of g past the farthest value it was seen at — by the
planner's reach through the chain (DESIGN 12: as far as the hand can follow) — and runs it
with the closed-loop controller, which pushes whatever lies in the way along.  Every step
goes to the online mode discovery, so a further object moved here is found here, and the
data (contacts, mappings, R_τ(g)) then reach the frontier.

A push can stop before the arm's reach does: the object is at its rail's end, or pushes the
next one against its end.  The hand is then blocked — it does not follow the commanded step
along the push, judged through the learned kinematics of the joint angles (proprioception is
exact, unlike y) — and the value where group g stopped pushed that way is recorded (:attr:`ReachDatabase.stops`) as evidence for the
planner: a target past it is infeasible, not unexplored.
"""
from __future__ import annotations

import numpy as np

from planshift.errors import PlanshiftError, UnreachableTargetError

AHEAD = (0.3, 0.15, 0.06)  # how far past the observed extreme a frontier push aims (tried in turn)
BLOCKED_STEPS = 3          # consecutive blocked steps that make a stop
SPEED = 1.6                # controller steps × this: as fast as steps 3 and 5 explore


def sweep_joints(world, discovery, rng: np.random.Generator, *, max_steps: int = 60) -> int:
    """Drive each joint to each end of its range, one at a time, from a reset posture.

    Babbling's correlated noise covers the joint range only in part (an elbow never
    straightened, say), and the hand's reach comes from the joint range seen
    (:mod:`planshift.learning.reach_chain`).  A joint has reached its end when it stops
    following a full step (proprioception is exact).  Every step goes to the mode
    discovery, which fits the kinematics on them too.  Returns the steps taken.
    """
    s = world.scene
    lo = np.array([lim[0] for lim in s.arm.joint_limits])
    hi = np.array([lim[1] for lim in s.arm.joint_limits])
    steps = 0
    for j in range(s.arm.n_joints):
        for sign in (1.0, -1.0):
            p = np.array(s.arm.initial_postures[rng.integers(len(s.arm.initial_postures))], float)
            qs = [o.initial if isinstance(o.initial, float) else float(rng.uniform(*o.initial)) for o in s.objects]
            obs = world.reset(options={"posture": np.clip(p, lo, hi), "objects": qs})
            discovery.observe(obs.y, theta=obs.theta, new_episode=True)
            u = np.zeros(s.arm.n_joints)
            u[j] = sign * s.max_joint_step
            for _ in range(max_steps):
                prev = obs.theta[j]
                obs = world.step(u)
                discovery.observe(obs.y, theta=obs.theta)
                steps += 1
                if abs(obs.theta[j] - prev) < 0.1 * s.max_joint_step:
                    break
    return steps


def observed_extreme(model, g: int, sign: float) -> float | None:
    """The farthest value group g (1-D) was seen at in direction ``sign`` while it moved."""
    vals = []
    for mode, groups in enumerate(model.discovery.mode_groups_):
        if g in groups:
            y = model.discovery.mode_data(mode)["y"]
            if len(y):
                vals.append(y[:, model.groups[g][0]])
    if not vals:
        return None
    v = np.concatenate(vals)
    return float(np.max(v) if sign > 0 else np.min(v))


class FrontierExplorer:
    """Planned pushes past each group's observed reach; records where pushes stop.

    Parameters
    ----------
    world, model, discovery, rng : as for :class:`planshift.learning.explore.Explorer`.
    """

    def __init__(self, world, model, discovery, rng: np.random.Generator) -> None:
        self.world, self.model, self.disc, self.rng = world, model, discovery, rng
        self.stops: list[tuple[int, float, float]] = []  # (group, direction, value)
        self.log: list[dict] = []  # one entry per push tried (for people, not the model)

    def run(self, steps_per_push: int, progress=None) -> dict:
        """One push per object group and direction, each from a reset; returns statistics.

        ``progress(fraction)`` is told the share of the pushes done, step by step.
        """
        from planshift.planning.controller import Controller
        from planshift.planning.planner import plan

        m = self.model
        pushes = reached = 0
        groups = [g for g in range(1, len(m.groups)) if len(m.groups[g]) == 1 and m.tip_mode(g) is not None]
        report = progress or (lambda f: None)
        n_push = max(2 * len(groups), 1)
        for gi, g in enumerate(groups):
            for si, sign in enumerate((1.0, -1.0)):
                k_push = 2 * gi + si
                report(k_push / n_push)
                obs = self._reset()
                extreme = observed_extreme(m, g, sign)
                if extreme is None:
                    continue
                p, unexplored = None, False
                for ahead in AHEAD:
                    target = {m.groups[g][0]: extreme + sign * ahead}
                    try:
                        p = plan(m, observation=obs.y, joints=obs.theta, target=target)
                        break
                    except UnreachableTargetError as exc:
                        unexplored = unexplored or exc.kind == "unexplored"
                    except PlanshiftError:
                        continue
                if p is None:
                    face = self._face_push(g, sign, steps_per_push) if unexplored else None
                    pushes += int(bool(face))
                    self.log.append({"group": g, "sign": sign, "extreme": extreme, "planned": False,
                                     **({"face_steps": face} if face is not None else {})})
                    continue
                pushes += 1
                ctl = Controller(m, p, max_steps=steps_per_push, speed=SPEED)
                blocked, done = 0, False
                for n in range(steps_per_push):
                    if n % 10 == 0:
                        report((k_push + n / steps_per_push) / n_push)
                    r = ctl.step(obs.y, obs.theta)
                    if r["done"]:
                        done = bool(r.get("success"))
                        break
                    prev = obs
                    obs = self.world.step(r["dtheta"])
                    self.disc.observe(obs.y, theta=obs.theta)
                    blocked = blocked + 1 if self._blocked(ctl, prev, obs, r["dtheta"]) else 0
                    if blocked == BLOCKED_STEPS:  # the end of g's travel this way: nothing more to see
                        self.stops.append((g, sign, float(ctl._filter.x[0])))
                        break
                reached += int(done)
                self.log.append({"group": g, "sign": sign, "extreme": extreme, "target": list(target.values())[0],
                                 "reached": done, "steps": ctl.steps, "end": float(ctl._filter.x[0]),
                                 "reason": None if done else r.get("reason"), "stop": blocked >= BLOCKED_STEPS})
        report(1.0)
        return {"pushes": pushes, "reached": reached, "stops": len(self.stops)}

    def _face_push(self, g: int, sign: float, steps: int) -> int | None:
        """Push group g way ``sign`` with the hand on the face it never pushed; the steps pushed.

        The planner refuses a direction no observed contact pushes (it has no via point), and
        the exploration of steps 3 and 5 pushes a first object from behind only where its
        alternating episodes happened to get the hand there; a deeper object (pushed through
        the chain, always away from the hand) is never pushed back.  So, where the hand has a
        boundary with g, the hand goes round to the far face (:meth:`Explorer._choose`'s
        unseen face: the object's extent behind the seen one) and pushes from there, with
        mode keeping, within the same step budget as a planned push — a new episode each
        time the approach is dropped.  ``None`` when the hand has no boundary with g.
        """
        from planshift.learning.explore import Explorer

        m = self.model
        if g not in m.pushed_by(0) or m.boundary_between(0, g) is None or m.map_between(0, g) is None:
            return None
        ex = Explorer(self.world, m, self.disc, self.rng)
        ex._episode = ex._flips = 0
        scene = self.world.scene
        t = pushed = 0
        while t < steps:
            obs = self._reset()
            plan = ex._choose(obs.y, False, tip=g, want=sign)
            if plan is None:
                break  # no route, or no contact of g to start from: nothing to try
            while plan is not None and t < steps:
                dtheta, intended = ex._act(plan, obs)
                prev = obs
                obs = self.world.step(np.clip(dtheta, -scene.max_joint_step, scene.max_joint_step))
                mode = self.disc.observe(obs.y, theta=obs.theta)
                t += 1
                pushed += int(intended is not None and mode in intended)
                plan = ex._update(plan, prev, obs, mode)
        return pushed

    def _reset(self):
        s = self.world.scene
        lo = np.array([lim[0] for lim in s.arm.joint_limits])
        hi = np.array([lim[1] for lim in s.arm.joint_limits])
        p = np.array(s.arm.initial_postures[self.rng.integers(len(s.arm.initial_postures))], float)
        p = np.clip(p + self.rng.normal(0.0, 0.1, p.shape), lo, hi)
        qs = [o.initial if isinstance(o.initial, float) else float(self.rng.uniform(*o.initial)) for o in s.objects]
        obs = self.world.reset(options={"posture": p, "objects": qs})
        self.disc.observe(obs.y, theta=obs.theta, new_episode=True)
        return obs

    def _blocked(self, ctl, prev, obs, dtheta) -> bool:
        """Pushing the planned group (or pressing into its face), the hand did not follow a real command.

        Judged in the hand's space through the learned kinematics of the exact joint angles: a
        redundant arm keeps moving its joints in the null space when the hand is blocked.
        """
        m = self.model
        last = len(ctl.chain) - 1
        if last < 1 or not ((ctl.sub == "target" and ctl.k == last) or (ctl.sub == "touch" and ctl.k == last - 1)):
            return False
        cmd = m.kin.predict(prev.theta + np.asarray(dtheta, float)) - m.kin.predict(prev.theta)
        size = float(np.linalg.norm(cmd))
        if size < 0.25 * m.settings.object_step:
            return False
        done = m.kin.predict(obs.theta) - m.kin.predict(prev.theta)
        return float(done @ cmd) / size < 0.25 * size
