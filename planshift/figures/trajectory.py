"""Figs 12–14 of the paper: an executed task, and the overview page for the README.

* :func:`trajectory_png` — the hand path coloured by the mode it moved in, the
  objects at the start and at the end, the target and the plan's via points;
* :func:`overview_png` — Fig. 10 (one bin) and the three tasks on one page.
"""
from __future__ import annotations

import math
import textwrap

import matplotlib

matplotlib.use("Agg")  # no display: figures are files and HTTP bodies

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib import patches  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402

from planshift.figures.boundaries import _boundary_panel  # noqa: E402
from planshift.world.scene import Box  # noqa: E402
from planshift.figures.common import (  # noqa: E402
    _MODE_COLOURS,
    _OBJ_FILL,
    _arm_posture,
    _draw_arm,
    _draw_object,
    _draw_rails,
    _hand_xy_order,
    _labels,
    _message_panel,
    _object_centre,
    _object_of_column,
    _png,
    hand_boundary,
    pick_bins,
)


# -- Figs 12–14 -------------------------------------------------------------------------------------
def _mode_label(model, mode: int) -> str:
    names = []
    for g in model.mode_groups(mode):
        found = _object_of_column(model, model.groups[g][0])
        names.append("hand" if found is None else found[1].name)
    return " + ".join(names) + (" moves" if len(names) == 1 else " move")


def _result_target(result) -> dict[int, float]:
    t = result.get("target") or (result.get("plan") or {}).get("target") or {}
    return {int(k): float(v) for k, v in t.items()}


def _draw_trajectory(ax, model, result, title: str, *, legend: bool = True, compact: bool = False) -> None:
    """One executed (or refused) task in world coordinates."""
    scene = model.scene
    labels = _labels(model)
    traj = np.asarray(result.get("trajectory") or [], float)
    hx, hy = labels.index("hand.x"), labels.index("hand.y")
    obj_cols = {}
    for col, lab in enumerate(labels):
        found = _object_of_column(model, col)
        if found is not None:
            obj_cols[found[0]] = col
    _draw_rails(ax, model)
    r = scene.arm.hand_radius
    if len(traj):
        y0, y1 = traj[0], traj[-1]
        # objects: filled at the start, outlined where they ended.  The start fills are drawn over
        # the end outlines (an end outline crossing another object's start hides nothing), and each
        # end outline is solid and thick, so that a target marker beside it never hides it
        end_labelled = False
        for k, obj in enumerate(scene.objects):
            col = obj_cols.get(k)
            if col is None:
                continue
            _draw_object(ax, obj, float(y0[col]), facecolor=_OBJ_FILL.get(obj.shape.kind, "0.85"),
                         edgecolor="0.35", lw=1.0, zorder=2.5, alpha=0.9,
                         label="objects at start" if legend and k == 0 else None)
            if abs(y1[col] - y0[col]) > 1e-3:
                _draw_object(ax, obj, float(y1[col]), fill=False, edgecolor="0.1", lw=1.8, zorder=2,
                             label="objects at end" if legend and not end_labelled else None)
                end_labelled = True
            if not compact:
                ax.annotate(obj.name, _object_centre(obj, float(y0[col])), ha="center", va="center",
                            fontsize=7.5, color="0.25", zorder=6)
        # the arm at the start and the end (true kinematics)
        th0 = _arm_posture(model, np.array([y0[hx], y0[hy]]))
        if th0 is not None:
            _draw_arm(ax, model, th0, alpha=0.35, label="arm at start" if legend else None)
            th1 = _arm_posture(model, np.array([y1[hx], y1[hy]]), seed_theta=th0)
            if th1 is not None and len(traj) > 1:
                _draw_arm(ax, model, th1, alpha=0.9, label="arm at end" if legend else None)
        # the hand path, coloured by the mode of each step (what the model says moved)
        if len(traj) > 1:
            segs, cols, seen, first = [], [], {}, {}
            for a, b_ in zip(traj[:-1], traj[1:]):
                mode = model.classify(a, b_)
                if mode is None:
                    continue
                n = len(model.mode_groups(mode))
                segs.append([[a[hx], a[hy]], [b_[hx], b_[hy]]])
                cols.append(_MODE_COLOURS[(n - 1) % len(_MODE_COLOURS)])
                seen.setdefault(n, _mode_label(model, mode))
                first.setdefault(n, (a[hx], a[hy]))
            if segs:
                ax.add_collection(LineCollection(segs, colors=cols, linewidths=2.2, zorder=4))
            # where each push really began (the hand's position when the next group first moved),
            # beside the plan's via points: the two agree when the controller made the planned contact
            for n, (x, y_) in sorted(first.items()):
                if n > 1:
                    ax.plot(x, y_, "D", mfc="white", mec=_MODE_COLOURS[(n - 1) % len(_MODE_COLOURS)], mew=1.6,
                            ms=7, zorder=8, label="push began here" if legend and n == min(k for k in first if k > 1)
                            else None)
            if legend:
                for n, lab in sorted(seen.items()):
                    ax.plot([], [], "-", color=_MODE_COLOURS[(n - 1) % len(_MODE_COLOURS)], lw=2.2,
                            label=f"hand path: {lab}")
        ax.add_patch(patches.Circle((y0[hx], y0[hy]), r, facecolor="tab:green", edgecolor="k", lw=0.6, zorder=5,
                                    label="hand at start" if legend else None))
        if len(traj) > 1:
            ax.add_patch(patches.Circle((y1[hx], y1[hy]), r, facecolor="none", edgecolor="k", lw=1.2, zorder=5,
                                        label="hand at end" if legend else None))
    # target
    tgt = _result_target(result)
    if tgt and {hx, hy} <= set(tgt):
        ax.plot(tgt[hx], tgt[hy], "x", color="k", ms=12, mew=2.5, zorder=7, label="target" if legend else None)
    for idx, v in tgt.items():
        found = _object_of_column(model, idx)
        if found is None:
            continue
        obj = found[1]
        c = _object_centre(obj, v)
        # an object's target: its outline there (dashed, thin) and a marker *above* it, not on
        # its centre, where it would hide the object's end position
        _draw_object(ax, obj, v, fill=False, edgecolor="k", lw=0.9, ls="--", zorder=3)
        top = (obj.shape.height / 2 if isinstance(obj.shape, Box) else obj.shape.radius) + 0.06
        ax.plot(c[0], c[1] + top, "v", color="k", ms=9, zorder=7, label="target" if legend else None)
    # via points of the (first) plan: on the hand plane, or on a rail for an object pusher
    vias = ((result.get("plan") or {}).get("via_points")) or []
    first, n_via = True, 0
    for v in vias:
        p = np.asarray(v["point"], float)
        pusher, pushed = v.get("boundary", [None, None])
        cols_ = model.groups[pusher] if pusher is not None and pusher < len(model.groups) else []
        if len(p) >= 2 and set(labels[c] for c in cols_) == {"hand.x", "hand.y"}:
            order = _hand_xy_order(model, cols_)
            wp = p[order[:2]]
        elif len(p) == 1 and cols_ and _object_of_column(model, cols_[0]) is not None:
            obj = _object_of_column(model, cols_[0])[1]
            wp = _object_centre(obj, float(p[0]))
            _draw_object(ax, obj, float(p[0]), fill=False, edgecolor="tab:purple", lw=1.0, ls=":", zorder=3)
        else:
            continue
        ax.plot(wp[0], wp[1], "+", color="tab:purple", ms=14, mew=2.5, zorder=8,
                label="via points on boundaries" if legend and first else None)
        n_via += 1
        if not compact or len(vias) > 1:  # number them when there are several (paper Fig. 14's two crosses)
            ax.annotate(f"via {n_via}", wp, textcoords="offset points", xytext=(6, 8), fontsize=8,
                        color="tab:purple", zorder=8)
        first = False
    base = scene.arm.base
    ax.plot(base[0], base[1], "s", color="0.2", ms=7, zorder=6)
    ax.set_aspect("equal")
    ax.autoscale_view()
    # a frame like the paper's Figs 12–14: the whole table the arm works on
    xs = [base[0] - 0.3, base[0] + sum(scene.arm.links) * 0.35]
    ys = [base[1] - 0.4, base[1] + 0.5]
    if len(traj):
        xs += list(traj[:, hx]) + [_object_centre(o, float(traj[0][obj_cols[k]]))[0] for k, o in enumerate(scene.objects) if k in obj_cols]
        xs += [_object_centre(o, float(traj[-1][obj_cols[k]]))[0] for k, o in enumerate(scene.objects) if k in obj_cols]
        ys += list(traj[:, hy])
    for idx, v in tgt.items():
        if idx == hx:
            xs.append(v)
        elif idx == hy:
            ys.append(v)
        elif _object_of_column(model, idx) is not None:
            xs.append(_object_centre(_object_of_column(model, idx)[1], v)[0])
    for obj in scene.objects:
        ys += [obj.rail.origin[1] - 0.25]
    ax.set_xlim(min(xs) - 0.2, max(xs) + 0.3)
    ax.set_ylim(min(ys) - 0.1, max(ys) + 0.15)
    ax.grid(alpha=0.25)
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_title(title, fontsize=10)
    reason = result.get("reason")
    if reason and not result.get("success"):
        text = ("refused: " if result.get("refused") else "failed: ") + str(reason)
        text = "\n".join(textwrap.wrap(text, 60 if compact else 90)[:3])  # stays inside the panel
        ax.text(0.02, 0.02, text, transform=ax.transAxes, fontsize=7.5, color="tab:red", va="bottom",
                bbox=dict(facecolor="white", alpha=0.85, edgecolor="tab:red"))


def _result_caption(result) -> str:
    if result.get("refused"):
        return "refused"
    ok = "success" if result.get("success") else "failure"
    return (f"{ok}: error {result.get('final_error', float('nan')):.4f}, {result.get('steps', 0)} steps, "
            f"{result.get('replans', 0)} re-plans")


def trajectory_png(model, result: dict, title: str = "", path=None) -> bytes:
    """Figs 12–14: an executed task — hand path, objects at start and end, target and via points.

    ``result`` is what :func:`planshift.planning.controller.rollout` returns (with its ``trajectory``).  A
    refused task is drawn from a dict with ``refused: True``, ``reason``, ``target`` and a
    one-observation ``trajectory`` (the start), as :func:`planshift.cli.demo.run_demo` builds it.
    """
    fig, ax = plt.subplots(figsize=(7.6, 5.6))
    full = f"{title}\n{_result_caption(result)}" if title else _result_caption(result)
    _draw_trajectory(ax, model, result, full)
    fig.legend(*ax.get_legend_handles_labels(), loc="center left", bbox_to_anchor=(0.9, 0.5), fontsize=8,
               frameon=False)
    return _png(fig, path)


def overview_png(model, results: list[tuple[str, dict]], path=None) -> bytes:
    """One page for the README: the learned boundary (one bin) and the tasks' trajectories."""
    n = 1 + len(results)
    ncol = 2
    nrow = math.ceil(n / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(6.2 * ncol, 4.6 * nrow), squeeze=False)
    flat = list(axes.ravel())
    b, data = hand_boundary(model)
    chosen = pick_bins(model, b, data, None, n=1, need="data")[:1] if b is not None else []
    if chosen:
        _boundary_panel(flat[0], model, b, data, chosen[0][0], chosen[0][1], legend=True)
        flat[0].legend(fontsize=7, loc="upper right", framealpha=0.85)
        flat[0].set_title("learned boundary, " + flat[0].get_title(), fontsize=10)
    else:
        _message_panel(flat[0], "no hand boundary learned")
    for ax, (title, res) in zip(flat[1:], results):
        _draw_trajectory(ax, model, res, f"{title}\n{_result_caption(res)}", legend=True, compact=True)
    if len(flat) > 1:
        handles, labels = [], []
        for ax in flat[1:]:
            for h, lab in zip(*ax.get_legend_handles_labels()):
                if lab not in labels:
                    handles.append(h)
                    labels.append(lab)
        fig.legend(handles, labels, loc="upper center", ncol=4, fontsize=8, frameon=False,
                   bbox_to_anchor=(0.5, 0.0))
    for ax in flat[n:]:
        ax.axis("off")
    fig.tight_layout()
    return _png(fig, path)
