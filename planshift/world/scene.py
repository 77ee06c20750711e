"""Scenes: the arm, the objects on their rails, and what the agent observes.

A scene is plain JSON validated by the pydantic models below (paper II, IV).
Every field is documented where it is declared; ``planshift scene show`` prints
a validated scene.  The preset ``paper`` is the Section IV scene with its
geometry chosen so that the paper's three tasks have the properties they need
(see :data:`PAPER_SCENE` and ``tests/test_scene.py``, which proves them).

Coordinates: the table is the x-y plane seen from above; angles in radians;
an object's configuration ``q`` is its coordinate along its rail, its centre
being ``rail.origin + q * rail.direction``.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Annotated, Literal, Union

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from planshift.errors import SceneError

Finite = Annotated[float, Field(allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]
Vec2 = Annotated[list[Finite], Field(min_length=2, max_length=2)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)


class Arm(_Strict):
    """A planar serial arm whose tip carries a disc-shaped hand."""

    base: Vec2 = Field(description="World position [x, y] of the first joint.")
    links: list[Positive] = Field(min_length=2, max_length=12, description="Link lengths, base to hand; one revolute joint per link.")
    joint_limits: list[Vec2] = Field(description="[lower, upper] angle of each joint (relative to the previous link).")
    hand_radius: Positive = Field(description="Radius of the hand disc, centred at the tip of the last link.")
    initial_postures: list[list[Finite]] = Field(
        min_length=1, description="Joint angles to reset to; a reset picks one with the episode's generator."
    )

    @model_validator(mode="after")
    def _shapes(self) -> "Arm":
        n = len(self.links)
        if len(self.joint_limits) != n:
            raise ValueError(f"joint_limits has {len(self.joint_limits)} entries but the arm has {n} links")
        for i, (lo, hi) in enumerate(self.joint_limits):
            if not lo < hi:
                raise ValueError(f"joint_limits[{i}] must have lower < upper")
        for k, p in enumerate(self.initial_postures):
            if len(p) != n:
                raise ValueError(f"initial_postures[{k}] has {len(p)} angles but the arm has {n} joints")
            for i, (a, (lo, hi)) in enumerate(zip(p, self.joint_limits)):
                if not lo <= a <= hi:
                    raise ValueError(f"initial_postures[{k}][{i}] = {a} is outside joint_limits[{i}]")
        return self

    @property
    def n_joints(self) -> int:
        return len(self.links)


class Box(_Strict):
    """A rectangle, axis-aligned with its rail (width along the rail)."""

    kind: Literal["box"]
    width: Positive = Field(description="Extent along the rail direction.")
    height: Positive = Field(description="Extent across the rail.")


class Disc(_Strict):
    """A circle."""

    kind: Literal["disc"]
    radius: Positive


class Rail(_Strict):
    """A straight prismatic rail: the object slides along ``direction`` only."""

    origin: Vec2 = Field(description="World point where q = 0.")
    direction: Vec2 = Field(description="Rail direction; normalised on load.")
    limits: Vec2 = Field(description="[lower, upper] of q; the object stops there.")

    @field_validator("direction")
    @classmethod
    def _unit(cls, v: list[float]) -> list[float]:
        n = math.hypot(*v)
        if n < 1e-9:
            raise ValueError("rail direction must be non-zero")
        return [v[0] / n, v[1] / n]

    @field_validator("limits")
    @classmethod
    def _ordered(cls, v: list[float]) -> list[float]:
        if not v[0] < v[1]:
            raise ValueError("rail limits must have lower < upper")
        return v


class SceneObject(_Strict):
    """A rigid object that moves only when pushed (paper II)."""

    name: str = Field(min_length=1, max_length=40, pattern=r"^[A-Za-z][A-Za-z0-9_]*$")
    shape: Annotated[Union[Box, Disc], Field(discriminator="kind")]
    rail: Rail
    initial: Union[Finite, Vec2] = Field(description="Initial q: a number, or [lo, hi] drawn uniformly at each reset.")

    @model_validator(mode="after")
    def _initial_on_rail(self) -> "SceneObject":
        lo, hi = self.rail.limits
        vals = [self.initial] if isinstance(self.initial, float) else list(self.initial)
        if isinstance(self.initial, list) and not self.initial[0] <= self.initial[1]:
            raise ValueError("initial range must have lo <= hi")
        for v in vals:
            if not lo <= v <= hi:
                raise ValueError(f"initial q {v} is outside the rail limits {self.rail.limits}")
        return self

    @property
    def half_extent_along_rail(self) -> float:
        return self.shape.width / 2 if isinstance(self.shape, Box) else self.shape.radius


class ObservationSpec(_Strict):
    """How the agent sees the world: y = [hand x, hand y, q_1, ..., q_m], permuted, noisy."""

    permutation: list[Annotated[int, Field(ge=0)]] | None = Field(
        default=None, description="Observed y[i] is true y[permutation[i]]; None keeps the true order."
    )
    noise_sigma: Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)] = Field(
        default=0.0, description="Standard deviation of i.i.d. Gaussian noise added to every y."
    )


class Physics(_Strict):
    """DART stepping for one quasi-static control step (DESIGN point 1)."""

    substeps: Annotated[int, Field(ge=1, le=50)] = 8
    dt: Positive = Field(default=0.005, description="Physics time step [s]; a control step lasts substeps*dt.")


class Scene(_Strict):
    """A whole scene: arm, objects, observation model, episode and step limits."""

    name: str = Field(min_length=1, max_length=60)
    arm: Arm
    objects: list[SceneObject] = Field(max_length=16)
    observation: ObservationSpec = ObservationSpec()
    episode_length: Annotated[int, Field(ge=1, le=100_000)] = Field(100, description="Reset every N control steps.")
    max_joint_step: Positive = Field(0.05, description="Largest |Δθ| per joint per control step [rad].")
    physics: Physics = Physics()

    @model_validator(mode="after")
    def _observation_fits(self) -> "Scene":
        ell = self.n_observations
        p = self.observation.permutation
        if p is not None and sorted(p) != list(range(ell)):
            raise ValueError(f"observation.permutation must be a permutation of 0..{ell - 1}")
        names = [o.name for o in self.objects]
        if len(set(names)) != len(names):
            raise ValueError("object names must be unique")
        return self

    @property
    def n_observations(self) -> int:
        return 2 + len(self.objects)

    def true_labels(self) -> list[str]:
        """Labels of the unpermuted observation vector."""
        return ["hand.x", "hand.y"] + [f"{o.name}.q" for o in self.objects]

    def observation_labels(self) -> list[str]:
        """Ground truth of each observed index (for people and tests, never the learner)."""
        labels = self.true_labels()
        p = self.observation.permutation or list(range(len(labels)))
        return [labels[k] for k in p]

    def with_overrides(self, *, permute: int | None = None, noise: float | None = None) -> "Scene":
        """A copy with the observation order shuffled by seed ``permute`` and/or noise ``noise``."""
        obs = self.observation.model_dump()
        if permute is not None:
            obs["permutation"] = [int(i) for i in np.random.default_rng(permute).permutation(self.n_observations)]
        if noise is not None:
            obs["noise_sigma"] = noise
        data = self.model_dump()
        data["observation"] = obs
        return parse_scene(data)


# The paper's Section IV scene.  Geometry (lengths in the paper's units):
#   base (0, 0.5); links 0.8 and 0.65; elbow limited to [-2.9, -0.1], so the
#   hand centre reaches at most 1.448 from the base.  Box 0.4 x 0.3 and disc
#   r = 0.1 share the rail y = 0; hand radius 0.05.
#   * The disc at 1.6 is 1.676 from the base: the hand would need to reach
#     1.676 - 0.15 = 1.526 > 1.448 to touch it — it cannot.
#   * Disc at 1.9 via the box: box centre 1.6, left face 1.4; the hand pushes
#     that face from (1.35, y), |y| <= 0.15, at most 1.395 from the base.
#   * Task 1 [1.3, 0.6] is 1.304 from the base; Task 2 (box at 0.5) pushes the
#     right face from x = 0.75.
#   Postures are elbow-down, left of, right of and above the box's range.
PAPER_SCENE: dict = {
    "name": "paper",
    "arm": {
        "base": [0.0, 0.5],
        "links": [0.8, 0.65],
        "joint_limits": [[-1.2, 1.6], [-2.9, -0.1]],
        "hand_radius": 0.05,
        "initial_postures": [[-0.072, -2.421], [0.056, -0.922], [0.658, -2.048]],
    },
    "objects": [
        {"name": "object1", "shape": {"kind": "box", "width": 0.4, "height": 0.3},
         "rail": {"origin": [0.0, 0.0], "direction": [1.0, 0.0], "limits": [0.0, 1.8]}, "initial": [0.6, 0.9]},
        {"name": "object2", "shape": {"kind": "disc", "radius": 0.1},
         "rail": {"origin": [0.0, 0.0], "direction": [1.0, 0.0], "limits": [1.0, 2.6]}, "initial": 1.6},
    ],
    "observation": {"permutation": None, "noise_sigma": 0.0},
    "episode_length": 100,
    "max_joint_step": 0.05,
    "physics": {"substeps": 8, "dt": 0.005},
}

PRESETS: dict[str, dict] = {"paper": PAPER_SCENE}


def _first_error(exc: ValidationError) -> str:
    err = exc.errors()[0]
    where = ".".join(str(p) for p in err["loc"]) or "scene"
    return f"{where}: {err['msg']}"


def parse_scene(data: dict) -> Scene:
    """Validate a scene given as a dict.

    Raises
    ------
    SceneError
        Naming the first invalid field, e.g. ``arm.links.0: Input should be greater than 0``.
    """
    if not isinstance(data, dict):
        raise SceneError("a scene must be a JSON object")
    # JSON has no int/float distinction for whole numbers; accept 1 where 1.0 is meant
    # but keep strict mode for everything else (no "1" -> 1, no false -> 0).
    try:
        return Scene.model_validate(_ints_to_floats(data, Scene))
    except ValidationError as exc:
        raise SceneError(f"invalid scene: {_first_error(exc)}") from None


def _ints_to_floats(data, model=None):
    # Strict pydantic refuses 1 for a float field; JSON writers emit 1 for 1.0.
    # Convert ints (not bools) to floats except where an int field is expected.
    int_fields = {"substeps", "episode_length", "permutation"}

    def walk(v, key=None):
        if isinstance(v, dict):
            return {k: walk(x, k) for k, x in v.items()}
        if isinstance(v, list):
            return [walk(x, key) for x in v]
        if isinstance(v, int) and not isinstance(v, bool) and key not in int_fields:
            return float(v)
        return v

    return walk(data)


def load_scene(spec: "str | Path | dict | Scene") -> Scene:
    """A scene from a preset name, a JSON file path, a dict, or a Scene.

    Examples
    --------
    >>> load_scene("paper").arm.n_joints
    2
    """
    if isinstance(spec, Scene):
        return spec
    if isinstance(spec, dict):
        return parse_scene(spec)
    name = str(spec)
    if name in PRESETS:
        return parse_scene(PRESETS[name])
    path = Path(name)
    if not path.is_file():
        raise SceneError(f"no preset or file named {name!r} (presets: {', '.join(PRESETS)})")
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SceneError(f"{name} is not a readable JSON file: {exc}") from None
    return parse_scene(data)
