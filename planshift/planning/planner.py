"""Planning through modes (paper III-G, Algorithm II steps 1–3; DESIGN points 9, 10).

1. The target's indices must be exactly one discovered group; its *target
   mode* i* is the mode in which that group moves at the tip of the chain.
2. τ† is the transition sequence of T that reaches i* (the chain of modes
   from the hand's up to i*).
3. g†: the bins g^y are those of the objects' current positions (ℓ_y0 of
   Alg. II step 3); among the boundary parameters g^s, those whose reachable
   region R_τ†(g) (III.30) holds the target.  Where no cell with exactly
   those bins holds it, neighbouring bins are accepted (the reach of a push
   hardly depends on where in a 0.1 bin the object started; ours, labelled
   ``reach_relaxed`` in the plan).  Where no cell holds it, the reach is
   extrapolated through the chain (DESIGN 12, :mod:`planshift.learning.reach_chain`):
   the hand by the learned kinematics over the observed joint range; an object
   as far as the hand can follow the chain in contact (``reach_extrapolated``).
   τ† need not be in T as a whole when each of its transitions was observed.
4. Via points: for every transition, the discrete boundary parameter is
   refined by the shortest motion in the planning space to a point on F = 0 (min t²
   s.t. F = 0 along the push normal: a bracketed 1-D root, Brent's method), near the
   curve z(s) within the chosen cell of s.

A target that cannot be reached is refused with a one-sentence reason, before
any motion: :class:`planshift.errors.UnreachableTargetError`, whose ``kind`` tells
"infeasible for the learned model" from "unexplored: learn with a larger budget".
"""
from __future__ import annotations

import math
import threading
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from planshift.planning.approach import contact_quality
from planshift.errors import InvalidInputError, SolverError, UnreachableTargetError
from planshift.learning.reach import bin_label
from planshift.learning.reach_chain import HAND_TOL, hand_reach, inside_object
from planshift.planning.projection import _projected, linspace
from planshift.planning.chain_limits import (MIN_FACE, STOP_TOL, _check_rail, _follow_contacts, _follow_past_data,
                                             _moved, _past_data, _pusher_ends, _rail_of)
from planshift.validation import finite_vector
from planshift.quantile import median, percentiles


@dataclass
class Plan:
    """A plan: the mode sequence, the transition identification g†, the via points, the predicted motion."""

    target: dict[int, float]
    group: int
    target_mode: int
    tau: tuple[int, ...]
    g: tuple
    mode_sequence: list[list[int]]
    via_points: list[dict]
    predicted: list[dict]
    reach_relaxed: bool = False
    reach_distance: float | None = 0.0
    timings_ms: dict = field(default_factory=dict)
    bin_width: float = 0.1
    reach_extrapolated: bool = False
    chain: list[int] = field(default_factory=list)  # the groups pushed along, hand first

    def g_explained(self) -> list[dict]:
        """g† spelt out, one entry per transition: the boundary, the curve component and node of
        the contact (ℓ_s), and the bin of the pushed group's value (ℓ_y) with the values it covers."""
        out = []
        w = self.bin_width
        for k, (s_lab, y_lab) in enumerate(self.g):
            comp, _, node = str(s_lab).partition(":")
            idx = [int(i) for i in str(y_lab).split(";")]
            out.append({"boundary": self.via_points[k]["boundary"] if k < len(self.via_points) else None,
                        "curve_component": int(comp.lstrip("c") or 0), "curve_node": int(node or 0),
                        "pushed_bin": str(y_lab),
                        "pushed_values": [[round((i - 0.5) * w, 6), round((i + 0.5) * w, 6)] for i in idx]})
        return out

    def to_dict(self) -> dict:
        return {
            "feasible": True,
            "target": {str(k): v for k, v in self.target.items()},
            "group": self.group,
            "target_mode": self.target_mode,
            "transition_sequence": list(self.tau),
            "g": [list(s) for s in self.g],
            "g_explained": self.g_explained(),
            "mode_sequence": self.mode_sequence,
            "via_points": self.via_points,
            "predicted": self.predicted,
            "reach_relaxed": self.reach_relaxed,
            "reach_distance": self.reach_distance,
            "reach_extrapolated": self.reach_extrapolated,
            "chain": list(self.chain),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "Plan":
        """The plan :meth:`to_dict` (or its JSON) describes; what a stored plan is stepped from.

        Raises
        ------
        InvalidInputError : ``d`` is not a feasible plan's dictionary.
        """
        def tuples(v):
            return tuple(tuples(x) for x in v) if isinstance(v, (list, tuple)) else v

        try:
            return cls(target={int(k): float(v) for k, v in d["target"].items()}, group=int(d["group"]),
                       target_mode=int(d["target_mode"]), tau=tuple(int(t) for t in d["transition_sequence"]),
                       g=tuples(d["g"]), mode_sequence=[list(m) for m in d["mode_sequence"]],
                       via_points=[dict(v) for v in d["via_points"]], predicted=list(d["predicted"]),
                       reach_relaxed=bool(d.get("reach_relaxed", False)),
                       reach_distance=None if d.get("reach_distance") is None else float(d["reach_distance"]),
                       reach_extrapolated=bool(d.get("reach_extrapolated", False)),
                       chain=[int(c) for c in d.get("chain", [])])
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise InvalidInputError(f"not a plan's dictionary ({type(exc).__name__}: {exc})") from None


def parse_target(target, n_obs: int) -> dict[int, float]:
    """{index: value} with int indices in range and finite values (keys may be strings "3")."""
    if not isinstance(target, dict) or not target:
        raise InvalidInputError("target must be a non-empty mapping of observation index to value")
    out: dict[int, float] = {}
    for k, v in target.items():
        try:
            i = int(k)
        except (TypeError, ValueError):
            raise InvalidInputError(f"target index {k!r} is not an integer") from None
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise InvalidInputError(f"target value for index {i} must be a finite number")
        if not 0 <= i < n_obs:
            raise InvalidInputError(f"target index {i} is outside the observation vector (0..{n_obs - 1})")
        out[i] = float(v)
    return out


def plan(model, *, observation, joints, target) -> Plan:
    """Plan for ``target`` from the current observation (Alg. II, steps 1–3, and via points).

    Raises
    ------
    InvalidInputError : malformed observation, joints or target.
    UnreachableTargetError : the target cannot be reached (with the reason).
    """
    import time

    t0 = time.perf_counter()
    y = finite_vector(observation, model.scene.n_observations, "observation")
    finite_vector(joints, model.scene.arm.n_joints, "joints")
    tgt = parse_target(target, len(y))
    defect = model.stats.get("defects", {}).get("hand")
    if defect:  # the learn finished with a robot group that is not the hand (learning/protocol.py)
        raise UnreachableTargetError(defect, kind="unexplored")
    # step 1: the owning group and the target mode
    idx = sorted(tgt)
    owners = {model.group_of(i) for i in idx}
    if None in owners:
        never = [i for i in idx if model.group_of(i) is None]
        raise UnreachableTargetError(f"{_names(never)} never moved during learning, so nothing is known to move "
                                     + ("it" if len(never) == 1 else "them") + ": learn with a larger budget",
                                     kind="unexplored")
    if len(owners) != 1:
        raise UnreachableTargetError(f"{_names(idx)} belong to different groups ({', '.join(map(str, sorted(owners)))}); "
                                     "a target must be one group")
    group = owners.pop()
    if sorted(model.groups[group]) != idx:
        raise UnreachableTargetError(f"{_names(idx)} {'is' if len(idx) == 1 else 'are'} only part of group {group} "
                                     f"({_names(model.groups[group])}); give a value for each of its variables")
    goal = np.array([tgt[i] for i in model.groups[group]])
    for c, v in zip(model.groups[group], goal):  # the scene's rails are input, like the arm's lengths
        rail = _rail_of(model.scene, c)
        if rail is not None and not rail[1] <= v <= rail[2]:
            raise UnreachableTargetError(f"target {_target_text(model.groups[group], goal)} is beyond the end of "
                                         f"{rail[0]}'s rail, which runs from {rail[1]:g} to {rail[2]:g}: "
                                         "nothing can move it there")
    _check_stop(model, group, y[model.groups[group]], goal)
    # the discovery's chain, or one through a direct push (planshift.learning.links), shortest first
    errors = []
    for chain in model.chains(group):
        try:
            return _plan_chain(model, y, tgt, group, goal, chain, t0)
        except UnreachableTargetError as exc:
            errors.append((chain == model.chain(group), exc))
    raise next((e for primary, e in errors if primary), errors[0][1])


def _plan_chain(model, y, tgt, group, goal, chain, t0) -> Plan:
    """Steps 2–3 and the via points along one chain from the hand to ``group``."""
    import time

    tau = model.chain_modes(chain)
    if None in tau:
        raise UnreachableTargetError(f"the mode sequence to move group {group} was never observed: "
                                     "learn with a larger budget", kind="unexplored")
    if tau not in model.reach.transitions and not _links_observed(model, chain):
        raise UnreachableTargetError(f"the mode sequence to move group {group} was never observed: "
                                     "learn with a larger budget", kind="unexplored")
    # step 3: g† — bins of the current positions, boundary parameters whose R holds the target
    want_bins = tuple(bin_label(y[model.groups[h]], model.settings.bin_width) for h in chain[1:])
    best = None
    cells = model.reach.cells_of(tau)  # a list of its own
    near = _nearest_in_cells([pts for _, pts in cells], goal)
    for (g, _), dist in zip(cells, near):
        if dist > model.reach.radius[group]:
            continue
        off = sum(abs(int(a.split(";")[0]) - int(b.split(";")[0])) for (_, a), b in zip(g, want_bins))
        score = (off, dist)
        if best is None or score < best[0]:
            best = (score, g, dist)
    if len(chain) == 1:  # the hand: reach from the learned kinematics (DESIGN 12)
        inside = inside_object(model, y, goal)
        if inside is not None:
            raise UnreachableTargetError(f"target {_target_text(model.groups[group], goal)} for the hand lies "
                                         f"inside group {inside} at its present position")
        if best is None:
            miss = hand_reach(model).residual(goal)
            if miss > HAND_TOL:
                raise UnreachableTargetError(
                    f"target {_target_text(model.groups[group], goal)} is {miss:.3g} beyond what the learned "
                    "kinematics of group 0 (the robot) reaches over its joint range")
    t1 = time.perf_counter()
    g = best[1] if best is not None else tuple(("c0:0", b) for b in want_bins)
    via, predicted = _via_points(model, y, chain, g, goal)
    if len(chain) > 1 and chain != model.chain(group):
        # a direct link's hand contact must be a place the hand can be without pushing another
        # object first: where its contacts were a push through the object between (its motion
        # unseen under noise) the via point lies inside that object, and the push never happens
        # there.  (Not on the discovery's chain: in a gap between two objects their polygons,
        # which overstate them a little, may overlap the contact.)
        other = inside_object(model, y, via[0]["point"])
        if other is not None and other != chain[1]:
            raise UnreachableTargetError(
                f"the hand's contact to push group {chain[1]} lies inside group {other} at its present position")
    for v in via:  # an object that pushes must not have to go past where it was seen stopped
        if v["boundary"][0] != 0:
            p = v["boundary"][0]
            _check_stop(model, p, y[model.groups[p]], np.asarray(v["pusher_end"]), pushing=group)
    for p, end, slack in _pusher_ends(model, y, chain, goal):  # … nor past its rail's end
        _check_rail(model, p, end, pushing=group, slack=slack)
    if best is not None and len(chain) > 1 and _past_data(cells, y[model.groups[group]], goal,
                                                          _concatenated([p for _, p in cells])[0]):
        # inside an R-ball but past every observation the way the push goes: the ball reaches
        # R_r beyond the data, where the hand may no longer follow.  Refused only when neither the
        # planned push (through the mappings, which may be off) nor the rest of the push on from
        # where the hand was at the farthest push observed (data, at whatever contact it had
        # there) is one the hand can follow
        # (the planned push first: when the hand can follow it, the data's rest is not solved)
        miss = float(via[0].get("end_outside_reach", 0.0))
        if miss > HAND_TOL:
            miss = min(miss, _follow_past_data(model, tau, group, y, goal, via[0]))
        if miss > HAND_TOL:
            raise UnreachableTargetError(
                f"target {_target_text(model.groups[group], goal)} needs the hand {miss:.3g} beyond what the learned "
                "kinematics reaches over the joint range, pushing on past the farthest push observed")
    if best is None and len(chain) > 1:
        # outside the observed R: reachable when the hand can follow the whole chain in
        # contact (DESIGN 12) — the via point of the first link was chosen for that
        miss = float(via[0].get("end_outside_reach", 0.0))
        if miss > HAND_TOL:  # the planned push extrapolates the mapping's slope: ask the contacts too
            data = _follow_contacts(model, y, chain, goal)
            miss = miss if data is None else min(miss, data)
        if miss > HAND_TOL:
            raise UnreachableTargetError(
                f"target {_target_text(model.groups[group], goal)} needs the hand {miss:.3g} beyond what the learned "
                "kinematics reaches over the joint range, pushing along the chain")
    t2 = time.perf_counter()
    if best is not None:
        (off, _), dist = best[0], best[2]
    else:  # how far past the observed data the target lies
        off, dist = 0, min(near, default=None)
    return Plan(target=tgt, group=group, target_mode=tau[-1], tau=tau, g=g,
                mode_sequence=[model.mode_groups(m) for m in tau], via_points=via, predicted=predicted,
                reach_relaxed=off > 0, reach_distance=None if dist is None else round(dist, 5),
                reach_extrapolated=best is None, chain=list(chain),
                timings_ms={"search": round(1e3 * (t1 - t0), 3), "via": round(1e3 * (t2 - t1), 3)})


def _nearest_in_cells(cells: list[np.ndarray], goal: np.ndarray) -> list[float]:
    """For each cell D_τ(g) (III.30), the distance from ``goal`` to its nearest point.

    One vectorised distance over all cells' points and a segmented minimum, instead of a norm per
    cell (a transition sequence has dozens of cells; each row's norm is the same either way).  The
    cells' concatenation depends on the model only, so it is kept (:data:`_CELLS_CAT`) for the
    cells it was made of; the norm is ``np.linalg.norm(·, axis=1)``'s own arithmetic without its
    dispatch (~0.1 ms a plan, which all this cost, most of it for one cell of two points).
    """
    sizes = [len(pts) for pts in cells]
    if not cells or min(sizes) == 0:  # an empty cell: the plain minimum says what is wrong
        return [float(np.min(np.linalg.norm(pts - goal, axis=1))) for pts in cells]
    cat, starts = _concatenated(cells)
    d = cat - goal
    d *= d
    return np.minimum.reduceat(np.sqrt(np.add.reduce(d, axis=1)), starts).tolist()


def _concatenated(cells: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(the cells' points in one array, each cell's first row in it), kept per tuple of the cells' ids.

    The entry holds the cells themselves, so their ids are not reused while it is kept; the reach
    database stores a grown cell as a new array (a new id), so a hit is the same data.
    """
    key = tuple(map(id, cells))
    with _CELLS_CAT_LOCK:  # a model loaded ahead in another thread prepares its cells (Model.prepare)
        hit = _CELLS_CAT.get(key)
        if hit is not None:
            _CELLS_CAT.move_to_end(key)
            return hit[1], hit[2]
    hit = (list(cells), np.concatenate(cells), np.cumsum([0] + [len(c) for c in cells[:-1]]))
    with _CELLS_CAT_LOCK:
        # the least recently used goes, not all of them: emptied when full, the cache dropped the
        # cells a model's prepare had just made whenever it filled up during it (a CI failure of
        # test_plan_speedups), and a service with many models lost every model's at once
        _CELLS_CAT[key] = hit
        while len(_CELLS_CAT) > _CELLS_CAT_MAX:
            _CELLS_CAT.popitem(last=False)
    return hit[1], hit[2]


#: concatenated reach cells per tuple of the cells' ids (see :func:`_nearest_in_cells`), least recently used first
_CELLS_CAT: OrderedDict = OrderedDict()
_CELLS_CAT_MAX = 64
_CELLS_CAT_LOCK = threading.Lock()


def _check_stop(model, group: int, now: np.ndarray, goal: np.ndarray, *, pushing: int | None = None) -> None:
    """Refuse when reaching ``goal`` takes 1-D ``group`` past where it was seen stopped pushed that way."""
    stops = getattr(model.reach, "stops", None)
    if not stops or len(goal) != 1:
        return
    sign = 1.0 if float(goal[0] - now[0]) > 0 else -1.0
    stop = model.reach.stop(group, sign)
    if stop is not None and sign * (float(goal[0]) - stop) > STOP_TOL:
        if pushing is None:
            msg = f"target {_target_text(model.groups[group], goal)} lies past {stop:.3f}"
        else:
            msg = f"moving group {pushing} there needs group {group} at {float(goal[0]):.3f}, past {stop:.3f}"
        raise UnreachableTargetError(f"{msg}, where group {group} was seen stopped when pushed that way "
                                     "(the end of its travel)")


def _links_observed(model, chain) -> bool:
    """Every transition of the chain was seen, in some episode (a boundary with contacts).

    T (III.26) keeps whole sequences; under noise a mode seen a few times may have been
    entered only after a spurious step, so its sequence is missing from T although each
    of its transitions was observed.  Consistent with the chain, they still make τ (ours).
    """
    for pusher, pushed in zip(chain, chain[1:]):
        b = model.boundary_between(pusher, pushed)
        if b is None or b.contact_x is None or not len(b.contact_x) or model.map_between(pusher, pushed) is None:
            return False
    return True


def _fmt(v) -> str:
    return "[" + ", ".join(f"{x:.3g}" for x in np.ravel(v)) + "]"


def _names(idx) -> str:
    """Observation indices as people read them: ``y[3]``, ``y[0] and y[1]``."""
    names = [f"y[{int(i)}]" for i in idx]
    return names[0] if len(names) == 1 else ", ".join(names[:-1]) + " and " + names[-1]


def _target_text(cols, goal) -> str:
    """``y[3] = 3.000`` or ``(y[0], y[1]) = (3.000, 3.000)``: a value, never a bare list."""
    if len(cols) == 1:
        return f"y[{cols[0]}] = {float(goal[0]):.3f}"
    return "(" + ", ".join(f"y[{c}]" for c in cols) + ") = (" + ", ".join(f"{float(v):.3f}" for v in goal) + ")"


def _via_points(model, y, chain, g, goal):
    """Via points from the top of the chain down (Alg. II (b), our choice of face).

    The face of group k+1 that group k must touch is the one whose observed pushes move
    k+1 toward its own next subgoal — the target for the tip, else the next via point.
    So the last link is decided first.  Each point is an observed contact moved to the
    object's present position (III.11), then projected onto F = 0 (:func:`planshift.planning.projection._project`).
    """
    links = list(zip(chain, chain[1:]))
    nxt_goal = goal
    total = np.asarray(goal) - y[model.groups[chain[-1]]]  # the pushed group's whole displacement
    points: dict[int, tuple] = {}
    for k in range(len(links) - 1, -1, -1):
        pusher, pushed = links[k]
        b = model.boundary_between(pusher, pushed)
        if b is None or b.contact_x is None or not len(b.contact_x) or model.map_between(pusher, pushed) is None:
            why = model.stats.get("defects", {}).get("boundaries", {}).get(f"{pusher}-{pushed}")
            raise UnreachableTargetError(f"no boundary was learned between groups {pusher} and {pushed}"
                                         + (f" (its SVM fit failed: {why})" if why else "")
                                         + ": learn with a larger budget", kind="unexplored")
        want = np.sign(np.asarray(nxt_goal) - y[b.pushed_cols])
        s_label = g[k][0] if k < len(g) else "c0:0"
        try:
            point, info = via_point(model, b, y, s_label, y[b.pusher_cols], want, pushed_total=total)
        except UnreachableTargetError as exc:
            if k != len(links) - 1 or exc.kind != "unexplored" or len(b.pushed_cols) != 1:
                raise
            way = "down" if want[0] > 0 else "up"
            raise UnreachableTargetError(
                f"target {_target_text(b.pushed_cols, goal)} lies behind where pushing can take group {pushed}: "
                f"it was only ever pushed {way} from where it is ({float(y[b.pushed_cols][0]):.3f}): "
                "learn with a larger budget", kind="unexplored") from None
        gmap = model.map_between(pusher, pushed)
        info["pusher_end"] = (point + gmap.dfollow(total)).tolist()
        points[k] = (point, info)
        nxt_goal = point
        # the pusher travels to its via point, then along with everything it pushes (III.11)
        total = (point - y[b.pusher_cols]) + gmap.dfollow(total)
    via, predicted = [], []
    for k, (pusher, pushed) in enumerate(links):
        point, info = points[k]
        # each mode moves its tip group from where it is now (a via point is the *pusher's* point,
        # of another group and dimension: it is not where the next group starts)
        start = y[model.groups[pusher]]
        via.append({"boundary": [pusher, pushed], "point": point.tolist(), **info})
        predicted.append({"mode": chain[: k + 1], "group": pusher,
                          "from": start.tolist(), "to": point.tolist(),
                          "length": float(np.linalg.norm(point - start))})
    tip = chain[-1]
    predicted.append({"mode": list(chain), "group": tip,
                      "from": y[model.groups[tip]].tolist(), "to": np.asarray(goal).tolist(),
                      "length": float(np.linalg.norm(np.asarray(goal) - y[model.groups[tip]]))})
    return via, predicted


def via_point(model, b, y, s_label: str, pusher_now: np.ndarray, want: np.ndarray, *,
              pushed_total: np.ndarray | None = None) -> tuple[np.ndarray, dict]:
    """The via point on boundary ``b`` that pushes the pushed group in direction ``want``.

    Candidates are the observed contacts whose push moved the pushed group that way and
    pushed straight (pusher motion along the push), moved to the pushed group's present
    position; the middle of the face they describe (away from corners) is refined by
    min t² s.t. F([p₀ + t·n; y_pushed]) = 0 — the via point on the SVM boundary, moved along the
    push normal only.
    """
    y_pushed = y[b.pushed_cols]
    gmap = model.map_between(b.pusher, b.pushed)
    face, n_out = _face(model, b, gmap, np.sign(want))
    cand = b.contacts_now(y_pushed, gmap)[face]
    # the middle of the face: on the face line (median along the normal), halfway across the
    # contacts' lateral extent — corners slip, and contacts often cluster near both corners
    if cand.shape[1] == 2:
        lat = np.array([-n_out[1], n_out[0]])
        c_n = median(cand @ n_out)
        lc = cand @ lat
        lo, hi = percentiles(lc, (10, 90))
        c_l = 0.5 * (lo + hi)
        # "inside the reachable region" (DESIGN 10): where the pusher ends after the whole
        # push must be a place it has reached; among those, the face's middle
        # candidates from the middle out: the first one whose whole push the hand can follow
        # is the best; if none can, the one that misses least
        lats = sorted(linspace(lo, hi, 9), key=lambda v: abs(v - c_l))
        qs = [c_n * n_out + v * lat for v in lats]
        p0, info_reach, first = qs[0], 0.0, None
        if pushed_total is not None and b.pusher == 0:
            # the middle candidate usually passes: its projection is solved for the hand's reach in
            # the same call as its push (each point on its own, so no residual changes), which saves
            # the reach solve of _out_of_reach below (made first: a KD query of its own would cost
            # every plan ~60 µs, more than the projection a middle proven out of reach wastes)
            first = _projected(model, b, qs[0], y_pushed, n_out)
            p0, info_reach, r_first = _followable(hand_reach(model), qs, gmap.dfollow(pushed_total),
                                                  also=first if isinstance(first, np.ndarray) else None)
            if r_first is None:
                first = None  # the middle's push did not pass: the one chosen is projected below
    else:
        p0, info_reach, first = np.array([median(c) for c in cand.T]), 0.0, None
    info = {"s_label": s_label, "pushed_at_plan": y_pushed.tolist(), "normal": n_out.tolist(),
            "direction": np.sign(want).tolist(),
            "contacts": int(len(cand)), "end_outside_reach": info_reach}
    p = _projected(model, b, p0, y_pushed, n_out) if first is None else first
    if isinstance(p, SolverError):
        p, exc = p0, p
        info.update({"refined": False, "solver": exc.status})
    else:
        info["refined"] = True
    if np.linalg.norm(p - p0) > 2 * model.settings.reach_radius:
        p, info["refined"] = p0, False  # F = 0 is far from every observed contact here: trust the data
    elif b.pusher == 0 and info.get("refined") and (
            float(r_first[0]) > HAND_TOL if first is not None else _out_of_reach(model, p, p0)):
        # (solved with the middle candidate's push, which passed: p0 is in reach)
        p, info["refined"] = p0, False  # F = 0 lies past the hand's reach where the contacts do not
    info["contact_quality"] = round(contact_quality(model, b, p, n_out, y), 4)
    return p, info


def _face(model, b, gmap, way: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(which observed contacts make the face, outward push normal) for pushing ``b``'s pushed
    group the way of the signs ``way`` — all zero: any way, the first observed push's.

    The face is the contacts whose push moved the pushed group that way (past the learner's motion
    floor, :func:`~planshift.planning.chain_limits._moved`) and pushed straight (pusher motion along
    the push normal).  None of this depends on where the groups are now,
    only on the model, so it is computed once per boundary, mapping and direction and kept on
    ``b`` (like :func:`planshift.planning.approach.free_hand_base`); a refit replaces the
    contact arrays or the mapping, and with them the cache.

    Raises
    ------
    UnreachableTargetError : no push that way was ever observed.
    """
    key = tuple(float(v) for v in way)
    cache = b.__dict__.get("_faces")
    if cache is None or cache[:3] != (id(b.contact_dv), id(b.contact_du), id(gmap.P_global_)):
        # ids of the arrays a refit replaces; the arrays are held in the cache, so an id is not reused
        cache = (id(b.contact_dv), id(b.contact_du), id(gmap.P_global_), {}, (b.contact_dv, b.contact_du, gmap.P_global_))
        b._faces = cache
    hit = cache[3].get(key)
    if hit is None:
        signs = np.sign(b.contact_dv)
        any_way = not np.any(way)
        match = np.ones(len(signs), bool) if any_way else np.all(signs == way, axis=1)
        match &= _moved(model, b.contact_dv)  # a step that moved it no way pushed it no way
        if not np.any(match):
            raise UnreachableTargetError(f"no push in the needed direction was ever observed for group {b.pushed}: "
                                         "learn with a larger budget", kind="unexplored")
        n_out = b.push_normal(gmap, signs[match][0] if any_way else way)
        u = b.contact_du / (np.linalg.norm(b.contact_du, axis=1, keepdims=True) + 1e-12)
        straight = np.abs(u @ -n_out) > 0.9 if b.contact_du.shape[1] > 1 else np.ones(len(signs), bool)
        # a face needs a few contacts: with fewer straight ones than MIN_FACE, one spurious step
        # (a push label under noise with the hand elsewhere) would place the via point alone
        face = match & straight if np.count_nonzero(match & straight) >= MIN_FACE else match
        hit = cache[3][key] = (face, n_out)
    return hit[0].copy(), hit[1].copy()  # the cache's own arrays are never handed out


def _out_of_reach(model, p, p0) -> bool:
    """Is the projected via point ``p`` out of the hand's reach while the contact ``p0`` it came from is not?"""
    r = hand_reach(model).solve_many(np.array([p, p0]))[1]
    return bool(r[0] > HAND_TOL >= r[1])


def _followable(hr, qs: list, shift: np.ndarray, also=None) -> tuple[np.ndarray, float, np.ndarray | None]:
    """(candidate, residual, residuals of ``also``): the first of ``qs`` (the face's middle first)
    whose whole push, the segment q → q + shift, the hand can follow (largest residual ≤ HAND_TOL);
    if none can, the one whose push ends nearest the reach, with that distance (DESIGN 10).  ``also``:
    points solved with the middle candidate's push; their residuals are returned if it passes, else None.

    The middle candidate's path is solved first: it usually passes, and then nothing else is.  Out-of-reach
    points cost the most (Gauss–Newton restarts), and where only the decision is used a point the reach
    sample proves out (:meth:`HandReach.proven_outside`, a KD query) is not solved: a path holding one
    fails unsolved, an end proven out is no candidate (solved only for the nearest miss).  Each point is
    solved on its own (:meth:`HandReach.solve_many`), so the answer is the full search's.
    """
    path = hr.path_points(qs[0], qs[0] + shift, spacing=0.05)
    pts = path if also is None else np.vstack([path, np.atleast_2d(also)])
    out, near = hr.proven_outside(pts)  # one KD query (~60 µs a call here), which solve_many reuses
    if not out[:len(path)].any():
        r = hr.solve_many(pts, nearest=near)[1]
        worst = float(r[:len(path)].max())
        if worst <= HAND_TOL:
            return qs[0], worst, None if also is None else r[len(path):]
    end_pts, ends = np.array([q + shift for q in qs]), np.full(len(qs), np.inf)
    out, near = hr.proven_outside(end_pts)
    out[0] = True  # the middle's end is no candidate any more: solved, like those proven out, for the nearest miss
    if not out.all():  # the paths' ends first: cheap, and the likeliest points of a path to fail
        ends[~out] = hr.solve_many(end_pts[~out], nearest=near[~out])[1]
    # the whole paths of the other candidates whose end is reachable, in order, each on its own: the
    # first the hand can follow is the answer, so the later ones are not solved (nor one proven out)
    for k in [k for k in range(1, len(qs)) if ends[k] <= HAND_TOL]:
        path = hr.path_points(qs[k], qs[k] + shift, spacing=0.05)
        out_k, near_k = hr.proven_outside(path)
        miss = math.inf if out_k.any() else float(hr.solve_many(path, nearest=near_k)[1].max())
        if miss <= HAND_TOL:
            return qs[k], miss, None
    # no push passes: the nearest miss is reported, so every end's residual is needed
    ends[out] = hr.solve_many(end_pts[out], nearest=near[out])[1]
    k = int(ends.argmin())
    return qs[k], float(ends[k]), None
