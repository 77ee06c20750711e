"""Wall time of the default learning protocol on `paper`, per seed and per phase (issue 5).

Prints one JSON line per seed on stdout::

    {"seed": 0, "total_s": 13.8, "babble_s": 0.8, "fit1_s": 3.9, "explore2_s": 0.5, "fit2_s": 7.7,
     "explore3_s": 1.0, "groups": 3}

(the phases are whatever ``model.timings`` holds), then a final line with the median of each
column over the seeds and whether the targets hold (issue 13): median CPU at most 4 s and at
most 20x the simulator floor.  ``sim_steps`` counts the DART control steps the learn took
(``World.step`` calls, counted by this script); ``floor_cpu_s`` is the CPU time of the same
number of ``World.step`` calls alone (measured in the
same run right after the learn: babbling that many steps, as ``bench/sim_throughput.py`` does) and ``floor_ratio`` = ``cpu_s`` / ``floor_cpu_s``.  With
``--scaling`` a last line learns seed ``--scaling-seed`` at 1x and at 4x the default budget and
prints the CPU ratio (cost must grow at most linearly: ratio <= 4).  Seeds run one after another in this process, so the numbers are for one core busy
with learning; anything else running on the machine shows up in ``total_s`` (wall) but hardly
in ``cpu_s`` (this process's CPU time), so a gap between the two means a loaded machine.

Each learned model is written to the model cache of ``bench/tasks.py``, so running this first
saves ``tasks.py`` the learning.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from tasks import cache_path, parse_seeds, source_hash  # noqa: E402

from planshift.world.babble import babble  # noqa: E402
from planshift.cli.demo import stdout_to_stderr  # noqa: E402
from planshift.learning.protocol import learn  # noqa: E402

import numpy as np  # noqa: E402

from planshift.cli.progress import LearnBar  # noqa: E402
from planshift.learning.protocol import Budget  # noqa: E402
from planshift.world.simulator import World  # noqa: E402

TARGET_CPU_S = 4.0
TARGET_FLOOR_RATIO = 20.0
_STEPS = [0]
_step = World.step


def _counting_step(self, dtheta):
    _STEPS[0] += 1
    return _step(self, dtheta)


World.step = _counting_step  # bench-only instrumentation: how many DART steps a learn takes


def sim_floor(steps: int, seed: int) -> float:
    """CPU seconds of simulating ``steps`` control steps alone: babbling on a fresh paper world.

    That is what ``bench/sim_throughput.py`` measures as the simulator's speed: DART plus the
    least Python a control step needs (resets every episode, correlated random joint steps).
    """
    c0 = time.process_time()
    babble("paper", steps, seed)
    return time.process_time() - c0


def timed_learn(seed: int, budget=None, quiet=True, label=""):
    """(model, wall s, cpu s, DART steps) of one learn."""
    _STEPS[0] = 0
    t0, c0 = time.perf_counter(), time.process_time()
    with stdout_to_stderr(), LearnBar(quiet=quiet, label=label) as bar:
        model = learn("paper", seed=seed, budget=budget, progress=bar)  # stdout is for the JSON lines only
    return model, time.perf_counter() - t0, time.process_time() - c0, _STEPS[0]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", default="0-9", help="e.g. 0-9 or 0,2,5 (default 0-9)")
    ap.add_argument("--quick", action="store_true", help="seeds 0-2 only")
    ap.add_argument("--no-cache", action="store_true", help="do not write the models to the tasks.py cache")
    ap.add_argument("--quiet", action="store_true", help="no progress bar on stderr")
    ap.add_argument("--scaling", action="store_true", help="also learn at 1x and 4x the default budget")
    ap.add_argument("--scaling-seed", type=int, default=0)
    args = ap.parse_args(argv)
    seeds = [0, 1, 2] if args.quick else parse_seeds(args.seeds)
    src = source_hash()
    babble("paper", 200, 0)  # warm-up: the first DART world pays one-off costs a user pays once per process
    rows = []
    for k, seed in enumerate(seeds):
        model, wall, cpu, steps = timed_learn(seed, quiet=args.quiet, label=f"seed {seed} ({k + 1}/{len(seeds)})")
        floor = sim_floor(steps, seed)
        row = {"seed": seed, "total_s": round(float(model.timings.get("total_s", wall)), 3)}
        row.update({k: v for k, v in model.timings.items() if k != "total_s"})
        row["cpu_s"] = round(cpu, 3)  # CPU time of this process: what wall time would be on an idle machine
        row["sim_steps"] = steps
        row["floor_cpu_s"] = round(floor, 3)
        row["floor_ratio"] = round(cpu / floor, 1)
        row["groups"] = len(model.groups)
        rows.append(row)
        print(json.dumps(row), flush=True)
        if not args.no_cache:
            model.save(cache_path(seed, src))
    cols = [k for k in rows[0] if k not in ("seed",)]
    med = {k: round(float(statistics.median(r[k] for r in rows if k in r)), 3) for k in cols}
    print(json.dumps({"seed": "median", "seeds": seeds, **med, "max_cpu_s": max(r["cpu_s"] for r in rows),
                      "target_cpu_s": TARGET_CPU_S, "target_floor_ratio": TARGET_FLOOR_RATIO,
                      "meets_target": med["cpu_s"] <= TARGET_CPU_S and med["floor_ratio"] <= TARGET_FLOOR_RATIO}),
          flush=True)
    if args.scaling:
        b1 = Budget()
        b4 = Budget(babble_steps=4 * b1.babble_steps, explore2_steps=4 * b1.explore2_steps,
                    explore3_steps=4 * b1.explore3_steps, frontier_steps=4 * b1.frontier_steps)
        out = {"scaling_seed": args.scaling_seed}
        for name, b in (("1x", b1), ("4x", b4)):
            _, wall, cpu, steps = timed_learn(args.scaling_seed, budget=b, quiet=args.quiet, label=f"budget {name}")
            out.update({f"cpu_s_{name}": round(cpu, 3), f"wall_s_{name}": round(wall, 3), f"sim_steps_{name}": steps})
        out["cpu_ratio_4x_1x"] = round(out["cpu_s_4x"] / out["cpu_s_1x"], 2)
        out["linear"] = out["cpu_ratio_4x_1x"] <= 4.0
        print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
