"""Request (``*Create``) and response (``*Public``) models of the HTTP API.

Request models are strict: unknown fields are refused (``extra="forbid"``), no silent coercion
(``false`` is not 0, ``"1"`` is not 1), every float must be finite (NaN/inf are refused), every
list has a length bound.  Limits that an operator can change (budget, scene size, rollout steps)
are checked by the routers against :class:`service.settings.Settings`; the bounds here are the
hard ceilings that keep a request parseable at all.
"""
from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, field_validator
from pydantic_core import PydanticCustomError

from planshift import SceneError
from planshift import PRESETS, Scene, load_scene

Finite = Annotated[float, Field(allow_inf_nan=False)]


def _integral(v: Any) -> Any:
    """A float with no fractional part is that integer (JSON Schema's ``integer`` counts 1.0 as one).

    Booleans and strings stay refused (strict mode), as do 1.5 and NaN.
    """
    if isinstance(v, float) and v.is_integer():
        return int(v)
    return v


#: An integer field: what the schema calls ``integer``, 1 and 1.0 alike.
Integer = Annotated[int, BeforeValidator(_integral)]
Index = Annotated[str, Field(pattern=r"^(0|[1-9][0-9]{0,2})$")]
Id = Annotated[str, Field(max_length=64, examples=["mdl_0123456789abcdef01234567"])]
PresetName = Literal[tuple(PRESETS)]  # type: ignore[valid-type]

MAX_OBSERVATION = 256
MAX_JOINTS = 64
MAX_TARGET_KEYS = 32


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


class _Public(BaseModel):
    """Response models: library-produced extra fields pass through unchanged."""

    model_config = ConfigDict(extra="allow")


Target = Annotated[
    dict[Index, Finite],
    Field(
        min_length=1,
        max_length=MAX_TARGET_KEYS,
        description="Target values by index into the observation vector y, e.g. {\"3\": 1.9}.",
        json_schema_extra={"additionalProperties": False, "minProperties": 1, "maxProperties": MAX_TARGET_KEYS},
        examples=[{"3": 1.9}],
    ),
]
Observation = Annotated[
    list[Finite],
    Field(min_length=1, max_length=MAX_OBSERVATION, description="The observation vector y, in the scene's order."),
]
Joints = Annotated[
    list[Finite], Field(min_length=1, max_length=MAX_JOINTS, description="The joint angles θ [rad], base first.")
]


# ----------------------------------------------------------------------------- models + jobs
class Budget(_Strict):
    """Steps of each phase of the learning protocol; unset keys take the library's defaults."""

    # ge: planshift's Budget.LIMITS (mode discovery's warm-up needs 300 babbling steps)
    babble_steps: Annotated[Integer, Field(ge=300, le=1_000_000)] | None = Field(None, description="Phase 1: random babbling.")
    explore2_steps: Annotated[Integer, Field(ge=0, le=1_000_000)] | None = Field(
        None, description="Phase 3: exploration of mode 2 with mode keeping."
    )
    explore3_steps: Annotated[Integer, Field(ge=0, le=1_000_000)] | None = Field(
        None, description="Phase 5: exploration of modes 2 and 3."
    )


class ModelCreate(_Strict):
    """Start learning a model of ``scene``."""

    scene: PresetName | Scene = Field(
        description="A preset name ('paper') or a full scene (see `planshift scene show paper`).",
        examples=["paper"],
    )
    seed: Annotated[Integer, Field(ge=0, le=2**31 - 1)] = Field(0, description="Makes learning reproducible.")
    budget: Budget | None = None

    @field_validator("scene", mode="before")
    @classmethod
    def _scene(cls, v: Any) -> Any:
        if isinstance(v, str) and v not in PRESETS:
            raise PydanticCustomError(
                "unknown_preset", "no preset scene named '{name}' (presets: {presets})",
                {"name": v[:60], "presets": ", ".join(PRESETS)},
            )
        if not isinstance(v, (str, dict, Scene)):
            raise PydanticCustomError("scene_type", "a scene is a preset name or a JSON object", {})
        if isinstance(v, dict):
            try:
                return load_scene(v)  # the library's own validation (names the field)
            except SceneError as exc:
                raise PydanticCustomError("invalid_scene", "{reason}", {"reason": str(exc)}) from None
        return v


class ModelCreated(_Public):
    job_id: str
    model_id: str
    state: Literal["queued", "running", "succeeded", "failed", "cancelled"]
    job_url: str
    model_url: str


class JobPublic(_Public):
    id: str
    model_id: str
    state: Literal["queued", "running", "succeeded", "failed", "cancelled"]
    progress: float = Field(ge=0, le=1)
    stage: str | None = Field(description="The protocol phase being run, e.g. 'babble'.")
    error: str | None = Field(description="Why the job failed; 'interrupted' if the service stopped during it.")
    created_at: float
    started_at: float | None
    finished_at: float | None


class ModelBrief(_Public):
    id: str
    state: Literal["learning", "ready", "failed", "cancelled", "corrupt"]
    scene_name: str
    seed: int
    budget: dict[str, Any] | None
    job_id: str
    checksum: str | None = Field(description="SHA-256 of the stored artifact (verified on every load).")
    size_bytes: int | None
    error: str | None = Field(description="Why learning failed, or (state 'corrupt') what is wrong with the artifact.")
    created_at: float
    updated_at: float


class ModelPublic(ModelBrief):
    scene: dict[str, Any] = Field(description="The validated scene the model was learned on.")
    n_observations: int
    n_joints: int
    summary: dict[str, Any] | None = Field(
        description="The learned-structure summary (groups, modes, transitions, stats, timings) once ready."
    )


class ModelList(_Public):
    items: list[ModelBrief]
    total: int
    limit: int
    offset: int


# ----------------------------------------------------------------------------- plans
class PlanCreate(_Strict):
    """Plan from the current state to a target."""

    observation: Observation
    joints: Joints
    target: Target


class PlanPublic(_Public):
    id: str
    model_id: str
    feasible: bool
    mode_sequence: list[Any] = Field(description="The modes the plan passes through (as groups that move).")
    via_points: list[Any] = Field(description="One via point per mode transition.")
    plan: dict[str, Any] = Field(description="Everything the planner returned.")
    target: dict[str, float]
    created_at: float
    step_url: str


class StepCreate(_Strict):
    """The robot's current state, for the next control step of a plan."""

    observation: Observation
    joints: Joints


class StepPublic(_Public):
    plan_id: str
    dtheta: list[float] = Field(description="The joint displacement to apply next [rad].")
    mode: Any = Field(description="The mode the controller believes it is in.")
    done: bool = Field(description="True when the target is reached; stop stepping.")


# ----------------------------------------------------------------------------- rollouts
class RolloutCreate(_Strict):
    """Run a plan closed-loop in the service's own DART world."""

    target: Target
    seed: Annotated[Integer, Field(ge=0, le=2**31 - 1)] = Field(0, description="Seeds the world's reset.")
    max_steps: Annotated[Integer, Field(ge=1, le=100_000)] | None = Field(
        None, description="Stop after this many control steps (at most the service's limit)."
    )


class RolloutPublic(_Public):
    model_id: str
    success: bool
    final_error: float | None
    steps: int
    mode_sequence: list[Any]
    replans: int
    trajectory: Any = Field(description="The executed trajectory as the library reports it.")


# ----------------------------------------------------------------------------- health
class Health(_Public):
    status: Literal["ok", "ready"]


class Ready(Health):
    models: int
    models_corrupt: int = Field(description="Models whose stored artifact failed its checksum (state 'corrupt').")
    jobs_running: int
    jobs_queued: int
    preloading: bool = Field(False, description="The most recent ready models are still being loaded ahead"
                             " of their first plan (after a start).")
