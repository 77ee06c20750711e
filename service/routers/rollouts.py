"""POST /v1/models/{model_id}/rollouts: plan and execute in the service's own DART world.

The response is JSON, or, when the request prefers ``text/html`` (``Accept: text/html``), the
rollout as one self-contained HTML page that replays it (``planshift.replay_html``).
"""
from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, Request
from fastapi.responses import HTMLResponse, JSONResponse

from service.deps import CoreDep
from service.problems import problem_responses
from service.schemas import RolloutCreate, RolloutPublic

router = APIRouter(tags=["rollouts"])

ModelId = Annotated[str, Path(max_length=64, description="A ready model's id.")]


def wants_html(accept: str | None) -> bool:
    """Does an Accept header prefer text/html to application/json (RFC 9110 q-values; JSON wins ties)?"""
    if not accept:
        return False
    q = {}
    for part in accept.split(","):
        media, *params = [p.strip() for p in part.split(";")]
        weight = 1.0
        for p in params:
            if p.startswith("q="):
                try:
                    weight = float(p[2:])
                except ValueError:
                    weight = 0.0
        q[media.lower()] = max(weight, q.get(media.lower(), 0.0))
    html = q.get("text/html", 0.0)
    json_ = max(q.get("application/json", 0.0), q.get("*/*", 0.0) if "text/html" not in q else 0.0)
    return html > 0 and html > json_


@router.post(
    "/v1/models/{model_id}/rollouts",
    response_model=RolloutPublic,
    responses={**problem_responses(400, 401, 404, 409, 413, 415, 422, 429, 500),
               200: {"content": {"text/html": {"schema": {"type": "string"}}},
                     "description": "The rollout (JSON), or its HTML replay with `Accept: text/html`."}},
)
def create_rollout(model_id: ModelId, body: RolloutCreate, core: CoreDep, request: Request):
    """Reset the world with `seed`, plan to `target` and run closed-loop; returns what `planshift run` prints,
    with the trajectory — or, with `Accept: text/html`, a page that replays it (arm, objects, via points and
    mode over the steps; play/pause and a step slider; no external resources)."""
    if wants_html(request.headers.get("accept")):
        return HTMLResponse(core.rollout_html(model_id, dict(body.target), body.seed, body.max_steps))
    out = core.rollout(model_id, dict(body.target), body.seed, body.max_steps)
    return JSONResponse(RolloutPublic(model_id=model_id, **out).model_dump(mode="json"))
