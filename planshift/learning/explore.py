"""Exploration of the modes above the hand's (paper III-F; IV steps 3 and 5).

Each episode the explorer makes a transition into the mode it explores and
then moves randomly inside it with mode keeping (Algorithm I):

* *approach* — pick a point z_ij(s) on a random component of the boundary
  curve of the current bin (away from the curve's ends, where contact is
  fragile), go first to a point just outside it along the outward normal
  (∇F points to the lower mode), then onto it;
* *push* — a random displacement of the tip group with a persistent direction
  (the direction the contact can push, found from the mapping and the
  normal), mapped down the chain with III.11 and kept in the mode.

When the mode is lost (contact slipped, the arm reached its limit) the
explorer approaches again.  In step 5 (``deepest=True``) it also pushes
through the boundary above into the next mode, and explores there.
Every observation goes to the online mode discovery, so a group first moved
here (usually the disc) is found here.  Returns the mode-keeping statistics.
"""
from __future__ import annotations

import numpy as np

from planshift.planning.approach import _has_contacts, object_polygon, obstacles, route, staging_point
from planshift.errors import PlanshiftError
from planshift.mapping.chain import ChainMotion

STAGING = 0.05  # distance of the staging point outside the via point, along the normal
# Exploration moves faster than the controller's β: 200 steps must carry the box
# from its start to the disc (≈0.5) and push the disc on (the paper's budget).
APPROACH_STEP = 0.035
PUSH_STEP = 0.025
LATERAL = 0.06  # sideways jitter of an exploratory contact along the face
TOUCH_TRAVEL = 0.12  # how far the hand moves into a face before the approach is given up


class Explorer:
    def __init__(self, world, model, discovery, rng: np.random.Generator) -> None:
        self.world, self.model, self.disc, self.rng = world, model, discovery, rng
        self.motion = ChainMotion(model)
        self._straight: dict = {}  # pushed group -> (boundary, map, du, dv, |cos| per contact)

    def run(self, steps: int, *, deepest: bool) -> dict:
        scene = self.world.scene
        kept = attempted = 0
        t = 0
        self._episode = 0
        self._flips = 0
        while t < steps:
            obs = self._reset()
            self._episode += 1
            self.disc.observe(obs.y, theta=obs.theta, new_episode=True)
            plan = None
            for _ in range(min(scene.episode_length - 1, steps - t)):
                if plan is None:
                    plan = self._choose(obs.y, deepest)
                if plan is None:
                    dtheta = self.rng.normal(0, 0.3 * scene.max_joint_step, scene.arm.n_joints)
                    intended = None
                else:
                    dtheta, intended = self._act(plan, obs)
                prev = obs
                obs = self.world.step(np.clip(dtheta, -scene.max_joint_step, scene.max_joint_step))
                mode = self.disc.observe(obs.y, theta=obs.theta)
                t += 1
                if plan is not None and intended is not None:
                    attempted += 1
                    kept += int(mode in intended)
                if plan is not None:
                    plan = self._update(plan, prev, obs, mode)
        return {"steps": attempted, "kept": kept, "fraction": round(kept / attempted, 4) if attempted else None}

    # -- episode start -------------------------------------------------------------------
    def _reset(self):
        s = self.world.scene
        lo = np.array([lim[0] for lim in s.arm.joint_limits])
        hi = np.array([lim[1] for lim in s.arm.joint_limits])
        p = np.array(s.arm.initial_postures[self.rng.integers(len(s.arm.initial_postures))], float)
        p = np.clip(p + self.rng.normal(0.0, 0.1, p.shape), lo, hi)
        qs = [o.initial if isinstance(o.initial, float) else float(self.rng.uniform(*o.initial)) for o in s.objects]
        return self.world.reset(options={"posture": p, "objects": qs})

    # -- what to do ------------------------------------------------------------------------
    def _choose(self, y, deepest: bool, tip: int | None = None, want: float | None = None):
        """A boundary point of the first link (hand → first object) to approach.

        ``tip`` and ``want`` fix the group pushed and the push direction (the frontier's
        pushes of a face never pushed, :mod:`planshift.learning.frontier`); else both are chosen here.
        """
        m = self.model
        firsts = [h for h in m.pushed_by(0) if m.boundary_between(0, h) is not None and m.map_between(0, h) is not None]
        if tip is not None:
            firsts = [h for h in firsts if h == tip]
        if not firsts:
            return None
        h = firsts[self.rng.integers(len(firsts))]
        b = m.boundary_between(0, h)
        try:
            b.parts_near(y[b.pushed_cols])
        except PlanshiftError:
            if tip is None:  # mode keeping needs the curves; a frontier push of a face goes by the contacts
                return None
        # aim where pushes were observed (every contact, moved to the object's position);
        # the push direction and the outward normal come from the observed push
        gmap = m.map_between(0, h)
        seen = b.contacts_now(y[b.pushed_cols], gmap)
        if not len(seen):
            return None
        signs = np.sign(b.contact_dv[:, 0])
        straight = self._straightness(b, gmap)
        # Coverage by design: step 3 alternates the push direction from episode to episode
        # (both faces, so the reach region extends both ways; a face never pushed is tried
        # where the object's extent puts it) and flips it when a push
        # started moving a further object; step 5 pushes toward where the next object was
        # seen to start moving, so the deeper mode is explored as far as the arm reaches.
        toward = self._toward_next(h, y) if deepest else 0.0
        if want is None:
            want = toward or (1.0 if (self._episode + self._flips) % 2 == 0 else -1.0)
        idx = np.flatnonzero((signs == want) & (straight > 0.9))
        if not len(idx):
            idx = np.flatnonzero(signs == want)
        unseen_face = not len(idx) and len(seen[0]) == 2
        if not len(idx):
            idx = np.arange(len(seen))
        i = int(idx[self.rng.integers(len(idx))])
        p, sign = seen[i], float(signs[i]) or 1.0
        polys = None
        if unseen_face and tip is not None:
            p, sign, poly, depth = self._far_face(b, y, seen, p, sign)
            polys = [object_polygon(m, m.boundary_between(0, q), y) for q in m.pushed_by(0)
                     if q != h and _has_contacts(m, q)] + [poly]
        elif unseen_face:
            # never pushed this way: try the face opposite the seen one, where the object's
            # extent (how far behind the seen face the hand moved freely) puts it
            follow = gmap.follow_[:, 0] / np.linalg.norm(gmap.follow_[:, 0])
            depth = float(np.ptp(object_polygon(m, b, y) @ follow))
            p, sign = p + sign * depth * follow, -sign
        n = b.push_normal(gmap, np.array([sign]))
        if len(p) == 2:  # try new contacts beside the known ones: heights become diverse
            p = p + self.rng.uniform(-LATERAL, LATERAL) * np.array([-n[1], n[0]])
        hand = y[m.groups[0]]
        ways = route(m, hand, staging_point(m, b, y, p, n, STAGING), polys if polys is not None else obstacles(m, y))
        return {"tip": h, "stage": "pre", "point": p, "normal": n, "boundary": b, "sign": sign,
                "deepest": deepest, "lost": 0, "stall": 0, "ways": ways, "best": np.inf, "since": 0,
                # the far face was put at the nearest free observation past it: the touch may go that far back
                "max_travel": max(TOUCH_TRAVEL, depth) if polys is not None else TOUCH_TRAVEL}

    def _straightness(self, b, gmap) -> np.ndarray:
        """|cos| between each stored contact's pusher step and the inward push normal of its push.

        It depends on the boundary's contacts and the mapping only, which stay the same while the
        explorer runs (the model is refitted between runs): computed once per boundary and
        mapping, not at every choice — per choice it grew with the contacts times the choices,
        O(budget²) (58,451 contacts looped over in a paper learn at 4x the budget, 6,412 at 1x).
        """
        cache = self._straight
        hit = cache.get(b.pushed)
        if hit is not None and hit[0] is b and hit[1] is gmap and hit[2] is b.contact_du and hit[3] is b.contact_dv:
            return hit[4]
        u = b.contact_du / (np.linalg.norm(b.contact_du, axis=1, keepdims=True) + 1e-12)
        # the normal depends on dv only through its sign pattern (Boundary.push_normal): one
        # call per pattern, not per contact; each dot product as before
        inward: dict[bytes, np.ndarray] = {}
        straight = []
        for ui, dv, sg in zip(u, b.contact_dv, np.sign(b.contact_dv)):
            kk = sg.tobytes()
            n_in = inward.get(kk)
            if n_in is None:
                n_in = inward[kk] = -b.push_normal(gmap, dv)
            straight.append(abs(float(ui @ n_in)))
        out = np.array(straight)
        out.setflags(write=False)  # shared by every choice: nobody may change it
        cache[b.pushed] = (b, gmap, b.contact_du, b.contact_dv, out)
        return out

    def _far_face(self, b, y, seen, p, sign):
        """The contact ``p`` moved to the face never pushed, and the push direction there.

        Along the object's line of motion (the mapping's follow direction), over the middle of
        the seen face, the hand-alone observations (moved with the object) behind that face
        are of two kinds: the hand resting against it without moving it (a few millimetres
        behind, within the noise), and the hand past the far face.  Nothing lies between —
        the object is there — so the far face is the upper end of the largest gap among them.
        (:func:`planshift.planning.approach.object_polygon`'s nearest 5 % falls among the
        first kind for a deep object seen in few pushes: 0.012 against a disc 0.16 wide,
        family scene 7.)
        """
        m = self.model
        follow = np.asarray(m.map_between(b.pusher, b.pushed).follow_, float)[:, 0]
        ax = follow / (np.linalg.norm(follow) + 1e-12)
        lat = np.array([-ax[1], ax[0]])
        own = np.sign(b.contact_dv[:, 0]) == sign
        face = float(np.median(seen[own] @ ax))
        c_lo, c_hi = np.percentile(seen[own] @ lat, [25, 75])
        low = m.discovery.mode_data(b.lower)["y"]
        free = low[:, b.pusher_cols] + np.outer(y[b.pushed_cols][0] - low[:, b.pushed_cols[0]], follow)
        behind = sign * (free @ ax - face)
        v = np.sort(behind[(free @ lat >= c_lo) & (free @ lat <= c_hi) & (behind >= 0.0)])
        if len(v) >= 2:
            depth = float(v[int(np.argmax(np.diff(v))) + 1])
        else:
            depth = float(np.ptp(object_polygon(m, b, y) @ ax))
        # the object for the route round it: between the faces, and across as far as the seen
        # contacts spread or, for a round one, half its depth (conservative: the route goes wider)
        mid_l = float(np.median(seen @ lat))
        half = max(0.5 * float(np.ptp(seen @ lat)), 0.5 * depth)
        a0, a1 = sorted((face, face + sign * depth))
        l0, l1 = mid_l - half, mid_l + half
        poly = np.array([a0 * ax + l0 * lat, a1 * ax + l0 * lat, a1 * ax + l1 * lat, a0 * ax + l1 * lat])
        return p + sign * depth * ax, -sign, poly, depth

    def _act(self, plan, obs):
        m, st = self.model, self.model.settings
        y, th = obs.y, obs.theta
        hand = y[m.groups[0]]
        if plan["stage"] == "pre":
            d = plan["ways"][0] - hand
            dist = float(np.linalg.norm(d))
            # the route keeps clear of the object; keeping here only fights it at corners
            r = self.motion.step(y, th, 0, d / max(dist, 1e-9) * min(APPROACH_STEP, dist), keep=False)
            return r.dtheta, None
        if plan["stage"] == "touch":
            # the learned F = 0 lies near, not on, the contact: keep moving into the face
            # (−∇F, toward the upper mode) until the object moves
            r = self.motion.step(y, th, 0, -0.5 * st.hand_step * plan["normal"], allow_touch=frozenset({plan["tip"]}))
            return r.dtheta, None
        tip = plan["tip"]
        if plan.get("anchor") is None:
            plan["anchor"] = {0: (hand.copy(), y[m.groups[tip]].copy())}
        mag = PUSH_STEP * self.rng.uniform(0.7, 1.0)
        if plan["max_travel"] > TOUCH_TRAVEL:
            # a face push (frontier): each step must move the object past the noise threshold,
            # or the discovery labels it hand-alone and the new face's contacts are lost
            # (σ = 0.002: threshold 0.018, while a 0.025 command moved a disc 0.017)
            mag = max(mag, 2.0 * float(np.max(self.disc.thresholds_[m.groups[tip]])))
        dy = plan["sign"] * mag * np.ones(len(m.groups[tip]))
        allow = frozenset(m.pushed_by(tip)) if plan["deepest"] else frozenset()
        r = self.motion.step(y, th, tip, dy, allow_touch=allow, anchors=plan["anchor"], chain=[0, tip])
        return r.dtheta, (self._mode(tip), *[self._mode(tip, h) for h in allow])

    def _mode(self, *groups) -> int | None:
        """The mode in which the hand pushes ``groups`` in turn (a first link, direct or not)."""
        return self.model.discovery.mode_of_groups([0, *groups])

    def _toward_next(self, h, y) -> float:
        """+1/−1: the direction of group h toward where a group it pushes was seen to start moving."""
        m = self.model
        for nxt in m.pushed_by(h):
            mode = self._mode(h, nxt)
            if mode is None:
                continue
            seen = self.disc.mode_data(mode)["y"]
            if len(seen):
                d = float(np.median(seen[:, m.groups[h]][:, 0]) - y[m.groups[h]][0])
                return 1.0 if d >= 0 else -1.0
        return 0.0

    def _update(self, plan, prev, obs, mode):
        m = self.model
        hand = obs.y[m.groups[0]]
        if plan["stage"] == "pre":
            dist = float(np.linalg.norm(hand - plan["ways"][0]))
            if dist < 0.01:
                plan["ways"] = plan["ways"][1:]
                plan["best"], plan["since"] = np.inf, 0
                if not plan["ways"]:
                    plan["stage"] = "touch"
                return plan
            # no progress for a while (blocked, or keeping fights the goal): choose anew
            if dist < plan["best"] - 0.005:
                plan["best"], plan["since"] = dist, 0
            else:
                plan["since"] += 1
            return None if plan["since"] > 8 or mode not in (None, m.tip_mode(0)) else plan
        tip_mode = self._mode(plan["tip"])
        if plan["stage"] == "touch":
            # a face push: the slow touch can move the object with the hand's own step under the
            # noise threshold (the object seen moving alone): that is contact too — push on
            if mode == tip_mode or (plan["max_travel"] > TOUCH_TRAVEL and mode is not None
                                    and plan["tip"] in self.disc.mode_groups_[mode]):
                plan["stage"] = "push"
            plan["travel"] = plan.get("travel", 0.0) + float(np.linalg.norm(hand - prev.y[m.groups[0]]))
            return None if plan["travel"] > plan["max_travel"] or plan["stall"] > 5 else plan
        # pushing: deeper mode reached → explore there; mode lost for a while → approach again
        deeper = [h for h in m.pushed_by(plan["tip"]) if self._mode(plan["tip"], h) is not None and mode == self._mode(plan["tip"], h)]
        if not plan["deepest"] and mode is not None and tip_mode is not None and mode != tip_mode and \
                set(m.mode_groups(tip_mode)) < set(self.disc.mode_groups_[mode]):
            # step 3 keeps mode 2: a push that started moving a further object (found
            # online, so not yet in the model's boundaries) is ended and turned around
            self._flips += 1
            return None
        if deeper and plan["deepest"]:
            # the deeper mode is explored by driving the same chain on: the box carries
            # the disc, so the poorly-known disc → box mapping is not needed yet
            plan["lost"] = 0
            return plan
        if plan["max_travel"] > TOUCH_TRAVEL:
            # a face push is kept while the object goes on moving the new way, whatever the
            # labels of single steps (near the noise threshold they flicker between modes)
            track = plan.setdefault("track", [])
            track.append(float(obs.y[m.groups[plan["tip"]][0]]))
            thr = float(np.max(self.disc.thresholds_[m.groups[plan["tip"]]]))
            if len(track) > 3 and plan["sign"] * (track[-1] - track[-4]) > 2.0 * thr:
                plan["lost"] = 0
                return plan
        if mode != tip_mode and not (mode is not None and mode in [self._mode(plan["tip"], h) for h in m.pushed_by(plan["tip"])]):
            plan["lost"] += 1
            if plan["lost"] >= 3:
                return None
        else:
            plan["lost"] = 0
        return plan
