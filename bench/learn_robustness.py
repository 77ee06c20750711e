"""Does any learn fail on a solver status?  Paper seeds with a permuted, noisy observation (issue 13).

For every seed K in ``--seeds`` and every noise level in ``--noise`` this learns the paper scene
with ``--permute K --noise SIGMA`` (what ``planshift learn --scene paper --seed K --permute K
--noise SIGMA`` does) and prints one JSON line: ``ok``, the error class and message when the learn
raised, ``cpu_s`` beside ``wall_s``, and per boundary which OSQP fallback, if any, gave the final
SVM fit (``fallbacks``; see ``planshift.boundary.svm.qp.solve_lsvm_dual``) and the boundaries
skipped because their SVM did not converge (``skipped_boundaries``).  A last line counts both.  ``--budget JSON`` (e.g. '{"babble_steps": 20000}') and ``--no-permute`` cover the
large-budget check of the same issue.

    python bench/learn_robustness.py --seeds 0-19 --noise 0.001,0.003
    python bench/learn_robustness.py --seeds 0-2 --noise 0 --no-permute --budget '{"babble_steps": 20000}'
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from tasks import parse_seeds  # noqa: E402

from planshift.cli.demo import stdout_to_stderr  # noqa: E402
from planshift.learning.protocol import learn  # noqa: E402
from planshift.world.scene import load_scene  # noqa: E402


def scene_for(seed: int, noise: float, permute: bool):
    """The paper scene as `planshift learn --permute K --noise SIGMA` builds it."""
    return load_scene("paper").with_overrides(permute=seed if permute else None, noise=noise or None)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", default="0-19")
    ap.add_argument("--noise", default="0.001,0.003")
    ap.add_argument("--no-permute", action="store_true")
    ap.add_argument("--budget", default=None, help="JSON object of steps per phase")
    args = ap.parse_args(argv)
    budget = json.loads(args.budget) if args.budget else None
    fails = runs = skipped = 0
    for noise in [float(v) for v in args.noise.split(",")]:
        for seed in parse_seeds(args.seeds):
            row = {"seed": seed, "noise": noise, "permute": None if args.no_permute else seed, "budget": budget}
            t0, c0 = time.perf_counter(), time.process_time()
            try:
                with stdout_to_stderr():
                    model = learn(scene_for(seed, noise, not args.no_permute), seed=seed, budget=budget)
                row["ok"] = True
                row["fallbacks"] = {f"{k[0]}-{k[1]}": getattr(b.svm.status_, "fallback", "")
                                    for k, b in model.boundaries.items()}
                row["groups"] = len(model.groups)
                # a boundary whose SVM did not converge is skipped, not raised: count it too
                row["skipped_boundaries"] = dict(model.stats.get("defects", {}).get("boundaries", {}))
                skipped += bool(row["skipped_boundaries"])
            except Exception as exc:  # noqa: BLE001  (counting every failure is the point)
                row.update(ok=False, error=type(exc).__name__, message=str(exc)[:300])
                fails += 1
            runs += 1
            row["cpu_s"] = round(time.process_time() - c0, 3)
            row["wall_s"] = round(time.perf_counter() - t0, 3)
            print(json.dumps(row), flush=True)
    print(json.dumps({"runs": runs, "failed": fails, "with_skipped_boundary": skipped}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
