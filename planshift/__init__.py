"""planshift: learn where to plan — planning-space shift learning.

Modes from motion synchronousness, SVM boundaries between them, boundary
curves, reachable regions, and a planner whose planning space shifts with the
mode.  See DESIGN.md and the paper for the algorithm.
"""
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

__all__ = [
    "InvalidInputError",
    "ModelFormatError",
    "NotFittedError",
    "PlanshiftError",
    "SceneError",
    "SolverError",
    "UnreachableTargetError",
    "__version__",
]
