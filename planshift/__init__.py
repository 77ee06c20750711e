"""planshift: learn where to plan — planning-space shift learning.

Modes from motion synchronousness, SVM boundaries between them, boundary
curves, reachable regions, and a planner whose planning space shifts with the
mode.  See DESIGN.md and the paper for the algorithm; the README's
"Architecture" section maps the subpackages onto the paper's sections.

This module is the public API: the service, the client and users import from
here, nothing deeper.  Names load on first use (PEP 562), so ``import
planshift`` does not pull in DART, CasADi or matplotlib until they are needed.

>>> import planshift
>>> model = planshift.learn("paper", seed=0)                    # doctest: +SKIP
>>> world = planshift.World("paper"); obs = world.reset(seed=0)  # doctest: +SKIP
>>> p = planshift.plan(model, observation=obs.y, joints=obs.theta, target={3: 1.9})  # doctest: +SKIP
"""
from __future__ import annotations

import importlib

from planshift.errors import (
    InvalidInputError,
    ModelFormatError,
    NotFittedError,
    PlanshiftError,
    SceneError,
    SolverError,
    UnreachableTargetError,
)

__version__ = "0.1.0"

# public name -> the module that defines it
_LAZY = {
    "Scene": "planshift.world.scene",
    "PRESETS": "planshift.world.scene",
    "load_scene": "planshift.world.scene",
    "parse_scene": "planshift.world.scene",
    "random_scene": "planshift.world.family",
    "World": "planshift.world.simulator",
    "Observation": "planshift.world.simulator",
    "babble": "planshift.world.babble",
    "Log": "planshift.world.babble",
    "learn": "planshift.learning.protocol",
    "Budget": "planshift.learning.budget",
    "Model": "planshift.learning.model",
    "plan": "planshift.planning.planner",
    "Plan": "planshift.planning.planner",
    "Controller": "planshift.planning.controller",
    "rollout": "planshift.planning.controller",
    "boundaries_png": "planshift.figures",
    "nodes_png": "planshift.figures",
    "trajectory_png": "planshift.figures",
    "overview_png": "planshift.figures",
    "replay_html": "planshift.figures.replay",
}

__all__ = sorted([
    "InvalidInputError",
    "ModelFormatError",
    "NotFittedError",
    "PlanshiftError",
    "SceneError",
    "SolverError",
    "UnreachableTargetError",
    "__version__",
    *_LAZY,
])


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'planshift' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later lookups skip this hook
    return value


def __dir__() -> list[str]:
    return __all__
