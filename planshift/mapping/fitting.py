"""Numerical helpers the motion mappings share: input checks, ridge by GCV, damped pseudo-inverse, robust IRLS.

The learned maps of paper III-D are linear least-squares problems; these are
the solvers behind them (:mod:`~planshift.mapping.kinematic`, :mod:`~planshift.mapping.push`).
"""
from __future__ import annotations

import numpy as np

FORMAT_VERSION = 1  # of every mapping's to_arrays()




def ridge_gcv(Phi: np.ndarray, Y: np.ndarray, lambdas=None) -> tuple[np.ndarray, float]:
    """Ridge regression Y ≈ Phi W with λ chosen by generalised cross-validation (one SVD)."""
    N, P = Phi.shape
    if P <= 64:
        U, s, Vt = np.linalg.svd(Phi, full_matrices=False)
        UtY = U.T @ Y
        lo = -14
    else:
        # many features: the eigen-decomposition of the P×P Gram matrix is several times
        # cheaper than the SVD of the tall N×P matrix; ridge weights below 1e-12·σ_max²
        # would not be resolved through the squared spectrum, so the grid starts there
        ev, V = np.linalg.eigh(Phi.T @ Phi)
        ev, V = ev[::-1], V[:, ::-1]
        s = np.sqrt(np.clip(ev, 0.0, None))
        keep = s > s[0] * 1e-9
        s, V = s[keep], V[:, keep]
        Vt = V.T
        UtY = (Vt @ (Phi.T @ Y)) / s[:, None]
        lo = -12
    resid0 = float(np.sum(Y**2) - np.sum(UtY**2))  # part of Y outside span(Phi)
    smax = s[0] if s.size else 1.0
    if lambdas is None:
        lambdas = (smax**2) * np.logspace(lo, -1, 2 * (-1 - lo) + 1)
    best = (np.inf, None)
    for lam in lambdas:
        f = s**2 / (s**2 + lam)
        r = resid0 + float(np.sum(((1.0 - f)[:, None] * UtY) ** 2))
        dof = float(np.sum(f))
        if N - dof <= 1e-9:
            continue
        g = N * r / (N - dof) ** 2
        if g < best[0]:
            best = (g, lam)
    lam = best[1] if best[1] is not None else float(lambdas[-1])
    W = Vt.T @ ((s / (s**2 + lam))[:, None] * UtY)
    return W, float(lam)


def solve_small(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """A⁻¹B for a small symmetric positive definite A (d, d), B (d, …): the planner's and the
    controller's local fits are 1×1 and 2×2 systems, for which ``np.linalg.solve``'s per-call
    set-up (~30 µs) is most of the cost; Cramer's rule is exact to rounding for these
    well-conditioned (ridge-regularised) systems.  Larger systems go to LAPACK."""
    d = A.shape[0]
    if d == 1:
        return B / A[0, 0]
    if d == 2:
        # Python floats: the same IEEE double arithmetic as numpy's scalars, without their overhead
        (a, b), (c, e) = A.tolist()
        det = a * e - b * c
        if det > 1e-12 * (a * e):  # else singular to working precision: LAPACK says so
            if B.shape == (2, 1):  # one right-hand side (a 1-D pushed group): floats throughout
                (u,), (v,) = B.tolist()
                return np.array([[(e * u - b * v) / det], [(a * v - c * u) / det]])
            out = np.empty(B.shape)
            out[0] = e * B[0] - b * B[1]
            out[1] = a * B[1] - c * B[0]
            out /= det
            return out
    return np.linalg.solve(A, B)


def damped_pinv_solve(J: np.ndarray, e: np.ndarray, damping: float) -> np.ndarray:
    """Minimum-norm (damped least-squares) solution of J x = e.

    λ² = (damping · σ_max(J))², so the damping is relative: it only matters near a
    singularity, where it bounds the step instead of letting J⁺ blow up.
    """
    JJ = J @ J.T
    if JJ.shape == (1, 1):  # one pushed coordinate (a rail): σ_max² is JJ itself
        return J[0] * (float(e[0]) / (JJ[0, 0] * (1.0 + damping**2) + 1e-300))
    lam2 = (damping**2) * max(float(np.linalg.eigvalsh(JJ)[-1]) if JJ.size else 0.0, 1e-300)
    return J.T @ np.linalg.solve(JJ + lam2 * np.eye(JJ.shape[0]), e)


_LOW63 = np.int64(0x7FFFFFFFFFFFFFFF)


def argsort_rows(e: np.ndarray) -> np.ndarray:
    """``np.argsort(e, axis=1)``, the same permutation, sorting integers where it can.

    A row whose values are all distinct has one sorting permutation, so any correct sort gives
    np.argsort's.  Such rows are sorted as int64 keys: the value's bits made order-preserving,
    the lowest ``bits`` of them replaced by the column (numpy sorts plain integers with SIMD,
    ~2x faster than its argsort of floats: it was the push map's bandwidth choice's largest
    part).  A row in which two keys' value parts are equal — a tie, or two values within
    2^bits ulps — and any array with a NaN are sorted by np.argsort itself, so ties keep its order.

    Parameters
    ----------
    e : (Q, N) numbers.

    Returns
    -------
    (Q, N) int64 indices, as ``np.argsort(e, axis=1)``.
    """
    e = np.asarray(e, float)
    Q, N = e.shape
    if N < 2 or Q == 0 or np.isnan(e).any():
        return np.argsort(e, axis=1)
    bits = int(N - 1).bit_length()
    k = (e + 0.0).view(np.int64)  # + 0.0: -0.0 becomes 0.0 (argsort holds them equal); a fresh array
    k ^= (k >> 63) & _LOW63       # negative values: their magnitude bits reversed, so ints order as floats
    k >>= bits
    k <<= bits
    k |= np.arange(N, dtype=np.int64)
    k.sort(axis=1)
    hi = k >> bits
    tied = (hi[:, 1:] == hi[:, :-1]).any(axis=1)
    k &= (1 << bits) - 1
    if tied.any():
        k[tied] = np.argsort(e[tied], axis=1)
    return k


def weighted_median(e: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Row-wise weighted median of e (Q, N) with weights w (Q, N)."""
    Q, N = e.shape
    order = argsort_rows(e)
    # flat indices of the sorted entries: one gather of w in sorted order (take_along_axis's),
    # and of e only the one entry per row that is the median (the whole sorted e was gathered)
    order += (np.arange(Q) * N)[:, None]
    cw = np.cumsum(np.ravel(w).take(order), axis=1)
    half = 0.5 * cw[:, -1:]
    idx = np.argmax(cw >= half, axis=1)
    return np.ravel(e).take(order[np.arange(Q), idx])


def robust_linear(du: np.ndarray, dv: np.ndarray, iters: int = 30) -> tuple[np.ndarray, float]:
    """Robust fit dv ≈ P du (IRLS: Huber from least squares, then Tukey's biweight).

    Returns P (d_j, d_i) and the robust residual scale (1.4826·MAD of residual norms).
    """
    d_i = du.shape[1]
    eps = 1e-12 * (float(np.mean(du**2)) + 1e-300)
    w = np.ones(len(du))
    P = None
    s = 0.0
    for it in range(iters):
        A = (du * w[:, None]).T @ du + eps * np.eye(d_i)
        P = np.linalg.solve(A, (du * w[:, None]).T @ dv).T
        e = np.linalg.norm(dv - du @ P.T, axis=1)
        s = 1.4826 * float(np.median(e))
        if s <= 1e-15:
            break
        if it < 5:
            c = 1.345 * s
            w = np.where(e <= c, 1.0, c / np.maximum(e, 1e-300))
        else:
            c = 4.685 * s
            w = np.clip(1.0 - (e / c) ** 2, 0.0, None) ** 2
        if np.count_nonzero(w) < d_i + 1:
            w = np.ones(len(du))
            break
    return P, max(s, 1e-12)
