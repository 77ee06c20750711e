"""Figures like the paper's Figs 10–14, as PNG bytes (matplotlib, Agg backend).

* :func:`boundaries_png` — Fig. 10: boundary data of modes 1 and 2 (the hand
  alone / the hand pushing the box) in the hand plane for two bins of q1, and
  the learned F = 0 contour of F(hand x, hand y, bin centre).
* :func:`nodes_png` — Fig. 11: the fitted curve nodes and curves z(s) for the
  same bins.
* :func:`trajectory_png` — Figs 12–14: an executed task: hand path coloured by
  the mode it moved in, the objects at the start and at the end, the target
  and the plan's via points.
* :func:`overview_png` — Fig. 10 (one bin) and the three tasks on one page,
  for the README.

Every function works for any model: a bin that was not learned is replaced by
the nearest learned one (and the panel says so), a model without a hand
boundary gets a panel that says what is missing rather than an exception.

The learner never sees the true geometry, but people reading a figure want
it: the true box/disc outlines and the hand-centre contact outline (the
object grown by the hand radius, where the learned F = 0 ought to lie) are
drawn from the scene as a yardstick.  With a permuted observation order the
scene's labels map the learned columns back to world axes.
"""
from __future__ import annotations

import io
import math
import textwrap
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # no display: figures are files and HTTP bodies

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib import patches, transforms  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402

from planshift.reach import bin_centre, bin_label  # noqa: E402
from planshift.scene import Box  # noqa: E402

__all__ = ["boundaries_png", "nodes_png", "trajectory_png", "overview_png", "hand_boundary", "pick_bins"]

#: q1 bins of the paper's Figs 10–11: 0.55 ≤ q1 < 0.65 and 0.65 ≤ q1 < 0.75.
PAPER_BIN_CENTRES = (0.6, 0.7)

_DPI = 110
# one colour per number of moving groups: hand alone, + one object, + two, ...
_MODE_COLOURS = ["tab:blue", "tab:orange", "tab:red", "tab:purple", "tab:brown"]
_OBJ_FILL = {"box": "#d9c7a3", "disc": "#a9c6de"}


# -- scene ground truth (for people only) ------------------------------------------------------
def _labels(model) -> list[str]:
    return model.scene.observation_labels()


def _object_of_column(model, col: int):
    """(index, SceneObject) of the object whose q is observed at ``col``, or None."""
    name = _labels(model)[col].split(".")[0]
    for k, obj in enumerate(model.scene.objects):
        if obj.name == name:
            return k, obj
    return None


def _hand_xy_order(model, cols) -> list[int]:
    """Positions in ``cols`` of (hand.x, hand.y), so plots are in world axes whatever the permutation."""
    labs = [_labels(model)[c] for c in cols]
    if len(cols) == 2 and set(labs) == {"hand.x", "hand.y"}:
        return [labs.index("hand.x"), labs.index("hand.y")]
    return list(range(len(cols)))


def _object_centre(obj, q: float) -> np.ndarray:
    return np.asarray(obj.rail.origin) + q * np.asarray(obj.rail.direction)


def _object_name(obj) -> str:
    return f"{obj.name} ({obj.shape.kind})"


def _draw_object(ax, obj, q: float, *, inflate: float = 0.0, **style):
    """The object at configuration ``q``; ``inflate`` > 0 draws its Minkowski sum with a disc.

    The hand centre touches the object exactly on the outline inflated by the hand radius,
    which is where a learned hand boundary should lie.
    """
    c = _object_centre(obj, q)
    if isinstance(obj.shape, Box):
        w, h = obj.shape.width, obj.shape.height
        if inflate > 0:
            p = patches.FancyBboxPatch((c[0] - w / 2, c[1] - h / 2), w, h,
                                       boxstyle=f"round,pad={inflate}", **style)
        else:
            p = patches.Rectangle((c[0] - w / 2, c[1] - h / 2), w, h, **style)
        ang = math.atan2(obj.rail.direction[1], obj.rail.direction[0])
        if abs(ang) > 1e-9:  # boxes are axis-aligned with their rail
            p.set_transform(transforms.Affine2D().rotate_around(c[0], c[1], ang) + ax.transData)
    else:
        p = patches.Circle(tuple(c), obj.shape.radius + inflate, **style)
    ax.add_patch(p)
    return p


def _draw_rails(ax, model) -> None:
    for obj in model.scene.objects:
        lo, hi = obj.rail.limits
        a, b = _object_centre(obj, lo), _object_centre(obj, hi)
        ax.plot([a[0], b[0]], [a[1], b[1]], color="0.75", lw=1.0, ls="-", zorder=0)


def _arm_posture(model, hand: np.ndarray, seed_theta=None):
    """True joint angles putting the hand at ``hand`` (for drawing the arm; None if out of reach)."""
    from planshift.oracle import inverse

    seeds = [seed_theta] if seed_theta is not None else []
    seeds += [np.asarray(p, float) for p in model.scene.arm.initial_postures]
    best = None
    for th0 in seeds:
        th, res = inverse(model.scene, hand, th0)
        if best is None or res < best[1]:
            best = (th, res)
    return best[0] if best is not None and best[1] < 1e-3 else None


def _draw_arm(ax, model, theta, *, alpha: float = 1.0, label=None) -> None:
    arm = model.scene.arm
    pts = [np.asarray(arm.base, float)]
    ang = 0.0
    for link, t in zip(arm.links, theta):
        ang += t
        pts.append(pts[-1] + link * np.array([math.cos(ang), math.sin(ang)]))
    pts = np.array(pts)
    ax.plot(pts[:, 0], pts[:, 1], "-", color="0.35", lw=2.5, alpha=alpha, solid_capstyle="round", zorder=2,
            label=label)
    ax.plot(pts[:-1, 0], pts[:-1, 1], "o", color="0.35", ms=4, alpha=alpha, zorder=2)


# -- model helpers ---------------------------------------------------------------------------------
def hand_boundary(model):
    """The learned boundary between the hand alone and the hand pushing an object, and its data.

    Returns ``(boundary, boundary_data)``; either may be None (nothing learned, or the data
    were not kept).  The hand is the group whose pusher is None (group 0 in discovery order).
    """
    cands = [b for (p, _), b in sorted(model.boundaries.items()) if model.pusher_of(p) is None and len(b.pusher_cols) >= 2]
    if not cands:
        cands = [b for _, b in sorted(model.boundaries.items()) if len(b.pusher_cols) >= 2]
    b = cands[0] if cands else None
    data = None
    if b is not None:
        try:
            data = model.discovery.B_.get((b.lower, b.upper))
        except Exception:  # a model whose discovery cannot rebuild B_: draw without data
            data = None
    return b, data


def _bins_with_data(b, data) -> dict[str, int]:
    """Number of mode-2 samples per bin of the pushed group."""
    if data is None or not len(data.x):
        return {lab: len(pts) for lab, pts in b.contacts.items()}
    nl = len(b.pusher_cols)
    up = data.x[data.d < 0, nl:]
    out: dict[str, int] = {}
    for u in up:
        lab = bin_label(u, b.bin_width)
        out[lab] = out.get(lab, 0) + 1
    return out


def pick_bins(model, b, data, bins=None, n: int = 2) -> list[tuple[str, str | None]]:
    """Bins to draw: ``[(label drawn, label requested or None)]``.

    ``bins`` holds labels ("6") or values (0.6) of the pushed group.  Default: the
    paper's q1 bins (0.6 and 0.7) on the paper scene, else the ``n`` bins with the
    most mode-2 data.  A requested bin without a fitted curve is replaced by the
    nearest bin that has one (or has data, when no curve was fitted at all); exact
    matches are kept first and two requests never map to the same bin while another
    is free.
    """
    counts = _bins_with_data(b, data)
    avail = sorted(b.curves) or sorted(counts)
    if not avail:
        return []
    w = b.bin_width
    if bins is None:
        if model.scene.name == "paper":
            bins = list(PAPER_BIN_CENTRES)
        else:
            bins = sorted(counts, key=lambda lab: -counts[lab])[:n] or avail[:n]
    want = [bin_label(np.atleast_1d(v), w) if not isinstance(v, str) else v for v in bins]
    got: dict[int, str] = {k: lab for k, lab in enumerate(want) if lab in avail}  # exact matches first
    used = set(got.values())
    for k, lab in enumerate(want):
        if k in got:
            continue
        c = bin_centre(lab, w)
        order = sorted(avail, key=lambda a: (float(np.linalg.norm(bin_centre(a, w) - c)), a))
        free = [a for a in order if a not in used] or order
        got[k] = free[0]
        used.add(free[0])
    out = [(got[k], None if got[k] == want[k] else want[k]) for k in range(len(want))]
    out.sort(key=lambda t: tuple(bin_centre(t[0], w)))  # panels left to right in the bins' order
    return out


def _png(fig, path=None) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=_DPI, bbox_inches="tight")
    plt.close(fig)
    data = buf.getvalue()
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_bytes(data)
    return data


def _message_panel(ax, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", wrap=True, fontsize=10, transform=ax.transAxes)
    ax.set_xticks([])
    ax.set_yticks([])


def _bin_title(model, b, lab: str, requested: str | None) -> str:
    w = b.bin_width
    c = float(bin_centre(lab, w)[0])
    name = _labels(model)[b.pushed_cols[0]]
    t = f"{c - w / 2:.2f} ≤ {name} < {c + w / 2:.2f}"
    if requested is not None:
        t += f"\n(nearest learned bin to {float(bin_centre(requested, w)[0]):.2f})"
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
    ax.set_title(_bin_title(model, b, lab, requested) + f"\n{n1} mode-1 and {len(m2)} mode-2 samples", fontsize=10)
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
    model : a learned :class:`planshift.model.Model`.
    bins : labels ("6") or values (0.6) of the pushed group's bins; default the paper's 0.6 and 0.7.
    path : also write the PNG there.
    """
    b, data = hand_boundary(model)
    chosen = pick_bins(model, b, data, bins) if b is not None else []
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
        fig.suptitle("Learned boundary between mode 1 (hand moves) and mode 2 (hand pushes "
                     f"{_pushed_name(model, b)}) — paper Fig. 10", fontsize=11)
    return _png(fig, path)


def _pushed_name(model, b) -> str:
    found = _object_of_column(model, b.pushed_cols[0])
    return _object_name(found[1]) if found else f"group {b.pushed}"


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
        # number the nodes where they are far enough apart to read; the end nodes always
        gaps = np.linalg.norm(np.diff(nodes, axis=0), axis=1) if len(nodes) > 1 else np.array([1.0])
        spaced = float(np.min(gaps)) > 0.025 * float(np.ptp(np.asarray(xlim)))
        for i, q in enumerate(nodes):
            if spaced or i in (0, len(nodes) - 1):
                ax.annotate(str(i), q[order[:2]], textcoords="offset points", xytext=(5, 4), fontsize=7, zorder=7)
        stats.append(f"c{c}: E_int {part.E_int:.3g}, max|F|/range {part.rel_F_max:.3f}")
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
        Ls = sorted({int(getattr(p, "n_segments", 0)) for lab, _ in chosen for p in b.curves.get(lab, [])})
        fig.suptitle("Node curves z(s) fitted on the boundary"
                     + (f" (L = {', '.join(map(str, Ls))} segments)" if Ls else "") + " — paper Fig. 11", fontsize=11)
    return _png(fig, path)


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
        # objects: filled at the start, outlined where they ended
        end_labelled = False
        for k, obj in enumerate(scene.objects):
            col = obj_cols.get(k)
            if col is None:
                continue
            _draw_object(ax, obj, float(y0[col]), facecolor=_OBJ_FILL.get(obj.shape.kind, "0.85"),
                         edgecolor="0.35", lw=1.0, zorder=1,
                         label="objects at start" if legend and k == 0 else None)
            if abs(y1[col] - y0[col]) > 1e-3:
                _draw_object(ax, obj, float(y1[col]), fill=False, edgecolor="0.15", lw=1.4, zorder=3,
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
            segs, cols, seen = [], [], {}
            for a, b_ in zip(traj[:-1], traj[1:]):
                mode = model.classify(a, b_)
                if mode is None:
                    continue
                n = len(model.mode_groups(mode))
                segs.append([[a[hx], a[hy]], [b_[hx], b_[hy]]])
                cols.append(_MODE_COLOURS[(n - 1) % len(_MODE_COLOURS)])
                seen.setdefault(n, _mode_label(model, mode))
            if segs:
                ax.add_collection(LineCollection(segs, colors=cols, linewidths=2.2, zorder=4))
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
        _draw_object(ax, obj, v, fill=False, edgecolor="k", lw=1.2, ls="--", zorder=3)
        ax.plot(c[0], c[1], "x", color="k", ms=12, mew=2.5, zorder=7,
                label="target" if legend else None)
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

    ``result`` is what :func:`planshift.control.rollout` returns (with its ``trajectory``).  A
    refused task is drawn from a dict with ``refused: True``, ``reason``, ``target`` and a
    one-observation ``trajectory`` (the start), as :func:`planshift.demo.run_demo` builds it.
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
    chosen = pick_bins(model, b, data, None, n=1)[:1] if b is not None else []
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
