"""Mode-keeping motion generation (paper III-D, Algorithm I; DESIGN point 6).

In mode m the moving groups form a chain G_1 (hand) → G_2 → … → G_k (tip).
A desired displacement of the tip group Δy^(k) is turned into one of every
group below it with the motion transform III.11 and finally into Δθ.  Before
it is used, the predicted configuration after the step is checked against
every boundary of m:

* the boundary below (m⁻ → m, the tip and its pusher): F must stay < −ε,
  i.e. on mode m's side (mode m is the "j" side of F, paper III-C);
* the boundary above (m → m⁺, the tip and the next, resting group): F must
  stay > ε, so that the next object is not touched unintentionally.

A step that would cross is corrected *away* from the boundary — the paper's
update Δy ← Δy − η∂Φ/∂y with Φ = F² moves toward F = 0, which contradicts its
own text (DESIGN point 6) — by moving the displacement of the group that
makes or breaks the contact along ∇F (for the boundary above, the tip; for
the one below, the pusher).  Where the correction would cancel the progress
wanted (a boundary squarely in the way), the step slides along the boundary
instead: the component of the wish that is tangent to F's level set, in the
direction of the wish.  A boundary that the current plan wants to cross (the
next transition) is exempt near its via point.

F is compared in units of its range over the training data, so ε is a
fraction (``eps``) and one value works for every boundary.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class KeepingConfig:
    """Parameters of Algorithm I."""

    eps: float = 0.05        # margin ε as a fraction of F's range
    eta: float = 0.5         # step of the correction along ∇F, as a fraction of the step length
    max_corrections: int = 8  # n_o of Algorithm I


@dataclass(frozen=True)
class BoundaryCheck:
    """One boundary to respect in the current step.

    Attributes
    ----------
    F, gradF : callables on x (n,) -> float / (n,), x = [y_lower; y_upper].
    lower, upper : slices of x belonging to the pushing and the pushed group.
    keep_sign : +1 to keep F > ε (stay below: do not touch), −1 to keep F < −ε (keep contact).
    scale : F's range over its training data.
    correct : "lower" or "upper" — whose displacement is corrected.
    """

    F: object
    gradF: object
    lower_size: int
    keep_sign: int
    scale: float
    correct: str


def keep_mode(x_now: np.ndarray, dx_wish: np.ndarray, checks: list[tuple[BoundaryCheck, np.ndarray, np.ndarray]],
              cfg: KeepingConfig = KeepingConfig()) -> tuple[np.ndarray, bool]:
    """Correct one step so that every boundary keeps its side (Algorithm I, corrected sign).

    Parameters
    ----------
    x_now : not used directly; kept for symmetry with the paper's notation.
    dx_wish : the wished displacement of the *corrected* coordinates.
    checks : (check, x_boundary_now, selector) — ``x_boundary_now`` is the boundary's x at the
        current configuration, ``selector`` maps the corrected coordinates' displacement to the
        boundary's x displacement (a matrix, (n_x, n_dx)).

    Returns
    -------
    (dx, kept) : the corrected displacement and whether every check holds after it.
    """
    dx = np.array(dx_wish, float)
    step = float(np.linalg.norm(dx)) or 1e-9
    for _ in range(cfg.max_corrections + 1):
        worst = None
        for chk, xb, sel in checks:
            f = chk.keep_sign * float(chk.F(xb + sel @ dx)) / chk.scale
            if f < cfg.eps and (worst is None or f < worst[0]):
                worst = (f, chk, xb, sel)
        if worst is None:
            return dx, True
        _, chk, xb, sel = worst
        g = chk.keep_sign * (sel.T @ np.asarray(chk.gradF(xb + sel @ dx), float))
        gn = float(np.linalg.norm(g))
        if gn < 1e-12:
            break
        g = g / gn
        along = float(dx_wish @ g)
        if along < 0 and np.linalg.norm(dx_wish) > 0:
            # the boundary is in the way: slide along it (tangent component of the wish)
            tangent = np.asarray(dx_wish, float) - along * g
            tn = float(np.linalg.norm(tangent))
            if tn > 1e-12:
                dx = tangent / tn * step + cfg.eta * step * g
                continue
        dx = dx + cfg.eta * step * g  # away from the boundary, onto mode m's side
    ok = all(chk.keep_sign * float(chk.F(xb + sel @ dx)) / chk.scale >= cfg.eps for chk, xb, sel in checks)
    return dx, ok
