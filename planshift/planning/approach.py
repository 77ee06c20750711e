"""Getting the hand to a boundary point from the right side (ours; the paper is silent).

Alg. II (b) sends the hand straight to a via point z_ij(s).  A straight line
from the far side of an object runs through it and pushes it the wrong way.
What the model knows about where the hand cannot go is the object's
boundary: the curves and observed contacts of the current bin (moved to the
object's present position with the learned mapping) enclose it.  So:

* the via point is approached from outside, along its normal (∇F points to
  the lower mode): a *staging* point p + d·n first, then p;
* the hand keeps out of the convex hull of each object's observed contacts
  (hand centres touching it: the object grown by the hand): if the segment to
  the staging point passes through one, the hand takes the shortest path
  around the hulls' corners, grown by a margin, among those it can reach.

Contact choice: the push moves the pusher along the mapping's direction J;
a contact whose normal is parallel to J pushes straight, one at a corner
slips.  :func:`contact_quality` scores that.
"""
from __future__ import annotations

import numpy as np

from planshift.quantile import median, percentiles


def object_disc(model, b, y: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre and radius of a disc enclosing every observed contact, moved to the object's position."""
    pts = b.contacts_now(y[b.pushed_cols], model.map_between(b.pusher, b.pushed))
    lo, hi = np.percentile(pts, 1, axis=0), np.percentile(pts, 99, axis=0)
    c = 0.5 * (lo + hi)  # the faces' midpoint: one face usually holds most contacts
    return c, float(np.max(np.linalg.norm(np.clip(pts, lo, hi) - c, axis=1)))


def object_polygon(model, b, y: np.ndarray, *, certain: bool = False) -> np.ndarray:
    """Where the hand's centre cannot go without touching the object: a rectangle (4, 2), CCW
    (:func:`_object_polygon`), moved to the object's present value.

    Every point the polygon is made of -- the contacts (:meth:`Boundary.contacts_now`) and the free
    hand positions (:func:`_free_hand`) -- is carried with the object by the same ``follow_ @ q``:
    so the polygon at ``q`` is the one at ``q = 0`` moved by ``follow_ @ q`` (medians and
    percentiles of shifted data are the shifted ones, equal to rounding).  That one is computed
    once per boundary, mapping and data, not at every call: the planner asks for it a few times a
    plan, and it was ~30 % of a hand plan's CPU (two sorts over every contact and free position).
    """
    hit = _at_zero(model, b, len(y), certain)
    if hit is None:
        return _object_polygon(model, b, y, certain=certain)
    q = np.asarray(y, float)[b.pushed_cols]
    return hit[1] + hit[0][1] @ q


def _at_zero(model, b, n_y: int, certain: bool) -> list | None:
    """object_polygon's kept entry: (the arrays it was made from, the polygon at q = 0, its
    half-planes or None until asked for), or None where the mapping has no ``follow_`` to move it by."""
    gmap = model.map_between(b.pusher, b.pushed)
    follow = getattr(gmap, "follow_", None)
    if follow is None or b.contact_x is None:
        return None
    # the entry remembers the very arrays it was made from: refits make new ones, never edit them
    base = free_hand_base(model, b)
    made = (gmap, follow, b.contact_x, b.contact_dv, base)
    cache = b.__dict__.setdefault("_polygon_at_zero", {})
    hit = cache.get(certain)
    if hit is None or any(u is not v for u, v in zip(hit[0], made)):
        hit = cache[certain] = [made, _object_polygon(model, b, np.zeros(n_y), certain=certain), None]
    return hit


def object_halfplanes(model, b, y: np.ndarray, *, certain: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(normals (4, 2), offsets (4,)) of :func:`object_polygon` at ``y``: n·x <= c inside.

    The polygon at q is the one at q = 0 moved by t = follow_ @ q, so its sides keep their normals
    and each offset moves by n·t: the half-planes at q = 0 are kept with that polygon, and a call is
    two small products.  Recomputing the sides of the moved polygon (:func:`_halfplanes`) was about
    a third of a hand plan's CPU, which asks whether its target lies inside an object
    (:func:`planshift.learning.reach_chain.inside_object`, issue 13).  The same half-planes to rounding.
    """
    hit = _at_zero(model, b, len(y), certain)
    t = None if hit is None else hit[0][1] @ np.asarray(y, float)[b.pushed_cols]
    if t is None or t.shape != hit[1].shape[1:]:  # no follow_, or a pusher that is not the planar hand
        return _halfplanes(object_polygon(model, b, y, certain=certain))
    if hit[2] is None:
        hit[2] = _halfplanes(hit[1])
    n, c0 = hit[2]
    return n, c0 + n @ t


def _object_polygon(model, b, y: np.ndarray, *, certain: bool = False) -> np.ndarray:
    """Where the hand's centre cannot go without touching the object, at ``y``: a rectangle (4, 2), CCW.

    The observed contacts, moved to the object's present position, are hand centres
    touching it: the object grown by the hand covers them.  The hand-alone observations
    (the lower mode), moved with the object likewise, are hand centres that did *not*
    touch it: the object ends before them.  In the frame of the object's line of motion
    in the hand's space (``GroupMap.follow_``):

    * along it, between the two faces — each the median contact of the pushes from that
      side; where pushes were seen from one side only, the depth behind that face is how
      far behind it the hand was seen moving freely (the nearest 5 % of the free
      observations across the face's middle; the face's extent if never);
    * across it, over the contacts' spread (1st to 99th percentile), and — unless
      ``certain`` — out to where the hand was seen moving freely alongside the object's
      middle (the nearest 5 % beyond the contacts): what is known free, not only what is
      known occupied, so that a route around it does not graze an edge no push touched.
    """
    gmap = model.map_between(b.pusher, b.pushed)
    pts = b.contacts_now(y[b.pushed_cols], gmap)
    if pts.shape[1] != 2 or len(pts) < 2 or b.contact_dv is None or len(b.contact_dv) != len(pts):
        c, rad = object_disc(model, b, y)
        a = np.linspace(0, 2 * np.pi, 16, endpoint=False)
        return c + rad / np.cos(np.pi / 16) * np.stack([np.cos(a), np.sin(a)], axis=1)
    follow = getattr(gmap, "follow_", None)  # the object's line of motion in the hand's space
    ax = follow[:, 0] / np.linalg.norm(follow[:, 0]) if follow is not None else \
        -b.push_normal(gmap, np.ones(len(b.pushed_cols)))
    lat = np.array([-ax[1], ax[0]])
    sign = np.sign(b.contact_dv[:, 0])
    along, across = pts @ ax, pts @ lat
    free = _free_hand(model, b, y)
    f_along, f_across = free @ ax, free @ lat
    lo_l, hi_l = percentiles(across, (1, 99))
    sides = {s: sign == s for s in (1.0, -1.0)}
    faces = {s: median(along[m]) for s, m in sides.items() if m.any()}
    # a face's spread: its contacts' 10-90 % range along the axis (pushes are labelled a step or two
    # late, so contacts scatter a little inside the object)
    spread = {s: max(0.01, float(np.subtract(*percentiles(along[sides[s]], (90, 10))))) for s in faces}
    if len(faces) == 2 and faces[-1.0] - faces[1.0] <= max(spread.values()):
        # the "−" face (pushed from the high side) at or below the "+" face is no face: a few
        # spurious push labels under noise; the face with more contacts is the object's
        weak = min(faces, key=lambda v: np.count_nonzero(sides[v]))
        del faces[weak]
    if len(faces) == 2:
        lo_a, hi_a = faces[1.0], faces[-1.0]  # "+" pushes from the low side, "−" from the high side
    else:
        (s, face), = faces.items()
        c_lo, c_hi = percentiles(across[sides[s]], (25, 75))  # the face's middle, not its edges
        behind = s * (f_along - face)  # how far into the object's side of the face
        # a free hand "behind" the face by less than the face's spread is at the face (the last
        # free steps before a late push label): it would make a sliver of the object, that a
        # route then cuts through
        mid = (f_across >= c_lo) & (f_across <= c_hi) & (behind > spread[s])
        depth = percentiles(behind[mid], (5,))[0] if np.count_nonzero(mid) >= 5 else float(hi_l - lo_l)
        lo_a, hi_a = (face, face + depth) if s > 0 else (face - depth, face)
    if hi_a < lo_a:
        lo_a, hi_a = hi_a, lo_a
    if not certain:
        q = 0.25 * (hi_a - lo_a)
        mid = (f_along >= lo_a + q) & (f_along <= hi_a - q)
        above, below = f_across[mid & (f_across > hi_l)], f_across[mid & (f_across < lo_l)]
        hi_l = percentiles(above, (5,))[0] if len(above) >= 5 else hi_l
        lo_l = percentiles(below, (95,))[0] if len(below) >= 5 else lo_l
    return np.array([lo_a * ax + lo_l * lat, hi_a * ax + lo_l * lat, hi_a * ax + hi_l * lat, lo_a * ax + hi_l * lat])


def _free_hand(model, b, y: np.ndarray) -> np.ndarray:
    """Hand positions of the lower mode (the hand moving, the object not), moved to the object's present value."""
    gmap = model.map_between(b.pusher, b.pushed)
    return free_hand_base(model, b) + gmap.dfollow(y[b.pushed_cols])


def free_hand_base(model, b) -> np.ndarray:
    """The lower mode's hand positions less the mapping's carry of their object value (cached on ``b``).

    dfollow is linear: hand + F(q_now − q) = (hand − Fq) + Fq_now, so the part without q_now is
    computed once per boundary and mapping (:meth:`planshift.learning.model.Model.prepare`).
    """
    key = "_free_hand"
    cached = getattr(b, key, None)
    gmap = model.map_between(b.pusher, b.pushed)
    if cached is None or cached[0] is not gmap:
        data = model.discovery.mode_data(b.lower)["y"]
        hand, q = data[:, b.pusher_cols], data[:, b.pushed_cols]
        base = hand - q @ np.asarray(gmap.follow_, float).T if len(q) and getattr(gmap, "follow_", None) is not None \
            else (hand - np.array([gmap.dfollow(v) for v in q]) if len(q) else np.empty((0, len(b.pusher_cols))))
        cached = (gmap, base)
        setattr(b, key, cached)
    return cached[1]


def staging_point(model, b, y: np.ndarray, point, normal, distance: float) -> np.ndarray:
    """The point ``distance`` outside the object's polygon along the via point's outward normal.

    The via point lies on the learned F = 0, which may sit a little inside the face the
    contacts show; the staging point is measured from whichever is farther out, and comes
    closer (down to a tenth) where the full distance is out of the hand's reach.
    """
    from planshift.learning.reach_chain import HAND_TOL, hand_reach

    point, normal = np.asarray(point, float), np.asarray(normal, float)
    if b.pusher != 0 or len(point) != 2:
        return point + distance * normal
    n, c = _halfplanes(object_polygon(model, b, y))
    # how far along the normal the point must move to leave the polygon: 0 when it is outside
    # already; else where the ray first crosses a side facing it (the polygon is convex, so
    # leaving one half-plane is leaving it — leaving every facing one would overshoot at a corner)
    inside = bool(np.all(n @ point <= c))
    out = min([(ci - ni @ point) / (ni @ normal) for ni, ci in zip(n, c) if ni @ normal > 0.3], default=0.0) if inside else 0.0
    out = max(out, 0.0)
    # near the edge of the hand's reach the full distance may be out of it, and in a gap between
    # two objects it may lie in the other one (the hand would push that one first): come in closer
    tries = [point + (out + f * distance) * normal for f in (1.0, 0.5, 0.25, 0.1)]
    ok = hand_reach(model).solve_many(np.array(tries))[1] <= HAND_TOL
    others = [object_polygon(model, model.boundary_between(0, h), y) for h in model.pushed_by(0)
              if h != b.pushed and _has_contacts(model, h)]
    free = ok & np.array([not any(_inside(t, poly) for poly in others) for t in tries])
    if free.any():
        return tries[int(np.argmax(free))]
    return tries[int(np.argmax(ok))] if ok.any() else tries[-1]


def _has_contacts(model, h) -> bool:
    b = model.boundary_between(0, h)
    return b is not None and model.map_between(0, h) is not None and b.contact_x is not None and len(b.contact_x) > 0


def obstacles(model, y: np.ndarray) -> list[np.ndarray]:
    """The polygons of every object the hand pushes (the objects it can run into)."""
    out = []
    for h in model.pushed_by(0):
        b = model.boundary_between(0, h)
        if b is not None and model.map_between(0, h) is not None and b.contact_x is not None and len(b.contact_x):
            out.append(object_polygon(model, b, y))
    return out


def _halfplanes(poly: np.ndarray):
    """(normals (k, 2), offsets (k,)) with n·x <= c inside, for a CCW convex polygon."""
    e = np.roll(poly, -1, axis=0) - poly
    n = np.stack([e[:, 1], -e[:, 0]], axis=1)
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-15
    return n, np.einsum("kd,kd->k", n, poly)


def segment_hits(a, b, poly: np.ndarray, grow: float = 0.0) -> bool:
    """Does the segment a → b pass through the polygon's interior, its sides moved out by ``grow``?  Cyrus–Beck."""
    n, c = _halfplanes(poly)
    c = c + grow
    a, d = np.asarray(a, float), np.asarray(b, float) - np.asarray(a, float)
    t0, t1 = 0.0, 1.0
    for ni, ci in zip(n, c):
        num, den = ci - ni @ a, ni @ d
        if abs(den) < 1e-15:
            if num < 0:
                return False
            continue
        t = num / den
        if den > 0:
            t1 = min(t1, t)
        else:
            t0 = max(t0, t)
        if t0 > t1:
            return False
    return t1 - t0 > 1e-9


def _inside(p, poly: np.ndarray) -> bool:
    n, c = _halfplanes(poly)
    return bool(np.all(n @ np.asarray(p, float) <= c))


def _grown(poly: np.ndarray, margin: float) -> list[np.ndarray]:
    """The corners of the polygon offset outward by ``margin`` (two per vertex, one per edge normal)."""
    n, _ = _halfplanes(poly)
    out = []
    for k, v in enumerate(poly):
        out.append(v + margin * n[k - 1])
        out.append(v + margin * n[k])
    return out


def route(model, hand: np.ndarray, staging: np.ndarray, polys: list[np.ndarray], *,
          margin: float = 0.04) -> list[np.ndarray]:
    """Waypoints from ``hand`` to ``staging`` that keep out of the objects' polygons.

    The shortest path in the visibility graph of the hand, the staging point and the
    polygons' corners grown by ``margin`` that the hand can reach (the learned kinematics
    over the observed joint range, :mod:`planshift.learning.reach_chain`).
    """
    from planshift.learning.reach_chain import HAND_TOL, hand_reach

    hand, staging = np.asarray(hand, float), np.asarray(staging, float)
    # a polygon the hand is already in (it overstates the object a little) does not bind
    # the first leg: the hand leaves it the shortest way the graph finds
    around = [p for p in polys if not _inside(hand, p)]
    # nor does one the staging point lies in (in a gap narrower than the polygons say, between
    # two objects): with it no path is clear, and the hand would go straight through the rest
    polys = [p for p in polys if not _inside(staging, p)]
    around = [p for p in around if not _inside(staging, p)]

    def clear(a, b, first=False, last=False):
        # a path keeps at least 40 % of the margin from every polygon — but the staging point
        # lies just outside the object's face, so the last leg need only stay out of it
        grow = -0.005 if last else 0.4 * margin
        return not any(segment_hits(a, b, p, grow) for p in (around if first else polys))

    if clear(hand, staging, first=True, last=True):
        return [staging]
    corners = [w for p in polys for w in _grown(p, margin)]
    if corners:
        ok = hand_reach(model).solve_many(np.array(corners))[1] <= HAND_TOL
        corners = [w for w, keep in zip(corners, ok) if keep]
    nodes = [hand, *corners, staging]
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
            if done[j] or not clear(nodes[i], nodes[j], first=i == 0, last=j == n - 1):
                continue
            d = dist[i] + float(np.linalg.norm(nodes[j] - nodes[i]))
            if d < dist[j]:
                dist[j], prev[j] = d, i
    if not np.isfinite(dist[-1]):  # no clear path (the hand starts inside a polygon): straight on
        return [staging]
    path, k = [], n - 1
    while k > 0:
        path.append(nodes[k])
        k = prev[k]
    return path[::-1]


def contact_quality(model, b, point: np.ndarray, normal: np.ndarray, y: np.ndarray) -> float:
    """|cos| between the contact normal and the direction the pusher moves when pushing (1 = straight push)."""
    tip = b.pushed
    probe = model.map_between(b.pusher, tip).dlower(point, y[b.pushed_cols], np.ones(len(b.pushed_cols)))
    return float(abs(probe @ normal) / (np.linalg.norm(probe) + 1e-12))
