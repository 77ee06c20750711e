"""The learning budget: steps per phase of the Section IV protocol.

Kept apart from the protocol so that what only needs the budget (``planshift learn --help``,
the service's request schema) does not import the learner and its scientific stack.
"""
from __future__ import annotations

from dataclasses import dataclass

from planshift.errors import InvalidInputError

MAX_STEPS = 100_000
# Mode discovery forms the robot's group Y1 only after its warm-up of moving steps
# (ModeDiscovery.warmup = 200, planshift/modes/discovery.py).  An episode's first step and
# the steps in which the arm stands still at a joint limit do not count, so 200 babbling
# steps never get there: 300 leave room for the paper scene's resets every 100 steps.
MIN_BABBLE_STEPS = 300

@dataclass(frozen=True)
class Budget:
    """Steps per phase (the paper: 3000 + 200 + 200; ``frontier_steps`` is ours, per push of step 6).

    ``LIMITS`` holds the accepted range of each field (also what ``planshift learn --help`` lists).
    """

    babble_steps: int = 3000
    explore2_steps: int = 200
    explore3_steps: int = 200
    frontier_steps: int = 150   # per object group and direction (ours, step 6)

    LIMITS = {"babble_steps": (MIN_BABBLE_STEPS, MAX_STEPS), "explore2_steps": (0, MAX_STEPS),
              "explore3_steps": (0, MAX_STEPS), "frontier_steps": (0, MAX_STEPS)}

    @classmethod
    def parse(cls, b: "Budget | dict | None") -> "Budget":
        if b is None:
            return cls()
        if isinstance(b, Budget):
            return b
        if not isinstance(b, dict):
            raise InvalidInputError("budget must be an object")
        unknown = set(b) - set(cls.__dataclass_fields__)
        if unknown:
            raise InvalidInputError(f"unknown budget field(s): {', '.join(sorted(unknown))} "
                                    f"(known: {', '.join(cls.__dataclass_fields__)})")
        out = cls(**b)
        for name in cls.__dataclass_fields__:
            v = getattr(out, name)
            lo, hi = cls.LIMITS[name]
            if not isinstance(v, int) or isinstance(v, bool) or not lo <= v <= hi:
                raise InvalidInputError(f"budget.{name} must be an integer in [{lo}, {hi}]")
        return out
