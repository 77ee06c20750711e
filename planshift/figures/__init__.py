"""Figures like the paper's Figs 10–14, as PNG bytes (matplotlib, Agg backend), and an HTML replay."""
from planshift.figures.boundaries import boundaries_png, nodes_png
from planshift.figures.common import hand_boundary, pick_bins
from planshift.figures.trajectory import overview_png, trajectory_png

__all__ = ["boundaries_png", "nodes_png", "trajectory_png", "overview_png", "hand_boundary", "pick_bins"]
