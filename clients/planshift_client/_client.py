"""The client: transport and retries in one place (:meth:`Client._request`), resources as attributes."""
from __future__ import annotations

import json as _json
import math
import os
import random
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import httpx

from planshift_client import _exceptions as exc
from planshift_client._types import Job, LearnStarted, Model, ModelPage, Plan, Rollout, Step

__all__ = ["Client"]

DEFAULT_BASE_URL = "http://127.0.0.1:8000"
IDEMPOTENT = frozenset({"GET", "HEAD", "PUT", "DELETE", "OPTIONS"})
RETRY_STATUSES_ANY = frozenset({429, 503})  # the service did nothing: safe to repeat any method
RETRY_STATUSES_IDEMPOTENT = frozenset({502, 504})
MAX_RETRY_AFTER_S = 60.0


def _floats(name: str, values: Sequence[float] | Any) -> list[float]:
    if hasattr(values, "tolist"):
        values = values.tolist()
    out = [float(v) for v in values]
    for i, v in enumerate(out):
        if not math.isfinite(v):
            raise ValueError(f"{name}[{i}] is {v}; the service accepts finite numbers only")
    return out


def _target(target: Mapping[int | str, float]) -> dict[str, float]:
    out = {}
    for k, v in target.items():
        v = float(v)
        if not math.isfinite(v):
            raise ValueError(f"target[{k}] is {v}; the service accepts finite numbers only")
        out[str(int(k))] = v
    return out


class Client:
    """A planshift service client.

    >>> client = Client("http://127.0.0.1:8000", api_key=None, timeout=30.0)   # doctest: +SKIP
    >>> model = client.models.learn(scene="paper", seed=0)                       # doctest: +SKIP
    >>> plan = client.plans.create(model.id, observation=y, joints=q, target={3: 1.9})  # doctest: +SKIP

    ``api_key`` defaults to ``$PLANSHIFT_API_KEY``.  Requests are retried ``max_retries`` times with
    exponential backoff on connection errors, 503 and 429 (honouring ``Retry-After``); read
    timeouts and 502/504 are retried only for idempotent methods.
    """

    def __init__(
        self,
        base_url: str | None = None,
        *,
        api_key: str | None = None,
        timeout: float | httpx.Timeout = 30.0,
        max_retries: int = 2,
        backoff: float = 0.25,
        max_backoff: float = 8.0,
        transport: httpx.BaseTransport | None = None,
        http_client: httpx.Client | None = None,
    ) -> None:
        self.base_url = (base_url or os.environ.get("PLANSHIFT_BASE_URL") or DEFAULT_BASE_URL).rstrip("/")
        self.api_key = api_key if api_key is not None else os.environ.get("PLANSHIFT_API_KEY") or None
        self.timeout = timeout
        self.max_retries = max_retries
        self.backoff = backoff
        self.max_backoff = max_backoff
        self._owns_http = http_client is None
        self._http = http_client or httpx.Client(base_url=self.base_url, timeout=timeout, transport=transport)
        self.models = Models(self)
        self.jobs = Jobs(self)
        self.plans = Plans(self)
        self.rollouts = Rollouts(self)

    def with_options(self, *, timeout: float | httpx.Timeout | None = None, max_retries: int | None = None) -> "Client":
        """A client sharing this one's connection pool, with other per-request options."""
        return Client(
            self.base_url, api_key=self.api_key, timeout=self.timeout if timeout is None else timeout,
            max_retries=self.max_retries if max_retries is None else max_retries, backoff=self.backoff,
            max_backoff=self.max_backoff, http_client=self._http,
        )

    # ------------------------------------------------------------------ transport
    def _headers(self) -> dict[str, str]:
        h = {"Accept": "application/json, application/problem+json", "User-Agent": "planshift-client/0.1"}
        if self.api_key:
            h["Authorization"] = f"Bearer {self.api_key}"
        return h

    def _sleep_for(self, attempt: int, response: httpx.Response | None) -> float:
        if response is not None:
            try:
                return min(MAX_RETRY_AFTER_S, max(0.0, float(response.headers["retry-after"])))
            except (KeyError, ValueError):
                pass
        delay = min(self.max_backoff, self.backoff * (2 ** attempt))
        return delay * (0.75 + 0.25 * random.random())

    def _request(self, method: str, path: str, *, json: Any = None, params: Mapping[str, Any] | None = None,
                 accept: str | None = None) -> httpx.Response:
        """Send one request with retries; return a 2xx response or raise the matching exception."""
        headers = self._headers()
        if accept:
            headers["Accept"] = accept
        content = None
        if json is not None:
            content = _json.dumps(json, allow_nan=False).encode()
            headers["Content-Type"] = "application/json"
        idempotent = method.upper() in IDEMPOTENT
        attempt = 0
        while True:
            response: httpx.Response | None = None
            try:
                response = self._http.request(method, path, content=content, params=params, headers=headers,
                                              timeout=self.timeout)
            except (httpx.ConnectError, httpx.ConnectTimeout) as e:  # never reached the service
                if attempt >= self.max_retries:
                    cls = exc.APITimeoutError if isinstance(e, httpx.ConnectTimeout) else exc.APIConnectionError
                    raise cls(f"cannot reach {self.base_url}: {e}", request=e.request) from e
            except httpx.TimeoutException as e:
                if not idempotent or attempt >= self.max_retries:
                    raise exc.APITimeoutError(f"{method} {path} timed out: {e}", request=e.request) from e
            except httpx.TransportError as e:
                if not idempotent or attempt >= self.max_retries:
                    raise exc.APIConnectionError(f"{method} {path} failed: {e}", request=e.request) from e
            else:
                if response.is_success:
                    return response
                retryable = response.status_code in RETRY_STATUSES_ANY or (
                    idempotent and response.status_code in RETRY_STATUSES_IDEMPOTENT)
                if not retryable or attempt >= self.max_retries:
                    raise exc.error_for(response)
            time.sleep(self._sleep_for(attempt, response))
            attempt += 1

    def _get(self, path: str, **kw: Any) -> Any:
        return self._request("GET", path, **kw).json()

    # ------------------------------------------------------------------ health
    def health(self) -> dict[str, Any]:
        """GET /healthz."""
        return self._get("/healthz")

    def ready(self) -> dict[str, Any]:
        """GET /readyz (raises :class:`ServiceUnavailableError` when the store is unreachable)."""
        return self._get("/readyz")

    def close(self) -> None:
        if self._owns_http:
            self._http.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *a: object) -> None:
        self.close()


class _Resource:
    def __init__(self, client: Client) -> None:
        self._client = client


class Jobs(_Resource):
    def get(self, job_id: str) -> Job:
        return Job.from_dict(self._client._get(f"/v1/jobs/{job_id}"))

    def cancel(self, job_id: str) -> Job:
        """Cancel a queued or running job (its worker is stopped before this returns)."""
        return Job.from_dict(self._client._request("DELETE", f"/v1/jobs/{job_id}").json())

    def wait(self, job_id: str, *, poll_interval: float = 0.5, timeout: float | None = None,
             on_progress: Callable[[Job], None] | None = None) -> Job:
        """Poll until the job is done; return it if it succeeded, else raise :class:`JobFailedError`."""
        deadline = None if timeout is None else time.monotonic() + timeout
        last: tuple[str, str | None, float] | None = None
        while True:
            job = self.get(job_id)
            key = (job.state, job.stage, round(job.progress, 3))
            if on_progress is not None and key != last:
                on_progress(job)
            last = key
            if job.state == "succeeded":
                return job
            if job.done:
                raise exc.JobFailedError(job)
            if deadline is not None and time.monotonic() > deadline:
                raise exc.WaitTimeoutError(f"job {job_id} is still {job.state} after {timeout} s")
            time.sleep(poll_interval)


class Models(_Resource):
    def create(self, *, scene: str | Mapping[str, Any] = "paper", seed: int = 0,
               budget: Mapping[str, int] | None = None) -> LearnStarted:
        """Start learning (POST /v1/models); returns the job and model ids at once."""
        body: dict[str, Any] = {"scene": scene if isinstance(scene, str) else dict(scene), "seed": int(seed)}
        if budget is not None:
            body["budget"] = {k: int(v) for k, v in budget.items()}
        return LearnStarted.from_dict(self._client._request("POST", "/v1/models", json=body).json())

    def learn(self, *, scene: str | Mapping[str, Any] = "paper", seed: int = 0,
              budget: Mapping[str, int] | None = None, poll_interval: float = 0.5, timeout: float | None = None,
              on_progress: Callable[[Job], None] | None = None) -> Model:
        """Learn and wait: start a job, poll it (``on_progress(job)`` on each change), return the ready model."""
        started = self.create(scene=scene, seed=seed, budget=budget)
        self._client.jobs.wait(started.job_id, poll_interval=poll_interval, timeout=timeout, on_progress=on_progress)
        return self.get(started.model_id)

    def list(self, *, limit: int = 50, offset: int = 0, state: str | None = None) -> ModelPage:
        params: dict[str, Any] = {"limit": limit, "offset": offset}
        if state:
            params["state"] = state
        d = self._client._get("/v1/models", params=params)
        return ModelPage(items=[Model.from_dict(m) for m in d["items"]], total=d["total"], limit=d["limit"],
                         offset=d["offset"])

    def get(self, model_id: str) -> Model:
        return Model.from_dict(self._client._get(f"/v1/models/{model_id}"))

    def delete(self, model_id: str) -> None:
        self._client._request("DELETE", f"/v1/models/{model_id}")

    def figure(self, model_id: str, name: str = "boundaries") -> bytes:
        """A PNG figure of the model."""
        return self._client._request("GET", f"/v1/models/{model_id}/figures/{name}", accept="image/png").content


class Plans(_Resource):
    def create(self, model_id: str, *, observation: Sequence[float], joints: Sequence[float],
               target: Mapping[int | str, float]) -> Plan:
        """Plan to ``target`` (index into y -> value); raises :class:`UnreachableTargetError` with the reason."""
        body = {"observation": _floats("observation", observation), "joints": _floats("joints", joints),
                "target": _target(target)}
        return Plan.from_dict(self._client._request("POST", f"/v1/models/{model_id}/plans", json=body).json())

    def get(self, plan_id: str) -> Plan:
        return Plan.from_dict(self._client._get(f"/v1/plans/{plan_id}"))

    def step(self, plan_id: str, *, observation: Sequence[float], joints: Sequence[float]) -> Step:
        """The next control step (``dtheta``) for the robot's current state."""
        body = {"observation": _floats("observation", observation), "joints": _floats("joints", joints)}
        return Step.from_dict(self._client._request("POST", f"/v1/plans/{plan_id}/step", json=body).json())


class Rollouts(_Resource):
    def create(self, model_id: str, *, target: Mapping[int | str, float], seed: int = 0,
               max_steps: int | None = None) -> Rollout:
        """Plan and execute in the service's simulator; the result of ``planshift run`` with the trajectory."""
        body: dict[str, Any] = {"target": _target(target), "seed": int(seed)}
        if max_steps is not None:
            body["max_steps"] = int(max_steps)
        return Rollout.from_dict(self._client._request("POST", f"/v1/models/{model_id}/rollouts", json=body).json())
