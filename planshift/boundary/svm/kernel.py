"""Gaussian kernel (paper eq. III.7) and the feature scaling used by the boundary SVM.

The boundary SVM works on features x = [y(k); y(l)] that concatenate observation
groups, e.g. ``[hand x, hand y, box q]`` (paper III.6).  All such variables are
positions in the same units, and the mode boundary is a contact geometry, so by
default we centre every feature and divide all of them by *one* common length
(``"isotropic"``): that keeps Euclidean distances -- and hence the meaning of the
kernel width sigma -- the same in every direction.  ``"standard"`` (per-feature
z-score) is there for features of mixed units; ``"none"`` leaves x as it is.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planshift.errors import InvalidInputError, ModelFormatError

SCALINGS = ("isotropic", "standard", "none")

# Rows per block when a kernel matrix would otherwise be huge (memory guard).
_CHUNK_ROWS = 4096


def matvec(M: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``M @ v`` without BLAS threads.

    The products here are small (a few hundred columns); a multi-threaded BLAS
    on a busy machine was measured 25x slower on them than one thread
    (bench/README.md), so we use numpy's own single-threaded loop.
    """
    return np.einsum("ij,j...->i...", M, v)


def squared_distances(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Pairwise squared Euclidean distances ``||a_i - b_j||^2``.

    For the few features of a boundary database (p <= 16) the sum runs over
    features by broadcasting: exact (no cancellation) and no BLAS.  Wider
    inputs use ``|a|^2 + |b|^2 - 2 a.b`` with the cancellation clipped.

    Parameters
    ----------
    A : (m, p) array
    B : (n, p) array

    Returns
    -------
    (m, n) array of non-negative floats.

    Examples
    --------
    >>> squared_distances(np.zeros((1, 2)), np.array([[3.0, 4.0]]))
    array([[25.]])
    """
    if A.shape[1] <= 16:
        out = np.subtract.outer(A[:, 0], B[:, 0])
        np.multiply(out, out, out=out)
        if A.shape[1] > 1:
            tmp = np.empty_like(out)
            for j in range(1, A.shape[1]):
                np.subtract.outer(A[:, j], B[:, j], out=tmp)
                np.multiply(tmp, tmp, out=tmp)
                out += tmp
        return out
    sq = (A * A).sum(1)[:, None] + (B * B).sum(1)[None, :] - 2.0 * (A @ B.T)
    np.maximum(sq, 0.0, out=sq)
    return sq


def gaussian_kernel(A: np.ndarray, B: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian kernel matrix ``K_ij = exp(-||a_i - b_j||^2 / sigma^2)`` (III.7).

    Note the paper's convention: sigma^2, not 2 sigma^2, in the denominator, so
    scikit-learn's ``gamma`` equals ``1 / sigma**2``.

    Parameters
    ----------
    A : (m, p) array
    B : (n, p) array
    sigma : float
        Kernel width, > 0.

    Returns
    -------
    (m, n) array with entries in (0, 1].

    Examples
    --------
    >>> float(gaussian_kernel(np.zeros((1, 1)), np.ones((1, 1)), 1.0)[0, 0])  # e^-1
    0.36787944117144233
    """
    K = squared_distances(A, B)
    K *= -1.0 / (sigma * sigma)
    np.exp(K, out=K)
    return K


def kernel_expansion(S: np.ndarray, A: np.ndarray, coef: np.ndarray, sigma: float,
                     intercept: float) -> np.ndarray:
    """Evaluate ``F(s) = sum_j coef_j K(s, a_j) + intercept`` for many rows s.

    This is the discrimination function of III.12 (plus the offset, see
    :mod:`planshift.boundary.svm.qp`).  Works in blocks of rows so that memory stays
    bounded for large queries.

    Parameters
    ----------
    S : (m, p) array of (scaled) query points
    A : (k, p) array of (scaled) expansion points
    coef : (k,) array
    sigma : float
    intercept : float

    Returns
    -------
    (m,) array.

    Examples
    --------
    >>> kernel_expansion(np.zeros((1, 1)), np.zeros((1, 1)), np.array([2.0]), 1.0, -1.0)
    array([1.])
    """
    out = np.empty(S.shape[0])
    for lo in range(0, S.shape[0], _CHUNK_ROWS):
        hi = min(lo + _CHUNK_ROWS, S.shape[0])
        out[lo:hi] = matvec(gaussian_kernel(S[lo:hi], A, sigma), coef)
    out += intercept
    return out


def kernel_expansion_cols(S: np.ndarray, A_cols: np.ndarray, coef: np.ndarray, sigma: float,
                          intercept: float) -> np.ndarray:
    """:func:`kernel_expansion` for a small query, with the expansion points given by feature.

    The same operations on every term as :func:`squared_distances`' per-feature loop and
    :func:`gaussian_kernel` (difference, square, the features added in order, scaled, exp, then
    :func:`matvec`), so the values are :func:`kernel_expansion`'s bit for bit; but each feature's
    column of the expansion points is contiguous (a strided column made each difference ~2x
    dearer), and the ~8 calls of set-up, chunking and copying a call are gone: the planner's
    via-point scans evaluate 9-41 rows a call (``Boundary.F_rows``), where those were a fifth
    of the cost.  No chunking: meant for a few hundred rows at most.

    Parameters
    ----------
    S : (m, p) array of (scaled) query points
    A_cols : (p, k) C-contiguous array, the transposed (scaled) expansion points
    coef : (k,) array
    sigma : float
    intercept : float

    Returns
    -------
    (m,) array.

    Examples
    --------
    >>> A = np.array([[0.0, 1.0], [2.0, 0.5]])
    >>> bool(np.array_equal(kernel_expansion_cols(np.ones((3, 2)), np.ascontiguousarray(A.T), np.ones(2), 1.0, 0.5),
    ...                     kernel_expansion(np.ones((3, 2)), A, np.ones(2), 1.0, 0.5)))
    True
    """
    K = np.subtract.outer(S[:, 0], A_cols[0])
    K *= K
    if len(A_cols) > 1:
        tmp = np.empty_like(K)
        for j in range(1, len(A_cols)):
            np.subtract.outer(S[:, j], A_cols[j], out=tmp)
            tmp *= tmp
            K += tmp
    K *= -1.0 / (sigma * sigma)
    np.exp(K, out=K)
    out = matvec(K, coef)
    out += intercept
    return out


def kernel_expansion_gradient(S: np.ndarray, A: np.ndarray, coef: np.ndarray,
                              sigma: float) -> np.ndarray:
    """Gradient of :func:`kernel_expansion` with respect to the scaled point s.

    dF/ds = sum_j coef_j K(s, a_j) * (-2 / sigma^2) (s - a_j), vectorised as
    ``-2/sigma^2 * (s * (K c) - K (c * A))``.

    Parameters
    ----------
    S : (m, p) array
    A : (k, p) array
    coef : (k,) array
    sigma : float

    Returns
    -------
    (m, p) array.

    Examples
    --------
    >>> kernel_expansion_gradient(np.ones((1, 1)), np.zeros((1, 1)), np.array([1.0]), 1.0)
    array([[-0.73575888]])
    """
    out = np.empty(S.shape)
    cA = coef[:, None] * A
    for lo in range(0, S.shape[0], _CHUNK_ROWS):
        hi = min(lo + _CHUNK_ROWS, S.shape[0])
        K = gaussian_kernel(S[lo:hi], A, sigma)
        out[lo:hi] = S[lo:hi] * matvec(K, coef)[:, None] - matvec(K, cA)
    out *= -2.0 / (sigma * sigma)
    return out


@dataclass(frozen=True)
class FeatureScaler:
    """Affine map ``s = (x - mean) / scale`` applied before the kernel.

    Attributes
    ----------
    kind : str
        ``"isotropic"`` (one common scale: the RMS of the per-feature standard
        deviations, so the scaled data has mean squared norm p as with
        z-scoring, but directions keep their relative lengths), ``"standard"``
        (per-feature standard deviation) or ``"none"``.
    mean : (p,) array
    scale : (p,) array, all > 0

    Examples
    --------
    >>> sc = FeatureScaler.fit(np.array([[0.0, 0.0], [2.0, 0.0]]), "isotropic")
    >>> sc.transform(np.array([[2.0, 0.0]]))
    array([[1.41421356, 0.        ]])
    """

    kind: str
    mean: np.ndarray
    scale: np.ndarray

    @classmethod
    def fit(cls, X: np.ndarray, kind: str = "isotropic") -> "FeatureScaler":
        """Estimate the scaling from training data.

        Parameters
        ----------
        X : (n, p) finite array
        kind : one of ``SCALINGS``

        Returns
        -------
        FeatureScaler

        Raises
        ------
        InvalidInputError
            Unknown ``kind``.
        """
        if kind not in SCALINGS:
            raise InvalidInputError(f"scaling must be one of {SCALINGS}, got {kind!r}")
        p = X.shape[1]
        if kind == "none":
            return cls(kind, np.zeros(p), np.ones(p))
        mean = X.mean(axis=0)
        std = X.std(axis=0)
        if kind == "standard":
            # A constant feature carries no information; scale 1 avoids 0/0.
            scale = np.where(std > 1e-12 * (1.0 + np.abs(mean)), std, 1.0)
        else:
            rms = float(np.sqrt(np.mean(std * std)))
            scale = np.full(p, rms if rms > 1e-12 * (1.0 + float(np.abs(mean).max())) else 1.0)
        return cls(kind, mean, scale)

    def transform(self, X: np.ndarray) -> np.ndarray:
        """Map raw features to scaled ones, ``(X - mean) / scale``."""
        return (X - self.mean) / self.scale

    def to_arrays(self) -> dict:
        """Plain arrays and strings for a model file (no pickle)."""
        return {"scaling": self.kind, "scale_mean": self.mean.copy(), "scale_scale": self.scale.copy()}

    @classmethod
    def from_arrays(cls, d: dict) -> "FeatureScaler":
        """Inverse of :meth:`to_arrays`.

        Raises
        ------
        ModelFormatError
            Missing keys, wrong shapes, non-finite or non-positive scales.
        """
        try:
            kind = str(d["scaling"])
            mean = np.asarray(d["scale_mean"], dtype=float).reshape(-1)
            scale = np.asarray(d["scale_scale"], dtype=float).reshape(-1)
        except (KeyError, TypeError, ValueError) as exc:
            raise ModelFormatError(f"boundary SVM scaler: {exc}") from exc
        if kind not in SCALINGS or mean.shape != scale.shape:
            raise ModelFormatError("boundary SVM scaler: bad kind or shapes")
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(scale)) and np.all(scale > 0)):
            raise ModelFormatError("boundary SVM scaler: non-finite or non-positive values")
        return cls(kind, mean, scale)
