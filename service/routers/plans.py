"""Plans: POST /v1/models/{model_id}/plans, GET /v1/plans/{plan_id}, POST /v1/plans/{plan_id}/step."""
from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Path, Response, status
from starlette.concurrency import run_in_threadpool

from service.deps import CoreDep
from service.jsontext import document_bytes
from service.problems import problem_responses
from service.schemas import PlanCreate, PlanPublic, StepCreate, StepPublic
from service.store import PlanRow

router = APIRouter(tags=["plans"])

ModelId = Annotated[str, Path(max_length=64, description="A ready model's id.")]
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
