"""Plans: POST /v1/models/{model_id}/plans, GET /v1/plans/{plan_id}, POST /v1/plans/{plan_id}/step."""
from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, Response, status
from starlette.concurrency import run_in_threadpool

from service.deps import CoreDep
from service.problems import problem_responses
from service.schemas import PlanCreate, PlanPublic, StepCreate, StepPublic
from service.store import PlanRow

router = APIRouter(tags=["plans"])

ModelId = Annotated[str, Path(max_length=64, description="A ready model's id.")]
PlanId = Annotated[str, Path(max_length=64, description="A plan id from POST /v1/models/{model_id}/plans.")]


def public(row: PlanRow) -> PlanPublic:
    p = row.plan
    return PlanPublic(id=row.id, model_id=row.model_id, feasible=bool(p.get("feasible", True)),
                      mode_sequence=list(p.get("mode_sequence") or []), via_points=list(p.get("via_points") or []),
                      plan=p, target=row.request["target"], created_at=row.created_at,
                      step_url=f"/v1/plans/{row.id}/step")


def as_json(doc: PlanPublic, status_code: int = 200, headers: dict[str, str] | None = None) -> Response:
    """``doc`` as the JSON response FastAPI would make of it for ``response_model=PlanPublic`` (pydantic's
    own serialisation, by alias), made here.  A route that returns a model has FastAPI validate it
    again against its response model first -- for a sync route in the thread pool, a second hop per
    request -- which a :class:`Response` skips (issue 13).  The model is built by
    :class:`PlanPublic` itself, so the document is checked all the same."""
    return Response(doc.model_dump_json(by_alias=True), status_code=status_code, headers=headers,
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
               **problem_responses(400, 401, 404, 409, 413, 422, 500)},
)
async def create_plan(model_id: ModelId, body: PlanCreate, core: CoreDep) -> Response:
    """Plan from the current observation and joints to a target; an unreachable target is a 422 with the reason."""
    # on the loop when nothing needs a wait, else in the thread pool (service.work.LibraryWork.create_plan_now)
    row = core.create_plan_now(model_id, body.observation, body.joints, dict(body.target))
    if not isinstance(row, PlanRow):
        row = await run_in_threadpool(row)
    return as_json(public(row), status.HTTP_201_CREATED, {"Location": f"/v1/plans/{row.id}"})


@router.get("/v1/plans/{plan_id}", response_model=PlanPublic, responses=problem_responses(401, 404, 422, 500))
def get_plan(plan_id: PlanId, core: CoreDep) -> Response:
    """A stored plan."""
    return as_json(public(core.get_plan(plan_id)))


@router.post(
    "/v1/plans/{plan_id}/step",
    response_model=StepPublic,
    responses=problem_responses(400, 401, 404, 409, 413, 422, 500),
)
def step(plan_id: PlanId, body: StepCreate, core: CoreDep) -> StepPublic:
    """One closed-loop control step: the next `dtheta` for the robot's current observation and joints."""
    out = core.step(plan_id, body.observation, body.joints)
    return StepPublic(plan_id=plan_id, **out)
