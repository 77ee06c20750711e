"""Motion mappings between groups and the displacement transform (paper III-A, III-D, III.11).

Two kinds of mapping are learned from the logs:

* **θ → Y1**, the arm's forward kinematics seen through the observation
  (:class:`KinematicMap`), with its analytic Jacobian and an inverse step
  Δθ = J⁺Δy (damped least squares, a few Gauss–Newton iterations on the learned
  model so that a finite step is realised, not just its first-order part).  For
  n > 2 joints the inverse is not unique: the pseudo-inverse picks the
  minimum-norm joint step, and an optional secondary motion is projected into
  the null space (I − J⁺J).
* **pushed group j → pushing group i** (:class:`PushMap`): while i pushes j
  (the mode in which j moves at the tip), the displacements obey
  Δy(j) = P(x) Δy(i), x = [y(i); y(j)] — a contact Jacobian that depends on the
  contact geometry (a disc pushing a box face: P = [1, 0]; at a corner the
  contact normal tilts it).  The displacement transform of III.11 is its
  minimum-norm inverse Δy(i) = P(x)⁺ Δy(j); :class:`MotionMappings` chains the
  links down to Δθ.

Choice of function approximators (the paper uses a small neural network):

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

FORMAT_VERSION = 1
_TRIG_MAX_FEATURES = 729  # 3**6


# ---------------------------------------------------------------------------- helpers
def _matrix(a, name: str, cols: int | None = None) -> np.ndarray:
    try:
        arr = np.asarray(a, dtype=float)
    except (TypeError, ValueError):
        raise InvalidInputError(f"{name} must be numbers") from None
    if arr.ndim == 1:
        arr = arr[:, None] if cols == 1 else arr[None, :]
    if arr.ndim != 2 or (cols is not None and arr.shape[1] != cols):
        raise InvalidInputError(f"{name} must be a 2-D array" + ("" if cols is None else f" with {cols} columns"))
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{name} must be finite (no NaN or infinity)")
    return arr


def _vector(v, name: str, size: int) -> np.ndarray:
    try:
        arr = np.asarray(v, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise InvalidInputError(f"{name} must be a vector of numbers") from None
    if arr.shape != (size,):
        raise InvalidInputError(f"{name} must have {size} entries, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{name} must be finite (no NaN or infinity)")
    return arr


def _ridge_gcv(Phi: np.ndarray, Y: np.ndarray, lambdas=None) -> tuple[np.ndarray, float]:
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


def _damped_pinv_solve(J: np.ndarray, e: np.ndarray, damping: float) -> np.ndarray:
    """Minimum-norm (damped least-squares) solution of J x = e.

    λ² = (damping · σ_max(J))², so the damping is relative: it only matters near a
    singularity, where it bounds the step instead of letting J⁺ blow up.
    """
    JJ = J @ J.T
    lam2 = (damping**2) * max(float(np.linalg.eigvalsh(JJ)[-1]) if JJ.size else 0.0, 1e-300)
    return J.T @ np.linalg.solve(JJ + lam2 * np.eye(JJ.shape[0]), e)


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
    damping : relative damping of the pseudo-inverse (see :func:`_damped_pinv_solve`).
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
        theta = _matrix(theta, "theta")
        y = _matrix(y, "y", None if np.ndim(y) == 2 else 1)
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
        W, lam = _ridge_gcv(phi, y)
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
        th = _matrix(theta, "theta", self.n_joints_)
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
        th = _matrix(theta, "theta", self.n_joints_)
        _, d = self._features(th, deriv=True)
        J = np.einsum("knp,pd->kdn", d, self.W_)
        return J[0] if single else J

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
        theta = _vector(theta, "theta", self.n_joints_)
        dy = _vector(dy, "dy", self.n_outputs_)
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
                lo = _vector(lo, "bounds lo", self.n_joints_)
                hi = _vector(hi, "bounds hi", self.n_joints_)
                if np.any(lo > hi):
                    raise InvalidInputError("bounds must have lo <= hi")
        target = self.predict(theta) + dy
        free = np.ones(self.n_joints_, dtype=bool)
        dth = np.zeros(self.n_joints_)
        for _ in range(self.n_joints_ + 1):
            for _ in range(max(it, 1)):
                cur = theta + dth
                e = target - self.predict(cur)
                if not free.any():
                    break
                dth[free] += _damped_pinv_solve(self.jacobian(cur)[:, free], e, self.damping)
            if null_space is not None:
                z = _vector(null_space, "null_space", self.n_joints_)
                J = self.jacobian(theta + dth)[:, free]
                zf = z[free]
                dth[free] += zf - _damped_pinv_solve(J, J @ zf, self.damping)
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
    base = np.stack([np.ones_like(c), c, s], axis=2)       # (N, n, 3)
    dbase = np.stack([np.zeros_like(c), -s, c], axis=2)    # d/dθ_k of base[:, k]
    phi = np.ones((N, 1))
    for k in range(n):
        phi = (phi[:, :, None] * base[:, k, None, :]).reshape(N, -1)
    if not deriv:
        return phi, None
    d = np.empty((N, n, 3**n))
    for j in range(n):
        f = np.ones((N, 1))
        for k in range(n):
            b = dbase[:, k] if k == j else base[:, k]
            f = (f[:, :, None] * b[:, None, :]).reshape(N, -1)
        d[:, j] = f
    return phi, d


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

    def fit(self, x, du, dv) -> "PushMap":
        """Fit on contexts ``x`` (N, d_i + d_j), pusher steps ``du`` (N, d_i), pushed steps ``dv`` (N, d_j).

        ``x`` is the configuration before the step: [y(i)(t−1); y(j)(t−1)].

        Returns
        -------
        self

        Raises
        ------
        InvalidInputError : shapes disagree, fewer than 3 samples, NaN/inf.
        """
        X = _matrix(x, "x")
        du = _matrix(du, "du")
        dv = _matrix(dv, "dv")
        if not (len(X) == len(du) == len(dv)):
            raise InvalidInputError("x, du and dv must have the same number of rows")
        if len(X) < 3:
            raise InvalidInputError("need at least 3 pushing steps")
        if X.shape[1] != du.shape[1] + dv.shape[1]:
            raise InvalidInputError("x must be [y(pusher); y(pushed)]")
        self.d_i_, self.d_j_ = du.shape[1], dv.shape[1]
        self.X_, self.du_, self.dv_ = X.copy(), du.copy(), dv.copy()
        self.x_mean_ = X.mean(0)
        sd = X.std(0)
        self.x_scale_ = np.where(sd > 1e-12, sd, 1.0)
        self.Z_ = (X - self.x_mean_) / self.x_scale_
        self.u2_ = float(np.mean(np.sum(du**2, axis=1))) or 1.0
        self.P_global_, self.scale_ = _robust_linear(du, dv)       # (d_j, d_i), residual scale
        self.bandwidth_ = self._select_bandwidth()
        res = dv - np.einsum("nji,ni->nj", self._local_P(self.Z_, self.bandwidth_), du)
        self.rmse_ = float(np.sqrt(np.mean(res**2)))
        return self

    def _weights(self, Zq: np.ndarray, h: float) -> np.ndarray:
        if np.isinf(h):
            return np.ones((len(Zq), len(self.Z_)))
        d2 = ((Zq[:, None, :] - self.Z_[None, :, :]) ** 2).sum(-1)
        return np.exp(-0.5 * d2 / h**2)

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
        uu = np.einsum("ni,nk->nik", du, du)
        uv = np.einsum("ni,nj->nij", du, dv)
        W = K
        P = None
        for it in range(4):
            if it > 0:
                e = np.linalg.norm(dv[None] - np.einsum("qji,ni->qnj", P, du), axis=2)
                scale = np.maximum(1.4826 * _weighted_median(e, K), self.scale_)
                W = K * np.clip(1.0 - (e / (4.685 * scale[:, None])) ** 2, 0.0, None) ** 2
            A = np.einsum("qn,nik->qik", W, uu) + lam * np.eye(self.d_i_)[None]
            B = np.einsum("qn,nij->qij", W, uv) + lam * self.P_global_.T[None]
            P = np.transpose(np.linalg.solve(A, B), (0, 2, 1))
        return P

    def _local_P(self, Zq: np.ndarray, h: float) -> np.ndarray:
        return self._solve_P(self._weights(Zq, h))

    def _select_bandwidth(self) -> float:
        """Leave-one-out choice of the kernel width (over a deterministic subset beyond 400 rows)."""
        N = len(self.Z_)
        idx = np.arange(N) if N <= 400 else np.linspace(0, N - 1, 400).astype(int)
        best = (np.inf, self.bandwidths[-1])
        for h in self.bandwidths:
            W = self._weights(self.Z_[idx], h)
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
        X = _matrix(x, "x", self.d_i_ + self.d_j_)
        P = self._local_P((X - self.x_mean_) / self.x_scale_, self.bandwidth_)
        return P[0] if single else P

    def forward(self, x, du) -> np.ndarray:
        """Predicted pushed displacement Δy(j) = P(x) Δy(i) for one x and pusher step du."""
        du = _vector(du, "du", self.d_i_)
        return self.jacobian(_vector(x, "x", self.d_i_ + self.d_j_)) @ du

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
        dv = _vector(dv, "dv", self.d_j_)
        P = self.jacobian(_vector(x, "x", self.d_i_ + self.d_j_))
        return _damped_pinv_solve(P, dv, self.damping)

    def support(self, x) -> float:
        """Kernel weight of the training data at x (effective number of nearby pushing steps)."""
        self._require()
        z = (_vector(x, "x", self.d_i_ + self.d_j_) - self.x_mean_) / self.x_scale_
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
            pm.fit(a["X"], a["du"], a["dv"])
            return pm
        except ModelFormatError:
            raise
        except (KeyError, ValueError, TypeError, IndexError, InvalidInputError) as exc:
            raise ModelFormatError(f"not a valid PushMap: {exc}") from None


def _weighted_median(e: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Row-wise weighted median of e (Q, N) with weights w (Q, N)."""
    order = np.argsort(e, axis=1)
    es = np.take_along_axis(e, order, axis=1)
    cw = np.cumsum(np.take_along_axis(w, order, axis=1), axis=1)
    half = 0.5 * cw[:, -1:]
    idx = np.argmax(cw >= half, axis=1)
    return es[np.arange(len(e)), idx]


def _robust_linear(du: np.ndarray, dv: np.ndarray, iters: int = 30) -> tuple[np.ndarray, float]:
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


# ---------------------------------------------------------------------------- chain
class MotionMappings:
    """All motion mappings of a discovered structure, and the chained transform III.11.

    Parameters
    ----------
    kinematic : keyword arguments for :class:`KinematicMap`.
    push : keyword arguments for :class:`PushMap`.
    min_push_steps : pushing steps a chain link needs to be fitted.
    interior_only : fit each link on the steps inside push streaks (pushing before and
        after), when there are ``min_push_steps`` of them.

    Attributes
    ----------
    groups_, chain_ : copied from the discovery.
    kin_ : KinematicMap of θ → Y1 (None without joint angles).
    push_ : {(pusher, pushed): PushMap}.

    Examples
    --------
    >>> mm = MotionMappings()
    >>> mm.kin_ is None
    True
    """

    def __init__(self, *, kinematic: dict | None = None, push: dict | None = None,
                 min_push_steps: int = 5, interior_only: bool = True) -> None:
        self.kinematic = dict(kinematic or {})
        self.push = dict(push or {})
        if not isinstance(min_push_steps, int) or min_push_steps < 3:
            raise InvalidInputError("min_push_steps must be an integer >= 3")
        self.min_push_steps = min_push_steps
        self.interior_only = bool(interior_only)
        self.kin_: KinematicMap | None = None
        self.push_: dict[tuple[int, int], PushMap] = {}
        self.groups_: list[list[int]] = []
        self.chain_: list[tuple[int, int]] = []

    def fit(self, discovery) -> "MotionMappings":
        """Fit θ → Y1 on every stored step with θ, and each chain link on its pushing steps.

        Parameters
        ----------
        discovery : a fitted :class:`planshift.modes.discovery.ModeDiscovery`.

        Returns
        -------
        self

        Raises
        ------
        NotFittedError : the discovery found no group yet.
        """
        groups = discovery.groups_
        if not groups:
            raise NotFittedError("the discovery has found no group yet")
        self.groups_ = [list(g) for g in groups]
        self.chain_ = [tuple(c) for c in discovery.chain_]
        data = discovery.all_data()
        self.kin_ = None
        if "theta" in data:
            th = np.concatenate([data["theta"], data["theta_prev"]])
            yy = np.concatenate([data["y"], data["y_prev"]])
            ok = np.all(np.isfinite(th), axis=1)
            # the same sample appears as y(t) of one record and y_prev of the next: keep one
            th, yy = th[ok], yy[ok][:, self.groups_[0]]
            _, uniq = np.unique(np.round(th, 12), axis=0, return_index=True)
            uniq = np.sort(uniq)
            if len(uniq) >= 2 * th.shape[1] + 1:
                self.kin_ = KinematicMap(**self.kinematic).fit(th[uniq], yy[uniq])
        self.push_ = {}
        mode_groups = discovery.mode_groups_
        lab = data["mode"]
        ep = data["episode"]
        same_prev = np.r_[False, ep[1:] == ep[:-1]]
        same_next = np.r_[ep[1:] == ep[:-1], False]
        for p, h in self.chain_:
            modes = [m for m, gs in enumerate(mode_groups) if p in gs and h in gs]
            sel = np.isin(lab, modes)
            if self.interior_only:
                # a step inside a push streak: contact held before and after it, so the
                # contact relation holds over the whole step (the first step of a push
                # covers a gap, the last one slides off)
                inner = sel & np.r_[False, sel[:-1]] & same_prev & np.r_[sel[1:], False] & same_next
                if np.count_nonzero(inner) >= self.min_push_steps:
                    sel = inner
            if np.count_nonzero(sel) < self.min_push_steps:
                continue
            yp, y = data["y_prev"][sel], data["y"][sel]
            ci, cj = self.groups_[p], self.groups_[h]
            x = np.concatenate([yp[:, ci], yp[:, cj]], axis=1)
            self.push_[(p, h)] = PushMap(**self.push).fit(x, y[:, ci] - yp[:, ci], y[:, cj] - yp[:, cj])
        return self

    def _pusher_of(self, g: int) -> int | None:
        for p, h in self.chain_:
            if h == g:
                return p
        return None

    def transform(self, group: int, dy, y, *, to_group: int = 0) -> np.ndarray:
        """Displacement of ``to_group`` that realises ``dy`` of ``group`` at observation ``y`` (III.11).

        Walks down the chain: Δy(i) = P_ij⁺ Δy(j) at each link.

        Parameters
        ----------
        group : group whose displacement is desired.
        dy : (|group|,) desired displacement.
        y : (ℓ,) current observation.
        to_group : a group below ``group`` in the chain (default Y1).

        Returns
        -------
        (|to_group|,) displacement.

        Raises
        ------
        InvalidInputError : unknown group, ``to_group`` not below ``group``, bad vectors.
        NotFittedError : a link of the chain has no mapping (too few pushing steps).
        """
        if not self.groups_:
            raise NotFittedError("MotionMappings is not fitted")
        if not (0 <= group < len(self.groups_)) or not (0 <= to_group < len(self.groups_)):
            raise InvalidInputError("unknown group")
        ell = max(v for g in self.groups_ for v in g) + 1
        y = np.asarray(y, dtype=float).reshape(-1)
        if y.size < ell:
            raise InvalidInputError(f"y must have at least {ell} entries")
        y = _vector(y, "y", y.size)
        d = _vector(dy, "dy", len(self.groups_[group]))
        g = group
        while g != to_group:
            p = self._pusher_of(g)
            if p is None:
                raise InvalidInputError(f"group {to_group} is not below group {group} in the chain")
            pm = self.push_.get((p, g))
            if pm is None:
                raise NotFittedError(f"no mapping from group {g} to group {p} (too few pushing steps)")
            x = np.concatenate([y[self.groups_[p]], y[self.groups_[g]]])
            d = pm.transform(x, d)
            g = p
        return d

    def to_theta(self, group: int, dy, y, theta, **kwargs) -> np.ndarray:
        """Joint step realising ``dy`` of ``group``: III.11 down to Y1, then the inverse kinematics.

        Extra keyword arguments go to :meth:`KinematicMap.inverse_step`.

        Raises
        ------
        NotFittedError : no kinematic map (no joint angles were logged) or a missing link.
        InvalidInputError : see :meth:`transform`.
        """
        if self.kin_ is None:
            raise NotFittedError("no kinematic map: the discovery saw no joint angles")
        d1 = self.transform(group, dy, y, to_group=0)
        return self.kin_.inverse_step(theta, d1, **kwargs)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Plain arrays (npz-safe, no pickle); keys are prefixed ``kin.`` and ``push.<i>.<j>.``."""
        if not self.groups_:
            raise NotFittedError("MotionMappings is not fitted")
        lens = np.array([len(g) for g in self.groups_], dtype=np.int64)
        out = {"format_version": np.array(FORMAT_VERSION), "kind": np.array("MotionMappings"),
               "group_lens": lens, "group_vars": np.array([v for g in self.groups_ for v in g], np.int64),
               "chain": np.array(self.chain_, dtype=np.int64).reshape(-1, 2),
               "links": np.array(sorted(self.push_), dtype=np.int64).reshape(-1, 2),
               "min_push_steps": np.array(self.min_push_steps),
               "interior_only": np.array(self.interior_only)}
        if self.kin_ is not None:
            out.update({f"kin.{k}": v for k, v in self.kin_.to_arrays().items()})
        for (p, h), pm in self.push_.items():
            out.update({f"push.{p}.{h}.{k}": v for k, v in pm.to_arrays().items()})
        return out

    @classmethod
    def from_arrays(cls, a: Mapping[str, np.ndarray]) -> "MotionMappings":
        """Rebuild from :meth:`to_arrays`.

        Raises
        ------
        ModelFormatError : wrong kind/version or inconsistent arrays.
        """
        try:
            if int(np.asarray(a["format_version"])) != FORMAT_VERSION or str(np.asarray(a["kind"])) != "MotionMappings":
                raise ModelFormatError("not MotionMappings of format version 1")
            mm = cls(min_push_steps=int(np.asarray(a["min_push_steps"])),
                     interior_only=bool(np.asarray(a["interior_only"])))
            lens = np.asarray(a["group_lens"], np.int64)
            vars_ = np.asarray(a["group_vars"], np.int64)
            if lens.sum() != vars_.size:
                raise ModelFormatError("MotionMappings groups are inconsistent")
            off = np.concatenate([[0], np.cumsum(lens)])
            mm.groups_ = [vars_[off[k]:off[k + 1]].tolist() for k in range(len(lens))]
            mm.chain_ = [tuple(int(v) for v in c) for c in np.asarray(a["chain"], np.int64).reshape(-1, 2)]
            kin = {k[4:]: v for k, v in a.items() if k.startswith("kin.")}
            mm.kin_ = KinematicMap.from_arrays(kin) if kin else None
            for p, h in np.asarray(a["links"], np.int64).reshape(-1, 2):
                pre = f"push.{p}.{h}."
                mm.push_[(int(p), int(h))] = PushMap.from_arrays(
                    {k[len(pre):]: v for k, v in a.items() if k.startswith(pre)})
            return mm
        except ModelFormatError:
            raise
        except (KeyError, ValueError, TypeError, IndexError, InvalidInputError) as exc:
            raise ModelFormatError(f"not valid MotionMappings: {exc}") from None
