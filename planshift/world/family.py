"""A family of random scenes beyond the paper's (issue 12), every one well formed.

``random_scene(seed)`` makes an arm of 2–4 joints and 1–3 boxes or discs on one
rail — the number of joints is ``2 + seed % 3`` and of objects ``1 + (seed // 3) % 3``,
so that any 9 consecutive seeds hold every combination — and draws everything
else from ``numpy.random.default_rng(seed)``: link lengths, base, joint limits,
shapes, sizes, gaps, fixed or ranged initial positions, rail limits, initial
postures, the observation noise (0, 0.001, 0.002 or 0.003) and a random order of
the observation.  The drawing is
derived from the geometry the true arm gives, never from the paper scene's
numbers: the arm is drawn first, its workspace computed
(:class:`~planshift.world.workspace.Workspace`), and the objects are placed on
the stretch of the rail the hand reaches.  Every scene it returns satisfies
(and ``tests/test_family.py`` checks independently):

* objects are ordered along the rail and do not overlap over their whole
  initial ranges (every pair of extremes);
* the hand can touch the first object's lower-q face, and push it at least
  ``MIN_TRAVEL`` toward higher q, wherever it starts;
* every initial posture keeps the hand at least ``POSTURE_CLEARANCE`` from
  every object over its whole initial range; postures sit left of, right of and
  above the first object, like the paper's (babbling starts there, so it pushes
  the first object);
* with probability ½ when there are ≥ 2 objects (the *tool* scenes), the last
  object cannot be touched by the hand anywhere from where it starts up to its
  rail's end, yet the chain of the others can push it at least ``MIN_TRAVEL``;
  otherwise the hand can touch the last object directly where it starts.

A draw that misses a property is redrawn from the same generator, so the scene
of a seed is fixed.
"""
from __future__ import annotations

import itertools

import numpy as np

from planshift.errors import PlanshiftError
from planshift.world.feasibility import GENEROUS_ANGLE, Feasibility
from planshift.world.oracle import forward, inverse
from planshift.world.scene import Scene, parse_scene
from planshift.world.workspace import Workspace

NOISE_LEVELS = (0.0, 0.001, 0.002, 0.003)
MIN_TRAVEL = 0.15         # the pushes a scene promises move the object at least this far
POSTURE_CLEARANCE = 0.02  # hand surface to object surface at every initial posture
MAX_ATTEMPTS = 400
PLACEMENTS_PER_ARM = 8    # object placements tried on one arm before drawing another
HAND_RADIUS = 0.05        # the paper's hand; the objects' sizes are drawn relative to the arm


def random_scene(seed: int) -> Scene:
    """A random well-formed scene (see the module docstring), the same for the same seed.

    Raises
    ------
    InvalidInputError : a seed that is not a non-negative integer.
    PlanshiftError : no well-formed scene within ``MAX_ATTEMPTS`` draws (not observed).

    Examples
    --------
    >>> s = random_scene(3)
    >>> 2 <= s.arm.n_joints <= 4 and 1 <= len(s.objects) <= 3
    True
    """
    from planshift.errors import InvalidInputError

    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise InvalidInputError("the scene seed must be a non-negative integer")
    rng = np.random.default_rng(seed)
    # The counts the bench slices by cycle with the seed (any 9 consecutive seeds hold every
    # pair of joints and objects); the tool property is drawn first.  Redrawing a scene that
    # misses a promise therefore cannot bias the slices toward the easy ones.
    n = 2 + seed % 3
    m = 1 + (seed // 3) % 3
    tool = m >= 2 and bool(rng.random() < 0.5)
    for _ in range(MAX_ATTEMPTS // PLACEMENTS_PER_ARM):
        arm = _arm(rng, n)
        ws = Workspace(parse_scene({"name": "probe", "arm": arm, "objects": []}))
        for _ in range(PLACEMENTS_PER_ARM):
            data = _draw(rng, seed, arm, ws, m, tool)
            if data is not None:
                return parse_scene(data)
    raise PlanshiftError(f"no well-formed random scene for seed {seed} in {MAX_ATTEMPTS} draws")


def is_tool_scene(scene: Scene) -> bool:
    """The paper's property: the hand cannot touch the last object where it starts (so a tool must push it)."""
    if len(scene.objects) < 2:
        return False
    f = Feasibility(scene)
    return not any(f.can_touch(len(scene.objects) - 1, q) for q in initial_corners(scene))


def initial_corners(scene: Scene) -> list[np.ndarray]:
    """Every combination of the objects' initial extremes (a fixed initial is its own extreme)."""
    ends = [[o.initial] if isinstance(o.initial, float) else list(o.initial) for o in scene.objects]
    return [np.array(c, float) for c in itertools.product(*ends)]


# -- drawing --------------------------------------------------------------------------------
def _arm(rng, n: int) -> dict:
    total = rng.uniform(1.2, 1.9)
    frac = rng.dirichlet(np.full(n, 4.0))
    frac = np.maximum(frac, 0.12)
    links = total * frac / frac.sum()
    limits = [[rng.uniform(-1.6, -0.6), rng.uniform(0.8, 1.8)]]
    for _ in range(n - 1):  # elbow-like joints bend mostly one way, some pass through straight
        if n == 2:
            limits.append([rng.uniform(-2.9, -2.2), rng.uniform(-0.3, 0.3)])
        else:
            limits.append([rng.uniform(-2.4, -1.0), rng.uniform(-0.2, 0.9)])
    base = [rng.uniform(-0.3, 0.3), total * rng.uniform(0.2, 0.45)]
    mid = [(lo + hi) / 2 for lo, hi in limits]
    return {"base": _r(base), "links": _r(links), "joint_limits": [_r(lim) for lim in limits],
            "hand_radius": HAND_RADIUS, "initial_postures": [_r(mid)]}


def _shape(rng, scale: float) -> dict:
    if rng.random() < 0.5:
        return {"kind": "box", "width": _r(scale * rng.uniform(0.1, 0.32)), "height": _r(scale * rng.uniform(0.08, 0.3))}
    return {"kind": "disc", "radius": _r(scale * rng.uniform(0.04, 0.12))}


def _half(shape: dict) -> float:
    return shape["width"] / 2 if shape["kind"] == "box" else shape["radius"]


def _draw(rng, seed: int, arm: dict, ws: Workspace, m: int, tool: bool) -> dict | None:
    scale = float(sum(arm["links"]))
    rail = {"origin": [0.0, 0.0], "direction": [1.0, 0.0]}
    # the stretch of the rail line (t = 0) the hand centre reaches, on the far side of the base
    xs = np.arange(arm["base"][0], arm["base"][0] + scale, 0.005)
    ok = ws.contains(np.stack([xs, np.zeros_like(xs)], axis=1))
    if ok.sum() < 20:
        return None
    runs = _runs(ok)
    i0, i1 = max(runs, key=lambda r: r[1] - r[0])
    xa, xb = xs[i0], xs[i1 - 1]
    if xb - xa < 0.4:
        return None
    r = HAND_RADIUS
    objects, hi_prev, half_prev = [], None, None
    for k in range(m):
        shape = _shape(rng, scale)
        e = _half(shape)
        width = 0.0 if rng.random() < 0.4 else float(rng.uniform(0.05, 0.3))
        if k == 0:  # the hand's lower-face contact x = q − e − r lies in [xa, xb] with room to push
            lo_q = xa + e + 3 * r + 0.05
            hi_q = xb + e + r - rng.uniform(MIN_TRAVEL + 0.05, 0.4) - width
            if hi_q < lo_q:
                return None
            q_lo = float(rng.uniform(lo_q, hi_q))
        else:
            gap = rng.uniform(0.02, 0.2) if tool else rng.uniform(0.03, 0.35)
            q_lo = hi_prev + half_prev + gap + e
        objects.append({"name": f"object{k + 1}", "shape": shape, "rail": dict(rail),
                        "initial": _r(q_lo) if width == 0 else _r([q_lo, q_lo + width])})
        hi_prev, half_prev = q_lo + width, e
    if tool:
        last = objects[-1]
        shift = _untouchable_shift(rng, arm, ws, objects)
        if shift is None:
            return None
        init = last["initial"]
        last["initial"] = _r(init + shift) if isinstance(init, float) else _r([init[0] + shift, init[1] + shift])
    for o in objects:
        lo, hi = (o["initial"], o["initial"]) if isinstance(o["initial"], float) else o["initial"]
        o["rail"]["limits"] = _r([lo - rng.uniform(0.15, 0.8), hi + rng.uniform(0.3, 1.0)])
    data = {"name": f"random-{seed}", "arm": arm, "objects": objects,
            "observation": {"permutation": [int(i) for i in rng.permutation(2 + m)],
                            "noise_sigma": float(rng.choice(NOISE_LEVELS))},
            "episode_length": 100, "max_joint_step": 0.05}
    if not _promises(parse_scene(data), tool, ws):
        return None
    postures = _postures(rng, parse_scene(data), ws)
    if len(postures) < 2:
        return None
    data["arm"]["initial_postures"] = postures
    return data


def _untouchable_shift(rng, arm, ws, objects) -> float | None:
    """How far to move the last object up the rail so the hand cannot touch it (None: never)."""
    trial = {"name": "probe", "arm": arm,
             "objects": [{**o, "rail": {**o["rail"], "limits": [-50.0, 50.0]}} for o in objects]}
    f = Feasibility(parse_scene(trial), workspace=ws)
    q = np.array([o["initial"] if isinstance(o["initial"], float) else o["initial"][0] for o in objects])
    k = len(objects) - 1
    base = q[k]
    for shift in np.arange(0.0, 1.5, 0.01):
        q[k] = base + shift
        if not f.can_touch(k, q):
            return float(shift + rng.uniform(0.01, 0.08))
    return None


def _postures(rng, scene: Scene, ws: Workspace) -> list[list[float]]:
    """Joint angles putting the hand left of, right of and above the first object (its whole initial range)."""
    f = Feasibility(scene, workspace=ws)
    o = scene.objects[0]
    lo, hi = (o.initial, o.initial) if isinstance(o.initial, float) else o.initial
    e, h, r = f.half[0], f.across[0], f.r
    side = np.sign(scene.arm.base[1] - scene.objects[0].rail.origin[1]) or 1.0
    wanted = [(lo - e - r - rng.uniform(0.03, 0.12), rng.uniform(-0.5, 0.5) * h),
              (hi + e + r + rng.uniform(0.03, 0.12), rng.uniform(-0.5, 0.5) * h),
              (rng.uniform(lo, hi), side * (h + r + rng.uniform(0.03, 0.12)))]
    lims = np.array(scene.arm.joint_limits)
    out = []
    for s, t in wanted:
        goal = f.world(s, t)
        for _ in range(8):  # random restarts: the damped least squares can stall at a joint limit
            th, res = inverse(scene, goal, rng.uniform(lims[:, 0], lims[:, 1]))
            if res < 1e-4:
                break
        else:
            continue
        th = _r(th)
        th = [float(np.clip(a, lo_, hi_)) for a, (lo_, hi_) in zip(th, lims)]
        if posture_clearance(scene, th) >= POSTURE_CLEARANCE:
            out.append(th)
    # the paper's babbling needs a start that pushes the first object up the rail
    return out if out and _left_of_first(scene, out) else []


def posture_clearance(scene: Scene, theta) -> float:
    """Least distance between the hand's surface and any object's surface over its whole initial range."""
    f = Feasibility(scene)  # geometry only: its workspace is never computed here
    s, t = f.rail(forward(scene, np.asarray(theta, float)))
    best = np.inf
    for k, o in enumerate(scene.objects):
        lo, hi = (o.initial, o.initial) if isinstance(o.initial, float) else o.initial
        best = min(best, float(f.clearance(k, s, t, lo, sweep=hi - lo)))
    return best


def _left_of_first(scene: Scene, postures) -> bool:
    o = scene.objects[0]
    lo = o.initial if isinstance(o.initial, float) else o.initial[0]
    return any(forward(scene, np.array(p))[0] < lo for p in postures)


def _promises(scene: Scene, tool: bool, ws: Workspace) -> bool:
    """The properties of the module docstring that need the oracle."""
    f = Feasibility(scene, workspace=ws)
    m = len(scene.objects)
    for q in initial_corners(scene):
        final, _ = f.push(0, 1, q)
        if final[0] - q[0] < MIN_TRAVEL:
            return False
        if tool:
            if f.can_touch(m - 1, q):
                return False
            if f.interval(m - 1, q).hi - q[m - 1] < MIN_TRAVEL:
                return False
            # nowhere on its way up the rail can the hand touch it either
            ahead = np.arange(q[m - 1], scene.objects[-1].rail.limits[1] + 1e-9, 0.01)
            for v in ahead:
                qq = q.copy()
                qq[m - 1] = v
                if f.can_touch(m - 1, qq, angle=GENEROUS_ANGLE):
                    return False
        elif m >= 2 and not f.can_touch(m - 1, q):
            return False
    return True


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) of every run of True."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


def _r(v, nd: int = 3):
    if isinstance(v, (list, tuple, np.ndarray)):
        return [round(float(x), nd) for x in v]
    return round(float(v), nd)
