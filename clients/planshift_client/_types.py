"""Typed results.  Each keeps the full JSON it came from in ``raw`` (fields the service adds later are not lost)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any


def _pick(cls: type, data: dict[str, Any]) -> dict[str, Any]:
    names = {f for f in cls.__dataclass_fields__ if f != "raw"}  # type: ignore[attr-defined]
    return {k: data.get(k) for k in names}


@dataclass(frozen=True)
class Job:
    id: str
    model_id: str
    state: str
    progress: float
    stage: str | None
    error: str | None
    created_at: float
    started_at: float | None
    finished_at: float | None
    raw: dict[str, Any] = field(repr=False, compare=False, default_factory=dict)

    @property
    def done(self) -> bool:
        return self.state in ("succeeded", "failed", "cancelled")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Job":
        return cls(**_pick(cls, d), raw=d)


@dataclass(frozen=True)
class LearnStarted:
    job_id: str
    model_id: str
    state: str
    raw: dict[str, Any] = field(repr=False, compare=False, default_factory=dict)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "LearnStarted":
        return cls(**_pick(cls, d), raw=d)


@dataclass(frozen=True)
class Model:
    id: str
    state: str
    scene_name: str
    seed: int
    budget: dict[str, Any] | None
    job_id: str
    checksum: str | None
    size_bytes: int | None
    error: str | None
    created_at: float
    updated_at: float
    summary: dict[str, Any] | None = None
    scene: dict[str, Any] | None = None
    n_observations: int | None = None
    n_joints: int | None = None
    raw: dict[str, Any] = field(repr=False, compare=False, default_factory=dict)

    @property
    def groups(self) -> list[list[int]] | None:
        return None if self.summary is None else self.summary.get("groups")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Model":
        return cls(**_pick(cls, d), raw=d)


@dataclass(frozen=True)
class ModelPage:
    items: list[Model]
    total: int
    limit: int
    offset: int


@dataclass(frozen=True)
class Plan:
    id: str
    model_id: str
    feasible: bool
    mode_sequence: list[Any]
    via_points: list[Any]
    plan: dict[str, Any]
    target: dict[str, float]
    created_at: float
    raw: dict[str, Any] = field(repr=False, compare=False, default_factory=dict)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Plan":
        return cls(**_pick(cls, d), raw=d)


@dataclass(frozen=True)
class Step:
    plan_id: str
    dtheta: list[float]
    mode: Any
    done: bool
    raw: dict[str, Any] = field(repr=False, compare=False, default_factory=dict)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Step":
        return cls(**_pick(cls, d), raw=d)


@dataclass(frozen=True)
class Rollout:
    model_id: str
    success: bool
    final_error: float | None
    steps: int
    mode_sequence: list[Any]
    replans: int
    trajectory: Any = field(repr=False)
    raw: dict[str, Any] = field(repr=False, compare=False, default_factory=dict)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Rollout":
        return cls(**_pick(cls, d), raw=d)
