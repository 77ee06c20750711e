"""What every figure shares: the scene's ground truth drawn for people, bins, PNG output.

The learner never sees the true geometry, but people reading a figure want
it: the true box/disc outlines and the hand-centre contact outline (the
object grown by the hand radius, where the learned F = 0 ought to lie) are
drawn from the scene as a yardstick.  With a permuted observation order the
scene's labels map the learned columns back to world axes.
"""
from __future__ import annotations

import io
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # no display: figures are files and HTTP bodies

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib import patches, transforms  # noqa: E402

from planshift.learning.reach import bin_centre, bin_label  # noqa: E402
from planshift.world.scene import Box  # noqa: E402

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
    from planshift.world.oracle import inverse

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


def pick_bins(model, b, data, bins=None, n: int = 2, *, need: str = "curves") -> list[tuple[str, str | None]]:
    """Bins to draw: ``[(label drawn, label requested or None)]``, distinct, in the bins' order.

    ``bins`` holds labels ("6") or values (0.6) of the pushed group.  Default: the
    paper's q1 bins (0.6 and 0.7) on the paper scene, else the ``n`` bins with the
    most mode-2 data.  A requested bin without a fitted curve (``need="curves"``, Fig. 11) or
    without mode-2 data (``need="data"``, Fig. 10: F is defined in every bin) is replaced by the
    bin nearest to it that has one (or has data, when no curve was fitted at all) —
    the nearest, even when another request already shows it: two requests that
    share their nearest bin share its panel, whose title names the request it
    stands for.
    """
    counts = _bins_with_data(b, data)
    avail = (sorted(b.curves) if need == "curves" else []) or sorted(counts)
    if not avail:
        return []
    w = b.bin_width
    if bins is None:
        if model.scene.name == "paper":
            bins = list(PAPER_BIN_CENTRES)
        else:
            bins = sorted(counts, key=lambda lab: -counts[lab])[:n] or avail[:n]
    want = [bin_label(np.atleast_1d(v), w) if not isinstance(v, str) else v for v in bins]
    chosen: dict[str, str | None] = {}
    for lab in want:
        if lab in avail:
            got, req = lab, None
        else:
            c = bin_centre(lab, w)
            got = min(avail, key=lambda a: (float(np.linalg.norm(bin_centre(a, w) - c)), a))
            req = lab
        if got not in chosen or chosen[got] is None:
            chosen[got] = req if got not in chosen else (req or chosen[got])
    out = sorted(chosen.items(), key=lambda t: tuple(bin_centre(t[0], w)))  # panels left to right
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
