"""The Python client: transport, retries, the exception hierarchy, and every route against the real service.

Retries are checked against a real (tiny, threaded) HTTP server that fails on purpose; the routes
against a real uvicorn process.  The learn -> plan -> step -> rollout loop through the client is in
``test_client_end_to_end`` (slow).
"""
from __future__ import annotations

import http.server
import json
import socket
import sys
import threading
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT / "clients") not in sys.path:  # not installed: use the source tree
    sys.path.insert(0, str(ROOT / "clients"))

import planshift_client as pc  # noqa: E402
from service.testing import LiveServer, free_port  # noqa: E402

API_KEY = "client-key"


# ----------------------------------------------------------------------------- a server that misbehaves on purpose
class Flaky(http.server.ThreadingHTTPServer):
    daemon_threads = True

    def __init__(self, script):
        self.script = list(script)  # statuses to answer with, in order; then 200
        self.hits = []
        super().__init__(("127.0.0.1", 0), FlakyHandler)
        threading.Thread(target=self.serve_forever, daemon=True).start()

    @property
    def url(self):
        return f"http://127.0.0.1:{self.server_address[1]}"


class FlakyHandler(http.server.BaseHTTPRequestHandler):
    def log_message(self, *a):
        pass

    def _answer(self):
        n = int(self.headers.get("content-length") or 0)
        body = self.rfile.read(n) if n else b""
        self.server.hits.append((self.command, self.path, self.headers.get("authorization"), body))
        status = self.server.script.pop(0) if self.server.script else 200
        if status == "drop":
            self.connection.shutdown(socket.SHUT_RDWR)
            return
        payload = (json.dumps({"status": "ok"}) if status == 200 else
                   json.dumps({"type": "about:blank", "title": "x", "status": status, "detail": f"status {status}."}))
        self.send_response(status)
        self.send_header("content-type", "application/json" if status == 200 else "application/problem+json")
        if status in (429, 503):
            self.send_header("retry-after", "0")
        self.send_header("content-length", str(len(payload)))
        self.end_headers()
        self.wfile.write(payload.encode())

    do_GET = do_POST = do_DELETE = _answer


def test_retries_on_503_and_429_then_succeeds():
    srv = Flaky([503, 429])
    try:
        with pc.Client(srv.url, max_retries=2, backoff=0.01) as c:
            assert c.health() == {"status": "ok"}
        assert len(srv.hits) == 3
    finally:
        srv.shutdown()


def test_gives_up_after_max_retries_with_typed_error():
    srv = Flaky([503, 503, 503, 503])
    try:
        with pc.Client(srv.url, max_retries=2, backoff=0.01) as c, pytest.raises(pc.ServiceUnavailableError) as e:
            c.health()
        assert e.value.status_code == 503 and e.value.detail == "status 503." and len(srv.hits) == 3
    finally:
        srv.shutdown()


def test_post_is_not_retried_after_a_dropped_connection_but_get_is():
    srv = Flaky(["drop", "drop"])
    try:
        with pc.Client(srv.url, max_retries=3, backoff=0.01) as c:
            with pytest.raises(pc.APIConnectionError):
                c.models.create(scene="paper")  # it may have been received: never sent twice
            assert len(srv.hits) == 1
            assert c.health() == {"status": "ok"}  # idempotent: retried past the second drop
            assert len(srv.hits) == 3
    finally:
        srv.shutdown()


def test_connection_refused_is_retried_then_raised():
    port = free_port()  # nothing listens here
    t0 = time.monotonic()
    with pc.Client(f"http://127.0.0.1:{port}", max_retries=2, backoff=0.05) as c, pytest.raises(pc.APIConnectionError):
        c.health()
    assert time.monotonic() - t0 >= 0.05 * (1 + 2) * 0.75  # it did back off


def test_api_key_header_and_finite_inputs():
    srv = Flaky([])
    try:
        with pc.Client(srv.url, api_key="k1") as c:
            c.health()
            assert srv.hits[-1][2] == "Bearer k1"
            with pytest.raises(ValueError, match="finite"):
                c.plans.create("mdl_x", observation=[0.0, float("nan")], joints=[0.0], target={1: 0.5})
            with pytest.raises(ValueError, match="finite"):
                c.rollouts.create("mdl_x", target={3: float("inf")})
        assert len(srv.hits) == 1  # nothing non-finite was sent
    finally:
        srv.shutdown()


# ----------------------------------------------------------------------------- against the real service
@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with LiveServer(tmp_path_factory.mktemp("client") / "data", env={"PLANSHIFT_API_KEY": API_KEY}) as srv:
        yield srv


@pytest.fixture()
def client(server):
    with pc.Client(server.url, api_key=API_KEY, timeout=30) as c:
        yield c


def test_status_codes_map_to_exceptions(server, client):
    assert client.health()["status"] == "ok" and client.ready()["status"] == "ready"
    with pc.Client(server.url, api_key="wrong") as bad, pytest.raises(pc.AuthenticationError) as e:
        bad.models.list()
    assert e.value.status_code == 401 and "API key" in e.value.detail and e.value.request_id
    with pytest.raises(pc.NotFoundError):
        client.models.get("mdl_missing")
    with pytest.raises(pc.NotFoundError):
        client.jobs.cancel("job_missing")
    with pytest.raises(pc.NotFoundError):
        client.plans.step("pln_missing", observation=[0.0] * 4, joints=[0.0, 0.0])
    with pytest.raises(pc.UnprocessableEntityError) as e:
        client.models.create(scene="nowhere")
    assert "no preset scene named 'nowhere'" in e.value.detail and e.value.problem["errors"]
    with pytest.raises(pc.UnprocessableEntityError, match="PLANSHIFT_MAX_BABBLE_STEPS"):
        client.models.create(scene="paper", budget={"babble_steps": 10**6})
    page = client.models.list(limit=3)
    assert isinstance(page, pc.ModelPage) and page.limit == 3 and page.items == []
    assert issubclass(pc.UnreachableTargetError, pc.UnprocessableEntityError)
    assert issubclass(pc.RateLimitError, pc.APIStatusError) and issubclass(pc.APIStatusError, pc.PlanshiftClientError)


@pytest.mark.slow
def test_client_end_to_end(server):
    """learn (and wait, with progress) -> plan -> step loop -> rollout -> refusals -> delete, all through the client."""
    from planshift.world.simulator import World

    events = []
    with pc.Client(server.url, api_key=API_KEY, timeout=60) as c:
        # the smallest budget: the hand target below needs no push (tests/test_service_e2e.py runs Tasks 2, 3)
        small = {"babble_steps": 300, "explore2_steps": 0, "explore3_steps": 0}
        model = c.models.learn(scene="paper", seed=0, budget=small, on_progress=events.append, poll_interval=0.25,
                               timeout=600)
        assert model.state == "ready" and model.groups and model.groups[0] == [0, 1]
        assert model.n_observations == 4 and len(model.checksum) == 64
        assert events and events[-1].state == "succeeded"
        assert [e.progress for e in events] == sorted(e.progress for e in events)
        assert model.id in [m.id for m in c.models.list().items]

        world = World("paper")
        obs = start = world.reset(seed=1)
        plan = c.plans.create(model.id, observation=obs.y, joints=obs.theta, target={0: 1.3, 1: 0.6})
        assert isinstance(plan, pc.Plan) and plan.feasible and c.plans.get(plan.id).plan == plan.plan
        plan_steps = 0
        for _ in range(700):
            step = c.plans.step(plan.id, observation=obs.y, joints=obs.theta)
            if step.done:
                break
            obs = world.step(step.dtheta)
            plan_steps += 1
        assert step.done and step.raw["success"]

        roll = c.rollouts.create(model.id, target={0: 1.3, 1: 0.6}, seed=1)
        assert isinstance(roll, pc.Rollout) and roll.success and roll.steps == plan_steps
        assert roll.trajectory[0] == pytest.approx(start.y.tolist())

        with pytest.raises(pc.UnreachableTargetError) as e:
            c.plans.create(model.id, observation=obs.y, joints=obs.theta, target={3: 3.0})
        assert e.value.reason and e.value.status_code == 422
        assert c.models.figure(model.id)[:8] == b"\x89PNG\r\n\x1a\n"

        started = c.models.create(scene="paper", seed=5)
        with pytest.raises(pc.ConflictError):
            c.plans.create(started.model_id, observation=obs.y, joints=obs.theta, target={0: 1.3, 1: 0.6})
        assert c.jobs.cancel(started.job_id).state == "cancelled"
        with pytest.raises(pc.JobFailedError, match="cancelled"):
            c.jobs.wait(started.job_id)

        c.models.delete(model.id)
        with pytest.raises(pc.NotFoundError):
            c.models.get(model.id)
