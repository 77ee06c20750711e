"""Figs 10 and 11 of the paper: boundary data with the learned F = 0, and the fitted node curves.

* :func:`boundaries_png` — Fig. 10: boundary data of modes 1 and 2 (the hand
  alone / the hand pushing the box) in the hand plane for two bins of q1, and
  the learned F = 0 contour of F(hand x, hand y, bin centre) (III-C).
* :func:`nodes_png` — Fig. 11: the fitted curve nodes and curves z(s) for the
  same bins (III-E).

A bin that was not learned is replaced by the nearest learned one (and the
panel says so); a model without a hand boundary gets a panel that says what
is missing rather than an exception.
"""
from __future__ import annotations


import matplotlib

matplotlib.use("Agg")  # no display: figures are files and HTTP bodies

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from planshift.learning.reach import bin_centre, bin_label  # noqa: E402
from planshift.world.scene import Box  # noqa: E402
from planshift.figures.common import (  # noqa: E402
    _OBJ_FILL,
    _draw_object,
    _hand_xy_order,
    _labels,
    _message_panel,
    _object_centre,
    _object_of_column,
    _png,
    hand_boundary,
    pick_bins,
)


def _bin_title(model, b, lab: str, requested: str | None, need: str = "curves") -> str:
    w = b.bin_width
    c = float(bin_centre(lab, w)[0])
    name = _labels(model)[b.pushed_cols[0]]
    t = f"{c - w / 2:.2f} ≤ {name} < {c + w / 2:.2f}"
    if requested is not None:
        why = "no curve was fitted there" if lab in b.curves and need == "curves" else "no data there"
        t += f"\nthe learned bin nearest to {name} = {float(bin_centre(requested, w)[0]):.2f}: {why}"
    return t


def _bin_samples(b, data, lab: str):
    """(mode-1 points, mode-2 points) of one bin, in the pusher's columns."""
    nl = len(b.pusher_cols)
    if data is None or not len(data.x):
        pts = b.contacts.get(lab, np.empty((0, nl)))
        return np.empty((0, nl)), pts
    labs = np.array([bin_label(u, b.bin_width) for u in data.x[:, nl:]])
    m = labs == lab
    return data.x[m & (data.d > 0), :nl], data.x[m & (data.d < 0), :nl]


def _window(b, lab: str, m2: np.ndarray, model) -> tuple[tuple[float, float], tuple[float, float]]:
    """Plot window around the bin's contacts, curves and the true object (world axes)."""
    pts = [m2] if len(m2) else []
    for part in b.curves.get(lab, []):
        pts.append(np.asarray(part.nodes))
    found = _object_of_column(model, b.pushed_cols[0])
    if found is not None:
        obj = found[1]
        c = _object_centre(obj, float(bin_centre(lab, b.bin_width)[0]))
        ext = obj.half_extent_along_rail + model.scene.arm.hand_radius
        hh = (obj.shape.height / 2 if isinstance(obj.shape, Box) else obj.shape.radius) + model.scene.arm.hand_radius
        pts.append(np.array([[c[0] - ext, c[1] - hh], [c[0] + ext, c[1] + hh]]))
    if not pts:
        return (-1, 1), (-1, 1)
    P = np.vstack([p for p in pts if p.ndim == 2 and p.shape[1] >= 2])
    order = _hand_xy_order(model, b.pusher_cols)
    P = P[:, order[:2]]
    lo, hi = P.min(axis=0), P.max(axis=0)
    pad = max(0.15, 0.25 * float(np.max(hi - lo)))
    return (lo[0] - pad, hi[0] + pad), (lo[1] - pad, hi[1] + pad)


def _F_grid(b, lab: str, xlim, ylim, order, n: int = 140):
    """F over a grid of the hand plane at the bin's centre, in world axes."""
    gx, gy = np.meshgrid(np.linspace(*xlim, n), np.linspace(*ylim, n))
    flat = np.zeros((gx.size, len(b.pusher_cols)))
    flat[:, order[0]] = gx.ravel()
    flat[:, order[1]] = gy.ravel()
    centre = bin_centre(lab, b.bin_width)
    X = np.hstack([flat, np.tile(centre, (len(flat), 1))])
    F = np.asarray(b.svm.decision_function(X), float).reshape(gx.shape)
    return gx, gy, F


def _truth_overlay(ax, model, b, lab: str, *, legend: bool) -> None:
    found = _object_of_column(model, b.pushed_cols[0])
    if found is None:
        return
    obj = found[1]
    q = float(bin_centre(lab, b.bin_width)[0])
    _draw_object(ax, obj, q, facecolor=_OBJ_FILL.get(obj.shape.kind, "0.85"), edgecolor="0.5", lw=0.8,
                 alpha=0.45, zorder=0, label=f"true {obj.shape.kind} at bin centre" if legend else None)
    _draw_object(ax, obj, q, inflate=model.scene.arm.hand_radius, fill=False, edgecolor="tab:green", lw=1.0,
                 ls=":", zorder=1, label="true contact (hand centre)" if legend else None)


# -- Fig. 10 ------------------------------------------------------------------------------------------
def _boundary_panel(ax, model, b, data, lab: str, requested, *, legend: bool, max_mode1: int = 1500) -> None:
    order = _hand_xy_order(model, b.pusher_cols)
    m1, m2 = _bin_samples(b, data, lab)
    xlim, ylim = _window(b, lab, m2, model)
    _truth_overlay(ax, model, b, lab, legend=legend)
    n1 = len(m1)
    if len(m1) > max_mode1:  # keep the circles readable; which ones is deterministic
        m1 = m1[np.linspace(0, len(m1) - 1, max_mode1).astype(int)]
    ax.scatter(m1[:, order[0]], m1[:, order[1]], s=14, facecolors="none", edgecolors="tab:blue", lw=0.6,
               alpha=0.6, label="mode 1: hand moves" if legend else None, zorder=2)
    ax.scatter(m2[:, order[0]], m2[:, order[1]], s=22, marker="x", color="tab:red", lw=1.0,
               label="mode 2: hand pushes" if legend else None, zorder=3)
    gx, gy, F = _F_grid(b, lab, xlim, ylim, order)
    if F.min() < 0 < F.max():
        ax.contour(gx, gy, F, levels=[0.0], colors="k", linewidths=1.6, zorder=4)
        if legend:
            ax.plot([], [], "k-", lw=1.6, label="learned F = 0")
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.set_aspect("equal")
    ax.set_title(_bin_title(model, b, lab, requested, "data") + f"\n{n1} mode-1 and {len(m2)} mode-2 samples",
                 fontsize=10)
    _hand_axes(ax, model, b)


def _hand_axes(ax, model, b) -> None:
    labs = [_labels(model)[c] for c in b.pusher_cols]
    order = _hand_xy_order(model, b.pusher_cols)
    ax.set_xlabel(f"y[{b.pusher_cols[order[0]]}] ({labs[order[0]]})")
    ax.set_ylabel(f"y[{b.pusher_cols[order[1]]}] ({labs[order[1]]})")
    ax.grid(alpha=0.25)


def boundaries_png(model, bins=None, path=None) -> bytes:
    """Fig. 10: boundary data and the learned F = 0 in the hand plane for two bins of the pushed group.

    Parameters
    ----------
    model : a learned :class:`planshift.learning.model.Model`.
    bins : labels ("6") or values (0.6) of the pushed group's bins; default the paper's 0.6 and 0.7.
    path : also write the PNG there.
    """
    b, data = hand_boundary(model)
    chosen = pick_bins(model, b, data, bins, need="data") if b is not None else []  # F is defined in every bin
    ncol = max(1, len(chosen))
    fig, axes = plt.subplots(1, ncol, figsize=(5.2 * ncol, 5.0), squeeze=False)
    if not chosen:
        _message_panel(axes[0, 0], "no boundary between the hand and an object was learned\n"
                                   "(the hand never pushed anything during learning)")
    for k, (lab, req) in enumerate(chosen):
        _boundary_panel(axes[0, k], model, b, data, lab, req, legend=k == 0)
    if chosen:
        fig.legend(*axes[0, 0].get_legend_handles_labels(), loc="lower center", ncol=5, fontsize=8.5,
                   frameon=False, bbox_to_anchor=(0.5, -0.06))
        fig.suptitle("Learned boundary between mode 1, the hand moving alone, and mode 2, the hand pushing "
                     f"{_pushed_name(model, b)} — paper Fig. 10", fontsize=11)
    return _png(fig, path)


def _pushed_name(model, b) -> str:
    found = _object_of_column(model, b.pushed_cols[0])
    return f"{found[1].name}, a {found[1].shape.kind}" if found else f"group {b.pushed}"


# -- Fig. 11 ------------------------------------------------------------------------------------------
def _nodes_panel(ax, model, b, data, lab: str, requested, *, legend: bool) -> None:
    order = _hand_xy_order(model, b.pusher_cols)
    _, m2 = _bin_samples(b, data, lab)
    xlim, ylim = _window(b, lab, m2, model)
    _truth_overlay(ax, model, b, lab, legend=legend)
    ax.scatter(m2[:, order[0]], m2[:, order[1]], s=14, marker="x", color="tab:red", lw=0.7, alpha=0.35,
               label="mode-2 data" if legend else None, zorder=2)
    gx, gy, F = _F_grid(b, lab, xlim, ylim, order)
    if F.min() < 0 < F.max():
        ax.contour(gx, gy, F, levels=[0.0], colors="0.55", linewidths=1.0, linestyles="--", zorder=3)
        if legend:
            ax.plot([], [], "--", color="0.55", lw=1.0, label="learned F = 0")
    parts = b.curves.get(lab, [])
    stats = []
    for c, part in enumerate(parts):
        nodes = np.asarray(part.nodes)
        colour = ["tab:purple", "tab:cyan", "tab:olive", "tab:pink"][c % 4]
        L = int(getattr(part, "n_segments", 0))
        if L > 0:
            zs = np.asarray(part.z(np.linspace(0.0, L, 40 * L)))
            ax.plot(zs[:, order[0]], zs[:, order[1]], "-", color=colour, lw=2.0, zorder=4,
                    label=f"curve z(s), component {c}" if legend or c > 0 else None)
        ax.plot(nodes[:, order[0]], nodes[:, order[1]], "o", color=colour, mec="k", mew=0.6, ms=6, zorder=5,
                label="nodes" if legend and c == 0 else None)
        ends = nodes[[0, -1]]
        ax.plot(ends[:, order[0]], ends[:, order[1]], "s", mfc="none", mec="k", mew=1.2, ms=10, zorder=6,
                label="end nodes (on nearest data)" if legend and c == 0 else None)
        # number the nodes where they are far enough apart to read; a curve too short for that
        # gets one label that says how short it is (numbers on top of each other say nothing)
        gaps = np.linalg.norm(np.diff(nodes, axis=0), axis=1) if len(nodes) > 1 else np.array([1.0])
        span = 0.025 * float(np.ptp(np.asarray(xlim)))
        length = float(np.sum(gaps)) if len(nodes) > 1 else 0.0
        if float(np.min(gaps)) > span:
            # each number outside the curve, away from the middle of the bin's data, so that
            # numbers of neighbouring nodes do not run into each other or into the curve
            mid = np.mean(m2, axis=0) if len(m2) else np.mean(nodes, axis=0)
            for i, q in enumerate(nodes):
                out = (q - mid)[order[:2]]
                out = out / (np.linalg.norm(out) + 1e-12)
                ax.annotate(str(i), q[order[:2]], textcoords="offset points", xytext=tuple(9 * out), fontsize=7,
                            ha="center", va="center", zorder=7)
        short = "" if float(np.min(gaps)) > span else " (too close together to number)"
        stats.append(f"c{c}: {len(nodes)} nodes, length {length:.3f}{short}, E_int {part.E_int:.3g}, "
                     f"max|F|/range {part.rel_F_max:.3f}")
    if not parts:
        why = b.curve_errors.get(lab, "no curve fitted for this bin")
        ax.text(0.03, 0.97, why[:90], transform=ax.transAxes, va="top", fontsize=8, color="tab:red")
    else:
        ax.text(0.03, 0.03, "\n".join(stats), transform=ax.transAxes, va="bottom", fontsize=7.5,
                bbox=dict(facecolor="white", alpha=0.8, edgecolor="0.8"))
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.set_aspect("equal")
    ax.set_title(_bin_title(model, b, lab, requested), fontsize=10)
    _hand_axes(ax, model, b)


def nodes_png(model, bins=None, path=None) -> bytes:
    """Fig. 11: the fitted nodes and curves z(s) on the boundary for the bins of :func:`boundaries_png`."""
    b, data = hand_boundary(model)
    chosen = pick_bins(model, b, data, bins) if b is not None else []
    ncol = max(1, len(chosen))
    fig, axes = plt.subplots(1, ncol, figsize=(5.2 * ncol, 5.0), squeeze=False)
    if not chosen:
        _message_panel(axes[0, 0], "no boundary between the hand and an object was learned,\nso no curve was fitted")
    for k, (lab, req) in enumerate(chosen):
        _nodes_panel(axes[0, k], model, b, data, lab, req, legend=k == 0)
    if chosen:
        handles, labels = [], []
        for ax in axes[0]:
            for h, lab in zip(*ax.get_legend_handles_labels()):
                if lab not in labels:
                    handles.append(h)
                    labels.append(lab)
        fig.legend(handles, labels, loc="lower center", ncol=4, fontsize=8.5, frameon=False,
                   bbox_to_anchor=(0.5, -0.08))
        # the paper's L is the number of nodes (III-E: "L denote the number of nodes"; Fig. 11: L = 9)
        Ls = sorted({len(np.asarray(p.nodes)) for lab, _ in chosen for p in b.curves.get(lab, [])})
        fig.suptitle("Node curves z(s) fitted on the boundary — paper Fig. 11"
                     + (f", L = {', '.join(map(str, Ls))} nodes per curve" if Ls else ""), fontsize=11)
    return _png(fig, path)
