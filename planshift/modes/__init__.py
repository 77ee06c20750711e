"""Modes from motion synchronousness (paper III-B): indicator sets, groups, chain, modes, databases.

:class:`ModeDiscovery` is the one entry point; the parts it orchestrates live beside it.
"""
from planshift.modes.discovery import BoundaryData, ModeDiscovery, robust_noise_scale

__all__ = ["BoundaryData", "ModeDiscovery", "robust_noise_scale"]
