"""The via point's projection onto the learned boundary F = 0 along the push normal (ours).

Alg. II (b) moves an observed contact to the pushed group's present position (III.11); the
point there is refined by min t² s.t. F([p₀ + t·n; y_pushed]) = 0 (III.12's F), which is
one-dimensional and solved as such (:func:`_project`).
"""
from __future__ import annotations

import numpy as np

from planshift.errors import SolverError


def _projected(model, b, p0, y_pushed, n):
    """:func:`_project`, with its SolverError returned rather than raised (the caller decides later)."""
    try:
        return _project(model, b, p0, y_pushed, n)
    except SolverError as exc:
        return exc


#: how far along the push normal the via point may move from the contact it starts at
PROJECT_REACH = 0.1
#: points per scan: 41 over ±PROJECT_REACH is a 5 mm grid, the same again inside a bracket 0.125 mm
_SCAN_POINTS = 41
_SCAN_GRID = np.linspace(-PROJECT_REACH, PROJECT_REACH, _SCAN_POINTS)  # the first scan's (read-only)
_SCAN_GRID.setflags(write=False)


def _project(model, b, p0, y_pushed, n):
    """The point p0 + t·n on F([p; y_pushed]) = 0 nearest p0: min t² s.t. F = 0, |t| ≤ PROJECT_REACH.

    Along the push normal only: where to touch across the face comes from the observed
    contacts; F says how close to the face the contact begins.  The problem is 1-D, so its
    solution is the root of t ↦ F(p0 + t·n) nearest t = 0 — found by bracketing rather than
    by an NLP from t = 0, which may stop at a farther root: F is scanned on a 5 mm grid (one
    vectorised evaluation of the SVM), the sign change nearest 0 is scanned again on a
    0.125 mm grid, and the root is the secant of that bracket (off by ~h²·F''/F' < 1e-7 for
    a kernel width of centimetres).  Two SVM evaluations: ~0.3 ms instead of an IPOPT solve,
    and no solver to build on a model's first plan.

    Raises
    ------
    SolverError : F has no zero within PROJECT_REACH of p0 along n (status ``"no_root"``).
    """
    p0, n = np.asarray(p0, float), np.asarray(n, float)
    rest = np.asarray(y_pushed, float).reshape(-1)

    def F(t):
        X = np.empty((len(t), len(p0) + len(rest)))
        X[:, :len(p0)] = p0[None, :] + t[:, None] * n[None, :]
        X[:, len(p0):] = rest
        return b.F_rows(X)

    ts = _SCAN_GRID
    for scan in range(2):
        if scan == 0:
            # the middle of the grid first: a bracket there is nearer 0 than any outside it, so it
            # is the whole scan's answer, bit for bit (the same grid points), at a fifth of the kernel
            # evaluations — the contact a via point starts from is usually close to F = 0
            mid = slice(_SCAN_POINTS // 2 - _SCAN_POINTS // 10, _SCAN_POINTS // 2 + _SCAN_POINTS // 10 + 1)
            f_mid = F(ts[mid])
            if (np.sign(f_mid[:-1]) * np.sign(f_mid[1:]) <= 0).any():
                ts, f = ts[mid], f_mid
            else:  # the rest of the grid only: each row's F does not depend on the rows beside it
                f = np.empty(_SCAN_POINTS)
                f[mid] = f_mid
                outer = F(np.concatenate([ts[: mid.start], ts[mid.stop:]]))
                f[: mid.start], f[mid.stop:] = outer[: mid.start], outer[mid.start:]
        else:
            # halves only where a row costs enough: each call has a fixed cost (~15 numpy calls)
            f = _near_half_first(F, ts) if len(ts) * _n_terms(b) >= _HALVES_MIN_TERMS else F(ts)
        at = (np.sign(f[:-1]) * np.sign(f[1:]) <= 0).nonzero()[0]  # brackets [t_k, t_k+1] holding a root
        if not len(at):
            raise SolverError(f"via-point projection: F has no zero within {PROJECT_REACH:g} of the contact "
                              "along the push normal", solver="bracket", status="no_root")
        # the bracket nearest t = 0 (its distance to 0; 0 when it straddles it)
        k = int(at[np.maximum(0.0, np.maximum(ts[at], -ts[at + 1])).argmin()])
        if scan == 0:
            ts = linspace(ts[k], ts[k + 1], _SCAN_POINTS)
    f0, f1 = float(f[k]), float(f[k + 1])
    t = ts[k] if f0 == f1 else ts[k] + (ts[k + 1] - ts[k]) * f0 / (f0 - f1)
    return p0 + float(t) * n


#: kernel terms (rows × support vectors) of a fine scan from which its near half is evaluated first.
#: Measured (bench/README.md, branch issue13j): a call costs ~45 µs, a term ~0.02 µs; at the paper
#: model's 156 support vectors the second call cost more than the halves saved (a T3 plan's F 0.45 →
#: 0.6 ms), at 4× the budget's 485–709 the halves save (a 41-row scan there is ~0.5 ms)
_HALVES_MIN_TERMS = _SCAN_POINTS * 400


def _n_terms(b) -> int:
    """Support vectors in F's kernel expansion (0 when F is not a fitted BoundarySVM's)."""
    A = getattr(getattr(b, "svm", None), "_A", None)
    return 0 if A is None else len(A)


def _near_half_first(F, ts: np.ndarray) -> np.ndarray:
    """F on the fine grid ``ts`` (one side of t = 0), the half nearer 0 first: if it holds a sign
    change, the nearest one is there and the far half is left unevaluated (NaN, which brackets
    nothing), else the far half too — the whole scan's answer bit for bit, since each row's F does
    not depend on the rows beside it.  Half the kernel evaluations when the root is near the
    contact; one more call when it is not (a larger model pays per row: 3.5× the support vectors
    at 4× the budget)."""
    f = np.full(len(ts), np.nan)
    half = len(ts) // 2
    if ts[0] >= 0:
        near, far = slice(0, half + 1), slice(half + 1, len(ts))
    elif ts[-1] <= 0:
        near, far = slice(half, len(ts)), slice(0, half)
    else:  # straddles 0 (not on the first scan's grid): no near side
        return F(ts)
    f[near] = F(ts[near])
    if not (np.sign(f[:-1]) * np.sign(f[1:]) <= 0).any():
        f[far] = F(ts[far])
    return f


def linspace(start: float, stop: float, num: int) -> np.ndarray:
    """``np.linspace(start, stop, num)`` for float scalars and num >= 2, bit for bit — numpy's own
    arithmetic (the index times (stop − start)/(num − 1), plus start, the last set to stop) without its
    ~20 µs of dispatch and dtype handling (the scans and the candidate search call it on every plan)."""
    step = (stop - start) / (num - 1)
    if step == 0 or not np.isfinite(step):  # numpy's own special cases (a denormal or zero step)
        return np.linspace(start, stop, num)
    y = np.arange(num, dtype=float)
    y *= step
    y += start
    y[-1] = stop
    return y
