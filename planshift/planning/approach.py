"""Getting the hand to a boundary point from the right side (ours; the paper is silent).

Alg. II (b) sends the hand straight to a via point z_ij(s).  A straight line
from the far side of an object runs through it and pushes it the wrong way.
What the model knows about where the hand cannot go is the object's
boundary: the curves and observed contacts of the current bin (moved to the
object's present position with the learned mapping) enclose it.  So:

* the via point is approached from outside, along its normal (∇F points to
  the lower mode): a *staging* point p + d·n first, then p;
* if the segment to the staging point passes through the disc that bounds
  the object's curves (inflated by a margin), the hand detours through a
  waypoint beside that disc — on the side with the shorter path among the
  waypoints lying in the hand's reachable region R (III.30).

Contact choice: the push moves the pusher along the mapping's direction J;
a contact whose normal is parallel to J pushes straight, one at a corner
slips.  :func:`contact_quality` scores that.
"""
from __future__ import annotations

import numpy as np


def object_disc(model, b, y: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre and radius of a disc enclosing every observed contact, moved to the object's position."""
    pts = b.contacts_now(y[b.pushed_cols], model.maps[b.pushed])
    lo, hi = np.percentile(pts, 1, axis=0), np.percentile(pts, 99, axis=0)
    c = 0.5 * (lo + hi)  # the faces' midpoint: one face usually holds most contacts
    return c, float(np.max(np.linalg.norm(np.clip(pts, lo, hi) - c, axis=1)))


def _segment_hits(a, b, c, r) -> bool:
    ab = b - a
    t = np.clip(np.dot(c - a, ab) / max(np.dot(ab, ab), 1e-12), 0.0, 1.0)
    return float(np.linalg.norm(a + t * ab - c)) < r


def contact_region(model, b, y: np.ndarray):
    """The region the observed contacts enclose (their convex hull, moved to the object's position).

    The contacts are hand-centre positions at which the hand touched the object, so the hand's
    centre inside their hull means touching it.  A disc (:func:`object_disc`) overstates a box's
    sides and cuts its corners: a path the disc test passed clipped a box corner and pushed it from
    there (Task 3, seed 0).  Returns a ``scipy.spatial.Delaunay`` or None (too few contacts, 1-D).
    """
    from scipy.spatial import Delaunay, QhullError

    pts = b.contacts_now(y[b.pushed_cols], model.maps[b.pushed])
    if pts.shape[1] != 2 or len(pts) < 4:
        return None
    lo, hi = np.percentile(pts, 1, axis=0), np.percentile(pts, 99, axis=0)
    try:
        return Delaunay(np.clip(pts, lo, hi))
    except QhullError:
        return None


def _segment_enters(a, b, region, step: float = 0.005) -> bool:
    if region is None:
        return False
    n = max(2, int(np.ceil(float(np.linalg.norm(b - a)) / step)) + 1)
    samples = a[None, :] + np.linspace(0.0, 1.0, n)[1:-1, None] * (b - a)[None, :]
    return bool(len(samples)) and bool(np.any(region.find_simplex(samples) >= 0))


def route(model, hand: np.ndarray, staging: np.ndarray, disc: tuple[np.ndarray, float], *, margin: float = 0.08,
          region=None) -> list[np.ndarray]:
    """Waypoints from ``hand`` to ``staging`` that keep outside the object's disc.

    The shortest path in the visibility graph of the hand, the staging point and 24 points
    on the inflated circle around the object that lie in the hand's reachable region R:
    one waypoint is not always enough (the disc overstates a box's corners).  With ``region``
    (:func:`contact_region`) a segment must also stay out of the contacts' hull, which holds a
    box's corners that the disc's core cuts off.
    """
    c, r = disc
    r_out = r + margin
    core = 0.85 * r  # the curves run a hand radius outside the object: its core is inside them

    def blocked(a, b_) -> bool:
        return _segment_hits(a, b_, c, core) or _segment_enters(a, b_, region)

    if not blocked(hand, staging):
        return [staging]
    hand_reach = _hand_reach_points(model)
    ring = [c + r_out * np.array([np.cos(a), np.sin(a)]) for a in np.linspace(0, 2 * np.pi, 24, endpoint=False)]
    if hand_reach is not None:
        ring = [w for w in ring if np.min(np.linalg.norm(hand_reach - w, axis=1)) <= 2 * model.settings.reach_radius]
    nodes = [np.asarray(hand, float), *ring, np.asarray(staging, float)]
    n = len(nodes)
    dist = np.full(n, np.inf)
    prev = [-1] * n
    dist[0] = 0.0
    done = np.zeros(n, bool)
    for _ in range(n):  # Dijkstra on a complete graph of a few dozen nodes
        i = int(np.argmin(np.where(done, np.inf, dist)))
        if not np.isfinite(dist[i]) or i == n - 1:
            break
        done[i] = True
        for j in range(n):
            if done[j] or blocked(nodes[i], nodes[j]):
                continue
            d = dist[i] + float(np.linalg.norm(nodes[j] - nodes[i]))
            if d < dist[j]:
                dist[j], prev[j] = d, i
    if not np.isfinite(dist[-1]):  # no clear path: go out radially first, then on
        out = c + r_out * (hand - c) / (np.linalg.norm(hand - c) + 1e-12)
        return [out, staging]
    path, k = [], n - 1
    while k > 0:
        path.append(nodes[k])
        k = prev[k]
    return path[::-1]


def _hand_reach_points(model):
    cells = list(model.reach.cells_of((model.tip_mode(0),)))
    if cells:
        return cells[0][1]
    data = model.discovery.mode_data(model.tip_mode(0))["y"]
    return data[:, model.groups[0]] if len(data) else None


def contact_quality(model, b, point: np.ndarray, normal: np.ndarray, y: np.ndarray) -> float:
    """|cos| between the contact normal and the direction the pusher moves when pushing (1 = straight push)."""
    tip = b.pushed
    probe = model.maps[tip].dlower(point, y[b.pushed_cols], np.ones(len(b.pushed_cols)))
    return float(abs(probe @ normal) / (np.linalg.norm(probe) + 1e-12))
