"""Wall time of the default learning protocol on `paper`, per seed and per phase (issue 5).

Prints one JSON line per seed on stdout::

    {"seed": 0, "total_s": 13.8, "babble_s": 0.8, "fit1_s": 3.9, "explore2_s": 0.5, "fit2_s": 7.7,
     "explore3_s": 1.0, "groups": 3}

(the phases are whatever ``model.timings`` holds), then a final line with the median of each
column over the seeds and whether the target holds: median total under 20 s on this 2-core
machine.  Seeds run one after another in this process, so the numbers are for one core busy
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

TARGET_S = 20.0


from planshift.cli.progress import LearnBar  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", default="0-9", help="e.g. 0-9 or 0,2,5 (default 0-9)")
    ap.add_argument("--quick", action="store_true", help="seeds 0-2 only")
    ap.add_argument("--no-cache", action="store_true", help="do not write the models to the tasks.py cache")
    ap.add_argument("--quiet", action="store_true", help="no progress bar on stderr")
    args = ap.parse_args(argv)
    seeds = [0, 1, 2] if args.quick else parse_seeds(args.seeds)
    src = source_hash()
    babble("paper", 200, 0)  # warm-up: the first DART world pays one-off costs a user pays once per process
    rows = []
    for k, seed in enumerate(seeds):
        t0, c0 = time.perf_counter(), time.process_time()
        with stdout_to_stderr(), LearnBar(quiet=args.quiet, label=f"seed {seed} ({k + 1}/{len(seeds)})") as bar:
            model = learn("paper", seed=seed, progress=bar)  # stdout is for the JSON lines only
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        row = {"seed": seed, "total_s": round(float(model.timings.get("total_s", wall)), 3)}
        row.update({k: v for k, v in model.timings.items() if k != "total_s"})
        row["cpu_s"] = round(cpu, 3)  # CPU time of this process: what wall time would be on an idle machine
        row["groups"] = len(model.groups)
        rows.append(row)
        print(json.dumps(row), flush=True)
        if not args.no_cache:
            model.save(cache_path(seed, src))
    cols = [k for k in rows[0] if k not in ("seed",)]
    med = {k: round(float(statistics.median(r[k] for r in rows if k in r)), 3) for k in cols}
    print(json.dumps({"seed": "median", "seeds": seeds, **med, "max_total_s": max(r["total_s"] for r in rows),
                      "target_total_s": TARGET_S, "meets_target": med["total_s"] < TARGET_S}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
