"""Beyond the paper's scene: learn on random scenes, then reach what the true geometry allows (issue 12).

For every scene seed K of ``--scenes`` (default 0-39; ``--quick`` 0-7) it draws
``planshift.random_scene(K)``, learns with the default settings
(``planshift.learn(scene, seed=K)``), and then, for every group (the hand and
each object), draws targets from the ground-truth oracle
(:mod:`planshift.world.feasibility`), each from its own initial state:

* ``feasible`` — ``--targets`` per group (default 3) spread over the whole oracle-feasible
  range, one from each third of the distance the group can go from where it starts (so the
  far end is always asked for).  An object target lies in the oracle's interval (contacts
  within 60° of the rail) shrunk by ``MARGIN``; a hand target is the hand of joint angles
  uniform within the limits, clear of the objects and connected to the start.
* infeasible, one of each kind the scene has: ``rail_limit`` (an object past its rail's end),
  ``push_chain`` (inside the rail, beyond the interval of the oracle with contacts up to 89°,
  by at least ``INFEASIBLE_MARGIN``), ``arm_reach`` (a hand point at least
  ``INFEASIBLE_MARGIN`` outside the arm's workspace).

Every target goes through ``planshift.rollout`` in DART.  Outcomes: ``success`` (final
error ≤ 0.01 on the TRUE state), ``failed`` (executed, missed), ``refused``
(UnreachableTargetError, with its reason), ``crash`` (any other exception, or a learn
that raised).  For an infeasible target a refusal is correct and a success is a *wrong
success* (an oracle or bench bug: the oracle said it cannot be done).

Output: one JSON line per scene (``"record": "scene"``, learn time) and per target on stdout,
then one ``"record": "summary"`` line; a markdown table of the summary goes to stderr.
``--out FILE`` appends the lines to FILE and skips scenes FILE already holds (restartable;
run disjoint ``--scenes`` ranges in several processes into several files and merge them with
``--summarise FILE...``).  ``--jobs N`` runs N scenes at once, each in its own spawned
process (a crash there kills only that scene).  ``--paper-seeds`` (default 0-2, quick: 0)
also learns the paper scene for the learn-time peer of the same run.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import statistics
import sys
import time
import traceback
from multiprocessing.connection import wait
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

SUCCESS_TOL = 0.01        # the success criterion on the true state
MARGIN = 0.01             # feasible object targets stay this far inside the oracle's interval
MIN_MOVE = 0.03           # a target at least this far from where the group starts
INFEASIBLE_MARGIN = 0.05  # infeasible targets lie at least this far beyond what is feasible


# -- target drawing --------------------------------------------------------------------------------
def obs_index(scene, true_index: int) -> int:
    perm = scene.observation.permutation or list(range(scene.n_observations))
    return list(perm).index(true_index)


def draw_targets(scene, oracle, n_feasible: int, seed: int) -> list[dict]:
    """Every target of one scene: [{group, kind, true_target, episode, fraction, needs_tool, oracle}]."""
    from planshift.world.feasibility import GENEROUS_ANGLE
    from planshift.world.simulator import World

    rng = np.random.default_rng([seed, 12])
    world = World(scene)
    out: list[dict] = []
    counter = [0]

    def start():
        counter[0] += 1
        ep = 1000 * seed + counter[0]
        return ep, world.reset(seed=ep).y_true

    # the hand
    lo = np.array([a for a, _ in scene.arm.joint_limits])
    hi = np.array([b for _, b in scene.arm.joint_limits])
    for third in range(n_feasible):
        ep, y0 = start()
        t = _hand_target(scene, oracle, rng, y0, lo, hi, third / n_feasible, (third + 1) / n_feasible)
        if t is not None:
            out.append({"group": "hand", "kind": "feasible", "episode": ep, **t})
    ep, y0 = start()
    for _ in range(2000):
        p = oracle.ws.base + rng.uniform(-1, 1, 2) * (oracle.ws.reach + 0.3)
        if float(oracle.ws.distance_outside(p)) >= INFEASIBLE_MARGIN:
            v = oracle.hand_target(p, y0[:2], y0[2:])
            out.append({"group": "hand", "kind": "arm_reach", "episode": ep, "true_target": {"0": _r(p[0]), "1": _r(p[1])},
                        "fraction": None, "needs_tool": False, "oracle": v.reason})
            break
    # the objects
    for k, obj in enumerate(scene.objects):
        for third in range(n_feasible):
            ep, y0 = start()
            q0 = y0[2:]
            iv = oracle.interval(k, q0)
            rooms = {1: iv.hi - MARGIN - q0[k], -1: q0[k] - iv.lo - MARGIN}
            sides = [s for s, room in rooms.items() if room >= MIN_MOVE]
            if not sides:
                continue
            w = np.array([rooms[s] for s in sides])
            side = sides[int(rng.choice(len(sides), p=w / w.sum()))]
            room = rooms[side]
            full = room + MARGIN  # how far the oracle says it can go this way
            dist = float(np.clip(rng.uniform(third / n_feasible, (third + 1) / n_feasible) * full, MIN_MOVE, room))
            value = q0[k] + side * dist
            direct, _ = oracle.push(k, side, q0)
            needs_tool = bool(side * (value - direct[k]) > 0)
            verdict = oracle.object_target(k, value, q0)
            assert verdict.feasible, verdict
            out.append({"group": obj.name, "kind": "feasible", "episode": ep, "true_target": {str(2 + k): _r(value)},
                        "fraction": _r(dist / full), "needs_tool": needs_tool,
                        "oracle": f"interval [{iv.lo:.3f}, {iv.hi:.3f}]"})
        ep, y0 = start()
        rail_lo, rail_hi = obj.rail.limits
        side = 1 if rng.random() < 0.5 else -1
        value = (rail_hi if side > 0 else rail_lo) + side * rng.uniform(INFEASIBLE_MARGIN, 0.3)
        out.append({"group": obj.name, "kind": "rail_limit", "episode": ep, "true_target": {str(2 + k): _r(value)},
                    "fraction": None, "needs_tool": False, "oracle": oracle.object_target(k, value, y0[2:]).reason})
        ep, y0 = start()
        ivg = oracle.interval(k, y0[2:], angle=GENEROUS_ANGLE)
        spans = [(a, b) for a, b in ((ivg.hi + INFEASIBLE_MARGIN, rail_hi), (rail_lo, ivg.lo - INFEASIBLE_MARGIN)) if b - a > 0.005]
        if spans:
            a, b = spans[int(rng.integers(len(spans)))]
            value = float(rng.uniform(a, b))
            v = oracle.object_target(k, value, y0[2:], angle=GENEROUS_ANGLE)
            assert not v.feasible and v.kind == "push_chain", v
            out.append({"group": obj.name, "kind": "push_chain", "episode": ep, "true_target": {str(2 + k): _r(value)},
                        "fraction": None, "needs_tool": False, "oracle": v.reason})
    for t in out:
        t["target"] = {str(obs_index(scene, int(i))): v for i, v in t["true_target"].items()}
        t["far"] = t["fraction"] is not None and t["fraction"] >= 2 / 3
    return out


def _hand_target(scene, oracle, rng, y0, lo, hi, f_lo, f_hi) -> dict | None:
    """A reachable hand point clear of the objects, its distance from the start in [f_lo, f_hi) of the farthest."""
    from planshift.world.oracle import forward

    h0 = y0[:2]
    pts = forward(scene, rng.uniform(lo, hi, size=(400, len(lo))))
    s, t = oracle.rail(pts)
    clear = np.ones(len(pts), bool)
    for i, q in enumerate(y0[2:]):
        clear &= oracle.clearance(i, s, t, q) >= 0.02
    pts = pts[clear]
    if not len(pts):
        return None
    dist = np.linalg.norm(pts - h0, axis=1)
    far = float(dist.max())
    order = rng.permutation(len(pts))
    for i in order:
        frac = dist[i] / far
        if f_lo <= frac < f_hi or (f_hi >= 1 and frac >= f_lo):
            if dist[i] < MIN_MOVE:
                continue
            if oracle.hand_target(pts[i], h0, y0[2:]).feasible:
                return {"true_target": {"0": _r(pts[i][0]), "1": _r(pts[i][1])}, "fraction": _r(frac),
                        "needs_tool": False, "oracle": "in the workspace, clear and connected"}
    return None


# -- one scene (in a child process) --------------------------------------------------------------------
def run_scene(task: dict) -> list[dict]:
    """Learn on one scene and run all its targets; returns the JSON records."""
    import planshift
    from planshift.errors import UnreachableTargetError
    from planshift.world.family import is_tool_scene
    from planshift.world.feasibility import Feasibility

    seed, kind = task["seed"], task["kind"]
    scene = planshift.load_scene("paper") if kind == "paper" else planshift.random_scene(seed)
    head = {"scene": f"{kind}-{seed}", "seed": seed}
    if kind == "paper":
        t0, c0 = time.perf_counter(), time.process_time()
        planshift.learn(scene, seed=seed)
        return [{"record": "scene", **head, "family": False, "learn_s": _r(time.perf_counter() - t0),
                 "learn_cpu_s": _r(time.process_time() - c0)}]
    tool = is_tool_scene(scene)
    info = {"joints": scene.arm.n_joints, "objects": len(scene.objects), "noise": scene.observation.noise_sigma,
            "tool_scene": tool}
    oracle = Feasibility(scene)
    targets = draw_targets(scene, oracle, task["targets"], seed)
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        model = planshift.learn(scene, seed=seed)
        learn_error = None
    except Exception as exc:  # a learn that raises is a crash of every target of the scene
        model, learn_error = None, f"learn raised {type(exc).__name__}: {exc}"
        learn_where = traceback.format_exc(limit=-4).strip().splitlines()[-9:]
    recs = [{"record": "scene", **head, "family": True, **info, "learn_s": _r(time.perf_counter() - t0),
             "learn_cpu_s": _r(time.process_time() - c0), "learn_error": learn_error,
             **({"learn_where": learn_where} if learn_error else {}),
             "groups": model.groups if model is not None else None, "targets": len(targets)}]
    for t in targets:
        rec = {"record": "target", **head, **info, **t}
        t1 = time.perf_counter()
        if model is None:
            rec.update(outcome="crash", reason=learn_error)
        else:
            try:
                r = planshift.rollout(model, target={int(k): v for k, v in t["target"].items()}, seed=t["episode"])
                ok = r["final_error"] <= SUCCESS_TOL
                rec.update(outcome="success" if ok else "failed", final_error=_r(r["final_error"], 5),
                           steps=r["steps"], replans=r["replans"], reason=r.get("reason"),
                           mode_sequence=r["mode_sequence"])
            except UnreachableTargetError as exc:
                rec.update(outcome="refused", reason=exc.reason)
            except Exception as exc:
                rec.update(outcome="crash", reason=f"{type(exc).__name__}: {exc}",
                           where=traceback.format_exc(limit=-3).strip().splitlines()[-3:])
        rec["wall_s"] = _r(time.perf_counter() - t1)
        recs.append(rec)
    return recs


def _child(task: dict, conn) -> None:
    from planshift.cli.demo import stdout_to_stderr

    with stdout_to_stderr():  # OSQP prints from C; stdout carries the JSON lines only
        try:
            recs = run_scene(task)
        except Exception as exc:
            recs = [{"record": "scene", "scene": f"{task['kind']}-{task['seed']}", "seed": task["seed"],
                     "family": task["kind"] == "family", "crash": f"{type(exc).__name__}: {exc}",
                     "where": traceback.format_exc(limit=-3).strip().splitlines()[-3:]}]
    conn.send_bytes(json.dumps(recs).encode())
    conn.close()


def run_all(tasks: list[dict], jobs: int, sink) -> None:
    """Each task in its own spawned process, ``jobs`` at a time; ``sink(records)`` as each finishes."""
    ctx = mp.get_context("spawn")
    pending, running = list(tasks), {}
    while pending or running:
        while pending and len(running) < jobs:
            task = pending.pop(0)
            r, w = ctx.Pipe(duplex=False)
            p = ctx.Process(target=_child, args=(task, w), daemon=True)
            p.start()
            w.close()
            running[r] = (p, task)
            sys.stderr.write(f"start {task['kind']}-{task['seed']}\n")
        for r in wait(list(running)):
            p, task = running.pop(r)
            try:
                recs = json.loads(r.recv_bytes())
            except EOFError:  # the child died (e.g. a segfault in native code)
                p.join()
                recs = [{"record": "scene", "scene": f"{task['kind']}-{task['seed']}", "seed": task["seed"],
                         "family": task["kind"] == "family", "crash": f"child process died with exit code {p.exitcode}"}]
            p.join()
            sink(recs)


# -- summary ------------------------------------------------------------------------------------------------
def _slices(rec: dict) -> list[str]:
    out = ["all", f"noise {rec['noise']:g}", f"joints {rec['joints']}", f"objects {rec['objects']}",
           "hand" if rec["group"] == "hand" else "object"]
    if rec["kind"] == "feasible":
        out.append("tool use" if rec["needs_tool"] else "no tool")
        out.append("far third" if rec["far"] else "near two thirds")
    else:
        out.append(f"infeasible: {rec['kind']}")
    return out


def summarise(records: list[dict]) -> dict:
    scenes = [r for r in records if r["record"] == "scene"]
    targets = [r for r in records if r["record"] == "target"]
    table: dict[str, dict] = {}
    for rec in targets:
        for name in _slices(rec):
            row = table.setdefault(name, {"feasible": 0, "success": 0, "failed": 0, "false_refusals": 0,
                                          "infeasible": 0, "correct_refusals": 0, "wrong_successes": 0,
                                          "not_refused": 0, "crashes": 0})
            o = rec["outcome"]
            if rec["kind"] == "feasible":
                row["feasible"] += 1
                row["success"] += o == "success"
                row["failed"] += o == "failed"
                row["false_refusals"] += o == "refused"
            else:
                row["infeasible"] += 1
                row["correct_refusals"] += o == "refused"
                row["wrong_successes"] += o == "success"
                row["not_refused"] += o == "failed"
            row["crashes"] += o == "crash"
    for row in table.values():
        row["success_pct"] = _r(100 * row["success"] / row["feasible"], 1) if row["feasible"] else None
        row["refused_pct"] = _r(100 * row["correct_refusals"] / row["infeasible"], 1) if row["infeasible"] else None
    reasons: dict[str, int] = {}
    for rec in targets:
        if rec["kind"] == "feasible" and rec["outcome"] in ("refused", "failed", "crash"):
            key = f"{rec['outcome']}: {_reason_class(rec.get('reason'))}"
            reasons[key] = reasons.get(key, 0) + 1
    fam = [s for s in scenes if s.get("family") and "learn_s" in s and not s.get("learn_error")]
    pap = [s for s in scenes if not s.get("family") and "learn_s" in s]
    med = lambda v: _r(statistics.median(v)) if v else None  # noqa: E731
    learn = {"family_median_s": med([s["learn_s"] for s in fam]), "family_median_cpu_s": med([s["learn_cpu_s"] for s in fam]),
             "paper_median_s": med([s["learn_s"] for s in pap]), "paper_median_cpu_s": med([s["learn_cpu_s"] for s in pap]),
             "family_scenes": len(fam), "paper_runs": len(pap)}
    if learn["family_median_cpu_s"] and learn["paper_median_cpu_s"]:
        learn["cpu_ratio_family_to_paper"] = _r(learn["family_median_cpu_s"] / learn["paper_median_cpu_s"], 2)
    crashed = [s["scene"] for s in scenes if s.get("crash") or s.get("learn_error")]
    return {"record": "summary", "scenes": sorted({s["scene"] for s in scenes if s.get("family")}),
            "slices": table, "not_reached_by_reason": dict(sorted(reasons.items(), key=lambda kv: -kv[1])),
            "learn": learn, "crashed_scenes": crashed}


def _reason_class(reason: str | None) -> str:
    """A refusal or give-up reason without its numbers, so that like counts with like."""
    import re

    if not reason:
        return "final error above 0.01"
    return re.sub(r"\s+", " ", re.sub(r"-?\d+(\.\d+)?(e-?\d+)?", "#", reason)).strip()


def markdown(summary: dict) -> str:
    order = ["all", "noise 0", "noise 0.001", "noise 0.002", "noise 0.003", "joints 2", "joints 3", "joints 4",
             "objects 1", "objects 2", "objects 3", "hand", "object", "tool use", "no tool", "far third",
             "near two thirds", "infeasible: rail_limit", "infeasible: push_chain", "infeasible: arm_reach"]
    lines = ["| slice | feasible | success | % | false refusals | failed | infeasible | refused | not refused "
             "| wrong successes | crashes |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name in order:
        row = summary["slices"].get(name)
        if row is None:
            continue
        pct = "—" if row["success_pct"] is None else f"{row['success_pct']:g}"
        lines.append(f"| {name} | {row['feasible']} | {row['success']} | {pct} | {row['false_refusals']} | {row['failed']} | "
                     f"{row['infeasible']} | {row['correct_refusals']} | {row['not_refused']} | {row['wrong_successes']} | "
                     f"{row['crashes']} |")
    return "\n".join(lines)


def parse_range(text: str) -> list[int]:
    """``0-9`` or ``0,3,5`` (or a mix: ``0-2,7``); empty for ``""``."""
    out: list[int] = []
    for part in filter(None, text.split(",")):
        a, sep, b = part.partition("-")
        out += list(range(int(a), int(b) + 1)) if sep else [int(a)]
    return out


def _r(v, nd: int = 4):
    return round(float(v), nd)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", default=None, help="scene seeds, e.g. 0-39 or 0,3,5 (default 0-39; --quick 0-7)")
    ap.add_argument("--quick", action="store_true", help="scenes 0-7 and one paper learn")
    ap.add_argument("--targets", type=int, default=3, help="feasible targets per group (default 3)")
    ap.add_argument("--paper-seeds", default=None, help="paper-scene learns for the learn-time peer (default 0-2; --quick 0)")
    ap.add_argument("--jobs", type=int, default=1, help="scenes run at once, each in its own process (default 1)")
    ap.add_argument("--out", default=None, help="append the JSON lines here; scenes already in it are skipped")
    ap.add_argument("--summarise", nargs="+", default=None, metavar="FILE", help="only summarise these JSON-lines files")
    args = ap.parse_args(argv)
    if args.summarise:
        recs = [json.loads(line) for f in args.summarise for line in Path(f).read_text().splitlines() if line.strip()]
        recs = [r for r in recs if r.get("record") in ("scene", "target")]
        summary = summarise(recs)
        print(json.dumps(summary), flush=True)
        sys.stderr.write(markdown(summary) + "\n")
        return 0
    if args.jobs < 1 or args.targets < 1:
        ap.error("--jobs and --targets must be positive")
    scenes = parse_range(args.scenes if args.scenes is not None else ("0-7" if args.quick else "0-39"))
    papers = parse_range(args.paper_seeds if args.paper_seeds is not None else ("0" if args.quick else "0-2"))
    done: list[dict] = []
    if args.out and Path(args.out).exists():
        done = [json.loads(line) for line in Path(args.out).read_text().splitlines() if line.strip()]
    have = {r["scene"] for r in done if r.get("record") == "scene"}
    tasks = [{"kind": "paper", "seed": s, "targets": args.targets} for s in papers if f"paper-{s}" not in have]
    tasks += [{"kind": "family", "seed": s, "targets": args.targets} for s in scenes if f"family-{s}" not in have]
    wanted = {f"paper-{s}" for s in papers} | {f"family-{s}" for s in scenes}
    records = [r for r in done if r.get("scene") in wanted and r.get("record") in ("scene", "target")]
    for r in records:
        print(json.dumps(r), flush=True)
    t_all = time.perf_counter()

    def sink(recs):
        out = open(args.out, "a") if args.out else None
        for r in recs:
            line = json.dumps(r)
            print(line, flush=True)
            if out:
                out.write(line + "\n")
            records.append(r)
        if out:
            out.close()
        s = recs[0]
        n_ok = sum(r.get("outcome") == "success" for r in recs if r.get("kind") == "feasible")
        n_f = sum(r.get("kind") == "feasible" for r in recs)
        sys.stderr.write(f"done {s['scene']}: learn {s.get('learn_s')} s; feasible {n_ok}/{n_f}"
                         f"{'; CRASH ' + s['crash'] if s.get('crash') else ''}\n")

    run_all(tasks, args.jobs, sink)
    summary = summarise(records)
    summary["wall_s"] = _r(time.perf_counter() - t_all, 1)
    print(json.dumps(summary), flush=True)
    sys.stderr.write(markdown(summary) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
