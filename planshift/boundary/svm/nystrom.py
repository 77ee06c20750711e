"""A low-rank stand-in of the boundary SVM: Nystroem features and the LSVM primal by Newton.

The LSVM dual of :mod:`planshift.boundary.svm.qp` is the dual of a squared-hinge
SVM with a regularised offset,

    min  1/2 |theta|^2 + nu/2 sum_k c_k max(0, 1 - d_k phi(a_k) . theta)^2,

where phi is the kernel's feature map with the offset as one more feature of
value b.  With a Nystroem map -- phi(x) = K(x, L) U Lambda^(-1/2) for ``m``
landmarks L, K(L, L) = U Lambda U^T -- that primal has m + 1 variables, and
Newton's method on it (the generalised Hessian I + nu Phi_A^T C_A Phi_A on the
points A inside the margin; Keerthi & DeCoste 2005, L2-SVM-MFN) converges in a
handful of steps, each O(n m) plus the points that entered or left A.

It is used for two things, never as the answer itself (issue 13: the dual
stays an OSQP QP):

* **ranking the (sigma, nu) grid** (:mod:`planshift.boundary.svm.selection`):
  the same loss and regulariser as the QP, so the held-out scores order the
  grid as the exact fits do, at a fraction of their cost;
* **starting the exact fit** (:mod:`planshift.boundary.svm.core`): the points
  with a Nystroem margin below 1 + slack are the working set of the first QP,
  and w_k = nu c_k xi_k (the primal-dual relation of the squared hinge) its
  warm start.  The QP's own margins on all points then certify the answer or
  add what the stand-in missed, as after any working-set round.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planshift.boundary.svm.kernel import gaussian_kernel

# Landmarks of the Nystroem map.  100 and 150 were measured (bench/README.md) to
# choose as the exact search does (or better) on the paper and learned boundaries;
# the Newton updates cost O(m^2) per point entering or leaving the margin, so 100.
LANDMARKS = 100
# Eigenvalues of K(L, L) below this share of the largest are dropped (they
# only amplify round-off in Lambda^(-1/2)).
EIG_RTOL = 1e-8
NEWTON_MAX_ITER = 50
# Newton stops once a full step moves fewer than this share of the points inside
# the margin across it: the last steps of an exact solve only move a handful of
# points (measured on the paper data: 16, 8, 4 of ~1,000), which changes neither
# a held-out score nor the working set the exact fit starts from.
SETTLE_SHARE = 0.01


@dataclass
class NystroemMap:
    """phi(x) = [K(x, L) T, b]: the landmarks L, T = U Lambda^(-1/2), sigma and b."""

    landmarks: np.ndarray
    transform: np.ndarray
    sigma: float
    bias_scale: float

    @classmethod
    def fit(cls, S: np.ndarray, sigma: float, rng: np.random.Generator,
            m: int = LANDMARKS, bias_scale: float = 1.0) -> "NystroemMap":
        """Landmarks: ``m`` training points drawn uniformly without replacement.

        Examples
        --------
        >>> S = np.random.default_rng(0).normal(size=(50, 2))
        >>> NystroemMap.fit(S, 1.0, np.random.default_rng(1), m=10).features(S).shape
        (50, 11)
        """
        idx = np.sort(rng.choice(len(S), size=min(int(m), len(S)), replace=False))
        L = S[idx]
        lam, U = np.linalg.eigh(gaussian_kernel(L, L, sigma))
        keep = lam > EIG_RTOL * lam.max()
        return cls(L, U[:, keep] / np.sqrt(lam[keep]), float(sigma), float(bias_scale))

    def features(self, S: np.ndarray) -> np.ndarray:
        """(n, r + 1) feature matrix, the offset feature last."""
        Z = gaussian_kernel(S, self.landmarks, self.sigma) @ self.transform
        return np.hstack([Z, np.full((len(S), 1), self.bias_scale)])


def l2svm_path(P: np.ndarray, d: np.ndarray, c: np.ndarray, nus,
               max_iter: int = NEWTON_MAX_ITER, settle: float = SETTLE_SHARE) -> list[np.ndarray]:
    """The primal's theta at each nu (increasing), Newton warm-started along the path.

    A full Newton step that leaves the set A of points inside the margin
    unchanged lands on the minimiser exactly (the objective is quadratic on A),
    which is the stopping test, or one that moves fewer than ``settle`` of A's
    points (``settle=0``: the exact minimiser); otherwise a backtracking step on the
    objective keeps the iteration monotone.

    Parameters
    ----------
    P : (n, q) features (:meth:`NystroemMap.features`)
    d : (n,) labels +1/-1
    c : (n,) positive point weights
    nus : increasing sequence of nu

    Returns
    -------
    list of (q,) arrays, one per nu.

    Examples
    --------
    >>> P = np.array([[1.0, 1.0], [-1.0, 1.0]]); d = np.array([1.0, -1.0])
    >>> [np.round(t, 3).tolist() for t in l2svm_path(P, d, np.ones(2), [1.0])]
    [[0.667, 0.0]]
    """
    n, q = P.shape
    theta, f = np.zeros(q), np.zeros(n)
    inside = np.zeros(n, bool)
    G, r = np.zeros((q, q)), np.zeros(q)  # Phi_A^T C_A Phi_A and Phi_A^T C_A d_A
    cd = c * d
    out = []
    for nu in nus:
        full = False
        for it in range(max_iter):
            now = d * f < 1.0
            add, rem = now & ~inside, inside & ~now
            if add.any():
                Pa = P[add]
                G += (Pa.T * c[add]) @ Pa
                r += Pa.T @ cd[add]
            if rem.any():
                Pr = P[rem]
                G -= (Pr.T * c[rem]) @ Pr
                r -= Pr.T @ cd[rem]
            inside = now
            moved = int(np.count_nonzero(add)) + int(np.count_nonzero(rem))
            if it and full and moved <= settle * np.count_nonzero(inside):
                break
            H = nu * G
            H[np.diag_indices(q)] += 1.0
            step = np.linalg.solve(H, nu * r) - theta
            fd = P @ step
            t, base = 1.0, _objective(theta, f, d, c, nu)
            while _objective(theta + t * step, f + t * fd, d, c, nu) > base and t > 1e-4:
                t *= 0.5
            full = t == 1.0
            theta, f = theta + t * step, f + t * fd
        out.append(theta.copy())
    return out


def _objective(theta, f, d, c, nu) -> float:
    xi = np.maximum(0.0, 1.0 - d * f)
    return 0.5 * float(theta @ theta) + 0.5 * nu * float(np.sum(c * xi * xi))
