"""Pushed group j → pushing group i: the contact Jacobian and its inverse, III.11 (paper III-D).

While i pushes j (the mode in which j moves at the tip), the displacements obey
Δy(j) = P(x) Δy(i), x = [y(i); y(j)] — a contact Jacobian that depends on the
contact geometry (a disc pushing a box face: P = [1, 0]; at a corner the
contact normal tilts it).  The displacement transform of III.11 is its
minimum-norm inverse Δy(i) = P(x)⁺ Δy(j).

* Contact Jacobian: **locally weighted linear regression** of Δy(j) on Δy(i),
  weighted by a Gaussian kernel in x, shrunk towards the global linear fit.
  The paper's assumption (II) is exactly that the pushed displacement is a
  function of the pusher's, so the model is linear in Δy(i) by construction
  and only its coefficients vary with the geometry.  Pushing data are scarce
  (tens to a few hundred steps), and a local linear fit with a prior needs no
  training, cannot overfit a handful of points, and extrapolates to the global
  fit; the bandwidth is picked by leave-one-out cross-validation.

III.11 is written Δy(i) = f̃(y(j) + Δy(j)) − f̃(y(j)) for a learned map
f̃: Y_j → Y_i.  With a pusher that can touch the object anywhere along a face
(the hand's y is free while it pushes a box along x) no such map exists — the
hand position is not a function of the box position — but its differential
P⁺ is well defined, and is what III.11 computes for small steps.
"""
from __future__ import annotations

from typing import Mapping

import numpy as np

from planshift.errors import InvalidInputError, ModelFormatError, NotFittedError
from planshift.mapping.fitting import (
    FORMAT_VERSION,
    damped_pinv_solve,
    robust_linear,
    solve_small,
    weighted_median,
)
from planshift.validation import finite_matrix, finite_vector


# ---------------------------------------------------------------------------- j → i
class PushMap:
    """Contact Jacobian Δy(j) = P(x) Δy(i), x = [y(i); y(j)], and its inverse (III-D, III.11).

    Learned from the steps in which group i pushes group j.  ``P(x)`` is the locally
    weighted least-squares fit around x (Gaussian kernel in standardised x, bandwidth
    by leave-one-out cross-validation), shrunk towards the global fit by ``prior``
    pseudo-samples.

    Parameters
    ----------
    bandwidths : candidate kernel widths in standardised units (``inf`` = global fit).
    prior : weight of the global fit, in pseudo-samples.
    damping : relative damping of the pseudo-inverse in :meth:`transform`.

    Raises
    ------
    InvalidInputError : a parameter out of range.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> du = rng.normal(0, 0.02, (100, 2))
    >>> x = rng.uniform(0, 1, (100, 3))
    >>> pm = PushMap().fit(x, du, du[:, :1])   # the pushed object follows the pusher's x
    >>> np.round(pm.transform(x[0], [0.01]), 4).tolist()
    [0.01, 0.0]
    """

    def __init__(self, *, bandwidths=(0.15, 0.3, 0.6, 1.2, np.inf), prior: float = 1.0,
                 damping: float = 1e-3) -> None:
        bw = np.asarray(bandwidths, float).reshape(-1)
        if bw.size == 0 or np.any(~(bw > 0)):
            raise InvalidInputError("bandwidths must be positive")
        if not (np.isfinite(prior) and prior > 0):
            raise InvalidInputError("prior must be positive")
        if not (np.isfinite(damping) and damping >= 0):
            raise InvalidInputError("damping must be >= 0")
        self.bandwidths, self.prior, self.damping = tuple(bw.tolist()), prior, damping
        self.X_: np.ndarray | None = None

    def fit(self, x, du, dv, *, bandwidth: float | None = None) -> "PushMap":
        """Fit on contexts ``x`` (N, d_i + d_j), pusher steps ``du`` (N, d_i), pushed steps ``dv`` (N, d_j).

        ``x`` is the configuration before the step: [y(i)(t−1); y(j)(t−1)].  ``bandwidth``, if
        given, is the kernel width the leave-one-out choice made on this very data before (a
        model file stores it): the choice is deterministic, so it is not made again on load.

        Returns
        -------
        self

        Raises
        ------
        InvalidInputError : shapes disagree, fewer than 3 samples, NaN/inf.
        """
        X = finite_matrix(x, "x")
        du = finite_matrix(du, "du")
        dv = finite_matrix(dv, "dv")
        if not (len(X) == len(du) == len(dv)):
            raise InvalidInputError("x, du and dv must have the same number of rows")
        if len(X) < 3:
            raise InvalidInputError("need at least 3 pushing steps")
        if X.shape[1] != du.shape[1] + dv.shape[1]:
            raise InvalidInputError("x must be [y(pusher); y(pushed)]")
        self.d_i_, self.d_j_ = du.shape[1], dv.shape[1]
        # everything below is computed from the contiguous copies a model file stores, so that a
        # loaded map refits bit for bit (BLAS sums a strided view of the caller's arrays in another order)
        self.X_, self.du_, self.dv_ = X.copy(), du.copy(), dv.copy()
        X, du, dv = self.X_, self.du_, self.dv_
        self.x_mean_ = X.mean(0)
        sd = X.std(0)
        self.x_scale_ = np.where(sd > 1e-12, sd, 1.0)
        self.Z_ = (X - self.x_mean_) / self.x_scale_
        self.u2_ = float(np.mean(np.sum(du**2, axis=1))) or 1.0
        self.P_global_, self.scale_ = robust_linear(du, dv)       # (d_j, d_i), residual scale
        self.bandwidth_ = self._select_bandwidth() if bandwidth is None else float(bandwidth)
        self.__dict__.pop("_rmse", None)
        return self

    @property
    def rmse_(self) -> float:
        """Training RMS error of the local fit at every pushing step.

        Computed on first use, not in :meth:`fit`: it is a local fit at each of the N steps
        against all N (O(N²)), nothing in the library reads it, and every fit during learning and
        every model load would pay for it (0.46 s of a 0.9 s load at 4x the budget).
        """
        self._require()
        cached = self.__dict__.get("_rmse")
        if cached is None:
            res = self.dv_ - np.einsum("nji,ni->nj", self._local_P(self.Z_, self.bandwidth_), self.du_)
            cached = self._rmse = float(np.sqrt(np.mean(res**2)))
        return cached

    def _weights(self, Zq: np.ndarray, h: float, half_d2: np.ndarray | None = None) -> np.ndarray:
        """Gaussian kernel weights (Q, N) of the queries ``Zq`` against the training data.

        ``half_d2``, if given, is :meth:`_half_sq_dist` of ``Zq``: the bandwidth choice weighs the
        same queries at every width, and the (Q, N, d) differences were most of each call.
        """
        if np.isinf(h):
            return np.ones((len(Zq), len(self.Z_)))
        if half_d2 is None:
            half_d2 = self._half_sq_dist(Zq)
        return np.exp(half_d2 / h**2)

    def _half_sq_dist(self, Zq: np.ndarray) -> np.ndarray:
        """−½ × squared distances (Q, N) of ``Zq`` to the training data: the exponent of
        :meth:`_weights` before the division by h² (the same operations in the same order)."""
        return -0.5 * ((Zq[:, None, :] - self.Z_[None, :, :]) ** 2).sum(-1)

    def _solve_P(self, K: np.ndarray) -> np.ndarray:
        """Robust local fit for each row of kernel weights K: (Q, d_j, d_i).

        Weighted least squares with the global fit as a prior, then three reweightings by
        Tukey's biweight of the residuals at the *local* robust scale (kernel-weighted
        median, never below the global one): steps in which contact began or ended
        part-way (the box moved less than the contact relation says) are outliers of the
        relation and must not drag it, while a region whose Jacobian differs (a corner)
        is fitted by its own samples.
        """
        lam = self.prior * self.u2_
        du, dv = self.du_, self.dv_
        if len(K) == 1:
            return self._solve_P_one(K[0], lam)[None]
        uu, uv = self._outer_products()
        W = K
        P = None
        for it in range(4):
            if it > 0:
                r = dv[None] - np.einsum("qji,ni->qnj", P, du)
                r *= r
                # = np.linalg.norm(r, axis=2), which is this; one pushed coordinate: the sum of one term
                e = np.sqrt(r[:, :, 0] if r.shape[2] == 1 else np.add.reduce(r, axis=2))
                scale = np.maximum(1.4826 * weighted_median(e, K), self.scale_)
                W = K * np.clip(1.0 - (e / (4.685 * scale[:, None])) ** 2, 0.0, None) ** 2
            A = np.einsum("qn,nik->qik", W, uu) + lam * np.eye(self.d_i_)[None]
            B = np.einsum("qn,nij->qij", W, uv) + lam * self.P_global_.T[None]
            P = np.transpose(np.linalg.solve(A, B), (0, 2, 1))
        return P

    def _solve_P_one(self, k: np.ndarray, lam: float) -> np.ndarray:
        """:meth:`_solve_P` for one query (the planner's and the controller's): the same fit in
        plain matrix products, without the batch's (Q, N, ·) einsums and row-wise sorts — a
        single-query local fit was ~1.3 ms, almost all of it array overhead on ~200 rows."""
        du, dv = self.du_, self.dv_
        prior = self.__dict__.get("_prior_one")
        if prior is None or prior[0] != lam or prior[1] is not self.P_global_:
            # the global fit's prior terms depend on the fit only (a refit replaces P_global_)
            prior = (lam, self.P_global_, lam * np.eye(self.d_i_), lam * self.P_global_.T)
            self._prior_one = prior
        prior_A, prior_B = prior[2], prior[3]
        w = k
        P = None
        for it in range(4):
            if it > 0:
                r = dv - du @ P.T
                if r.shape[1] == 1:  # a 1-D pushed group: the norm is sqrt(r²), einsum's sum of one term
                    r0 = r[:, 0]
                    e = np.sqrt(r0 * r0)
                else:
                    e = np.sqrt(np.einsum("nj,nj->n", r, r))
                order = e.argsort()
                cw = k[order].cumsum()
                med = e[order[int(cw.searchsorted(0.5 * cw[-1]))]]  # weighted median, as weighted_median
                scale = max(1.4826 * float(med), self.scale_)
                t = e / (4.685 * scale)
                t *= t
                np.subtract(1.0, t, out=t)
                np.maximum(t, 0.0, out=t)
                w = k * t
                w *= t
            wdu = du * w[:, None]
            P = solve_small(wdu.T @ du + prior_A, wdu.T @ dv + prior_B).T
        return P

    def _outer_products(self) -> tuple[np.ndarray, np.ndarray]:
        """Δu Δuᵀ and Δu Δvᵀ of every pushing step: they do not depend on the query, so they are
        computed once per fit rather than on every local fit (the planner's and the controller's)."""
        cached = self.__dict__.get("_outer")
        if cached is None or cached[0] is not self.du_ or cached[1] is not self.dv_:
            du, dv = self.du_, self.dv_
            cached = (du, dv, np.einsum("ni,nk->nik", du, du), np.einsum("ni,nj->nij", du, dv))
            self._outer = cached
        return cached[2], cached[3]

    def _local_P(self, Zq: np.ndarray, h: float) -> np.ndarray:
        return self._solve_P(self._weights(Zq, h))

    def _select_bandwidth(self) -> float:
        """Leave-one-out choice of the kernel width (over a deterministic subset beyond 400 rows)."""
        N = len(self.Z_)
        idx = np.arange(N) if N <= 400 else np.linspace(0, N - 1, 400).astype(int)
        best = (np.inf, self.bandwidths[-1])
        half_d2 = self._half_sq_dist(self.Z_[idx]) if not all(np.isinf(self.bandwidths)) else None
        for h in self.bandwidths:
            W = self._weights(self.Z_[idx], h, half_d2)
            W[np.arange(len(idx)), idx] = 0.0
            P = self._solve_P(W)
            err = self.dv_[idx] - np.einsum("nji,ni->nj", P, self.du_[idx])
            # median, not mean: the steps in which the pusher first reaches the object
            # (it covers a gap, then pushes) are outliers of the contact relation
            score = float(np.median(np.sum(err**2, axis=1)))
            if score < best[0] * (1 - 1e-9):
                best = (score, h)
        return float(best[1])

    def _require(self) -> None:
        if self.X_ is None:
            raise NotFittedError("PushMap is not fitted")

    def jacobian(self, x) -> np.ndarray:
        """P(x): (d_j, d_i) for one x = [y(i); y(j)], (Q, d_j, d_i) for many.

        Raises
        ------
        NotFittedError, InvalidInputError
        """
        self._require()
        single = np.ndim(x) == 1
        X = finite_matrix(x, "x", self.d_i_ + self.d_j_)
        P = self._local_P((X - self.x_mean_) / self.x_scale_, self.bandwidth_)
        return P[0] if single else P

    def forward(self, x, du) -> np.ndarray:
        """Predicted pushed displacement Δy(j) = P(x) Δy(i) for one x and pusher step du."""
        du = finite_vector(du, self.d_i_, "du")
        return self.jacobian(finite_vector(x, self.d_i_ + self.d_j_, "x")) @ du

    def transform(self, x, dv) -> np.ndarray:
        """Pusher displacement Δy(i) = P(x)⁺ Δy(j) that realises pushed displacement ``dv`` (III.11).

        Parameters
        ----------
        x : (d_i + d_j,) current [y(i); y(j)].
        dv : (d_j,) desired displacement of the pushed group.

        Returns
        -------
        (d_i,) Δy(i), the minimum-norm one (e.g. straight along the contact normal).

        Raises
        ------
        NotFittedError, InvalidInputError
        """
        dv = finite_vector(dv, self.d_j_, "dv")
        P = self.jacobian(finite_vector(x, self.d_i_ + self.d_j_, "x"))
        return damped_pinv_solve(P, dv, self.damping)

    def local_one(self, x, min_support: float = 0.0) -> tuple[np.ndarray | None, float]:
        """(P(x), support(x)) for one x from one evaluation of the kernel weights: what
        :meth:`jacobian` and :meth:`support` give, for the caller that needs both (III.11 at
        the controller's every step and the planner's every via point).

        Parameters
        ----------
        x : (d_i + d_j,) the configuration [y(i); y(j)].
        min_support : below this support P(x) is not fitted and None is returned in its place
            (a caller that then uses the global fit does not pay for the four robust
            reweightings it would throw away).

        Raises
        ------
        NotFittedError, InvalidInputError
        """
        self._require()
        z = (finite_vector(x, self.d_i_ + self.d_j_, "x") - self.x_mean_) / self.x_scale_
        if np.isinf(self.bandwidth_):
            # every step weighs 1 wherever x is: the fit does not depend on the query, so it is
            # solved once per fit and kept (the planner's contact check and the controller's every
            # step on such a map solved the same four reweightings, ~0.3 ms, each time)
            sup = float(len(self.Z_))
            if sup < min_support:
                return None, sup
            return self._P_everywhere().copy(), sup
        else:
            # the expressions of _weights and support: the numbers are theirs bit for bit (below 8
            # columns the squared distance summed column by column, in order, is what numpy's sum
            # over the short axis does — from 8 on it sums pairwise; a third cheaper on ~200 rows)
            d = self.Z_ - z
            d *= d
            if d.shape[1] < 8:
                s = d[:, 0].copy()
                for j in range(1, d.shape[1]):
                    s += d[:, j]
            else:
                s = d.sum(1)
            k = np.exp(-0.5 * s / self.bandwidth_**2)
            sup = float(k.sum())
        if sup < min_support:
            return None, sup
        return self._solve_P_one(k, self.prior * self.u2_), sup

    def _P_everywhere(self) -> np.ndarray:
        """The local fit at an infinite kernel width (unit weights), kept per fit: the arrays it is
        computed from are held with it, so a refit (new arrays) or another prior recomputes it."""
        lam = self.prior * self.u2_
        key = (self.du_, self.dv_, self.P_global_, lam, self.scale_)
        hit = self.__dict__.get("_P_inf")
        if hit is None or any(a is not b for a, b in zip(hit[0][:3], key[:3])) or hit[0][3:] != key[3:]:
            hit = self._P_inf = (key, self._solve_P_one(np.ones(len(self.Z_)), lam))
        return hit[1]

    def support(self, x) -> float:
        """Kernel weight of the training data at x (effective number of nearby pushing steps)."""
        self._require()
        z = (finite_vector(x, self.d_i_ + self.d_j_, "x") - self.x_mean_) / self.x_scale_
        if np.isinf(self.bandwidth_):
            return float(len(self.Z_))
        return float(np.exp(-0.5 * ((self.Z_ - z) ** 2).sum(1) / self.bandwidth_**2).sum())

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Plain arrays (npz-safe, no pickle)."""
        self._require()
        return {"format_version": np.array(FORMAT_VERSION), "kind": np.array("PushMap"),
                "X": self.X_.copy(), "du": self.du_.copy(), "dv": self.dv_.copy(),
                "bandwidths": np.array(self.bandwidths, float),
                "params": np.array([self.prior, self.damping, self.bandwidth_, self.scale_], float)}

    @classmethod
    def from_arrays(cls, a: Mapping[str, np.ndarray]) -> "PushMap":
        """Rebuild from :meth:`to_arrays` (refits deterministically from the stored data).

        Raises
        ------
        ModelFormatError : wrong kind/version or inconsistent arrays.
        """
        try:
            if int(np.asarray(a["format_version"])) != FORMAT_VERSION or str(np.asarray(a["kind"])) != "PushMap":
                raise ModelFormatError("not a PushMap of format version 1")
            p = np.asarray(a["params"], float)
            pm = cls(bandwidths=np.asarray(a["bandwidths"], float), prior=float(p[0]), damping=float(p[1]))
            if not float(p[2]) > 0:  # NaN or not positive: not a width the choice can have made
                raise ModelFormatError(f"not a valid PushMap: kernel width {float(p[2])!r}")
            pm.fit(a["X"], a["du"], a["dv"], bandwidth=float(p[2]))
            return pm
        except ModelFormatError:
            raise
        except (KeyError, ValueError, TypeError, IndexError, InvalidInputError) as exc:
            raise ModelFormatError(f"not a valid PushMap: {exc}") from None
