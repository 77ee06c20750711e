"""The via point's projection onto the learned boundary F = 0 along the push normal (ours).

Alg. II (b) moves an observed contact to the pushed group's present position (III.11); the
point there is refined by min t² s.t. F([p₀ + t·n; y_pushed]) = 0 (III.12's F), which is
one-dimensional and solved as such (:func:`_project`).
"""
from __future__ import annotations

import math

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
    a kernel width of centimetres).  Each scan evaluates only the grid points the nearest sign
    change needs (:func:`_coarse_scan`, :func:`_fine_scan`; the full grids' answer bit for bit):
    ~0.2 ms instead of an IPOPT solve, and no solver to build on a model's first plan.

    Raises
    ------
    SolverError : F has no zero within PROJECT_REACH of p0 along n (status ``"no_root"``).
    """
    p0, n = np.asarray(p0, float), np.asarray(n, float)
    rest = np.asarray(y_pushed, float).reshape(-1)

    F = b.F_line(p0, n, rest)  # t ↦ F([p0 + t·n; rest]), F_rows' numbers

    ts = _SCAN_GRID_LIST
    f = _coarse_scan(F, _SCAN_GRID)
    k = _nearest_bracket(ts, f)
    # the fine grid's ends are the coarse bracket's ends (linspace keeps both bits): their F is known
    fine = linspace(ts[k], ts[k + 1], _SCAN_POINTS)
    f = _fine_scan(F, fine, f[k], f[k + 1])
    ts = fine.tolist()
    k = _nearest_bracket(ts, f)
    f0, f1 = f[k], f[k + 1]
    t = ts[k] if f0 == f1 else ts[k] + (ts[k + 1] - ts[k]) * f0 / (f0 - f1)
    return p0 + t * n


#: the coarse grid as Python floats, for the scans' bookkeeping
_SCAN_GRID_LIST = _SCAN_GRID.tolist()


# The scans' bookkeeping is in Python floats on lists of <= 41 values: a sign test and an argmin
# over them cost ~2 µs so, where the same in numpy was ~6 calls of ~4 µs each on this machine
# (bench/README.md, issue13p).  The tests are numpy's to the bit: sign(a)·sign(b) <= 0 is
# "a <= 0 <= b or b <= 0 <= a" (a zero brackets, a NaN — a point not evaluated — does not), and the
# first bracket of least distance to 0 is what argmin picks.

def _has_bracket(f: list) -> bool:
    """Does ``f`` change sign between neighbours (np.sign(f[:-1]) * np.sign(f[1:]) <= 0 anywhere)?"""
    for a, b in zip(f, f[1:]):
        if a <= 0.0 <= b or b <= 0.0 <= a:
            return True
    return False


def _nearest_bracket(ts: list, f: list) -> int:
    """The bracket [t_k, t_k+1] of ``f`` on the grid ``ts`` nearest t = 0 (its distance to 0, 0 when it
    straddles it; the first of equal ones).

    Raises
    ------
    SolverError : no sign change (status ``"no_root"``).
    """
    best, k_best = math.inf, -1
    for k in range(len(f) - 1):
        a, b = f[k], f[k + 1]
        if a <= 0.0 <= b or b <= 0.0 <= a:
            d = max(0.0, max(ts[k], -ts[k + 1]))
            if d < best:
                best, k_best = d, k
    if k_best < 0:
        raise SolverError(f"via-point projection: F has no zero within {PROJECT_REACH:g} of the contact "
                          "along the push normal", solver="bracket", status="no_root")
    return k_best


def _fill(F, ts: np.ndarray, f: list, idx: list) -> None:
    """f[i] = F(ts[i]) for i in ``idx`` in one call (each row's F does not depend on the rows beside it)."""
    if idx:
        for i, v in zip(idx, F(ts[idx[0]:idx[-1] + 1] if idx[-1] - idx[0] + 1 == len(idx) else ts[idx]).tolist()):
            f[i] = v


def _coarse_scan(F, ts: np.ndarray) -> list:
    """F on the 5 mm grid ``ts`` (symmetric about t = 0), as far out from the middle as the nearest
    bracket needs; the points left out are NaN.

    A span of grid points symmetric about the middle holds every bracket nearer 0 than any bracket
    outside it (one inside ends at most a grid step nearer than one outside begins), so when the span
    holds a sign change, the nearest of the whole grid is there: the whole scan's answer, bit for bit.
    The middle ±4 points first (the contact a via point starts from is often close to F = 0); else the
    span out to where the line through the middle's ends meets 0, plus two points (F is smooth on the
    scale of the kernel width, so the extrapolation is rarely short); else the rest.  On the paper
    models the nearest bracket is 1–12 points out (bench/README.md, issue13p): the span is ~10 rows
    where the rest of the grid was 32, and an exp of a kernel term is what a row costs.
    """
    n = len(ts)
    c, r = n // 2, n // 10
    f = [math.nan] * n
    _fill(F, ts, f, list(range(c - r, c + r + 1)))
    if _has_bracket(f):
        return f
    lo, hi = f[c - r], f[c + r]
    if lo != hi:  # the root of the line through the middle's ends, in grid steps from the middle
        t_lo, t_hi = float(ts[c - r]), float(ts[c + r])
        steps = abs(t_lo - lo * (t_hi - t_lo) / (hi - lo)) / (float(ts[1]) - float(ts[0]))
        if math.isfinite(steps) and r < steps + 2 < c:
            reach = int(steps) + 2
            _fill(F, ts, f, list(range(c - reach, c - r)) + list(range(c + r + 1, c + reach + 1)))
            if _has_bracket(f):
                return f
    _fill(F, ts, f, [i for i in range(n) if f[i] != f[i]])  # the points still NaN
    return f


def _fine_scan(F, ts: np.ndarray, f_first: float, f_last: float) -> list:
    """F on the fine grid ``ts`` inside a coarse bracket, whose ends' F are ``f_first`` and ``f_last``
    (the coarse scan's), from the end nearer t = 0 only as far as the nearest sign change needs; the
    points left out are NaN.

    On one side of 0 the bracket nearest 0 is the first sign change from the near end, so every point
    before it is needed and none after: the points up to two past where the secant of the ends puts
    the root (F is close to linear over 5 mm), then, only if they hold no sign change, the rest.  A
    bracket straddling 0 has no near end: the whole grid.
    """
    m = len(ts)
    f = [math.nan] * m
    f[0], f[-1] = a, b = float(f_first), float(f_last)
    x = (m - 1) * a / (a - b) if a != b else math.nan  # the secant's root, in fine grid steps
    if math.isfinite(x) and (ts[0] >= 0 or ts[-1] <= 0):
        j = int(x)  # it lies in [t_j, t_j+1]
        near = list(range(1, min(m - 1, j + 3))) if ts[0] >= 0 else list(range(max(1, j - 1), m - 1))
        _fill(F, ts, f, near)
        if _has_bracket(f):
            return f
    _fill(F, ts, f, [i for i in range(1, m - 1) if f[i] != f[i]])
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
