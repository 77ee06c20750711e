"""Control steps per second of the DART world on the `paper` scene while babbling (issue 2).

Prints one JSON line: {"steps_per_s": ..., "steps": ..., "seconds": ..., "object1_moved": ...}.
Target: at least 5,000 on one core.
"""
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from planshift.world.babble import babble  # noqa: E402


def main(steps: int = 3000, repeats: int = 3) -> None:
    babble("paper", 200, 0)  # warm-up: imports, first world
    best = None
    for r in range(repeats):
        t0 = time.perf_counter()
        log = babble("paper", steps, r)
        dt = time.perf_counter() - t0
        best = dt if best is None else min(best, dt)
    print(json.dumps({"steps_per_s": round(steps / best), "steps": steps, "seconds": round(best, 3),
                      "object1_moved": int(log.moved[:, 2].sum()), "repeats": repeats}))


if __name__ == "__main__":
    main()
