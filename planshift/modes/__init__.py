"""Modes from motion synchronousness (paper III-B): indicator sets, groups, chain, modes, databases.

:class:`ModeDiscovery` (``discovery.py``) is the one entry point, a thin orchestrator over
its parts, in the order a step passes through them:

* ``records.py`` — one record per step, shared by the parts (III.5's store);
* ``noise.py`` — the noise model and the motion test (III.1–III.2, V; DESIGN 3);
* ``groups.py`` — group formation and the chain (III.3–III.4, II);
* ``labels.py`` — moving groups → modes (III-B after III.2);
* ``databases.py`` — O(k), B_ij and M_i (III.5–III.6), incl. :class:`BoundaryData`;
* ``fileformat.py`` — the names of ModeDiscovery's arrays in the model file.
"""
from planshift.modes.discovery import BoundaryData, ModeDiscovery, robust_noise_scale

__all__ = ["BoundaryData", "ModeDiscovery", "robust_noise_scale"]
