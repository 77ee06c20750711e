"""The HTTP contract against a real uvicorn process: problem+json errors, strict input, limits, auth, metrics.

Every test runs on both databases: SQLite in the data directory and a real PostgreSQL.  No learning
happens here (see test_service_e2e.py); every request below must be refused with the right 4xx, a
sentence, no traceback — and leave the store exactly as it was.
"""
from __future__ import annotations

import copy
import json

import httpx
import pytest

from planshift.world.scene import PAPER_SCENE
from service.store import snapshot_of
from service.testing import LiveServer

API_KEY = "s3cret-key"
VALID_PLAN = {"observation": [1.0, 0.5, 0.75, 1.6], "joints": [0.1, -1.0], "target": {"3": 1.9}}


@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def backend(request):
    return request.param


@pytest.fixture(scope="module")
def server(tmp_path_factory, backend, store_env):
    d = tmp_path_factory.mktemp("api") / "data"
    with LiveServer(d, env={"PLANSHIFT_MAX_BODY_BYTES": "65536", **store_env(backend)}) as srv:
        yield srv


@pytest.fixture(scope="module")
def http(server):
    with server.client() as c:
        yield c


def assert_problem(r: httpx.Response, status: int, *, slug: str | None = None, contains: str | None = None):
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/problem+json"), r.headers
    body = r.json()
    assert body["status"] == status and body["title"] and body["type"]
    assert isinstance(body["detail"], str) and body["detail"].endswith(".") and len(body["detail"]) > 10
    assert "Traceback" not in r.text and 'File "' not in r.text
    if slug:
        assert body["type"] == f"urn:planshift:problem:{slug}", body
    if contains:
        assert contains in body["detail"], body["detail"]
    return body


def test_health_ready_docs(http):
    assert http.get("/healthz").json() == {"status": "ok"}
    ready = http.get("/readyz").json()
    assert ready["status"] == "ready" and ready["jobs_running"] == 0
    schema = http.get("/openapi.json").json()
    assert schema["info"]["title"] == "planshift"
    assert http.get("/docs").status_code == 200


def test_openapi_documents_every_error_response(http):
    schema = http.get("/openapi.json").json()
    assert "Problem" in schema["components"]["schemas"]
    for path, ops in schema["paths"].items():
        for method, op in ops.items():
            codes = set(op["responses"])
            assert "500" in codes, (method, path)
            if path.startswith("/v1/"):
                assert "422" in codes, (method, path)
            if "{" in path:
                assert "404" in codes, (method, path)
            if "requestBody" in op:
                assert {"400", "413", "422"} <= codes, (method, path)
            for code, resp in op["responses"].items():
                if code.startswith(("4", "5")):
                    assert list(resp["content"]) == ["application/problem+json"], (method, path, code)
    assert "429" in schema["paths"]["/v1/models"]["post"]["responses"]
    assert "409" in schema["paths"]["/v1/models/{model_id}/plans"]["post"]["responses"]


def test_the_schema_reads_in_resource_order_though_plans_are_matched_first(http):
    """The plans router is included first (FastAPI tries included routers in order, and a plan
    request should not pay for the others); the schema still lists health, models, jobs, plans,
    rollouts, each router's paths in its own order."""
    from service.main import DOCUMENTED, create_app
    from service.routers import plans

    listed = list(http.get("/openapi.json").json()["paths"])
    expected = list(dict.fromkeys(route.path for r in DOCUMENTED for route in r.routes))
    assert listed == expected
    assert listed[0] == "/healthz" and listed.index("/v1/models") < listed.index("/v1/models/{model_id}/plans")
    included = [r for r in create_app().routes if hasattr(r, "original_router")]
    assert included[0].original_router is plans.router


@pytest.mark.parametrize(
    ("method", "path", "body"),
    [
        ("GET", "/v1/models/mdl_nope", None),
        ("DELETE", "/v1/models/mdl_nope", None),
        ("GET", "/v1/models/mdl_nope/figures/boundaries", None),
        ("GET", "/v1/jobs/job_nope", None),
        ("DELETE", "/v1/jobs/job_nope", None),
        ("GET", "/v1/plans/pln_nope", None),
        ("POST", "/v1/models/mdl_nope/plans", VALID_PLAN),
        ("POST", "/v1/plans/pln_nope/step", {"observation": [1.0, 0.5, 0.7, 1.6], "joints": [0.0, -1.0]}),
        ("POST", "/v1/models/mdl_nope/rollouts", {"target": {"3": 1.9}, "seed": 0}),
    ],
)
def test_unknown_ids_are_404(http, method, path, body):
    assert_problem(http.request(method, path, json=body), 404, slug="not-found", contains="nope")


def test_unknown_route_and_wrong_method(http):
    assert_problem(http.get("/v2/anything"), 404, contains="/v2/anything")
    r = http.put("/v1/models", json={})
    assert_problem(r, 405, contains="PUT")
    assert r.headers["allow"] == "POST" or set(r.headers["allow"].split(", ")) == {"GET", "POST"}
    r = http.patch("/v1/jobs/job_x")
    assert_problem(r, 405)
    assert set(r.headers["allow"].split(", ")) == {"GET", "DELETE"}


BAD_BODIES = [
    # (path, raw body, status, words in the detail)
    ("/v1/models", b"{not json", 400, "not valid JSON"),
    ("/v1/models", b"", 422, "Field required"),
    ("/v1/models", b"[1, 2]", 422, "valid dictionary"),
    ("/v1/models", b'{"scene": "paper", "seed": "1"}', 422, "seed"),
    ("/v1/models", b'{"scene": "paper", "seed": false}', 422, "seed"),
    ("/v1/models", b'{"scene": "paper", "seed": 1.5}', 422, "seed"),
    ("/v1/models", b'{"scene": "paper", "seed": 1e300}', 422, "seed"),
    ("/v1/models", b'{"scene": "paper", "seed": NaN}', 422, "seed"),
    ("/v1/models", b'{"scene": "paper", "seed": -1}', 422, "seed"),
    ("/v1/models", b'{"scene": "paper", "colour": "red"}', 422, "colour"),
    ("/v1/models", b'{"scene": "/etc/passwd"}', 422, "no preset scene named '/etc/passwd'"),
    ("/v1/models", b'{"scene": 5}', 422, "preset name or a JSON object"),
    ("/v1/models", b'{"scene": {"name": "x"}}', 422, "invalid scene: arm"),
    ("/v1/models", b'{"scene": "paper", "budget": {"babble_steps": 1000000}}', 422, "PLANSHIFT_MAX_BABBLE_STEPS"),
    ("/v1/models", b'{"scene": "paper", "budget": {"explore2_steps": 999999}}', 422, "PLANSHIFT_MAX_EXPLORE_STEPS"),
    ("/v1/models", b'{"scene": "paper", "budget": {"babble_steps": 100000000000}}', 422, "babble_steps"),
    ("/v1/models", b'{"scene": "paper", "budget": {"babble_steps": true}}', 422, "babble_steps"),
    ("/v1/models", b'{"scene": "paper", "budget": {"steps": 5}}', 422, "steps"),
    ("/v1/models/mdl_x/plans", b'{"observation": [1, 0.5, NaN, 1.6], "joints": [0, 0], "target": {"3": 1.9}}', 422,
     "finite"),
    ("/v1/models/mdl_x/plans", b'{"observation": [1, 0.5, 1, 1.6], "joints": [0, Infinity], "target": {"3": 1.9}}',
     422, "finite"),
    ("/v1/models/mdl_x/plans", b'{"observation": [1, 0.5, 1, 1.6], "joints": [0, 0], "target": {"3": -Infinity}}',
     422, "finite"),
    ("/v1/models/mdl_x/plans", b'{"observation": [1, 0.5, 1, 1.6], "joints": [0, 0], "target": {"3": "1.9"}}', 422,
     "target"),
    ("/v1/models/mdl_x/plans", b'{"observation": [1, 0.5, 1, 1.6], "joints": [0, 0], "target": {"x": 1.9}}', 422,
     "target"),
    ("/v1/models/mdl_x/plans", b'{"observation": [1, 0.5, 1, 1.6], "joints": [0, 0], "target": {}}', 422, "target"),
    ("/v1/models/mdl_x/plans", b'{"observation": [true, 0.5, 1, 1.6], "joints": [0, 0], "target": {"3": 1}}', 422,
     "observation"),
    ("/v1/models/mdl_x/plans", json.dumps({"observation": [0.0] * 300, "joints": [0, 0], "target": {"3": 1}}).encode(),
     422, "observation"),
    ("/v1/plans/pln_x/step", b'{"observation": [1, 0.5, 1, 1.6]}', 422, "joints"),
    ("/v1/models/mdl_x/rollouts", b'{"target": {"3": 1.9}, "seed": 0, "max_steps": 0}', 422, "max_steps"),
]


@pytest.mark.parametrize(("path", "raw", "status", "words"), BAD_BODIES, ids=[b[1][:40].decode() for b in BAD_BODIES])
def test_bad_input_is_a_4xx_sentence_and_changes_nothing(server, http, path, raw, status, words):
    before = snapshot_of(server.store_target)
    r = http.post(path, content=raw, headers={"content-type": "application/json"})
    body = assert_problem(r, status, contains=words)
    if status == 422 and body["type"].endswith("validation-error"):
        assert body["errors"] and all({"loc", "msg", "type"} <= set(e) for e in body["errors"])
    assert snapshot_of(server.store_target) == before


@pytest.mark.parametrize("content_type", [None, "application/x-www-form-urlencoded", "text/plain"])
@pytest.mark.parametrize("path", ["/v1/models", "/v1/models/mdl_x/plans", "/v1/plans/pln_x/step"])
def test_a_body_not_sent_as_json_is_a_415_that_says_so(server, http, path, content_type):
    # the body is good JSON; only its content type is wrong (curl -d sends form-encoded by default)
    raw = json.dumps({"scene": "paper"} if path == "/v1/models" else
                     {"observation": [1, 0.5, 1, 1.6], "joints": [0, 0], "target": {"3": 1.9}}).encode()
    before = snapshot_of(server.store_target)
    headers = {"content-type": content_type} if content_type else {}
    r = http.post(path, content=raw, headers=headers)
    body = assert_problem(r, 415, contains="Content-Type: application/json")
    assert body["type"].endswith("unsupported-media-type")
    assert (content_type or "without a Content-Type") in body["detail"]
    assert snapshot_of(server.store_target) == before
    # the same body as JSON is not refused for its type (it reaches validation or the route)
    assert http.post(path, content=raw, headers={"content-type": "application/json"}).status_code != 415


def test_scene_over_the_size_limits(server, http):
    scene = copy.deepcopy(PAPER_SCENE)
    n = 9
    scene["arm"]["links"] = [0.2] * n
    scene["arm"]["joint_limits"] = [[-1.0, 1.0]] * n
    scene["arm"]["initial_postures"] = [[0.0] * n]
    before = snapshot_of(server.store_target)
    assert_problem(http.post("/v1/models", json={"scene": scene}), 422, slug="limit-exceeded",
                   contains="PLANSHIFT_MAX_JOINTS")
    scene = copy.deepcopy(PAPER_SCENE)
    obj = scene["objects"][1]
    scene["objects"] += [{**obj, "name": f"extra{k}"} for k in range(3)]
    assert_problem(http.post("/v1/models", json={"scene": scene}), 422, slug="limit-exceeded",
                   contains="PLANSHIFT_MAX_OBJECTS")
    assert snapshot_of(server.store_target) == before


def test_body_limit(server, http):
    before = snapshot_of(server.store_target)
    big = b'{"scene": "paper", "pad": "' + b"x" * 70_000 + b'"}'
    assert_problem(http.post("/v1/models", content=big, headers={"content-type": "application/json"}), 413,
                   slug="body-too-large")

    def chunks():  # no Content-Length: the limit is counted while reading
        for _ in range(20):
            yield b"x" * 8192

    assert_problem(http.post("/v1/models", content=chunks(), headers={"content-type": "application/json"}), 413)
    assert snapshot_of(server.store_target) == before


def test_query_parameters_are_strict(http):
    assert_problem(http.get("/v1/models", params={"limit": 0}), 422, contains="limit")
    assert_problem(http.get("/v1/models", params={"limit": "many"}), 422, contains="limit")
    assert_problem(http.get("/v1/models", params={"state": "bogus"}), 422, contains="state")
    assert http.get("/v1/models", params={"limit": 5, "state": "ready"}).json()["limit"] == 5


def test_request_id_and_metrics(http):
    r = http.get("/v1/models", headers={"x-request-id": "trace-123"})
    assert r.headers["x-request-id"] == "trace-123"
    r = http.get("/v1/models/mdl_nope")
    assert r.json()["request_id"] == r.headers["x-request-id"]
    text = http.get("/metrics").text
    assert http.get("/metrics").headers["content-type"].startswith("text/plain; version=")
    assert "# TYPE planshift_http_request_duration_seconds histogram" in text
    assert 'route="/v1/models/{model_id}",status="404"' in text  # templates, not ids
    assert "mdl_nope" not in text
    assert 'planshift_jobs{state="running"}' in text and 'planshift_jobs{state="failed"}' in text
    for line in text.splitlines():
        assert line.startswith("#") or len(line.rsplit(" ", 1)) == 2, line


@pytest.fixture(scope="module")
def keyed(tmp_path_factory, backend, store_env):
    env = {"PLANSHIFT_API_KEY": API_KEY, **store_env(backend)}
    with LiveServer(tmp_path_factory.mktemp("auth") / "data", env=env) as srv:
        yield srv


@pytest.mark.parametrize(
    ("method", "path", "body"),
    [("GET", "/v1/models", None), ("POST", "/v1/models", {"scene": "paper"}), ("GET", "/v1/jobs/job_x", None),
     ("DELETE", "/v1/models/mdl_x", None), ("POST", "/v1/models/mdl_x/plans", VALID_PLAN)],
)
def test_api_key_guards_every_v1_route(keyed, method, path, body):
    before = snapshot_of(keyed.store_target)
    with keyed.client() as c:
        r = c.request(method, path, json=body)
        assert_problem(r, 401, slug="unauthorized", contains="API key")
        assert r.headers["www-authenticate"].startswith("Bearer")
        assert_problem(c.request(method, path, json=body, headers={"Authorization": "Bearer wrong"}), 401,
                       contains="not valid")
        assert_problem(c.request(method, path, json=body, headers={"X-API-Key": "wrong"}), 401)
        assert_problem(c.request(method, path, json=body, headers={"Authorization": f"Basic {API_KEY}"}), 401)
    assert snapshot_of(keyed.store_target) == before


def test_api_key_accepted_and_health_stays_open(keyed):
    with keyed.client() as c:
        assert c.get("/v1/models", headers={"Authorization": f"Bearer {API_KEY}"}).status_code == 200
        assert c.get("/v1/models", headers={"X-API-Key": API_KEY}).status_code == 200
        for path in ("/healthz", "/readyz", "/metrics", "/openapi.json"):
            assert c.get(path).status_code == 200, path
        schema = c.get("/openapi.json").json()
        assert {"HTTPBearer", "APIKeyHeader"} <= set(schema["components"]["securitySchemes"])
