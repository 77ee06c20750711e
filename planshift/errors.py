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
    """The planner refuses a target; ``reason`` says why in one sentence.

    Attributes
    ----------
    reason : str
        The sentence.
    kind : str
        Which kind of refusal (DESIGN 12): ``"infeasible"`` — the learned model says the
        target cannot be reached (outside the kinematics' reach over the observed joint
        range, past where a pusher can follow, past where an object was seen blocked, or a
        malformed target); ``"unexplored"`` — learning did not see enough to decide (a
        variable, mode sequence or push direction never observed): learn with a larger budget.
    """

    KINDS = ("infeasible", "unexplored")

    def __init__(self, reason: str, kind: str = "infeasible") -> None:
        if kind not in self.KINDS:
            raise ValueError(f"kind must be one of {self.KINDS}")
        super().__init__(reason)
        self.reason = reason
        self.kind = kind
