"""Where a push along the chain must stop short of the target (issue 12; ours, DESIGN 12).

The planner's reach through the chain (:mod:`planshift.learning.reach_chain`) says how far the
hand can follow a push; these say what else ends it:

* a pusher that is itself an object cannot go past its rail's end (scene input, like the
  target's own rail check): where it ends is the pushed group's end less their observed contact
  offset, down the chain (:func:`_pusher_ends`, :func:`_check_rail`);
* a target inside an R-ball (III.30) but past every observation of the push lies up to R_r
  beyond the data, where the hand may no longer follow: the hand must follow on from where it
  was at the farthest push (:func:`_past_data`, :func:`_follow_past_data`).
"""
from __future__ import annotations

import numpy as np

from planshift.errors import UnreachableTargetError
from planshift.learning.reach_chain import hand_reach
from planshift.quantile import median, percentiles

#: a target this far past where a group was seen stopped, or a pusher past its rail's end, is refused
STOP_TOL = 0.02
#: contacts that make a face (a median of 3 outvotes one outlier); the planner's via points use it too
MIN_FACE = 3


def _rail_of(scene, col: int):
    """(object name, lo, hi) of the rail whose position is observed at ``col``, or None.

    The scene states its rails' limits (they are input, like the arm's lengths); the learner never
    uses them, but a target beyond one is impossible whatever was learned, and the reason says so.
    """
    # observation_labels()'s order, without building its list (every plan asks for each target column):
    # the unpermuted vector is the hand's x and y, then each object's q in the scene's order
    p = scene.observation.permutation
    k = p[col] if p else col
    if k < 2:
        return None
    obj = scene.objects[k - 2]
    return obj.name, float(obj.rail.limits[0]), float(obj.rail.limits[1])


def _pusher_ends(model, y, chain, goal):
    """(pusher, its end value, slack) down a chain of 1-D groups, for pushing the tip to ``goal``.

    Each object pusher ends where the group it pushes ends less their observed contact offset
    (the median of pushed − pusher over the contacts that pushed that way; the contacts are
    the data, a via point is one of them moved onto the SVM's F = 0).  The slack is the
    offsets' 10-90 % spread.  Empty where a group of the chain is not 1-D.
    """
    out = []
    end = np.asarray(goal, float)
    for pusher, pushed in reversed(list(zip(chain, chain[1:]))):
        if pusher == 0:
            break
        b = model.boundary_between(pusher, pushed)
        if b is None or b.contact_x is None or not len(b.contact_x) or len(b.pusher_cols) != 1 or len(end) != 1:
            break
        way = np.sign(end - y[b.pushed_cols])
        offset = _contact_offset(b, way)
        if offset is None:
            break
        end = end - offset[0]
        out.append((pusher, end.copy(), offset[1]))
    return out


def _contact_offset(b, way: np.ndarray):
    """(median, 10-90 % spread) of pushed − pusher over ``b``'s contacts that pushed the way of the
    signs ``way`` (all zero: every contact), or None with fewer than MIN_FACE of them.

    It depends on the model only, so it is kept on ``b`` per sign pattern (like the planner's face
    cache), for the contact arrays it was computed from: a refit replaces them, and with them the
    entry.  The numbers are the same as computed afresh (~0.2 ms a plan through a chain of objects).
    """
    key = tuple(float(v) for v in way)
    cache = b.__dict__.get("_offsets")
    if cache is None or cache[0] is not b.contact_x or cache[1] is not b.contact_dv:
        cache = b._offsets = (b.contact_x, b.contact_dv, {})
    if key not in cache[2]:
        k = len(b.pusher_cols)
        off = b.contact_x[:, k:k + 1] - b.contact_x[:, :k]
        match = np.all(np.sign(b.contact_dv) == way, axis=1) if np.any(way) else np.ones(len(off), bool)
        if np.count_nonzero(match) < MIN_FACE:
            cache[2][key] = None
        else:
            o = off[match, 0]
            p90, p10 = percentiles(o, (90, 10))
            cache[2][key] = (median(o), float(np.subtract(p90, p10)))
    return cache[2][key]


def _check_rail(model, group: int, end: np.ndarray, *, pushing: int, slack: float = 0.0) -> None:
    """Refuse when pushing ``pushing`` along the chain needs the pusher ``group`` past its rail's end.

    The rails' limits are scene input (like the target's own rail check); where the pusher ends
    is the learned mappings' prediction (``pusher_end``), so a target is refused only when that
    end lies more than STOP_TOL plus ``slack`` (the spread of the contact offsets it is predicted
    from, :func:`_pusher_ends`) outside the rail.
    """
    for c, v in zip(model.groups[group], np.ravel(end)):
        rail = _rail_of(model.scene, c)
        if rail is None:
            continue
        past = max(rail[1] - float(v), float(v) - rail[2])
        if past > STOP_TOL + slack:
            raise UnreachableTargetError(
                f"moving group {pushing} there needs group {group} at {float(v):.3f}, beyond the end of "
                f"{rail[0]}'s rail, which runs from {rail[1]:g} to {rail[2]:g}")


def _past_data(cells: list, now: np.ndarray, goal: np.ndarray, points: np.ndarray | None = None) -> bool:
    """Does a 1-D ``goal`` lie past every observed value of its group in the direction from ``now``?
    ``points``: the cells' points concatenated, when the caller has them (the planner keeps them)."""
    if len(goal) != 1 or not cells:
        return False
    pts = (np.concatenate([p for _, p in cells]) if points is None else points)[:, 0]
    if not len(pts):
        return False
    return bool(goal[0] > pts.max()) if goal[0] > now[0] else bool(goal[0] < pts.min())


def _follow_past_data(model, tau, group, y, goal, via0) -> float:
    """How far outside its reach the hand must go to push a 1-D group on from the farthest push
    observed (in the tip mode τ[-1], the way from ``y`` to ``goal``) to ``goal``.

    The hand's position at that push is data; the rest of its path is the planned push's, scaled:
    the mappings are linear (III.11), so the hand moves (pusher_end − via point) · (goal − far) /
    (goal − now) beyond it.  The largest residual along that segment (0: it can follow).
    """
    col = model.groups[group][0]
    rows = model.discovery.mode_data(tau[-1])["y"]
    now, g = float(y[col]), float(goal[0])
    if not len(rows) or g == now:
        return 0.0
    far_row = rows[int(np.argmax(rows[:, col]))] if g > now else rows[int(np.argmin(rows[:, col]))]
    far = float(far_row[col])
    hand = far_row[model.groups[0]]
    whole = np.asarray(via0["pusher_end"], float) - np.asarray(via0["point"], float)
    end = hand + whole * (g - far) / (g - now)
    hr = hand_reach(model)
    # the hand was at ``hand`` (data): whatever residual the learned kinematics gives there is the
    # map's error near the edge of the reach (or noise), not a place it cannot go
    return max(0.0, hr.path_residual(hand, end) - hr.residual(hand))


def _moved(model, dv: np.ndarray) -> np.ndarray:
    """Rows of ``dv`` (pushed steps) in which the pushed group moved at all: past the learner's
    smallest motion threshold (its ``floor``).  Without noise a step labelled as a push may move
    the object by a settling 2e-5 with the hand far away; it pushed the object no way."""
    floor = float(getattr(model.discovery, "floor", 0.0) or 0.0)
    return np.max(np.abs(dv), axis=1) >= floor


def _theil_sen(q: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Median of the pairwise slopes dp/dq (per column of p (N, d)) over pairs 1 cm apart or more."""
    i, j = np.triu_indices(len(q), 1)
    dq = q[j] - q[i]
    keep = np.abs(dq) > 0.01
    if not np.any(keep):
        return np.full(p.shape[1], np.nan)
    return np.median((p[j[keep]] - p[i[keep]]) / dq[keep, None], axis=0)


#: observed contacts (quantiles across the face) whose own push the hand is tried on
_FOLLOW_CONTACTS = 9


def _follow_contacts(model, y, chain, goal) -> float | None:
    """How far outside its reach the hand must go to push a chain of 1-D groups to ``goal``, from
    the observed contacts themselves (ours, DESIGN 12): None where that cannot be said.

    The planned push moves the hand by the mapping's follow slope (P⁺) times the whole displacement
    of the first object; a slope a few per cent off (partial-contact steps in P's fit) or tilted off
    the rail puts the end centimetres from where the hand will be, at the edge of the reach.  Here:

    * the first object's end is where the chain's contact offsets put it (:func:`_pusher_ends`, the
      data, as the rail check uses);
    * each observed hand contact that pushed it that way is carried with the object along the
      mapping's follow direction, as far per unit of the object as the contacts themselves moved
      along it (their position against the pushed value, Theil–Sen: positions, unlike steps, are not
      biased by a step that began before the contact; a lateral slope from a handful of contacts
      would be the hand's drift, family scene 26, where it let the hand "follow" a push it cannot);
    * the hand can follow when, for some of them, the push from where that contact is now to where
      it is at the end stays in the reach (the oracle's "some contact offset is reachable").
    """
    if len(chain) < 2 or len(model.groups[0]) != 2 or any(len(model.groups[g]) != 1 for g in chain[1:]):
        return None
    first = chain[1]
    ends = _pusher_ends(model, y, chain, goal)
    if len(ends) != len(chain) - 2:
        return None
    v1 = float(ends[-1][1][0]) if ends else float(np.ravel(goal)[0])
    b = model.boundary_between(0, first)
    if b is None or b.contact_x is None or not len(b.contact_x) or b.contact_dv is None:
        return None
    now = float(y[model.groups[first]][0])
    if v1 == now:
        return 0.0
    k = len(b.pusher_cols)
    way = np.sign(v1 - now)
    sel = (np.sign(b.contact_dv[:, 0]) == way) & _moved(model, b.contact_dv)
    if np.count_nonzero(sel) < MIN_FACE:
        return None
    p, q = b.contact_x[sel, :k], b.contact_x[sel, k]
    # the line's direction is the mapping's (fitted on every pushing step); how far a contact moves
    # along it per unit of the pushed group is the contacts' own (their positions along it against
    # the pushed value): a lateral slope from a handful of contacts is the hand's drift, not the rail
    f = np.asarray(model.map_between(0, first).follow_, float)[:, 0]
    along = f / (np.linalg.norm(f) + 1e-12)
    beta = float(_theil_sen(q, (p @ along)[:, None])[0])
    if not (np.isfinite(beta) and beta > 0):
        return None
    rho = beta * along
    base = p - q[:, None] * rho
    # inliers of the face: the contacts' offset along the line (a spurious contact, with the hand
    # elsewhere, lies off it)
    dev = np.abs(base @ along - np.median(base @ along))
    keep = dev <= max(3.0 * 1.4826 * float(np.median(dev)), 0.01)
    if np.count_nonzero(keep) < MIN_FACE:
        return None
    base = base[keep]
    # a few contacts across the face, by quantile of where along the face they touched
    order = np.argsort(base @ np.array([-along[1], along[0]]))
    pick = order[np.unique(np.linspace(0, len(order) - 1, _FOLLOW_CONTACTS).round().astype(int))]
    hr = hand_reach(model)
    starts, stops = base[pick] + now * rho, base[pick] + v1 * rho
    paths = [hr.path_points(a, c, spacing=0.05) for a, c in zip(starts, stops)]
    res = hr.solve_many(np.vstack(paths))[1]
    cuts = np.cumsum([0] + [len(pp) for pp in paths])
    return float(min(np.max(res[cuts[i]:cuts[i + 1]]) for i in range(len(paths))))
