"""Plans: POST /v1/models/{model_id}/plans, GET /v1/plans/{plan_id}, POST /v1/plans/{plan_id}/step."""
from __future__ import annotations

from collections.abc import Callable, Coroutine
from typing import Annotated, Any

import orjson
from fastapi import APIRouter, Path, Request, Response, status
from fastapi.routing import APIRoute
from fastapi.telemetry import get_telemetry_data
from starlette.concurrency import run_in_threadpool

from service.core import Core
from service.deps import CoreDep
from service.jsontext import document_bytes
from service.problems import problem_responses
from service.schemas import PlanCreate, PlanPublic, StepCreate, StepPublic
from service.store import PlanRow

#: the longest model id (ModelId's max_length): a longer one is FastAPI's to refuse
MODEL_ID_MAX = 64


class PlanRoute(APIRoute):
    """FastAPI's route, with a shorter request handler for ``create_plan``'s plain requests.

    A robot calls the plan route in a loop, and FastAPI's generic handler (dependency solving,
    content-type dispatch, ``json.loads``, validation through a ``TypeAdapter``) was ~0.17 of the
    ~1 ms an in-process plan request took (issue 13).  For a body sent as JSON that orjson parses and
    :class:`PlanCreate` validates -- the model FastAPI validates it with -- the handler calls the
    route's own :func:`create_plan_in` at once.  Everything else goes to FastAPI's handler, which
    answers it as it always did (the body is kept on the request, so it is read once): another
    content type, a body orjson or the model refuses (NaN, a wrong field: the same 415, 400 or 422),
    a model id over its length, an API key (the routers then carry its dependency), a dependency
    override, and FastAPI's telemetry when it is on.  Errors raised here reach the app's exception
    handlers as the route's own do: this is the route's handler, inside FastAPI's error handling.
    """

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        default = super().get_route_handler()
        if self.name != "create_plan":
            return default

        async def handler(request: Request) -> Response:
            model_id = request.path_params.get("model_id", "")
            if (not _json_type(request.headers.get("content-type")) or len(model_id) > MODEL_ID_MAX
                    or request.app.state.settings.api_key is not None or request.app.dependency_overrides
                    or get_telemetry_data() is not None):
                return await default(request)
            try:
                body = PlanCreate.model_validate(orjson.loads(await request.body()))
            except ValueError:  # orjson's JSONDecodeError and pydantic's ValidationError are ValueErrors
                return await default(request)
            return await create_plan_in(request.app.state.core, model_id, body)

        return handler


def _json_type(content_type: str | None) -> bool:
    """``application/json`` or ``application/*+json``, parameters aside: what FastAPI parses as JSON."""
    if not content_type:
        return False
    media = content_type.split(";", 1)[0].strip().lower()
    return media == "application/json" or (media.startswith("application/") and media.endswith("+json"))


router = APIRouter(tags=["plans"], route_class=PlanRoute)

ModelId = Annotated[str, Path(max_length=MODEL_ID_MAX, description="A ready model's id.")]
PlanId = Annotated[str, Path(max_length=64, description="A plan id from POST /v1/models/{model_id}/plans.")]


def document_fields(row: PlanRow) -> dict[str, Any]:
    """The fields of :class:`PlanPublic`, in its order, as its validation makes them (``feasible`` a
    bool, the target's values floats)."""
    p = row.plan
    return {"id": row.id, "model_id": row.model_id, "feasible": bool(p.get("feasible", True)),
            "mode_sequence": list(p.get("mode_sequence") or []), "via_points": list(p.get("via_points") or []),
            "plan": p, "target": {str(k): float(v) for k, v in row.request["target"].items()},
            "created_at": float(row.created_at), "step_url": f"/v1/plans/{row.id}/step"}


def document(row: PlanRow, status_code: int = 200, headers: dict[str, str] | None = None) -> Response:
    """The plan's JSON response: the document FastAPI made of ``response_model=PlanPublic``, written by
    orjson from the stored row's fields (:func:`document_fields`).

    Before (issue 13): a :class:`PlanPublic` built and validated -- a copy of the whole plan -- then
    ``model_dump_json``, ~0.2 ms of a plan request for a document whose shape the route fixes
    itself; ~10 us this way.  (A route that returns a model has FastAPI validate it again against its
    response model, for a sync route in the thread pool, a second hop per request: a
    :class:`Response` skips that too.)  That the two documents are the same is
    ``tests/test_service_plan_path.py``'s to check."""
    return Response(document_bytes(document_fields(row)), status_code=status_code, headers=headers,
                    media_type="application/json")


@router.post(
    "/v1/models/{model_id}/plans",
    status_code=status.HTTP_201_CREATED,
    response_model=PlanPublic,
    responses={201: {"headers": {"Location": {"description": "The new plan.", "schema": {"type": "string"}}},
                     "links": {
                         "GetPlan": {"operationId": "get_plan", "parameters": {"plan_id": "$response.body#/id"}},
                         "Step": {"operationId": "step", "parameters": {"plan_id": "$response.body#/id"}},
                     }},
               **problem_responses(400, 401, 404, 409, 413, 415, 422, 500)},
)
async def create_plan(model_id: ModelId, body: PlanCreate, core: CoreDep) -> Response:
    """Plan from the current observation and joints to a target; an unreachable target is a 422 with the reason."""
    return await create_plan_in(core, model_id, body)


async def create_plan_in(core: Core, model_id: str, body: PlanCreate) -> Response:
    """:func:`create_plan`'s work, for it and for :class:`PlanRoute`'s handler."""
    # on the loop when nothing needs a wait, else in the thread pool (service.work.LibraryWork.create_plan_now)
    row = core.create_plan_now(model_id, body.observation, body.joints, dict(body.target))
    if not isinstance(row, PlanRow):
        row = await run_in_threadpool(row)
    return document(row, status.HTTP_201_CREATED, {"Location": f"/v1/plans/{row.id}"})


@router.get("/v1/plans/{plan_id}", response_model=PlanPublic, responses=problem_responses(401, 404, 422, 500))
def get_plan(plan_id: PlanId, core: CoreDep) -> Response:
    """A stored plan."""
    return document(core.get_plan(plan_id))


@router.post(
    "/v1/plans/{plan_id}/step",
    response_model=StepPublic,
    responses=problem_responses(400, 401, 404, 409, 413, 415, 422, 500),
)
def step(plan_id: PlanId, body: StepCreate, core: CoreDep) -> StepPublic:
    """One closed-loop control step: the next `dtheta` for the robot's current observation and joints."""
    out = core.step(plan_id, body.observation, body.joints)
    return StepPublic(plan_id=plan_id, **out)
