"""A small typed client for the planshift HTTP service.

    from planshift_client import Client

    with Client("http://127.0.0.1:8000") as client:
        model = client.models.learn(scene="paper", seed=0, on_progress=lambda j: print(j.stage, j.progress))
        plan = client.plans.create(model.id, observation=y, joints=q, target={3: 1.9})
"""
from planshift_client._client import Client
from planshift_client._exceptions import (
    APIConnectionError,
    APIStatusError,
    APITimeoutError,
    AuthenticationError,
    BadRequestError,
    ConflictError,
    InternalServerError,
    JobFailedError,
    NotFoundError,
    PayloadTooLargeError,
    PlanshiftClientError,
    RateLimitError,
    ServiceUnavailableError,
    UnprocessableEntityError,
    UnreachableTargetError,
    WaitTimeoutError,
)
from planshift_client._types import Job, LearnStarted, Model, ModelPage, Plan, Rollout, Step

__version__ = "0.1.0"

__all__ = [
    "APIConnectionError", "APIStatusError", "APITimeoutError", "AuthenticationError", "BadRequestError", "Client",
    "ConflictError", "InternalServerError", "Job", "JobFailedError", "LearnStarted", "Model", "ModelPage",
    "NotFoundError", "PayloadTooLargeError", "Plan", "PlanshiftClientError", "RateLimitError", "Rollout",
    "ServiceUnavailableError", "Step", "UnprocessableEntityError", "UnreachableTargetError", "WaitTimeoutError",
]
