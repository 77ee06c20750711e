"""POST /v1/models/{model_id}/rollouts: plan and execute in the service's own DART world."""
from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path

from service.deps import CoreDep
from service.problems import problem_responses
from service.schemas import RolloutCreate, RolloutPublic

router = APIRouter(tags=["rollouts"])

ModelId = Annotated[str, Path(max_length=64, description="A ready model's id.")]


@router.post(
    "/v1/models/{model_id}/rollouts",
    response_model=RolloutPublic,
    responses=problem_responses(400, 401, 404, 409, 413, 422, 429, 500),
)
def create_rollout(model_id: ModelId, body: RolloutCreate, core: CoreDep) -> RolloutPublic:
    """Reset the world with `seed`, plan to `target` and run closed-loop; returns what `planshift run` prints,
    with the trajectory."""
    out = core.rollout(model_id, dict(body.target), body.seed, body.max_steps)
    return RolloutPublic(model_id=model_id, **out)
