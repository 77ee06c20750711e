"""The paper's tasks and random ones over many seeds: success, accuracy, path, plan latency (issue 6).

Prints one JSON line per task kind on stdout (progress on stderr)::

    {"task": "T3", "runs": 10, "successes": 9, "refused": 0, "errors": 0, "median_final_error": ..., "median_steps": ...,
     "path_ratio": ..., "plan_ms_p50": ..., "plan_ms_p95": ..., "plan_ms_cold_p50": ..., "seeds": [...]}

Task kinds (targets by index into y of the ``paper`` scene):

* ``T1`` hand to [1.3, 0.6]; ``T2`` box to 0.5; ``T3`` disc to 1.9 — one run per seed, from the
  scene's initial state drawn with that seed (as ``planshift run --seed K``).
* ``random-hand`` / ``random-box`` / ``random-disc`` — ``--random`` targets per seed drawn with a
  seeded generator from plausible ranges: hand points the true arm reaches (joint angles uniform
  inside the limits with a 10 % margin, clear of the objects at the start), box q1 in [0.35, 1.2],
  disc q2 in [1.65, 1.9]; each from its own initial state.
* ``unreachable`` — disc at 3.0, hand at [3, 3], box at −1: a success is a refusal
  (:class:`~planshift.errors.UnreachableTargetError`); nothing is executed.

Columns: ``median_final_error`` and ``median_steps`` over the executed runs (not refused);
``path_ratio`` = executed hand path length / :func:`planshift.world.oracle.oracle_path_length` (the
shortest hand path an agent knowing the true geometry takes), median over the successful runs;
``plan_cpu_ms_p50``/``p95`` = CPU time (the thread's) of in-process :func:`planshift.planning.planner.plan`
at the start state, over ``--plan-repeats`` repeated calls per run after the first call
(``plan_cpu_ms_cold_p50``: that first call, on a freshly loaded model; ``cold_to_warm_cpu`` their
ratio), with ``plan_ms_*``, the wall time, beside it.  ``--budget-scale K`` learns with every
phase's budget times K (its own cache entries), for plan time against the amount of data.

One model per seed, learned with the default budget and cached in a temp directory keyed by the
seed and a hash of the library's source, so re-running after a code change relearns but re-running
the bench does not.  ``--quick`` runs seeds 0–2.  ``--noise SIGMA`` learns and runs on the paper scene
with that observation noise (its own cache entries).
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from planshift.cli.progress import steps  # noqa: E402
from planshift.planning.controller import rollout  # noqa: E402
from planshift.cli.demo import stdout_to_stderr  # noqa: E402
from planshift.errors import PlanshiftError, UnreachableTargetError  # noqa: E402
from planshift.world.oracle import forward, oracle_path_length  # noqa: E402
from planshift.planning.planner import plan  # noqa: E402
from planshift.world.simulator import World  # noqa: E402

KINDS = ["T1", "T2", "T3", "random-hand", "random-box", "random-disc", "unreachable"]
FIXED = {"T1": {0: 1.3, 1: 0.6}, "T2": {2: 0.5}, "T3": {3: 1.9}}
UNREACHABLE = [{3: 3.0}, {0: 3.0, 1: 3.0}, {2: -1.0}]
BOX_RANGE, DISC_RANGE = (0.35, 1.2), (1.65, 1.9)


# -- model cache (shared with bench/learn_time.py) ---------------------------------------------
#: subpackages that cannot change what is learned (presentation and command line)
_NOT_LEARNING = {"figures", "cli"}


def source_hash() -> str:
    """Hash of the library's source: a cached model is only reused by the code that learned it."""
    h = hashlib.sha1()
    for p in sorted((ROOT / "planshift").rglob("*.py")):
        rel = p.relative_to(ROOT / "planshift")
        if rel.parts[0] in _NOT_LEARNING:
            continue
        h.update(str(rel).encode())
        h.update(p.read_bytes())
    return h.hexdigest()[:12]


def cache_dir() -> Path:
    d = Path(os.environ.get("PLANSHIFT_BENCH_CACHE", Path(tempfile.gettempdir()) / "planshift-bench-models"))
    d.mkdir(parents=True, exist_ok=True)
    return d


def cache_path(seed: int, src: str | None = None, noise: float | None = None, budget_scale: int = 1) -> Path:
    tag = ("" if noise is None else f"-noise{noise:g}") + ("" if budget_scale == 1 else f"-budget{budget_scale}x")
    # PLANSHIFT_BENCH_SRC pins the models to one code version's, so a planning change is timed on
    # the very models its predecessor planned on (a before/after on the same data).
    return cache_dir() / f"paper{tag}-seed{seed}-{src or os.environ.get('PLANSHIFT_BENCH_SRC') or source_hash()}.npz"


def paper_scene(noise: float | None = None):
    from planshift.world.scene import load_scene

    scene = load_scene("paper")
    return scene if noise is None else scene.with_overrides(noise=noise)


def scaled_budget(k: int) -> dict | None:
    """Every phase of the default budget times ``k`` (None for k = 1: the default itself)."""
    from dataclasses import asdict

    from planshift.learning.protocol import Budget

    return None if k == 1 else {f: k * v for f, v in asdict(Budget()).items()}


def get_model(seed: int, *, fresh: bool = False, noise: float | None = None, budget_scale: int = 1):
    """The default-budget model of ``seed`` (on the paper scene, at observation noise ``noise``
    if given; every phase's budget times ``budget_scale``): from the cache, or learned (and cached)."""
    from planshift.errors import ModelFormatError
    from planshift.learning.protocol import learn
    from planshift.learning.model import Model

    path = cache_path(seed, noise=noise, budget_scale=budget_scale)
    if path.exists() and not fresh:
        try:
            return Model.load(path), 0.0, True
        except ModelFormatError:
            pass  # a stale or broken cache entry: learn again
    t0 = time.perf_counter()
    with stdout_to_stderr():  # stdout is for the JSON lines only
        model = learn(paper_scene(noise), seed=seed, budget=scaled_budget(budget_scale))
    model.save(path)
    # read back: the first plan is then always on a freshly loaded model (what plan_cpu_ms_cold says),
    # whether the model was cached or learned in this run
    return Model.load(path), time.perf_counter() - t0, False


# -- targets -------------------------------------------------------------------------------------------
def _true_order(scene, y_obs) -> np.ndarray:
    """The unpermuted [hand x, hand y, q...] from an observation-order vector."""
    perm = scene.observation.permutation or list(range(scene.n_observations))
    out = np.empty(len(perm))
    out[np.asarray(perm)] = np.asarray(y_obs, float)
    return out


def _obs_index(scene, true_index: int) -> int:
    perm = scene.observation.permutation or list(range(scene.n_observations))
    return list(perm).index(true_index)


def random_hand_target(scene, rng, objects0) -> dict[int, float]:
    """A point the true arm reaches with margin, not on an object at the start."""
    lo = np.array([a for a, _ in scene.arm.joint_limits])
    hi = np.array([b for _, b in scene.arm.joint_limits])
    m = 0.1 * (hi - lo)
    r = scene.arm.hand_radius
    for _ in range(1000):
        p = forward(scene, rng.uniform(lo + m, hi - m))
        clear = True
        for obj, q in zip(scene.objects, objects0):
            c = np.asarray(obj.rail.origin) + q * np.asarray(obj.rail.direction)
            if obj.shape.kind == "box":
                d = np.abs(p - c) - np.array([obj.shape.width, obj.shape.height]) / 2
                dist = float(np.linalg.norm(np.maximum(d, 0.0)) + min(max(d[0], d[1]), 0.0))
            else:
                dist = float(np.linalg.norm(p - c) - obj.shape.radius)
            clear &= dist > r + 0.05
        if clear:
            return {_obs_index(scene, 0): round(float(p[0]), 3), _obs_index(scene, 1): round(float(p[1]), 3)}
    raise RuntimeError("no clear hand target found")


def targets_for(kind: str, seed: int, n_random: int, scene) -> list[tuple[dict[int, float], int]]:
    """[(target, episode seed)] of one kind for one model seed."""
    if kind in FIXED:
        return [({_obs_index(scene, k): v for k, v in FIXED[kind].items()}, seed)]
    if kind == "unreachable":
        return [({_obs_index(scene, k): v for k, v in t.items()}, seed) for t in UNREACHABLE]
    rng = np.random.default_rng([seed, KINDS.index(kind)])
    out = []
    for j in range(n_random):
        ep = 1000 * seed + 10 * KINDS.index(kind) + j  # its own initial state
        if kind == "random-hand":
            y0 = World(scene).reset(seed=ep).y_true  # already in the true order
            out.append((random_hand_target(scene, rng, y0[2:]), ep))
        elif kind == "random-box":
            out.append(({_obs_index(scene, 2): round(float(rng.uniform(*BOX_RANGE)), 3)}, ep))
        else:
            out.append(({_obs_index(scene, 3): round(float(rng.uniform(*DISC_RANGE)), 3)}, ep))
    return out


# -- one run --------------------------------------------------------------------------------------------
def plan_latency(model, obs, target, repeats: int) -> tuple[list[float], list[float], bool, str | None]:
    """(wall ms list, CPU ms list, refused, error) for plan() at the observation: the first call, then
    ``repeats`` warm ones.  CPU time (this thread's) is what other load on the machine disturbs least."""
    times, cpu, refused, error = [], [], False, None
    for _ in range(repeats + 1):
        t0, c0 = time.perf_counter(), time.thread_time()
        try:
            plan(model, observation=obs.y, joints=obs.theta, target=target)
        except UnreachableTargetError:
            refused = True
        except PlanshiftError as exc:  # the planner failing otherwise is a failure of the run, not of the bench
            error = f"plan() raised {type(exc).__name__}: {exc}"
        times.append(1e3 * (time.perf_counter() - t0))
        cpu.append(1e3 * (time.thread_time() - c0))
    return times, cpu, refused, error


def hand_path_length(scene, traj) -> float:
    cols = [_obs_index(scene, 0), _obs_index(scene, 1)]
    h = np.asarray(traj, float)[:, cols]
    return float(np.sum(np.linalg.norm(np.diff(h, axis=0), axis=1)))


def run_one(model, kind: str, target: dict[int, float], episode: int, repeats: int) -> dict:
    scene = model.scene
    obs = World(scene).reset(seed=episode)
    wall, cpu, refused, error = plan_latency(model, obs, target, repeats)
    rec = {"kind": kind, "target": {str(k): v for k, v in target.items()}, "episode": episode,
           "plan_ms_first": wall[0], "plan_ms": wall[1:], "plan_cpu_ms_first": cpu[0], "plan_cpu_ms": cpu[1:],
           "refused": refused}
    if error is not None:
        rec.update(success=False, error=error)
        return rec
    if kind == "unreachable":
        rec["success"] = refused
        return rec
    if refused:
        rec["success"] = False
        return rec
    try:
        r = rollout(model, target=target, seed=episode)
    except UnreachableTargetError:  # the plan() above succeeded, so this would be a library bug
        rec.update(success=False, refused=True)
        return rec
    except PlanshiftError as exc:
        rec.update(success=False, error=str(exc))
        return rec
    y0 = _true_order(scene, r["trajectory"][0])
    true_target = {scene.observation.permutation[k] if scene.observation.permutation else k: v
                   for k, v in target.items()}
    oracle = oracle_path_length(scene, y0[:2], true_target, y0[2:])
    rec.update(success=bool(r["success"]), final_error=float(r["final_error"]), steps=int(r["steps"]),
               replans=int(r["replans"]), hand_path=hand_path_length(scene, r["trajectory"]), oracle_path=oracle,
               mode_sequence=r["mode_sequence"], reason=r.get("reason"))
    return rec


# -- aggregation ----------------------------------------------------------------------------------------
def _median(v):
    return round(float(statistics.median(v)), 5) if v else None


def _pct(v, q):
    return round(float(np.percentile(v, q)), 3) if v else None


def aggregate(kind: str, recs: list[dict], seeds: list[int]) -> dict:
    ex = [r for r in recs if "steps" in r]
    ok = [r for r in ex if r["success"]]
    warm = [t for r in recs for t in r["plan_ms"]]
    cpu = [t for r in recs for t in r["plan_cpu_ms"]]
    ratios = [r["hand_path"] / r["oracle_path"] for r in ok if r["oracle_path"] > 0.01]
    return {
        "task": kind, "runs": len(recs), "successes": sum(bool(r["success"]) for r in recs),
        "refused": sum(bool(r["refused"]) for r in recs),
        "errors": sum("error" in r for r in recs),
        "median_final_error": _median([r["final_error"] for r in ex]),
        "median_steps": _median([r["steps"] for r in ex]),
        "path_ratio": _median(ratios),
        "plan_cpu_ms_p50": _pct(cpu, 50), "plan_cpu_ms_p95": _pct(cpu, 95),
        "plan_cpu_ms_cold_p50": _pct([r["plan_cpu_ms_first"] for r in recs], 50),
        "cold_to_warm_cpu": round(_pct([r["plan_cpu_ms_first"] for r in recs], 50) / _pct(cpu, 50), 3)
        if cpu and _pct(cpu, 50) else None,
        "plan_ms_p50": _pct(warm, 50), "plan_ms_p95": _pct(warm, 95),
        "plan_ms_cold_p50": _pct([r["plan_ms_first"] for r in recs], 50),
        "seeds": seeds,
        "failed": [{"target": r["target"], "episode": r["episode"],
                    **({"reason": r.get("reason") or r.get("error")} if "steps" in r or "error" in r
                       else {"reason": "refused" if r["refused"] else "not refused"})}
                   for r in recs if not r["success"]][:5],
    }


def parse_seeds(text: str) -> list[int]:
    """``0-9`` or ``0,3,5`` (or a mix: ``0-2,7``)."""
    out: list[int] = []
    for part in text.split(","):
        a, sep, b = part.partition("-")
        out += list(range(int(a), int(b) + 1)) if sep else [int(a)]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", default="0-9", help="model seeds, e.g. 0-9 or 0,2,5 (default 0-9)")
    ap.add_argument("--quick", action="store_true", help="seeds 0-2 only (a few minutes)")
    ap.add_argument("--random", type=int, default=3, help="random targets per seed and kind (default 3)")
    ap.add_argument("--plan-repeats", type=int, default=5, help="timed plan() calls per run (default 5)")
    ap.add_argument("--kinds", default=",".join(KINDS), help="comma-separated subset of " + ",".join(KINDS))
    ap.add_argument("--fresh", action="store_true", help="relearn even if a cached model exists")
    ap.add_argument("--noise", type=float, default=None,
                    help="observation noise σ of the paper scene (default: the preset's)")
    ap.add_argument("--budget-scale", type=int, default=1,
                    help="learn with every phase's budget times K (plan time against the data's size; own cache)")
    ap.add_argument("--details", default=None, help="also write every run as JSON lines to this file")
    ap.add_argument("--quiet", action="store_true", help="no progress bar or per-run lines on stderr")
    args = ap.parse_args(argv)
    seeds = [0, 1, 2] if args.quick else parse_seeds(args.seeds)
    kinds = [k for k in args.kinds.split(",") if k]
    bad = set(kinds) - set(KINDS)
    if bad:
        ap.error(f"unknown kind(s): {', '.join(sorted(bad))}")
    recs: dict[str, list[dict]] = {k: [] for k in kinds}
    # every model stays referenced until the end (what the planner caches on a model lives as long)
    models = []
    t_all = time.perf_counter()
    per_seed = {"random-hand": args.random, "random-box": args.random, "random-disc": args.random,
                "unreachable": len(UNREACHABLE)}
    bar = steps(None, total=len(seeds) * sum(per_seed.get(k, 1) for k in kinds), desc="runs", quiet=args.quiet)
    say = (lambda text: None) if args.quiet else (lambda text: bar.write(text.rstrip("\n"), file=sys.stderr))
    for seed in seeds:
        bar.set_description(f"seed {seed}: learning")
        model, learn_s, cached = get_model(seed, fresh=args.fresh, noise=args.noise, budget_scale=args.budget_scale)
        models.append(model)
        bar.set_description(f"seed {seed}")
        say(f"seed {seed}: model {'from cache' if cached else f'learned in {learn_s:.1f} s'}; groups {model.groups}")
        for kind in kinds:
            for target, ep in targets_for(kind, seed, args.random, model.scene):
                t0 = time.perf_counter()
                with stdout_to_stderr():
                    rec = run_one(model, kind, target, ep, args.plan_repeats)
                rec["seed"] = seed
                rec["wall_s"] = round(time.perf_counter() - t0, 3)
                recs[kind].append(rec)
                status = "ok" if rec["success"] else ("refused" if rec["refused"] else "FAIL")
                extra = f" err {rec['final_error']:.4f} steps {rec['steps']}" if "steps" in rec else ""
                say(f"  {kind:<12} {json.dumps(rec['target']):<32} {status:<7}{extra}")
                bar.update(1)
    bar.close()
    for kind in kinds:
        print(json.dumps({**aggregate(kind, recs[kind], seeds), "budget_scale": args.budget_scale}), flush=True)
    if args.details:
        with open(args.details, "w") as f:
            for kind in kinds:
                for r in recs[kind]:
                    f.write(json.dumps(r) + "\n")
    sys.stderr.write(f"total {time.perf_counter() - t_all:.1f} s\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
