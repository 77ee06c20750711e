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
   ``reach_relaxed`` in the plan).
4. Via points: for every transition, the discrete boundary parameter is
   refined by a CasADi/IPOPT NLP — the shortest motion in the planning space
   to a point on F = 0, near the curve z(s) within the chosen cell of s.

A target that cannot be reached is refused with a one-sentence reason, before
any motion: :class:`planshift.errors.UnreachableTargetError`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from planshift.approach import contact_quality
from planshift.errors import InvalidInputError, SolverError, UnreachableTargetError
from planshift.reach import bin_centre, bin_label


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
    reach_distance: float = 0.0
    timings_ms: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {
            "feasible": True,
            "target": {str(k): v for k, v in self.target.items()},
            "group": self.group,
            "target_mode": self.target_mode,
            "transition_sequence": list(self.tau),
            "g": [list(s) for s in self.g],
            "mode_sequence": self.mode_sequence,
            "via_points": self.via_points,
            "predicted": self.predicted,
            "reach_relaxed": self.reach_relaxed,
            "reach_distance": self.reach_distance,
        }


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


def _vector(v, n: int, name: str) -> np.ndarray:
    try:
        a = np.asarray(v, float).reshape(-1)
    except (TypeError, ValueError):
        raise InvalidInputError(f"{name} must be a list of {n} numbers") from None
    if a.shape != (n,):
        raise InvalidInputError(f"{name} must have {n} entries, got {a.size}")
    if not np.all(np.isfinite(a)):
        raise InvalidInputError(f"{name} must be finite (no NaN or infinity)")
    return a


def plan(model, *, observation, joints, target) -> Plan:
    """Plan for ``target`` from the current observation (Alg. II, steps 1–3, and via points).

    Raises
    ------
    InvalidInputError : malformed observation, joints or target.
    UnreachableTargetError : the target cannot be reached (with the reason).
    """
    import time

    t0 = time.perf_counter()
    y = _vector(observation, model.scene.n_observations, "observation")
    _vector(joints, model.scene.arm.n_joints, "joints")
    tgt = parse_target(target, len(y))
    # step 1: the owning group and the target mode
    idx = sorted(tgt)
    owners = {model.group_of(i) for i in idx}
    if None in owners:
        never = [i for i in idx if model.group_of(i) is None]
        raise UnreachableTargetError(f"observation variable(s) {never} never moved during learning, so nothing is known to move them")
    if len(owners) != 1:
        raise UnreachableTargetError(f"indices {idx} belong to different groups {sorted(owners)}; a target must be one group")
    group = owners.pop()
    if sorted(model.groups[group]) != idx:
        raise UnreachableTargetError(f"indices {idx} are only part of group {model.groups[group]}; give a value for each of its variables")
    chain = model.chain(group)
    tau = tuple(model.tip_mode(g) for g in chain)
    if None in tau or tau not in model.reach.transitions:
        raise UnreachableTargetError(f"the mode sequence to move group {group} was never observed")
    goal = np.array([tgt[i] for i in model.groups[group]])
    # step 3: g† — bins of the current positions, boundary parameters whose R holds the target
    want_bins = tuple(bin_label(y[model.groups[h]], model.settings.bin_width) for h in chain[1:])
    best = None
    for g, pts in model.reach.cells_of(tau):
        dist = float(np.min(np.linalg.norm(pts - goal, axis=1)))
        if dist > model.reach.radius[group]:
            continue
        off = sum(abs(int(a.split(";")[0]) - int(b.split(";")[0])) for (_, a), b in zip(g, want_bins))
        score = (off, dist)
        if best is None or score < best[0]:
            best = (score, g, dist)
    if best is None:
        raise UnreachableTargetError(
            f"target {_fmt(goal)} for group {group} lies outside every reachable region estimated during exploration")
    (off, _), g, dist = best
    t1 = time.perf_counter()
    via, predicted = _via_points(model, y, chain, g, goal)
    t2 = time.perf_counter()
    return Plan(target=tgt, group=group, target_mode=tau[-1], tau=tau, g=g,
                mode_sequence=[model.mode_groups(m) for m in tau], via_points=via, predicted=predicted,
                reach_relaxed=off > 0, reach_distance=round(dist, 5),
                timings_ms={"search": round(1e3 * (t1 - t0), 3), "via": round(1e3 * (t2 - t1), 3)})


def _fmt(v) -> str:
    return "[" + ", ".join(f"{x:.3g}" for x in np.ravel(v)) + "]"


def _via_points(model, y, chain, g, goal):
    via, predicted = [], []
    cur = {k: y[model.groups[k]].copy() for k in chain}
    for k, (pusher, pushed) in enumerate(zip(chain, chain[1:])):
        b = model.boundary_between(pusher, pushed)
        if b is None:
            raise UnreachableTargetError(f"no boundary was learned between groups {pusher} and {pushed}")
        s_label = g[k][0] if k < len(g) else "c0:0"
        point, info = via_point(model, b, y, s_label, cur[pusher])
        via.append({"boundary": [pusher, pushed], "point": point.tolist(), **info})
        predicted.append({"mode": model.mode_groups(model.tip_mode(pusher)), "group": pusher,
                          "from": cur[pusher].tolist(), "to": point.tolist(),
                          "length": float(np.linalg.norm(point - cur[pusher]))})
        if k + 1 < len(chain) - 1:  # where the pushed group will be when it meets the next one
            cur[pushed] = cur[pushed]
    tip = chain[-1]
    predicted.append({"mode": model.mode_groups(model.tip_mode(tip)), "group": tip, "from": cur[tip].tolist(),
                      "to": goal.tolist(), "length": float(np.linalg.norm(goal - cur[tip]))})
    return via, predicted


def via_point(model, b, y, s_label: str, pusher_now: np.ndarray) -> tuple[np.ndarray, dict]:
    """The via point on boundary ``b`` for the pushed group's current value (Alg. II (b)).

    The discrete candidate z(s_d) of the chosen cell (component, s index) on the curve of the
    nearest bin is moved to the object's position (the mapping, III.11) and refined by an NLP:
    min ‖p − y_pusher‖² + w‖p − z(s) − shift‖²  s.t.  F([p; y_pushed]) = 0,  s in the cell.
    """
    y_pushed = y[b.pushed_cols]
    lab, parts = b.parts_near(y_pushed)
    comp, _, s_idx = s_label.partition(":")
    c = int(comp[1:]) if comp.startswith("c") and comp[1:].isdigit() else 0
    c = min(c, len(parts) - 1)
    part = parts[c]
    L = getattr(part, "n_segments", 0)
    s_d = float(np.clip(float(s_idx or 0) * model.settings.s_step, 0, L)) if L else 0.0
    z = np.asarray(part.z(s_d), float).reshape(-1)
    shift = b.transfer(z, lab, y_pushed, model.maps[b.pushed]) - z
    info = {"bin": lab, "component": c, "s_discrete": s_d, "pushed_at_plan": y_pushed.tolist()}
    if L == 0:  # a point boundary: the refinement is the root of F on the line
        p = z + shift
        info["s"] = 0.0
        info["refined"] = False
        return p, info
    lo, hi = max(0.0, s_d - 0.5 * model.settings.s_step), min(float(L), s_d + 0.5 * model.settings.s_step)
    try:
        s_opt, p = _refine(model, b, lab, c, part, pusher_now, y_pushed, shift, (lo, hi), s_d)
        info.update({"s": s_opt, "refined": True})
    except SolverError as exc:
        p = z + shift
        info.update({"s": s_d, "refined": False, "solver": exc.status})
    n = b.normal(p, y_pushed)
    info["normal"] = n.tolist()
    info["contact_quality"] = round(contact_quality(model, b, p, n, y), 4)
    return p, info


_SOLVERS: dict = {}


def _refine(model, b, lab, c, part, pusher_now, y_pushed, shift, bounds, s0):
    key = (id(b), lab, c)
    if key not in _SOLVERS:
        dim = len(b.pusher_cols)
        s = ca.SX.sym("s")
        p = ca.SX.sym("p", dim)
        prm = ca.SX.sym("prm", dim + len(b.pushed_cols) + dim)  # pusher now, pushed now, shift
        hand, q, sh = prm[:dim], prm[dim:dim + len(b.pushed_cols)], prm[dim + len(b.pushed_cols):]
        F = b.casadi()
        z = part.z_casadi(s) + sh
        obj = ca.sumsqr(p - hand) + 50.0 * ca.sumsqr(p - z)
        g = F(ca.vertcat(p, q)) / b.f_range
        nlp = {"x": ca.vertcat(s, p), "p": prm, "f": obj, "g": g}
        opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "ipopt.max_iter": 60,
                "ipopt.tol": 1e-8}
        _SOLVERS[key] = ca.nlpsol(f"via_{len(_SOLVERS)}", "ipopt", nlp, opts)
    solver = _SOLVERS[key]
    z0 = np.asarray(part.z(s0), float).reshape(-1) + shift
    dim = len(z0)
    res = solver(x0=np.concatenate([[s0], z0]), p=np.concatenate([pusher_now, y_pushed, shift]),
                 lbx=np.concatenate([[bounds[0]], -np.inf * np.ones(dim)]),
                 ubx=np.concatenate([[bounds[1]], np.inf * np.ones(dim)]), lbg=0.0, ubg=0.0)
    status = solver.stats()["return_status"]
    if status not in ("Solve_Succeeded", "Solved_To_Acceptable_Level"):
        raise SolverError(f"via-point NLP did not converge: {status}", solver="ipopt", status=status)
    x = np.asarray(res["x"], float).reshape(-1)
    return float(x[0]), x[1:]
