"""θ → Y1: the arm's forward kinematics seen through the observation (paper III-A, III-D).

:class:`KinematicMap` learns it, with its analytic Jacobian and an inverse step
Δθ = J⁺Δy (damped least squares, a few Gauss–Newton iterations on the learned
model so that a finite step is realised, not just its first-order part).  For
n > 2 joints the pseudo-inverse picks the minimum-norm joint step, and an optional
secondary motion is projected into the null space (I − J⁺J).

The paper uses a small neural network; we use instead (a labelled deviation):

* Kinematics: ridge regression on the **multilinear trigonometric basis**
  {1, cos θ_k, sin θ_k}^⊗n (3ⁿ features).  The hand position of *any* serial
  arm of revolute joints (planar or spatial) is a multilinear polynomial in
  (cos θ_k, sin θ_k) — products of rotation matrices — so this basis
  represents the true map exactly; nothing about link lengths or the chain's
  structure is assumed.  The fit is a linear least-squares problem: closed
  form and deterministic, with the ridge weight chosen by generalised
  cross-validation from one SVD.  On 3000 points (measured on a loaded 2-core
  machine): n = 2–4 in 0.01–0.4 s; n = 5 (243 features) ~1.5 s and n = 6 (729)
  ~4 s — beyond four joints pass ``basis="rff"`` when the 1 s budget matters.  Because the model class contains
  the truth, its error is set by the observation noise alone (about 10⁻⁴ on
  the paper scene at σ = 10⁻³), where a small neural network would need
  thousands of iterations and a random restart to reach 10⁻³, and would not be
  deterministic.  The Jacobian is analytic.  Beyond six joints (or with
  prismatic joints, where the basis is not exact) ``basis="rff"`` uses random
  Fourier features of a Gaussian kernel instead (seeded).

Examples
--------
>>> import numpy as np
>>> rng = np.random.default_rng(0)
>>> th = rng.uniform(-1, 1, (300, 2))
>>> hand = np.stack([np.cos(th[:, 0]) + np.cos(th.sum(1)), np.sin(th[:, 0]) + np.sin(th.sum(1))], 1)
>>> km = KinematicMap().fit(th, hand)
>>> dth = km.inverse_step(th[0], [0.01, 0.0])
>>> np.allclose(km.predict(th[0] + dth) - km.predict(th[0]), [0.01, 0.0], atol=1e-6)
True
"""
from __future__ import annotations

from typing import Mapping

import numpy as np

from planshift.errors import InvalidInputError, ModelFormatError, NotFittedError
from planshift.mapping.fitting import (
    FORMAT_VERSION,
    damped_pinv_solve,
    ridge_gcv,
)
from planshift.validation import finite_matrix, finite_vector

_TRIG_MAX_FEATURES = 729  # 3**6


# ---------------------------------------------------------------------------- θ → Y1
class KinematicMap:
    """Learned forward map θ → y(Y1), its Jacobian, and the inverse step (III-A, III-D).

    Parameters
    ----------
    basis : "trig" (multilinear trigonometric, exact for revolute arms), "rff" (random
        Fourier features) or "auto" (trig up to 6 joints).
    n_features : number of random Fourier features (``basis="rff"``).
    bandwidth : RFF kernel width in radians (None: median pairwise distance of the data).
    seed : seed of the random features (only ``rff`` is random).
    damping : relative damping of the pseudo-inverse (see :func:`damped_pinv_solve`).
    iterations : Gauss–Newton iterations of :meth:`inverse_step`.

    Attributes
    ----------
    n_joints_, n_outputs_ : dimensions.
    W_ : (P, d) weights; ``ridge_`` the chosen ridge weight; ``rmse_`` training RMS error.
    theta_min_, theta_max_ : range of the training θ.

    Raises
    ------
    InvalidInputError : a parameter out of range.

    Examples
    --------
    >>> th = np.random.default_rng(1).uniform(-1, 1, (200, 3))
    >>> y = np.stack([np.cos(np.cumsum(th, 1)).sum(1), np.sin(np.cumsum(th, 1)).sum(1)], 1)
    >>> km = KinematicMap().fit(th, y)
    >>> km.jacobian(th[0]).shape
    (2, 3)
    """

    def __init__(self, *, basis: str = "auto", n_features: int = 300, bandwidth: float | None = None,
                 seed: int = 0, damping: float = 1e-3, iterations: int = 4) -> None:
        if basis not in ("auto", "trig", "rff"):
            raise InvalidInputError('basis must be "auto", "trig" or "rff"')
        if not isinstance(n_features, int) or n_features < 1:
            raise InvalidInputError("n_features must be a positive integer")
        if bandwidth is not None and not (np.isfinite(bandwidth) and bandwidth > 0):
            raise InvalidInputError("bandwidth must be positive")
        if not (np.isfinite(damping) and damping >= 0):
            raise InvalidInputError("damping must be >= 0")
        if not isinstance(iterations, int) or iterations < 1:
            raise InvalidInputError("iterations must be a positive integer")
        self.basis, self.n_features, self.bandwidth = basis, n_features, bandwidth
        self.seed, self.damping, self.iterations = seed, damping, iterations
        self.W_: np.ndarray | None = None

    # -- features ---------------------------------------------------------------
    def _features(self, theta: np.ndarray, deriv: bool = False):
        """Φ (N, P) and, with ``deriv``, ∂Φ/∂θ (N, n, P)."""
        if self.basis_ == "trig":
            return _trig_features(theta, deriv)
        z = theta @ self.omega_ + self.phase_
        c = np.sqrt(2.0 / self.omega_.shape[1])
        phi = np.concatenate([np.ones((len(theta), 1)), c * np.cos(z)], axis=1)
        if not deriv:
            return phi, None
        d = -c * np.sin(z)[:, None, :] * self.omega_[None, :, :]
        d = np.concatenate([np.zeros((len(theta), theta.shape[1], 1)), d], axis=2)
        return phi, d

    # -- fitting ----------------------------------------------------------------
    def fit(self, theta, y) -> "KinematicMap":
        """Fit the forward map on joint angles ``theta`` (N, n) and observations ``y`` (N, d).

        Returns
        -------
        self

        Raises
        ------
        InvalidInputError : shapes disagree, fewer samples than 2·n + 1, NaN/inf.
        """
        theta = finite_matrix(theta, "theta")
        y = finite_matrix(y, "y", None if np.ndim(y) == 2 else 1)
        if len(theta) != len(y):
            raise InvalidInputError(f"theta has {len(theta)} rows but y has {len(y)}")
        n = theta.shape[1]
        if len(theta) < 2 * n + 1:
            raise InvalidInputError(f"need at least {2 * n + 1} samples to fit a {n}-joint map")
        basis = self.basis
        if basis == "auto":
            basis = "trig" if 3**n <= _TRIG_MAX_FEATURES else "rff"
        self.basis_ = basis
        if basis == "rff":
            rng = np.random.default_rng(self.seed)
            bw = self.bandwidth
            if bw is None:
                idx = rng.choice(len(theta), size=min(len(theta), 500), replace=False)
                sub = theta[idx]
                dist = np.sqrt(((sub[:, None, :] - sub[None, :, :]) ** 2).sum(-1))
                bw = float(np.median(dist[np.triu_indices(len(sub), 1)])) or 1.0
            self.bandwidth_ = bw
            self.omega_ = rng.normal(0.0, 1.0 / bw, size=(n, self.n_features))
            self.phase_ = rng.uniform(0.0, 2 * np.pi, size=self.n_features)
        phi, _ = self._features(theta)
        W, lam = ridge_gcv(phi, y)
        self.W_, self.ridge_ = W, lam
        self.n_joints_, self.n_outputs_ = n, y.shape[1]
        self.rmse_ = float(np.sqrt(np.mean((phi @ W - y) ** 2)))
        self.theta_min_, self.theta_max_ = theta.min(0), theta.max(0)
        return self

    def _require(self) -> None:
        if self.W_ is None:
            raise NotFittedError("KinematicMap is not fitted")

    # -- evaluation -------------------------------------------------------------
    def predict(self, theta) -> np.ndarray:
        """y(Y1) for ``theta`` (n,) -> (d,) or (N, n) -> (N, d).

        Raises
        ------
        NotFittedError, InvalidInputError
        """
        self._require()
        single = np.ndim(theta) == 1
        th = finite_matrix(theta, "theta", self.n_joints_)
        out = self._features(th)[0] @ self.W_
        return out[0] if single else out

    def jacobian(self, theta) -> np.ndarray:
        """∂y(Y1)/∂θ: (d, n) for one θ, (N, d, n) for many.

        Raises
        ------
        NotFittedError, InvalidInputError
        """
        self._require()
        single = np.ndim(theta) == 1
        th = finite_matrix(theta, "theta", self.n_joints_)
        _, d = self._features(th, deriv=True)
        J = np.einsum("knp,pd->kdn", d, self.W_)
        return J[0] if single else J

    def _value_and_jacobian(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``predict(theta)`` and ``jacobian(theta)`` for one checked (n,) θ, bit for bit, from
        one feature evaluation (the Gauss–Newton steps of :meth:`inverse_step` want both)."""
        phi, d = self._features(theta[None, :], deriv=True)
        return (phi @ self.W_)[0], np.einsum("knp,pd->kdn", d, self.W_)[0]

    def inverse_step(self, theta, dy, *, iterations: int | None = None, null_space=None,
                     max_step: float | None = None, bounds=None) -> np.ndarray:
        """Joint step Δθ that moves y(Y1) by ``dy`` from ``theta`` (the inverse of III-A).

        Solves f(θ + Δθ) − f(θ) = Δy by Gauss–Newton iterations of the damped
        pseudo-inverse step Δθ += J⁺(θ+Δθ)·(f(θ) + Δy − f(θ+Δθ)), starting from 0: the
        minimum-norm solution for a redundant arm.  The displacement is taken through
        the model (f(θ)+Δy, not y+Δy), as III.11 does, so a model offset cancels.

        Parameters
        ----------
        theta : (n,) current joint angles.
        dy : (d,) desired displacement of Y1.
        iterations : Gauss–Newton iterations (default: the constructor's).
        null_space : optional (n,) secondary joint motion, projected onto (I − J⁺J).
        max_step : optional bound on max |Δθ_k|; the step is scaled down uniformly.
        bounds : optional joint range for θ + Δθ: ``"data"`` (the range seen in training)
            or a pair (lo, hi) of (n,) arrays.  A joint that would leave it is held at its
            bound and the others are re-solved (an active set): a redundant arm still
            realises Δy; a non-redundant one does the best it can.

        Returns
        -------
        (n,) Δθ.

        Raises
        ------
        NotFittedError, InvalidInputError
        """
        self._require()
        theta = finite_vector(theta, self.n_joints_, "theta")
        dy = finite_vector(dy, self.n_outputs_, "dy")
        it = self.iterations if iterations is None else int(iterations)
        lo = hi = None
        if bounds is not None:
            if isinstance(bounds, str):
                if bounds != "data":
                    raise InvalidInputError('bounds must be "data" or a pair (lo, hi)')
                lo, hi = self.theta_min_, self.theta_max_
            else:
                try:
                    lo, hi = bounds
                except (TypeError, ValueError):
                    raise InvalidInputError("bounds must be a pair (lo, hi)") from None
                lo = finite_vector(lo, self.n_joints_, "bounds lo")
                hi = finite_vector(hi, self.n_joints_, "bounds hi")
                if np.any(lo > hi):
                    raise InvalidInputError("bounds must have lo <= hi")
        target = self.predict(theta) + dy
        free = np.ones(self.n_joints_, dtype=bool)
        dth = np.zeros(self.n_joints_)
        for _ in range(self.n_joints_ + 1):
            for _ in range(max(it, 1)):
                cur = theta + dth
                f, J = self._value_and_jacobian(cur)  # one feature evaluation for both
                e = target - f
                if not free.any():
                    break
                dth[free] += damped_pinv_solve(J[:, free], e, self.damping)
            if null_space is not None:
                z = finite_vector(null_space, self.n_joints_, "null_space")
                J = self.jacobian(theta + dth)[:, free]
                zf = z[free]
                dth[free] += zf - damped_pinv_solve(J, J @ zf, self.damping)
                null_space = None if lo is None else null_space
            if lo is None:
                break
            new = theta + dth
            bad = free & ((new < lo) | (new > hi))
            if not bad.any():
                break
            dth[bad] = np.clip(new[bad], lo[bad], hi[bad]) - theta[bad]
            free &= ~bad
        if max_step is not None:
            if not (np.isfinite(max_step) and max_step > 0):
                raise InvalidInputError("max_step must be positive")
            m = float(np.max(np.abs(dth)))
            if m > max_step:
                dth = dth * (max_step / m)
        return dth

    # -- serialisation ----------------------------------------------------------
    def to_arrays(self) -> dict[str, np.ndarray]:
        """Plain arrays (npz-safe, no pickle)."""
        self._require()
        out = {"format_version": np.array(FORMAT_VERSION), "kind": np.array("KinematicMap"),
               "basis": np.array(self.basis_), "W": self.W_.copy(),
               "params": np.array([self.n_features, self.seed, self.damping, self.iterations,
                                   self.n_joints_, self.n_outputs_, self.ridge_, self.rmse_], float),
               "theta_min": self.theta_min_.copy(), "theta_max": self.theta_max_.copy()}
        if self.basis_ == "rff":
            out.update(omega=self.omega_.copy(), phase=self.phase_.copy(),
                       bandwidth=np.array(self.bandwidth_))
        return out

    @classmethod
    def from_arrays(cls, a: Mapping[str, np.ndarray]) -> "KinematicMap":
        """Rebuild from :meth:`to_arrays`.

        Raises
        ------
        ModelFormatError : wrong kind/version or inconsistent arrays.
        """
        try:
            if int(np.asarray(a["format_version"])) != FORMAT_VERSION or str(np.asarray(a["kind"])) != "KinematicMap":
                raise ModelFormatError("not a KinematicMap of format version 1")
            p = np.asarray(a["params"], float)
            basis = str(np.asarray(a["basis"]))
            km = cls(basis=basis, n_features=int(p[0]), seed=int(p[1]), damping=float(p[2]),
                     iterations=int(p[3]))
            km.basis_ = basis
            km.n_joints_, km.n_outputs_ = int(p[4]), int(p[5])
            km.ridge_, km.rmse_ = float(p[6]), float(p[7])
            km.W_ = np.asarray(a["W"], float).copy()
            km.theta_min_ = np.asarray(a["theta_min"], float).copy()
            km.theta_max_ = np.asarray(a["theta_max"], float).copy()
            if basis == "rff":
                km.omega_ = np.asarray(a["omega"], float).copy()
                km.phase_ = np.asarray(a["phase"], float).copy()
                km.bandwidth_ = float(np.asarray(a["bandwidth"]))
                P = km.omega_.shape[1] + 1
            else:
                P = 3**km.n_joints_
            if km.W_.shape != (P, km.n_outputs_) or not np.all(np.isfinite(km.W_)):
                raise ModelFormatError("KinematicMap weights have the wrong shape")
            return km
        except ModelFormatError:
            raise
        except (KeyError, ValueError, TypeError, IndexError, InvalidInputError) as exc:
            raise ModelFormatError(f"not a valid KinematicMap: {exc}") from None


def _trig_features(theta: np.ndarray, deriv: bool):
    """Multilinear trigonometric basis ⊗_k [1, cos θ_k, sin θ_k] and its θ-derivatives."""
    N, n = theta.shape
    c, s = np.cos(theta), np.sin(theta)
    # filled in place rather than np.stack'ed: the planner evaluates this on ~10 points at a
    # time, where np.stack's argument handling was a fifth of the hand-reach solve
    base = np.empty((N, n, 3))                             # (N, n, 3): [1, cos, sin]
    base[..., 0], base[..., 1], base[..., 2] = 1.0, c, s
    if not deriv:
        phi = np.ones((N, 1))
        for k in range(n):
            phi = (phi[:, :, None] * base[:, k, None, :]).reshape(N, -1)
        return phi, None
    # Φ and its n derivatives together: factor row j uses d/dθ_k of base[:, k] where k == j
    # and row n is Φ itself.  Each entry is still the product 1·b_0·b_1·…·b_{n−1} taken in
    # that order, so the values are those of n + 1 separate products, bit for bit — in n
    # numpy passes instead of n·(n + 1) (exploration's inverse steps call this per iteration).
    fac = np.empty((N, n + 1, n, 3))
    fac[:] = base[:, None]
    idx = np.arange(n)
    fac[:, idx, idx, 0] = 0.0
    fac[:, idx, idx, 1] = -s
    fac[:, idx, idx, 2] = c
    f = np.ones((N, n + 1, 1))
    for k in range(n):
        f = (f[:, :, :, None] * fac[:, :, k, None, :]).reshape(N, n + 1, -1)
    return f[:, n].copy(), f[:, :n].copy()
