"""The planshift exception hierarchy.

Every failure a user can cause or meet is one of these, so that the CLI can
turn it into exit status 2 and one sentence, and the service into a
problem+json 4xx, without ever showing a traceback.  Solver and simulator
exceptions are wrapped, never leaked.
"""
from __future__ import annotations


class PlanshiftError(Exception):
    """Base of every error planshift raises on purpose."""


class InvalidInputError(PlanshiftError, ValueError):
    """Input that is malformed, out of range, or not finite (NaN, inf)."""


class SceneError(InvalidInputError):
    """A scene description that does not validate; names the field."""


class SolverError(PlanshiftError):
    """A numerical solver (OSQP, IPOPT) did not reach its tolerance.

    Attributes
    ----------
    solver : str
        Which backend failed ("osqp", "ipopt").
    status : str
        The solver's own status string.
    """

    def __init__(self, message: str, *, solver: str = "", status: str = "") -> None:
        super().__init__(message)
        self.solver = solver
        self.status = status


class NotFittedError(PlanshiftError):
    """A learned component was used before it was fitted."""


class ModelFormatError(PlanshiftError):
    """A saved model that is of the wrong version, truncated or tampered."""


class UnreachableTargetError(PlanshiftError):
    """The planner refuses a target; ``reason`` says why in one sentence."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason
