"""/v1/models: start learning, list, inspect, delete, figures."""
from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Path, Query, Response, status

from service.core import n_joints, n_observations
from service.deps import CoreDep
from service.problems import problem_responses
from service.schemas import ModelBrief, ModelCreate, ModelCreated, ModelList, ModelPublic
from service.store import ModelRow

router = APIRouter(prefix="/v1/models", tags=["models"])

ModelId = Annotated[str, Path(max_length=64, description="A model id from POST /v1/models.")]


def brief(row: ModelRow) -> dict:
    return {
        "id": row.id, "state": row.state, "scene_name": row.scene_name, "seed": row.seed, "budget": row.budget,
        "job_id": row.job_id, "checksum": row.sha256, "size_bytes": row.size, "error": row.error,
        "created_at": row.created_at, "updated_at": row.updated_at,
    }


def public(row: ModelRow) -> ModelPublic:
    return ModelPublic(**brief(row), scene=row.scene, n_observations=n_observations(row.scene),
                       n_joints=n_joints(row.scene), summary=row.summary)


@router.post(
    "",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=ModelCreated,
    responses={202: {"headers": {"Location": {"description": "The job to poll.", "schema": {"type": "string"}}},
                     "links": {
                         "GetJob": {"operationId": "get_job", "parameters": {"job_id": "$response.body#/job_id"}},
                         "CancelJob": {"operationId": "cancel_job", "parameters": {"job_id": "$response.body#/job_id"}},
                         "GetModel": {"operationId": "get_model",
                                      "parameters": {"model_id": "$response.body#/model_id"}},
                         "DeleteModel": {"operationId": "delete_model",
                                         "parameters": {"model_id": "$response.body#/model_id"}},
                         "CreatePlan": {"operationId": "create_plan",
                                        "parameters": {"model_id": "$response.body#/model_id"}},
                         "CreateRollout": {"operationId": "create_rollout",
                                           "parameters": {"model_id": "$response.body#/model_id"}},
                         "GetFigure": {"operationId": "get_figure",
                                       "parameters": {"model_id": "$response.body#/model_id"}},
                     }},
               **problem_responses(400, 401, 413, 415, 422, 429, 500)},
)
def create_model(body: ModelCreate, core: CoreDep, response: Response) -> ModelCreated:
    """Start learning a model; returns at once with the job to poll (GET /v1/jobs/{job_id})."""
    from planshift import load_scene

    scene = load_scene(body.scene) if isinstance(body.scene, str) else body.scene
    scene_dict = scene.model_dump(mode="json")
    budget = body.budget.model_dump(exclude_none=True) if body.budget is not None else None
    model, job = core.start_learning(scene=scene_dict, scene_name=scene.name, seed=body.seed, budget=budget or None)
    job_url = f"/v1/jobs/{job.id}"
    response.headers["Location"] = job_url
    return ModelCreated(job_id=job.id, model_id=model.id, state=job.state, job_url=job_url,
                        model_url=f"/v1/models/{model.id}")


@router.get("", response_model=ModelList, responses=problem_responses(401, 422, 500))
def list_models(
    core: CoreDep,
    limit: Annotated[int, Query(ge=1, le=100)] = 50,
    offset: Annotated[int, Query(ge=0, le=1_000_000)] = 0,
    state: Literal["learning", "ready", "failed", "cancelled", "corrupt"] | None = None,
) -> ModelList:
    """Models, newest first."""
    rows, total = core.store.list_models(limit=limit, offset=offset, state=state)
    return ModelList(items=[ModelBrief(**brief(r)) for r in rows], total=total, limit=limit, offset=offset)


@router.get("/{model_id}", response_model=ModelPublic, responses=problem_responses(401, 404, 422, 500))
def get_model(model_id: ModelId, core: CoreDep) -> ModelPublic:
    """A model: its state and, once learned, the learned-structure summary (as `planshift inspect`)."""
    return public(core.get_model_row(model_id))


@router.delete(
    "/{model_id}", status_code=status.HTTP_204_NO_CONTENT, response_class=Response,
    responses=problem_responses(401, 404, 409, 422, 500),
)
def delete_model(model_id: ModelId, core: CoreDep) -> Response:
    """Delete a model that is not learning, with its plans (cancel a learning model's job first)."""
    core.delete_model(model_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.get(
    "/{model_id}/figures/{name}",
    response_class=Response,
    responses={200: {"content": {"image/png": {"schema": {"type": "string", "format": "binary"}}},
                     "description": "A PNG image."}, **problem_responses(401, 404, 409, 422, 500)},
)
def get_figure(model_id: ModelId, name: Literal["boundaries"], core: CoreDep) -> Response:
    """A figure of the learned model as PNG: `boundaries` (the mode boundaries and their curves)."""
    return Response(core.figure(model_id, name), media_type="image/png",
                    headers={"Cache-Control": "private, max-age=3600"})
