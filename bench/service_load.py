"""Load on the planshift service against its floor: concurrent plan requests for a bounded time.

    python bench/service_load.py                       # learn a model, then 1 and 8 clients x 10 s, service and floor
    python bench/service_load.py --clients 4 --duration 30
    python bench/service_load.py --data-dir D --model-id mdl_...   # reuse a learned model
    python bench/service_load.py --replicas 2          # the scale-out form: 1 vs 2 replicas, 1 vs 2 workers

Starts the real service (``python -m service`` under uvicorn) on a free loopback port, learns one
model through the API (unless ``--model-id`` is given), and for each client count of ``--clients``
runs that many threads, each with its own keep-alive connection, sending ``POST
/v1/models/{id}/plans`` back to back for ``--duration`` seconds in all — against the service and
against the **floor** (``bench/floor_app.py``: a minimal FastAPI app with that one POST route under
the same uvicorn settings, doing no work) with the same client loop, in the same run, alternating
``--rounds`` windows of each (default 5 of 2 s), so that the machine's drift during the run falls on
both.  Before the first window each thread sends ``--warm`` requests (connection set-up, first
imports, the model's first use are not throughput).  The start states are the world's reset states
for seeds 0..15, the targets the paper's Task 1 (hand to [1.3, 0.6]) and Task 2 (box to 0.5).

Prints one JSON line per client count: for the service and the floor ``requests``, ``errors``
(anything but 201), ``rps``, ``p50_ms``, ``p99_ms``, ``cpu_s`` (the server process's CPU time
over the windows) beside ``duration_s``, and the ratios ``rps_ratio`` (service / floor) and
``p99_ratio``, with ``rps_ratio_rounds``, each window pair's own ratio, and ``steal_pct`` (the share
of the machine's CPU time its hypervisor gave to other guests during the windows; per window pair in
``steal_pct_rounds``: a contended host lowers the ratio, bench/README.md).  Then one line with the
**first-request latencies** on their own:
``first_plan_after_ready_ms`` (the first plan the moment the learn job reports success) and
``first_plan_after_restart_ms`` (the first plan after the service is stopped and started again on
the same data), each with the server's CPU time for it (``*_cpu_ms``), beside the warm p50 and CPU
per request of one client.

``--replicas N`` starts a real PostgreSQL and redis-server (the Debian packages' binaries, as the
tests do) and measures the queue form: learn-job throughput with 1 worker, then with N workers
(``--jobs`` learn jobs each, all submitted at once), and plan throughput against 1 replica, then
against N replicas (the clients spread over them). It prints one JSON line with each figure,
``cpu_s`` of the service's processes beside the wall time, the ratios N/1 of throughput and of
throughput per CPU second, the first plan on a replica after the model became ready, and the load
average (on a shared machine, more processes only help when there are idle cores).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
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

from service.testing import LiveServer, LiveWorker, PostgresServer, RedisServer, free_port  # noqa: E402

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


def plan_body(i: int, states) -> dict:
    obs, joints = states[i % len(states)]
    return {"observation": obs, "joints": joints, "target": TARGETS[i % len(TARGETS)]}


def first_plan_ms(url: str, model_id: str, pid: int | None = None) -> tuple[float, float | None]:
    """(wall ms, server CPU ms) of one plan request on a fresh connection (the first after a restart or
    a model's readiness).  The CPU time is the server process's over the request, in clock ticks (10 ms)."""
    body = plan_body(0, start_states(1))
    with httpx.Client(base_url=url, timeout=120) as c:
        c.get("/healthz")
        cpu0 = cpu_seconds([pid]) if pid else None
        t = time.perf_counter()
        r = c.post(f"/v1/models/{model_id}/plans", json=body)
        ms = 1e3 * (time.perf_counter() - t)
        cpu = round(1e3 * (cpu_seconds([pid]) - cpu0), 1) if pid else None
    if r.status_code != 201:
        raise SystemExit(f"the first plan answered {r.status_code}: {r.text[:200]}")
    return round(ms, 2), cpu


def run_load(url: str | list[str], model_id: str, clients: int, duration: float, warm: int = 0,
             keep_latencies: bool = False) -> dict:
    states = start_states()
    latencies: list[list[float]] = [[] for _ in range(clients)]
    statuses: list[Counter] = [Counter() for _ in range(clients)]
    barrier = threading.Barrier(clients + 1)
    stop_at = [0.0]

    urls = [url] if isinstance(url, str) else url

    def worker(k: int) -> None:
        with httpx.Client(base_url=urls[k % len(urls)], timeout=30) as c:
            i = k
            c.get("/healthz")  # open the connection before the clock starts
            for w in range(warm):  # and warm up: the timed window measures throughput only
                c.post(f"/v1/models/{model_id}/plans", json=plan_body(k + w, states))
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
    stop_at[0] = float("inf")
    barrier.wait(600)
    t0 = time.perf_counter()
    stop_at[0] = t0 + duration
    for t in threads:
        t.join(duration + 60)
    elapsed = time.perf_counter() - t0
    lat = np.array([x for per in latencies for x in per]) * 1000
    total = Counter()
    for s in statuses:
        total.update(s)
    return {**figures(lat, total, elapsed, clients), **({"_latencies_ms": lat} if keep_latencies else {})}


def figures(lat_ms: np.ndarray, statuses: Counter, elapsed: float, clients: int) -> dict:
    """requests, errors (anything but 201), rps and the latency percentiles of one load."""
    n = int(lat_ms.size)
    return {
        "requests": n,
        "errors": n - statuses.get("201", 0),
        "rps": round(n / elapsed, 2) if elapsed else 0.0,
        "p50_ms": round(float(np.percentile(lat_ms, 50)), 2) if n else None,
        "p99_ms": round(float(np.percentile(lat_ms, 99)), 2) if n else None,
        "clients": clients,
        "duration_s": round(elapsed, 2),
        "statuses": dict(sorted(statuses.items())),
    }


def cpu_seconds(pids: list[int]) -> float:
    """utime + stime of each process and of its reaped children (a worker's work horses), from /proc."""
    tick = os.sysconf("SC_CLK_TCK")
    total = 0
    for pid in pids:
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        total += sum(int(fields[i]) for i in (11, 12, 13, 14))  # utime stime cutime cstime
    return total / tick


def warm_up(urls: list[str], model_id: str) -> None:
    """A few plans on each replica before the clock: the model's first load and the planner's first
    solves (CasADi builds its solvers) are start-up costs, not throughput."""
    states = start_states(4)
    with httpx.Client(timeout=120) as c:
        for url in urls:
            for i, (obs, joints) in enumerate(states):
                c.post(f"{url}/v1/models/{model_id}/plans",
                       json={"observation": obs, "joints": joints, "target": TARGETS[i % len(TARGETS)]})


def learn_throughput(urls: list[str], jobs: int, pids: list[int]) -> dict:
    """Submit ``jobs`` learn jobs at once (seeds 0..jobs-1) and wait for all: jobs per minute."""
    cpu0, t0 = cpu_seconds(pids), time.perf_counter()
    ids = []
    with httpx.Client(timeout=60) as c:
        for k in range(jobs):
            r = c.post(urls[k % len(urls)] + "/v1/models", json={"scene": "paper", "seed": k})
            r.raise_for_status()
            ids.append(r.json())
        done: dict[str, dict] = {}
        while len(done) < len(ids):
            for started in ids:
                if started["job_id"] not in done:
                    job = c.get(urls[0] + f"/v1/jobs/{started['job_id']}").json()
                    if job["state"] not in ("queued", "running"):
                        done[started["job_id"]] = job
            if time.perf_counter() - t0 > 1800:
                raise SystemExit("learning took too long")
            time.sleep(0.5)
    wall = time.perf_counter() - t0
    failed = [j for j in done.values() if j["state"] != "succeeded"]
    if failed:
        raise SystemExit(f"learning failed: {failed[0]['error']}")
    return {"jobs": jobs, "wall_s": round(wall, 2), "cpu_s": round(cpu_seconds(pids) - cpu0, 2),
            "jobs_per_min": round(60 * jobs / wall, 3), "model_id": ids[0]["model_id"]}


def scale_out(a: argparse.Namespace) -> dict:
    """The queue form on a real PostgreSQL and Redis: 1 vs N workers, 1 vs N replicas."""
    out: dict = {"replicas": a.replicas, "clients": a.clients, "duration_s": a.duration, "cpu_count": os.cpu_count()}
    with tempfile.TemporaryDirectory(prefix="planshift-scale-") as tmp, PostgresServer() as pg, RedisServer() as rd:
        env = {"PLANSHIFT_DATABASE_URL": pg.new_database("bench"), "PLANSHIFT_QUEUE_URL": rd.url(),
               "PLANSHIFT_LOG_LEVEL": "WARNING", "PLANSHIFT_MAX_CONCURRENT_JOBS": str(a.replicas),
               "PLANSHIFT_MAX_QUEUED_JOBS": str(2 * a.jobs)}
        servers = [LiveServer(Path(tmp) / f"api{k}", env=env).start() for k in range(a.replicas)]
        workers: list[LiveWorker] = []
        try:
            urls = [s.url for s in servers]
            for n in sorted({1, a.replicas}):
                while len(workers) < n:
                    workers.append(LiveWorker(tmp, env=env, name=f"worker{len(workers)}").start())
                res = learn_throughput(urls, a.jobs, [w.pid for w in workers if w.pid])
                out[f"learn_{n}_workers"] = res
                out.setdefault("model_id", res["model_id"])
            # the first plan on each replica after the model became ready (it was loaded ahead: by the
            # replica that saw its job succeed, and by every replica's poller)
            out["first_plan_after_ready_ms"] = [first_plan_ms(u, out["model_id"], s.pid)[0]
                                                for u, s in zip(urls, servers)]
            warm_up(urls, out["model_id"])  # then a few plans on every replica before the clock
            for n in sorted({1, a.replicas}):
                pids = [s.pid for s in servers[:n] if s.pid]
                cpu0 = cpu_seconds(pids)
                load = run_load(urls[:n], out["model_id"], a.clients, a.duration)
                load["cpu_s"] = round(cpu_seconds(pids) - cpu0, 2)
                out[f"plan_{n}_replicas"] = load
        finally:
            for w in workers:
                w.stop()
            for s in servers:
                s.stop()
    for key, per in (("learn", "jobs"), ("plan", "requests")):
        for res in (v for k, v in out.items() if k.startswith(key + "_") and isinstance(v, dict)):
            res[f"{per}_per_cpu_s"] = round(res[per] / res["cpu_s"], 3) if res.get("cpu_s") else None
    out["load_average"] = os.getloadavg()[0]
    if a.replicas > 1:
        n = a.replicas
        out[f"plan_rps_ratio_{n}_to_1"] = round(out[f"plan_{n}_replicas"]["rps"] / out["plan_1_replicas"]["rps"], 3)
        out[f"learn_throughput_ratio_{n}_to_1"] = round(
            out[f"learn_{n}_workers"]["jobs_per_min"] / out["learn_1_workers"]["jobs_per_min"], 3)
        # the same per CPU second: ~1 when sharing the database and queue costs nothing extra, whatever
        # share of the machine the run got
        out[f"plan_per_cpu_ratio_{n}_to_1"] = round(
            out[f"plan_{n}_replicas"]["requests_per_cpu_s"] / out["plan_1_replicas"]["requests_per_cpu_s"], 3)
    return out


class FloorServer:
    """``bench/floor_app.py`` in its own process on a free loopback port."""

    def __init__(self) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.proc: subprocess.Popen[bytes] | None = None

    def __enter__(self) -> "FloorServer":
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        self.proc = subprocess.Popen([sys.executable, str(ROOT / "bench" / "floor_app.py"), "--port", str(self.port)],
                                     env=env, cwd=str(ROOT), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                httpx.get(self.url + "/", timeout=1.0)  # any answer (a 404) means it serves
                return self
            except httpx.TransportError:
                time.sleep(0.1)
        raise SystemExit("the floor app did not start")

    def __exit__(self, *exc: object) -> None:
        if self.proc is not None:
            self.proc.terminate()
            self.proc.wait(20)


def host_ticks() -> tuple[int, int]:
    """(steal, all) CPU ticks of the whole machine since boot, from /proc/stat (0, 0 where there is none).

    Steal is the time the hypervisor gave this VM's virtual CPUs to another guest while they had
    work: on the shared 2-core host of bench/README.md it was 20-30 % during a 1-client run, and the
    service (a few ms of work a request, after an idle wait each time) loses more to it than the floor."""
    try:
        with open("/proc/stat") as f:
            fields = [int(v) for v in f.readline().split()[1:]]
    except (OSError, ValueError):
        return 0, 0
    # user nice system idle iowait irq softirq steal [guest guest_nice: already inside user and nice]
    return (fields[7] if len(fields) > 7 else 0), sum(fields[:8])


def timed_load(url: str, pid: int | None, model_id: str, clients: int, duration: float, warm: int) -> dict:
    """run_load with the server process's CPU time and the machine's steal ticks over the window (warm-up
    included in neither)."""
    cpu, host = {}, {}

    def mark(key):
        cpu[key] = cpu_seconds([pid]) if pid else None
        host[key] = host_ticks()

    # the warm-up is inside run_load: CPU is read around the whole call, then the warm-up's share is
    # removed by measuring it on its own first
    res = run_load(url, model_id, clients, min(1.0, duration), warm=warm) if warm else None
    mark("0")
    out = run_load(url, model_id, clients, duration, keep_latencies=True)  # against_floor merges windows
    mark("1")
    out["cpu_s"] = round(cpu["1"] - cpu["0"], 2) if pid else None
    out["cpu_ms_per_request"] = round(1e3 * out["cpu_s"] / out["requests"], 3) if pid and out["requests"] else None
    out["warm_requests"] = (res or {}).get("requests", 0)
    out["_host_ticks"] = tuple(b - a for a, b in zip(host["0"], host["1"]))
    out["steal_pct"] = steal_pct([out["_host_ticks"]])
    return out


def steal_pct(ticks: list[tuple[int, int]]) -> float | None:
    """The machine's steal time over windows of (steal, all) ticks, in per cent of all its CPU time."""
    total = sum(t for _, t in ticks)
    return round(100.0 * sum(s for s, _ in ticks) / total, 1) if total else None


def merged(rounds: list[dict]) -> dict:
    """One load figure of several windows of the same server: requests over their summed time, the
    percentiles of every latency, the CPU summed."""
    lat = np.concatenate([r.pop("_latencies_ms") for r in rounds])
    statuses: Counter = Counter()
    for r in rounds:
        statuses.update(r["statuses"])
    out = figures(lat, statuses, sum(r["duration_s"] for r in rounds), rounds[0]["clients"])
    cpu = None if any(r["cpu_s"] is None for r in rounds) else round(sum(r["cpu_s"] for r in rounds), 2)
    n = out["requests"]
    return {**out, "cpu_s": cpu, "cpu_ms_per_request": round(1e3 * cpu / n, 3) if cpu is not None and n else None,
            "warm_requests": rounds[0]["warm_requests"], "steal_pct": steal_pct([r.pop("_host_ticks") for r in rounds])}


def against_floor(a: argparse.Namespace, srv: LiveServer, model_id: str) -> list[dict]:
    """For each client count: the service and the floor, the same client loop, in ``--rounds``
    alternating windows of ``--duration / --rounds`` seconds each; their ratios.

    Alternating: the machine's speed drifts (another tenant, the clock), and two back-to-back 10 s
    runs put that drift into the ratio -- on a shared 2-core host the 1-client ratio moved by +-0.1
    between runs that way.  ``rps_ratio_rounds`` is each window pair's ratio."""
    lines = []
    with FloorServer() as floor:
        fpid = floor.proc.pid if floor.proc else None
        for n in a.clients:
            pairs = []
            for k in range(a.rounds):
                warm = a.warm if k == 0 else 0  # the connections and first uses are warmed once
                pairs.append((timed_load(srv.url, srv.pid, model_id, n, a.duration / a.rounds, warm),
                              timed_load(floor.url, fpid, model_id, n, a.duration / a.rounds, warm)))
            per_round = [round(s["rps"] / f["rps"], 3) if f["rps"] else None for s, f in pairs]
            steal_rounds = [(s["steal_pct"], f["steal_pct"]) for s, f in pairs]
            svc, flo = merged([s for s, _ in pairs]), merged([f for _, f in pairs])
            line = {"clients": n, "service": svc, "floor": flo, "rounds": a.rounds, "rps_ratio_rounds": per_round,
                    "steal_pct_rounds": steal_rounds,
                    "rps_ratio": round(svc["rps"] / flo["rps"], 3) if flo["rps"] else None,
                    "p50_ratio": round(svc["p50_ms"] / flo["p50_ms"], 3) if flo["p50_ms"] else None,
                    "p99_ratio": round(svc["p99_ms"] / flo["p99_ms"], 3) if flo["p99_ms"] else None,
                    "load_average": os.getloadavg()[0], "cpu_count": os.cpu_count()}
            print(json.dumps(line), flush=True)
            lines.append(line)
    return lines


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--clients", default="1,8", help="client counts, comma-separated (default 1,8)")
    p.add_argument("--duration", type=float, default=10.0, help="seconds of load per run (bounded)")
    p.add_argument("--rounds", type=int, default=5,
                   help="alternating service/floor windows per client count, sharing --duration (default 5)")
    p.add_argument("--warm", type=int, default=10, help="requests per client before the clock starts (default 10)")
    p.add_argument("--data-dir", default=None, help="serve this data directory (default: a temporary one)")
    p.add_argument("--model-id", default=None, help="plan with this ready model instead of learning one")
    p.add_argument("--replicas", type=int, default=None, choices=(1, 2, 3, 4),
                   help="the scale-out form with this many API replicas and workers (PostgreSQL + Redis)")
    p.add_argument("--jobs", type=int, default=2, help="--replicas: learn jobs per worker count (default 2)")
    a = p.parse_args()
    if not 0 < a.duration <= 600:
        raise SystemExit("--duration must be in (0, 600] seconds")
    if not 1 <= a.rounds <= 100:
        raise SystemExit("--rounds must be in [1, 100]")
    try:
        a.clients = [int(c) for c in str(a.clients).split(",") if c]
    except ValueError:
        raise SystemExit("--clients must be integers, comma-separated") from None
    if not a.clients or min(a.clients) < 1:
        raise SystemExit("--clients must be positive")
    if a.replicas is not None:
        a.clients = max(a.clients)
        print(json.dumps(scale_out(a)))
        return
    with tempfile.TemporaryDirectory(prefix="planshift-load-") as tmp:
        data = Path(a.data_dir) if a.data_dir else Path(tmp) / "data"
        env = {"PLANSHIFT_LOG_LEVEL": "WARNING"}
        first: dict = {}
        with LiveServer(data, env=env) as srv:
            learn_s = 0.0
            model_id = a.model_id
            if model_id is None:
                model_id, learn_s = learn(srv.url, None)  # the default protocol (fitting dominates its time)
                first["first_plan_after_ready_ms"], first["first_plan_after_ready_cpu_ms"] = \
                    first_plan_ms(srv.url, model_id, srv.pid)
            lines = against_floor(a, srv, model_id)
        with LiveServer(data, env=env) as srv:  # a restart on the same data: the models are loaded ahead
            t = time.perf_counter()
            while httpx.get(srv.url + "/readyz", timeout=30).json().get("preloading") and time.perf_counter() - t < 300:
                time.sleep(0.2)
            first["preload_s"] = round(time.perf_counter() - t, 2)
            first["first_plan_after_restart_ms"], first["first_plan_after_restart_cpu_ms"] = \
                first_plan_ms(srv.url, model_id, srv.pid)
        one = next((ln for ln in lines if ln["clients"] == 1), lines[0])
        print(json.dumps({**first, "warm_p50_ms": one["service"]["p50_ms"],
                          "warm_cpu_ms_per_request": one["service"]["cpu_ms_per_request"], "learn_s": round(learn_s, 2),
                          "model_id": model_id, "cpu_count": os.cpu_count()}), flush=True)


if __name__ == "__main__":
    main()
