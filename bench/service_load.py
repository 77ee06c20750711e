"""Load on the planshift service: concurrent plan requests from several clients for a bounded time.

    python bench/service_load.py                       # learn a small model, then 4 clients x 10 s
    python bench/service_load.py --clients 8 --duration 30
    python bench/service_load.py --data-dir D --model-id mdl_...   # reuse a learned model

Starts the real service (``python -m service`` under uvicorn) on a free loopback port, learns one
model through the API (unless ``--model-id`` is given), then runs ``--clients`` threads, each with its
own HTTP connection, sending ``POST /v1/models/{id}/plans`` back to back for ``--duration`` seconds.
The start states are the world's reset states for seeds 0..15 (computed with the library's DART
world), the targets the paper's Task 1 (hand to [1.3, 0.6]) and Task 2 (box to 0.5).

Prints one JSON line: ``requests``, ``errors`` (anything but 201), ``rps``, ``p50_ms``, ``p99_ms``,
plus ``clients``, ``duration_s``, ``statuses`` and ``learn_s``.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import httpx  # noqa: E402
import numpy as np  # noqa: E402

from service.testing import LiveServer  # noqa: E402

TARGETS = [{"0": 1.3, "1": 0.6}, {"2": 0.5}]


def start_states(n: int = 16) -> list[tuple[list[float], list[float]]]:
    from planshift.world.simulator import World

    world = World("paper")
    out = []
    for seed in range(n):
        obs = world.reset(seed=seed)
        out.append(([float(v) for v in obs.y], [float(v) for v in obs.theta]))
    return out


def learn(url: str, budget: dict | None, timeout: float = 900) -> tuple[str, float]:
    t0 = time.perf_counter()
    with httpx.Client(base_url=url, timeout=60) as c:
        r = c.post("/v1/models", json={"scene": "paper", "seed": 0, **({"budget": budget} if budget else {})})
        r.raise_for_status()
        started = r.json()
        while True:
            job = c.get(f"/v1/jobs/{started['job_id']}").json()
            if job["state"] == "succeeded":
                return started["model_id"], time.perf_counter() - t0
            if job["state"] in ("failed", "cancelled"):
                raise SystemExit(f"learning {job['state']}: {job['error']}")
            if time.perf_counter() - t0 > timeout:
                raise SystemExit("learning took too long")
            time.sleep(0.5)


def run_load(url: str, model_id: str, clients: int, duration: float) -> dict:
    states = start_states()
    latencies: list[list[float]] = [[] for _ in range(clients)]
    statuses: list[Counter] = [Counter() for _ in range(clients)]
    barrier = threading.Barrier(clients + 1)
    stop_at = [0.0]

    def worker(k: int) -> None:
        with httpx.Client(base_url=url, timeout=30) as c:
            i = k
            c.get("/healthz")  # open the connection before the clock starts
            barrier.wait()
            while time.perf_counter() < stop_at[0]:
                obs, joints = states[i % len(states)]
                body = {"observation": obs, "joints": joints, "target": TARGETS[i % len(TARGETS)]}
                t = time.perf_counter()
                try:
                    status = c.post(f"/v1/models/{model_id}/plans", json=body).status_code
                except httpx.HTTPError as exc:
                    status = type(exc).__name__
                latencies[k].append(time.perf_counter() - t)
                statuses[k][str(status)] += 1
                i += clients

    threads = [threading.Thread(target=worker, args=(k,), daemon=True) for k in range(clients)]
    for t in threads:
        t.start()
    t0 = time.perf_counter()
    stop_at[0] = t0 + duration
    barrier.wait()
    for t in threads:
        t.join(duration + 60)
    elapsed = time.perf_counter() - t0
    lat = np.array([x for per in latencies for x in per]) * 1000
    total = Counter()
    for s in statuses:
        total.update(s)
    n = int(lat.size)
    return {
        "requests": n,
        "errors": n - total.get("201", 0),
        "rps": round(n / elapsed, 2),
        "p50_ms": round(float(np.percentile(lat, 50)), 2) if n else None,
        "p99_ms": round(float(np.percentile(lat, 99)), 2) if n else None,
        "clients": clients,
        "duration_s": round(elapsed, 2),
        "statuses": dict(sorted(total.items())),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--clients", type=int, default=4)
    p.add_argument("--duration", type=float, default=10.0, help="seconds of load (bounded)")
    p.add_argument("--data-dir", default=None, help="serve this data directory (default: a temporary one)")
    p.add_argument("--model-id", default=None, help="plan with this ready model instead of learning one")
    a = p.parse_args()
    if not 0 < a.duration <= 600:
        raise SystemExit("--duration must be in (0, 600] seconds")
    with tempfile.TemporaryDirectory(prefix="planshift-load-") as tmp:
        data = Path(a.data_dir) if a.data_dir else Path(tmp) / "data"
        env = {"PLANSHIFT_LOG_LEVEL": "WARNING"}
        with LiveServer(data, env=env) as srv:
            learn_s = 0.0
            model_id = a.model_id
            if model_id is None:
                model_id, learn_s = learn(srv.url, None)  # the default protocol (fitting dominates its time)
            out = run_load(srv.url, model_id, a.clients, a.duration)
            out["learn_s"] = round(learn_s, 2)
            out["model_id"] = model_id
            out["cpu_count"] = os.cpu_count()
    print(json.dumps(out))


if __name__ == "__main__":
    main()
