"""The scale-out form for real: a PostgreSQL, a redis-server, two API replicas and an RQ worker, each its own
process (issue 14).

One scenario, in order (each step needs the one before):

1. a model learned by the worker (submitted to replica A, polled on replica B) is planned on by both
   replicas, neither restarted;
2. a plan created on A (Task 2: route, touch, push) is stepped alternately on A and B to the target,
   and the motion is exactly the one a single process makes (B's rollout in its own world, step for
   step);
3. RQ's job timeout fails a job with ``timeout`` (a third replica enqueues with a 3 s limit);
4. ``DELETE /v1/jobs/{id}`` on A stops the job running on the worker before it answers;
5. the concurrency and queue bounds hold across replicas (429 from the replica that did not queue);
6. the worker killed (SIGKILL) mid-job leaves the job ``failed``/``interrupted`` and no model.
"""
from __future__ import annotations

import os
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from planshift.world.simulator import World
from service.store import snapshot_of
from service.testing import LiveServer, LiveWorker, free_port
from conftest import LONGEST_BUDGET

pytestmark = pytest.mark.slow

TASK2 = {"2": 0.5}  # box to 0.5: the hand routes, touches, then pushes — a controller with state to carry


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def wait_job(c: httpx.Client, job_id: str, until, timeout: float = 300.0) -> dict:
    deadline = time.monotonic() + timeout
    seen = []
    while True:
        job = c.get(f"/v1/jobs/{job_id}").json()
        seen.append(job)
        if until(job):
            job["seen"] = seen
            return job
        assert time.monotonic() < deadline, f"job {job_id} never got there: {job}"
        time.sleep(0.25)


def running_pid(url: str, job_id: str) -> int:
    for row in snapshot_of(url)["tables"]["jobs"]:
        if row[0] == job_id:
            return row[6]
    raise AssertionError(job_id)


@pytest.fixture()
def cluster(tmp_path, postgres, redis_server):
    redis_server.flush()
    env = {"PLANSHIFT_DATABASE_URL": postgres.new_database(), "PLANSHIFT_QUEUE_URL": redis_server.url(),
           "PLANSHIFT_WORKER_HEARTBEAT_S": "1", "PLANSHIFT_MAX_CONCURRENT_JOBS": "1",
           "PLANSHIFT_MAX_QUEUED_JOBS": "1", "PLANSHIFT_LOG_LEVEL": "WARNING"}
    started = []
    try:
        worker = LiveWorker(tmp_path, env={**env, "PLANSHIFT_METRICS_PORT": str(free_port())}).start()
        started.append(worker)
        a = LiveServer(tmp_path / "a", env=env).start()
        started.append(a)
        b = LiveServer(tmp_path / "b", env=env).start()
        started.append(b)
        yield env, a, b, worker
    finally:
        for p in reversed(started):
            p.stop()


def test_two_replicas_and_a_worker(cluster, tmp_path):
    env, a, b, worker = cluster
    url = env["PLANSHIFT_DATABASE_URL"]
    with a.client() as ca, b.client() as cb:
        # 1. learned by the worker, seen and planned on by both replicas -----------------------------
        r = ca.post("/v1/models", json={"scene": "paper", "seed": 0})
        assert r.status_code == 202, r.text
        first = r.json()
        job = wait_job(cb, first["job_id"], lambda j: j["state"] not in ("queued", "running"))
        assert job["state"] == "succeeded", (job, worker.log_tail())
        progress = [j["progress"] for j in job["seen"]]
        assert progress == sorted(progress) and {"babble", "fit"} <= {j["stage"] for j in job["seen"]}
        assert running_pid(url, first["job_id"]) is None
        for c in (ca, cb):
            assert c.get(f"/v1/models/{first['model_id']}").json()["state"] == "ready"
        # the work horse (a forked child) counted the job; the worker's own endpoint aggregates it
        # (it counts just after committing the job's success, so the count may lag the state a little)
        counted_by = time.monotonic() + 30
        while True:
            text = httpx.get(f"http://127.0.0.1:{worker.env['PLANSHIFT_METRICS_PORT']}/metrics").text
            if 'planshift_learn_jobs_total{outcome="succeeded"} 1.0' in text or time.monotonic() > counted_by:
                break
            time.sleep(0.2)
        assert 'planshift_learn_jobs_total{outcome="succeeded"} 1.0' in text
        assert 'planshift_learn_job_duration_seconds_count 1.0' in text

        # 2. a plan made on A, stepped on A and B in turn -------------------------------------------
        world = World("paper")
        obs = world.reset(seed=0)
        r = ca.post(f"/v1/models/{first['model_id']}/plans",
                    json={"observation": obs.y.tolist(), "joints": obs.theta.tolist(), "target": TASK2})
        assert r.status_code == 201, r.text
        plan = r.json()
        assert cb.get(f"/v1/plans/{plan['id']}").json()["plan"] == plan["plan"]
        traj, steps = [obs.y.tolist()], 0
        for k in range(700):
            s = (ca, cb)[k % 2].post(f"/v1/plans/{plan['id']}/step",
                                     json={"observation": obs.y.tolist(), "joints": obs.theta.tolist()})
            assert s.status_code == 200, s.text
            s = s.json()
            if s["done"]:
                break
            obs = world.step(np.asarray(s["dtheta"]))
            traj.append(obs.y.tolist())
            steps += 1
        assert s["done"] and s["success"], s
        states = {row[0]: row[1] for row in snapshot_of(url)["tables"]["plan_states"]}
        assert states[plan["id"]] == steps + 1  # every step's state went through the database
        roll = cb.post(f"/v1/models/{first['model_id']}/rollouts", json={"target": TASK2, "seed": 0}).json()
        assert roll["success"] and roll["steps"] == steps
        assert np.allclose(roll["trajectory"], traj, atol=1e-9)  # the same motion as one process makes

        # 3. RQ's timeout ---------------------------------------------------------------------------
        with LiveServer(tmp_path / "c", env={**env, "PLANSHIFT_JOB_TIMEOUT_S": "3"}) as c3, c3.client() as cc:
            short = cc.post("/v1/models", json={"scene": "paper", "seed": 7, "budget": LONGEST_BUDGET}).json()
            job = wait_job(ca, short["job_id"], lambda j: j["state"] not in ("queued", "running"))
            assert (job["state"], job["error"]) == ("failed", "timeout: learning ran longer than 3 s"), job
            assert ca.get(f"/v1/models/{short['model_id']}").json()["state"] == "failed"

        # 4. cancel on A stops the work horse on the worker ---------------------------------------
        doomed = cb.post("/v1/models", json={"scene": "paper", "seed": 8, "budget": LONGEST_BUDGET}).json()
        wait_job(ca, doomed["job_id"], lambda j: j["state"] == "running")
        horse = running_pid(url, doomed["job_id"])
        assert horse and alive(horse)
        r = ca.delete(f"/v1/jobs/{doomed['job_id']}")
        assert r.status_code == 200 and r.json()["state"] == "cancelled", r.text
        assert not alive(horse)
        assert cb.get(f"/v1/models/{doomed['model_id']}").json()["state"] == "cancelled"
        assert ca.delete(f"/v1/jobs/{doomed['job_id']}").status_code == 409

        # 5. one running, one waiting: the next is refused by the other replica -----------------------
        victim = ca.post("/v1/models", json={"scene": "paper", "seed": 9, "budget": LONGEST_BUDGET}).json()
        wait_job(cb, victim["job_id"], lambda j: j["state"] == "running")
        waiting = ca.post("/v1/models", json={"scene": "paper", "seed": 10, "budget": LONGEST_BUDGET}).json()
        r = cb.post("/v1/models", json={"scene": "paper", "seed": 11})
        assert r.status_code == 429 and r.headers["retry-after"], r.text
        assert cb.get(f"/v1/jobs/{waiting['job_id']}").json()["state"] == "queued"  # held back by RQ's limit
        assert cb.delete(f"/v1/jobs/{waiting['job_id']}").json()["state"] == "cancelled"

        # 6. the worker killed mid-job ---------------------------------------------------------------
        horse = running_pid(url, victim["job_id"])
        worker.stop(kill=True)
        deadline = time.monotonic() + 15
        while alive(horse) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not alive(horse), "the work horse outlived its worker"
        job = wait_job(cb, victim["job_id"], lambda j: j["state"] != "running", timeout=180)
        assert (job["state"], job["error"]) == ("failed", "interrupted"), job
        m = ca.get(f"/v1/models/{victim['model_id']}").json()
        assert m["state"] == "failed" and m["checksum"] is None
        snap = snapshot_of(url)
        assert [sha for sha, _ in snap["artifacts"]] == [ca.get(f"/v1/models/{first['model_id']}").json()["checksum"]]

        text = ca.get("/metrics").text
        assert 'planshift_jobs{state="failed"} 2.0' in text and 'planshift_jobs{state="cancelled"} 2.0' in text
