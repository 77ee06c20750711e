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
    label = scene.observation_labels()[col]
    name, _, var = label.partition(".")
    for obj in scene.objects:
        if obj.name == name and var == "q":
            return obj.name, float(obj.rail.limits[0]), float(obj.rail.limits[1])
    return None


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
        k = len(b.pusher_cols)
        off = b.contact_x[:, k:k + 1] - b.contact_x[:, :k]
        way = np.sign(end - y[b.pushed_cols])
        match = np.all(np.sign(b.contact_dv) == way, axis=1) if np.any(way) else np.ones(len(off), bool)
        if np.count_nonzero(match) < MIN_FACE:
            break
        o = off[match, 0]
        end = end - median(o)
        p90, p10 = percentiles(o, (90, 10))
        out.append((pusher, end.copy(), float(np.subtract(p90, p10))))
    return out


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


def _past_data(cells: list, now: np.ndarray, goal: np.ndarray) -> bool:
    """Does a 1-D ``goal`` lie past every observed value of its group in the direction from ``now``?"""
    if len(goal) != 1 or not cells:
        return False
    pts = np.concatenate([p for _, p in cells])[:, 0]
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
