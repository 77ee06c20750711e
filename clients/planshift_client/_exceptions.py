"""Exceptions of the client, one class per kind of failure, mapped from HTTP status codes."""
from __future__ import annotations

from typing import Any

import httpx


class PlanshiftClientError(Exception):
    """Base of everything the client raises."""


class APIConnectionError(PlanshiftClientError):
    """The service could not be reached (after the retries)."""

    def __init__(self, message: str, *, request: httpx.Request | None = None) -> None:
        super().__init__(message)
        self.request = request


class APITimeoutError(APIConnectionError):
    """The request timed out (after the retries)."""


class APIStatusError(PlanshiftClientError):
    """The service answered with an error status; ``problem`` is its RFC 9457 body."""

    status_code: int = 0

    def __init__(self, response: httpx.Response, problem: dict[str, Any]) -> None:
        self.response = response
        self.status_code = response.status_code
        self.problem = problem
        self.detail: str = str(problem.get("detail") or problem.get("title") or response.reason_phrase)
        self.type: str = str(problem.get("type", "about:blank"))
        self.request_id: str | None = problem.get("request_id") or response.headers.get("x-request-id")
        super().__init__(f"{self.status_code} {self.detail}")


class BadRequestError(APIStatusError):
    """400: the body is not valid JSON."""


class AuthenticationError(APIStatusError):
    """401: missing or wrong API key."""


class NotFoundError(APIStatusError):
    """404: no such model, job, plan or route."""


class ConflictError(APIStatusError):
    """409: e.g. the model is still learning, or the job has already finished."""


class PayloadTooLargeError(APIStatusError):
    """413: the request body is over the service's limit."""


class UnprocessableEntityError(APIStatusError):
    """422: a field is invalid or over a limit (``problem['errors']`` lists them)."""


class UnreachableTargetError(UnprocessableEntityError):
    """422 from the planner: the target cannot be reached; ``reason`` says why."""

    @property
    def reason(self) -> str:
        return str(self.problem.get("reason") or self.detail)


class RateLimitError(APIStatusError):
    """429: too many jobs or rollouts; ``retry_after`` seconds."""

    @property
    def retry_after(self) -> float | None:
        try:
            return float(self.response.headers["retry-after"])
        except (KeyError, ValueError):
            return None


class InternalServerError(APIStatusError):
    """5xx."""


class ServiceUnavailableError(InternalServerError):
    """503: the service is not ready (its store is unreachable)."""


class JobFailedError(PlanshiftClientError):
    """A learning job ended ``failed`` or ``cancelled``; ``job`` is its last state."""

    def __init__(self, job: Any) -> None:
        self.job = job
        super().__init__(f"job {job.id} {job.state}" + (f": {job.error}" if job.error else ""))


class WaitTimeoutError(PlanshiftClientError):
    """A wait for a job ran out of time; the job goes on in the service."""


_BY_STATUS: dict[int, type[APIStatusError]] = {
    400: BadRequestError,
    401: AuthenticationError,
    404: NotFoundError,
    409: ConflictError,
    413: PayloadTooLargeError,
    422: UnprocessableEntityError,
    429: RateLimitError,
    503: ServiceUnavailableError,
}


def error_for(response: httpx.Response) -> APIStatusError:
    try:
        body = response.json()
        problem = body if isinstance(body, dict) else {"detail": str(body)}
    except ValueError:
        problem = {"detail": response.text[:500] or response.reason_phrase}
    cls = _BY_STATUS.get(response.status_code)
    if cls is None:
        cls = InternalServerError if response.status_code >= 500 else APIStatusError
    if cls is UnprocessableEntityError and str(problem.get("type", "")).endswith(":unreachable-target"):
        cls = UnreachableTargetError
    return cls(response, problem)
