"""End to end against a real uvicorn process: learn -> poll -> plan -> step loop -> rollout; restart;
a corrupt artifact; crash recovery; the job queue's limits and a cancel that really stops the worker.

The learn-and-plan tests run in both forms: embedded (SQLite, the server's own worker processes) and
queue (a real PostgreSQL and redis-server, the job learned by a ``planshift worker``).

The robot for the step loop is the library's own DART world, run here in the test (the client side),
exactly as a user with their own simulator would.
"""
from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from planshift.world.simulator import World
import sqlalchemy as sa

from service import db
from service.store import snapshot_of
from service.testing import LiveServer, LiveWorker, remember_learned
from conftest import LONGEST_BUDGET, assert_same_learn

pytestmark = pytest.mark.slow

TASK1 = {"0": 1.3, "1": 0.6}  # hand to [1.3, 0.6]
TASK2 = {"2": 0.5}  # box to 0.5
TASK3 = {"3": 1.9}  # disc to 1.9, through the box


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def problem(r: httpx.Response, status: int, slug: str | None = None) -> dict:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    body = r.json()
    assert body["detail"].endswith(".") and "Traceback" not in r.text
    if slug:
        assert body["type"] == f"urn:planshift:problem:{slug}", body
    return body


# The queue form learns on the smallest budget: what it adds is the worker, the queue and the shared
# store, not the planner.  Tasks 2 and 3 run on the embedded form's default-budget model only (they
# need the disc pushed during learning), the library's shared model of tests/test_tasks.py.
QUEUE_BUDGET = {"babble_steps": 300, "explore2_steps": 0, "explore3_steps": 0}
EMBEDDED_ONLY = pytest.mark.parametrize("learned", ["embedded"], indirect=True)


@pytest.fixture(scope="module", params=["embedded", "queue"])
def learned(request, tmp_path_factory):
    """A server that has learned one model through the API, and what that took."""
    base = tmp_path_factory.mktemp("e2e")
    data = base / "data"
    env: dict[str, str] = {}
    worker = None
    if request.param == "queue":
        env = {"PLANSHIFT_DATABASE_URL": request.getfixturevalue("postgres").new_database(),
               "PLANSHIFT_QUEUE_URL": request.getfixturevalue("redis_server").url()}
        worker = LiveWorker(base, env=env).start()
    request.addfinalizer(lambda: worker and worker.stop())
    srv = LiveServer(data, env=env).start()
    t0 = time.perf_counter()
    with srv.client() as c:
        body = {"scene": "paper", "seed": 0}
        if request.param == "queue":
            body["budget"] = QUEUE_BUDGET
        r = c.post("/v1/models", json=body)
        assert r.status_code == 202, r.text
        started = r.json()
        assert r.headers["location"] == f"/v1/jobs/{started['job_id']}"
        # still learning: plans are refused with 409, not attempted
        early = c.post(f"/v1/models/{started['model_id']}/plans",
                       json={"observation": [1.0, 0.5, 0.7, 1.6], "joints": [0.0, -1.0], "target": TASK1})
        seen = []
        while True:
            job = c.get(f"/v1/jobs/{started['job_id']}").json()
            seen.append(job)
            if job["state"] not in ("queued", "running"):
                break
            time.sleep(0.25)
    info = {"model_id": started["model_id"], "job_id": started["job_id"], "early": early, "jobs": seen,
            "learn_s": time.perf_counter() - t0, "form": request.param}
    if seen[-1]["state"] == "succeeded" and request.param == "embedded":
        srv.stop()  # offer a pristine copy to later tests (schemathesis) before these ones change it
        shutil.copytree(data, base / "pristine")
        remember_learned(base / "pristine", started["model_id"])
        srv.start()
    yield srv, info
    srv.stop()


@pytest.fixture(scope="module")
def http(learned):
    srv, _ = learned
    with srv.client() as c:
        yield c


def test_learning_job_reports_progress_and_yields_a_model(learned, http):
    srv, info = learned
    problem(info["early"], 409, "model-not-ready")
    jobs = info["jobs"]
    assert jobs[-1]["state"] == "succeeded", jobs[-1]
    progress = [j["progress"] for j in jobs]
    assert progress == sorted(progress) and progress[-1] == 1.0
    # the job says which phase it is in: the protocol's own names only, and at least one phase seen
    # while it ran.  Which phases a poll every 0.25 s catches depends on the machine: the queue
    # form's 300-step babble takes ~30 ms on a fast one (the phases' order and fractions, as the
    # protocol reports them in process, are test_cli_newcomer's)
    stages = {j["stage"] for j in jobs}
    phases = {"babble", "fit", "explore2", "explore3", "reach", "frontier"}
    assert stages <= phases | {"queued", "starting", "done", None}, sorted(map(str, stages))
    assert stages & phases, stages
    m = http.get(f"/v1/models/{info['model_id']}").json()
    assert m["state"] == "ready" and m["n_observations"] == 4 and m["n_joints"] == 2
    assert m["summary"]["groups"][0] == [0, 1] and len(m["summary"]["groups"]) >= 2
    assert snapshot_of(srv.store_target)["artifacts"] == [(m["checksum"], m["size_bytes"])]
    listed = http.get("/v1/models", params={"state": "ready"}).json()
    assert [x["id"] for x in listed["items"]] == [info["model_id"]] and listed["total"] == 1
    png = http.get(f"/v1/models/{info['model_id']}/figures/boundaries")
    assert png.status_code == 200 and png.headers["content-type"] == "image/png" and png.content[:8] == b"\x89PNG\r\n\x1a\n"
    metrics = http.get("/metrics").text
    assert 'planshift_jobs{state="succeeded"} 1.0' in metrics


@EMBEDDED_ONLY
def test_the_service_learns_the_librarys_model_bit_for_bit(learned, http, paper_model):
    """Whole-learn determinism (issue 16): two learns with one seed, the service's (in its own worker
    process, default budget) and the library's shared one (tests/conftest.py), are the same model."""
    from planshift.learning.model import Model

    srv, info = learned
    sha = http.get(f"/v1/models/{info['model_id']}").json()["checksum"]
    engine = db.make_engine(db.default_url(srv.data_dir))
    with engine.begin() as c:
        data = c.execute(sa.select(db.artifacts.c.data).where(db.artifacts.c.sha256 == sha)).scalar_one()
    engine.dispose()
    assert_same_learn(Model.from_bytes(data), paper_model)


def _close_loop(http, plan_id, world, obs, max_steps=700):
    """The client side of the closed loop: our own DART world, the service's controller."""
    steps, traj = [], [obs.y.tolist()]
    for _ in range(max_steps):
        r = http.post(f"/v1/plans/{plan_id}/step",
                      json={"observation": obs.y.tolist(), "joints": obs.theta.tolist()})
        assert r.status_code == 200, r.text
        s = r.json()
        steps.append(s)
        if s["done"]:
            break
        obs = world.step(np.asarray(s["dtheta"]))
        traj.append(obs.y.tolist())
    return steps, obs, traj


def test_plan_then_step_loop_reaches_the_target(learned, http):
    _, info = learned
    world = World("paper")
    obs = world.reset(seed=0)
    before = snapshot_of(learned[0].store_target)
    r = http.post(f"/v1/models/{info['model_id']}/plans",
                  json={"observation": obs.y.tolist(), "joints": obs.theta.tolist(), "target": TASK1})
    assert r.status_code == 201, r.text
    plan = r.json()
    assert r.headers["location"] == f"/v1/plans/{plan['id']}"
    assert plan["feasible"] and plan["mode_sequence"] == [[0]] and plan["target"] == TASK1
    assert http.get(f"/v1/plans/{plan['id']}").json()["plan"] == plan["plan"]
    assert len(snapshot_of(learned[0].store_target)["tables"]["plans"]) == len(before["tables"]["plans"]) + 1
    steps, obs, traj = _close_loop(http, plan["id"], world, obs)
    assert steps[-1]["done"] and steps[-1]["success"], steps[-1]
    assert np.linalg.norm(obs.y_true[:2] - np.array([1.3, 0.6])) < 0.01
    assert all(len(s["dtheta"]) == 2 and all(np.isfinite(s["dtheta"])) for s in steps)

    # the same task run inside the service's own world: the very same motion, step for step
    roll = http.post(f"/v1/models/{info['model_id']}/rollouts", json={"target": TASK1, "seed": 0})
    assert roll.status_code == 200, roll.text
    roll = roll.json()
    assert roll["success"] and roll["final_error"] <= 0.01
    assert np.allclose(roll["trajectory"], traj, atol=1e-9) and roll["steps"] == len(steps) - 1


TASK_MODES = {"Task 2": (TASK2, [[0], [0, 1]]), "Task 3": (TASK3, [[0], [0, 1], [0, 1, 2]])}


@EMBEDDED_ONLY
@pytest.mark.parametrize("name", list(TASK_MODES))
def test_tasks_through_the_box_plan_and_succeed_in_the_service(learned, http, name):
    """Tasks 2 and 3 on the model the service learned (paper, seed 0 — the library's shared model of
    tests/test_tasks.py): planned through the modes, and executed with success in the service's world."""
    _, info = learned
    target, modes = TASK_MODES[name]
    obs = World("paper").reset(seed=0)
    r = http.post(f"/v1/models/{info['model_id']}/plans",
                  json={"observation": obs.y.tolist(), "joints": obs.theta.tolist(), "target": target})
    assert r.status_code == 201, r.text
    assert r.json()["mode_sequence"] == modes
    out = http.post(f"/v1/models/{info['model_id']}/rollouts", json={"target": target, "seed": 0})
    assert out.status_code == 200, out.text
    roll = out.json()
    assert roll["success"] is True, roll["reason"]
    assert roll["final_error"] <= 0.01
    (index, value), = target.items()
    assert abs(roll["trajectory"][-1][int(index)] - value) <= 0.01  # the world's true state
    assert roll["planned_mode_sequence"] == modes and roll["mode_sequence"] == modes
    again = http.post(f"/v1/models/{info['model_id']}/rollouts", json={"target": target, "seed": 0}).json()
    assert again == roll  # deterministic for a seed


@EMBEDDED_ONLY
def test_task3_step_loop_pushes_the_disc_with_the_box(learned, http):
    """Task 3 closed through POST /v1/plans/{id}/step with the client's own DART world."""
    _, info = learned
    world = World("paper")
    obs = world.reset(seed=0)
    r = http.post(f"/v1/models/{info['model_id']}/plans",
                  json={"observation": obs.y.tolist(), "joints": obs.theta.tolist(), "target": TASK3})
    assert r.status_code == 201, r.text
    steps, obs, traj = _close_loop(http, r.json()["id"], world, obs)
    assert steps[-1]["done"] and steps[-1]["success"], steps[-1]
    assert abs(obs.y_true[3] - 1.9) <= 0.01 and obs.y_true[2] > 1.2  # the disc at 1.9, the box beside it
    executed = [s["mode"] for s in steps if s["mode"] is not None]
    assert [m for k, m in enumerate(executed) if k == 0 or m != executed[k - 1]] == [[0], [0, 1], [0, 1, 2]]
    roll = http.post(f"/v1/models/{info['model_id']}/rollouts", json={"target": TASK3, "seed": 0}).json()
    assert np.allclose(roll["trajectory"], traj, atol=1e-9)  # the same motion as inside the service


@pytest.mark.parametrize(
    ("target", "words"),
    [({"3": 3.0}, None), ({"0": 3.0, "1": 3.0}, None), ({"2": -1.0}, None), ({"0": 1.0, "2": 0.5}, None)],
)
def test_unreachable_target_is_422_with_reason_and_nothing_stored(learned, http, target, words):
    srv, info = learned
    obs = World("paper").reset(seed=0)
    before = snapshot_of(srv.store_target)
    r = http.post(f"/v1/models/{info['model_id']}/plans",
                  json={"observation": obs.y.tolist(), "joints": obs.theta.tolist(), "target": target})
    body = problem(r, 422, "unreachable-target")
    assert body["reason"]
    assert snapshot_of(srv.store_target) == before


def test_state_that_does_not_fit_the_model_is_422(learned, http):
    srv, info = learned
    before = snapshot_of(srv.store_target)
    url = f"/v1/models/{info['model_id']}/plans"
    problem(http.post(url, json={"observation": [1.0, 0.5, 0.7], "joints": [0.0, -1.0], "target": TASK1}), 422)
    problem(http.post(url, json={"observation": [1.0, 0.5, 0.7, 1.6], "joints": [0.0], "target": TASK1}), 422)
    problem(http.post(url, json={"observation": [1.0, 0.5, 0.7, 1.6], "joints": [0.0, -1.0], "target": {"4": 1.0}}),
            422)
    problem(http.post(f"/v1/models/{info['model_id']}/rollouts", json={"target": TASK1, "max_steps": 10**5}), 422,
            "limit-exceeded")
    assert snapshot_of(srv.store_target) == before


def test_restart_keeps_models_and_plans(learned, tmp_path):
    srv, info = learned
    obs = World("paper").reset(seed=3)
    body = {"observation": obs.y.tolist(), "joints": obs.theta.tolist(), "target": TASK1}
    with srv.client() as c:
        first = c.post(f"/v1/models/{info['model_id']}/plans", json=body).json()
        step_before = c.post(f"/v1/plans/{first['id']}/step",
                             json={"observation": body["observation"], "joints": body["joints"]}).json()
    assert srv.stop() in (0, -15)  # graceful SIGTERM (uvicorn re-raises the signal once it has shut down)
    assert '"Application shutdown complete."' in srv.log_tail(200)
    srv.start()  # same data directory, new process
    with srv.client() as c:
        m = c.get(f"/v1/models/{info['model_id']}").json()
        assert m["state"] == "ready"
        again = c.post(f"/v1/models/{info['model_id']}/plans", json=body).json()
        assert again["plan"] == first["plan"]  # same model, same input, same plan
        assert c.get(f"/v1/plans/{first['id']}").json()["plan"] == first["plan"]
        step_after = c.post(f"/v1/plans/{first['id']}/step",
                            json={"observation": body["observation"], "joints": body["joints"]}).json()
        assert step_after == step_before  # the controller is rebuilt from the stored plan


def test_corrupt_artifact_marks_the_model_and_is_refused(learned):
    """A byte flipped in the stored model: a process that loads it marks it corrupt, for every replica."""
    srv, info = learned
    engine = db.make_engine(db.default_url(srv.data_dir) if "://" not in srv.store_target else srv.store_target)
    with engine.begin() as c:
        data = bytearray(c.execute(sa.select(db.artifacts.c.data)).scalar_one())
        data[len(data) // 2] ^= 0xFF
        c.execute(db.artifacts.update().values(data=bytes(data)))
    engine.dispose()
    srv.stop()
    srv.start()  # a process that has not loaded the model yet
    obs = World("paper").reset(seed=0)
    body = {"observation": obs.y.tolist(), "joints": obs.theta.tolist(), "target": TASK1}
    with srv.client() as c:
        detail = problem(c.post(f"/v1/models/{info['model_id']}/plans", json=body), 409, "model-corrupt")["detail"]
        assert "corrupt" in detail and "checksum" in detail
        m = c.get(f"/v1/models/{info['model_id']}").json()
        assert m["state"] == "corrupt" and "checksum" in m["error"]
        problem(c.post(f"/v1/models/{info['model_id']}/rollouts", json={"target": TASK1}), 409, "model-corrupt")
        assert c.get("/readyz").json()["models_corrupt"] == 1
        assert [x["id"] for x in c.get("/v1/models", params={"state": "corrupt"}).json()["items"]] == [info["model_id"]]


def test_delete_model_then_404(learned):
    srv, info = learned
    with srv.client() as c:
        assert c.delete(f"/v1/models/{info['model_id']}").status_code == 204
        problem(c.get(f"/v1/models/{info['model_id']}"), 404, "not-found")
        problem(c.delete(f"/v1/models/{info['model_id']}"), 404)
    snap = snapshot_of(srv.store_target)
    assert snap["artifacts"] == [] and snap["tables"]["plans"] == [] and snap["tables"]["plan_states"] == []


# ----------------------------------------------------------------------------- jobs: limits, cancel, crash
def _running_pid(data_dir, job_id, timeout=60):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for row in snapshot_of(data_dir)["tables"]["jobs"]:
            if row[0] == job_id and row[2] == "running" and row[6]:
                return row[6]
        time.sleep(0.1)
    raise AssertionError(f"job {job_id} never ran")


def test_queue_bound_429_and_cancel_really_stops(tmp_path):
    env = {"PLANSHIFT_MAX_CONCURRENT_JOBS": "1", "PLANSHIFT_MAX_QUEUED_JOBS": "1", "PLANSHIFT_RETRY_AFTER_S": "7"}
    with LiveServer(tmp_path / "data", env=env) as srv, srv.client() as c:
        a = c.post("/v1/models", json={"scene": "paper", "seed": 1, "budget": LONGEST_BUDGET}).json()
        b = c.post("/v1/models", json={"scene": "paper", "seed": 2, "budget": LONGEST_BUDGET}).json()
        before = snapshot_of(srv.data_dir)
        r = c.post("/v1/models", json={"scene": "paper", "seed": 3})
        problem(r, 429, "too-many-jobs")
        assert r.headers["retry-after"] == "7"
        after = snapshot_of(srv.data_dir)
        assert [row[0] for row in after["tables"]["models"]] == [row[0] for row in before["tables"]["models"]]
        assert c.get(f"/v1/jobs/{b['job_id']}").json()["state"] == "queued"

        pid = _running_pid(srv.data_dir, a["job_id"])
        assert alive(pid)
        r = c.delete(f"/v1/jobs/{a['job_id']}")
        assert r.status_code == 200 and r.json()["state"] == "cancelled"
        assert not alive(pid)  # stopped before DELETE answered
        assert c.get(f"/v1/models/{a['model_id']}").json()["state"] == "cancelled"
        problem(c.delete(f"/v1/jobs/{a['job_id']}"), 409, "job-finished")

        pid_b = _running_pid(srv.data_dir, b["job_id"])  # b got the freed slot
        problem(c.delete(f"/v1/models/{b['model_id']}"), 409, "model-not-ready")  # learning: cancel first
        assert c.delete(f"/v1/jobs/{b['job_id']}").json()["state"] == "cancelled" and not alive(pid_b)
        assert c.delete(f"/v1/models/{b['model_id']}").status_code == 204
        text = c.get("/metrics").text
        assert 'planshift_jobs{state="cancelled"} 2.0' in text


def test_killed_server_leaves_no_worker_and_restart_marks_interrupted(tmp_path):
    srv = LiveServer(tmp_path / "data").start()
    try:
        with srv.client() as c:
            started = c.post("/v1/models", json={"scene": "paper", "seed": 4, "budget": LONGEST_BUDGET}).json()
        pid = _running_pid(srv.data_dir, started["job_id"])
        srv.stop(kill=True)  # SIGKILL: no shutdown handler runs
        deadline = time.monotonic() + 10
        while alive(pid) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not alive(pid), "the learning worker outlived its server"
        srv.start()
        with srv.client() as c:
            job = c.get(f"/v1/jobs/{started['job_id']}").json()
            assert (job["state"], job["error"]) == ("failed", "interrupted")
            assert c.get(f"/v1/models/{started['model_id']}").json()["state"] == "failed"
            problem(c.post(f"/v1/models/{started['model_id']}/plans",
                           json={"observation": [1.0, 0.5, 0.7, 1.6], "joints": [0.0, -1.0], "target": TASK1}),
                    409, "model-not-ready")
    finally:
        srv.stop()
