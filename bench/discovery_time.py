"""CPU time of mode discovery over a babble log, beside babbling that log (issue 13).

Prints one JSON line per noise level: ``discovery_cpu_s`` (best of ``--repeats`` fits of
``ModeDiscovery`` on the log, after one warm-up fit), ``babble_cpu_s`` (simulating the same
steps) and ``ratio_to_babble``, with the wall times beside them.

    python bench/discovery_time.py                 # 3,000 steps, noise 0 and 3 mm
    python bench/discovery_time.py --steps 12000   # the 4x budget's babble
"""
import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import planshift  # noqa: E402
from planshift.modes.discovery import ModeDiscovery  # noqa: E402


def _timed(fn):
    c0, w0 = time.process_time(), time.perf_counter()
    out = fn()
    return out, time.process_time() - c0, time.perf_counter() - w0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    for sigma in (0.0, 0.003):
        scene = planshift.load_scene("paper").model_dump()
        scene["observation"]["noise_sigma"] = sigma
        log, b_cpu, b_wall = _timed(lambda: planshift.babble(scene, steps=args.steps, seed=args.seed))
        ModeDiscovery().fit(log)  # warm-up: imports, first calls
        best = min((_timed(lambda: ModeDiscovery().fit(log))[1:] for _ in range(args.repeats)))
        print(json.dumps({"steps": args.steps, "noise_sigma": sigma, "discovery_cpu_s": round(best[0], 3),
                          "discovery_wall_s": round(best[1], 3), "babble_cpu_s": round(b_cpu, 3),
                          "babble_wall_s": round(b_wall, 3),
                          "ratio_to_babble": round(best[0] / b_cpu, 3)}), flush=True)


if __name__ == "__main__":
    main()
