"""Motion mappings between groups (paper III-A, III-D, III.11) and mode keeping (Algorithm I).

* :mod:`~planshift.mapping.kinematic` — θ → hand, learned, with its Jacobian and inverse step;
* :mod:`~planshift.mapping.push` — the contact Jacobian of a pushed group and its III.11 inverse;
* :mod:`~planshift.mapping.mappings` — all of them for a discovered chain, chained down to Δθ;
* :mod:`~planshift.mapping.fitting` — the least-squares solvers they share;
* :mod:`~planshift.mapping.adapters` — the two calls the chain motion makes of them;
* :mod:`~planshift.mapping.chain` — a tip-group displacement down the chain to Δθ (III.11);
* :mod:`~planshift.mapping.keeping` — Algorithm I with the corrected sign (DESIGN point 6).
"""
from planshift.mapping.kinematic import KinematicMap
from planshift.mapping.mappings import MotionMappings
from planshift.mapping.push import PushMap

__all__ = ["KinematicMap", "MotionMappings", "PushMap"]
