"""Service settings, read from the environment (``PLANSHIFT_*``) by pydantic-settings.

Every limit the service enforces lives here, with a safe default, so that an
operator can tighten or loosen it without touching code::

    PLANSHIFT_DATA_DIR=/var/lib/planshift PLANSHIFT_MAX_CONCURRENT_JOBS=2 planshift serve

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
    data_dir: Path = Field(Path("planshift-data"), description="SQLite metadata and model artifacts live here.")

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

    # --- synchronous work ----------------------------------------------------------------
    max_concurrent_rollouts: int = Field(2, ge=1, description="Rollouts simulated at once; beyond it 429.")
    model_cache_size: int = Field(4, ge=1, description="Loaded models kept in memory.")
    plan_cache_size: int = Field(256, ge=1, description="Live controllers (plans being stepped) kept in memory.")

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
