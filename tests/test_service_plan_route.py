"""The plan route's short handler (``service.routers.plans.PlanRoute``, issue 13).

* a plain plan request -- a JSON body that orjson parses and ``PlanCreate`` validates -- is answered
  without FastAPI's generic handler (no dependency solving), with the document, status and Location
  FastAPI's own handler gives for the same request;
* every other request goes to FastAPI's handler and is answered as before: another content type, a
  body orjson or the model refuses, a model id over its length, an API key, a dependency override.

The app runs in-process (``httpx.ASGITransport``) on a real Core, SQLite store and the paper model, so
that FastAPI's ``solve_dependencies`` can be counted; the routes' answers over a real uvicorn are
test_service_api's.
"""
from __future__ import annotations

import asyncio

import fastapi.routing
import httpx
import pytest

from service import store as st
from service.core import Core
from service.deps import get_core
from service.main import create_app
from service.settings import Settings
from test_service_preload import _stored_model

TARGET = {"0": 1.3, "1": 0.6}  # Task 1: the hand to [1.3, 0.6]


@pytest.fixture(scope="module")
def served(tmp_path_factory, paper_model, paper_start):
    """(Core with a ready paper model loaded ahead, the model's id, a plan request's body)."""
    data = tmp_path_factory.mktemp("route") / "d"
    s = st.Store(data).open()
    row, _ = _stored_model(s, paper_model.to_bytes())
    s.close()
    core = Core(Settings(data_dir=data))
    try:
        assert core.preloaded.wait(120)
        yield core, row.id, {"observation": [float(v) for v in paper_start.y],
                             "joints": [float(v) for v in paper_start.theta],
                             "target": TARGET}
    finally:
        core.close()


def _post(core, path, *, settings=None, overrides=None, **kw):
    """(response, FastAPI's solve_dependencies calls) for one POST to a fresh app on ``core``."""
    app = create_app(settings or Settings(data_dir=core.settings.data_dir), core)
    app.state.core = core  # what the lifespan sets; ASGITransport does not run it
    app.dependency_overrides.update(overrides or {})
    calls = []
    solve = fastapi.routing.solve_dependencies

    async def counted(*a, **k):
        calls.append(1)
        return await solve(*a, **k)

    async def go():
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://t") as c:
            return await c.post(path, **kw)

    fastapi.routing.solve_dependencies = counted
    try:
        return asyncio.run(go()), len(calls)
    finally:
        fastapi.routing.solve_dependencies = solve


def _document(r):
    doc = r.json()
    assert doc["step_url"] == f"/v1/plans/{doc['id']}" + "/step" and r.headers["location"] == f"/v1/plans/{doc['id']}"
    return {k: v for k, v in doc.items() if k not in ("id", "created_at", "step_url")}


def test_a_plain_plan_request_skips_fastapis_handler_and_answers_as_it_does(served):
    core, model_id, body = served
    path = f"/v1/models/{model_id}/plans"
    short, solved = _post(core, path, json=body)
    assert short.status_code == 201 and solved == 0
    # FastAPI's own handler for the same request (an override sends it there): the same answer
    full, solved = _post(core, path, json=body, overrides={get_core: lambda: core})
    assert full.status_code == 201 and solved > 0
    assert _document(short) == _document(full)
    assert short.headers["content-type"] == full.headers["content-type"] == "application/json"


JSON = {"content-type": "application/json"}


@pytest.mark.parametrize(("why", "path", "kw", "status", "slug"), [
    ("another content type", None, {"content": b'{"observation": [1, 0, 1, 1], "joints": [0, 0], "target": {"2": 1}}',
                                    "headers": {"content-type": "text/plain"}}, 415, "unsupported-media-type"),
    ("not JSON", None, {"content": b'{"observation": [', "headers": JSON}, 400, "malformed-json"),
    ("NaN", None, {"content": b'{"observation": [NaN, 0, 0, 0], "joints": [0, 0], "target": {"2": 1}}',
                   "headers": JSON}, 422, "validation-error"),
    ("a field the model refuses", None, {"json": {"observation": [1, 0, 1, 1], "joints": [0, 0], "target": {}}},
     422, "validation-error"),
    ("a model id over its length", "/v1/models/" + "m" * 65 + "/plans",
     {"json": {"observation": [1, 0, 1, 1], "joints": [0, 0], "target": {"2": 1}}}, 422, "validation-error"),
])
def test_any_other_request_goes_to_fastapis_handler(served, why, path, kw, status, slug):
    core, model_id, _ = served
    r, solved = _post(core, path or f"/v1/models/{model_id}/plans", **kw)
    assert r.status_code == status, (why, r.text)
    assert r.headers["content-type"] == "application/problem+json"
    assert r.json()["type"].endswith(slug), (why, r.text)
    # FastAPI's handler solves the dependencies once the body is parsed (a body that is not JSON
    # it refuses before that, with the problem only it raises: malformed-json)
    assert solved > 0 or slug == "malformed-json", why


def test_with_an_api_key_the_routes_dependencies_run(served):
    core, model_id, body = served
    settings = Settings(data_dir=core.settings.data_dir, api_key="k")
    r, solved = _post(core, f"/v1/models/{model_id}/plans", settings=settings, json=body,
                      headers={"authorization": "Bearer k"})
    assert r.status_code == 201 and solved > 0
