"""Service settings, read from the environment (``PLANSHIFT_*``) by pydantic-settings.

Every limit the service enforces lives here, with a safe default, so that an
operator can tighten or loosen it without touching code::

    PLANSHIFT_DATA_DIR=/var/lib/planshift PLANSHIFT_MAX_CONCURRENT_JOBS=2 planshift serve

Two forms (README "The service"):

* embedded (the default): SQLite in the data directory, learning in worker processes the server
  spawns; one server per data directory (it holds a lock on it);
* scale-out: ``PLANSHIFT_DATABASE_URL=postgresql://...`` and ``PLANSHIFT_QUEUE_URL=redis://...``; any
  number of ``planshift serve`` replicas and ``planshift worker`` processes share them.

Routers get the settings through the cached dependency :func:`get_settings`
(``Annotated[Settings, Depends(get_settings)]``); tests and :func:`service.main.create_app`
can hand in an explicit :class:`Settings` instead.
"""
from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    """All knobs of the service.  Environment variable = ``PLANSHIFT_`` + field name in capitals."""

    model_config = SettingsConfigDict(env_prefix="PLANSHIFT_", extra="ignore", frozen=True)

    # --- storage -----------------------------------------------------------------
    data_dir: Path = Field(Path("planshift-data"), description="The SQLite database (embedded form) lives here.")
    database_url: str | None = Field(
        None, description="sqlite:///PATH or postgresql://USER:PASS@HOST/DB; default: SQLite in the data directory."
    )
    queue_url: str | None = Field(
        None, description="redis://HOST:PORT/DB: learning jobs go to this RQ queue, run by `planshift worker`."
    )
    queue_name: str = Field("planshift-learn", min_length=1, max_length=100, description="The RQ queue's name.")
    worker_heartbeat_s: int = Field(
        10, ge=1, le=600,
        description="How often an RQ worker reports that its job still runs (RQ's job_monitoring_interval); a job"
                    " whose worker died is failed ('interrupted') at most this + 60 s later.",
    )
    min_free_bytes: int = Field(
        16 * 1_048_576, ge=0,
        description="Below this much free space on the data directory's file system /readyz says the storage is full.",
    )

    # --- security ----------------------------------------------------------------
    api_key: SecretStr | None = Field(
        None, description="When set, every /v1 route requires 'Authorization: Bearer KEY' (or 'X-API-Key: KEY')."
    )

    # --- request limits ------------------------------------------------------------
    max_body_bytes: int = Field(1_048_576, ge=1024, description="Largest request body; beyond it 413.")
    max_joints: int = Field(8, ge=2, le=12, description="Largest arm (number of links/joints) a learn request may use.")
    max_objects: int = Field(4, ge=0, le=16, description="Most objects a learn request's scene may hold.")
    max_babble_steps: int = Field(20_000, ge=1, description="Largest budget.babble_steps a learn request may ask for.")
    max_explore_steps: int = Field(5_000, ge=1, description="Largest budget.explore*_steps a learn request may ask for.")
    max_rollout_steps: int = Field(2_000, ge=1, description="Largest max_steps of a rollout request.")

    # --- learning jobs ---------------------------------------------------------------
    max_concurrent_jobs: int = Field(1, ge=1, le=64, description="Learning worker processes running at once.")
    max_queued_jobs: int = Field(8, ge=0, le=10_000, description="Jobs waiting beyond the running ones; beyond it 429.")
    job_timeout_s: float = Field(1800.0, gt=0, description="A learning job running longer than this fails ('timeout').")
    retry_after_s: int = Field(10, ge=1, description="Retry-After sent with a 429.")
    cancel_wait_s: float = Field(15.0, gt=0, description="How long DELETE /v1/jobs/{id} waits for a worker to stop.")

    # --- connections ------------------------------------------------------------------------
    header_timeout_s: float = Field(
        10.0, gt=0, le=600, description="A connection that has not sent a request's complete headers in this time is closed."
    )
    body_timeout_s: float = Field(
        20.0, gt=0, le=600, description="A request whose body has not fully arrived in this time gets 408 and is closed."
    )
    keep_alive_s: int = Field(5, ge=1, le=600, description="An idle keep-alive connection is closed after this.")

    # --- synchronous work ----------------------------------------------------------------
    max_concurrent_rollouts: int = Field(2, ge=1, description="Rollouts simulated at once; beyond it 429.")
    model_cache_size: int = Field(4, ge=1, description="Loaded models kept in memory.")
    plan_cache_size: int = Field(256, ge=1, description="Live controllers (plans being stepped) kept in memory.")
    preload_poll_s: float = Field(0.5, ge=0, le=60, description="Queue form: how often a replica looks for newly"
                                  " ready models to load ahead of their first plan (0: never).")

    # --- metrics -------------------------------------------------------------------
    metrics_port: int | None = Field(
        None, ge=1, le=65535, description="`planshift worker` serves its Prometheus metrics on this port."
    )

    # --- logging -------------------------------------------------------------------
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
    log_format: Literal["json", "text"] = "json"

    @field_validator("api_key", mode="before")
    @classmethod
    def _empty_key_is_no_key(cls, v: object) -> object:
        # compose passes PLANSHIFT_API_KEY="" when the operator set none: that means "no auth", not "key ''"
        raw = v.get_secret_value() if isinstance(v, SecretStr) else v
        return None if raw is None or (isinstance(raw, str) and not raw.strip()) else v


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process-wide settings, read from the environment once."""
    return Settings()
