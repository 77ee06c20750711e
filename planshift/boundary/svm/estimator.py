"""Mode boundaries: the Gaussian-kernel Lagrangian SVM of paper III-C.

For two neighbouring modes i < j the boundary database B_ij (III.6) holds
feature vectors x = [y(k); y(l)] labelled d = +1 (mode i, the lower one) or
d = -1 (mode j).  :class:`BoundarySVM` learns the discrimination function

    F(x) = sum_k d_k w_k K(x, a_k) + b^2 sum_k d_k w_k            (III.12 + offset)

with K the Gaussian kernel (III.7) and w the solution of the Lagrangian-SVM
dual (III.9-III.10), solved by OSQP through its own interface
(:mod:`planshift.boundary.svm.qp`).  F > 0 means mode i, F < 0 mode j, F = 0 is the
boundary that the boundary-curve (III-E) and via-point (III-G) NLPs use through
:meth:`BoundarySVM.casadi_function`.

What we add to the paper, and why:

* **Speed** -- a dense kernel QP on all of B_ij costs O(n^3).  Only points
  with margin d_k F(a_k) < 1 carry dual weight, so with more than
  ``max_points`` points the QP is solved in rounds on a working set
  (:mod:`planshift.boundary.svm.working_set`): a stratified, class-balanced importance
  sample first, then the points the previous F puts inside the margin (if
  they are too many: those nearest F = 0, and a weighted sample of the
  rest), plus a few weighted anchors.  When everything that can carry weight fits, the
  answer is *certified* optimal for the paper's QP on all points
  (``reduction_["certified"]``); otherwise it is the QP of an unbiased,
  importance-weighted subsample, and ``reduction_`` says how many left-out
  points still violate their margin.
* **Unbalanced modes** -- ``class_weight="balanced"`` puts c = n / (2 n_class)
  into the diagonal 1/(nu c_k) of Q, so each mode weighs the same in the loss
  however few mode-j points there are (unweighted, the paper's plain LSVM lost
  4-6 points of balanced accuracy on the shell sets).
* **sigma, nu** -- chosen by held-out balanced accuracy
  (:mod:`planshift.boundary.svm.selection`) unless given.
* **Scaling** -- features are centred and divided by one common length
  (:mod:`planshift.boundary.svm.kernel`); sigma is in those scaled units.
* **Offset** -- III.12 as printed has no offset, but III.10's e e^T term is
  exactly the LSVM offset; F includes it (:mod:`planshift.boundary.svm.qp`).
"""
from __future__ import annotations

import inspect

import numpy as np

from planshift.errors import InvalidInputError, ModelFormatError, NotFittedError
from planshift.boundary.svm.core import class_weights, fit_dual_path
from planshift.boundary.svm.kernel import (FeatureScaler, kernel_expansion,
                                  kernel_expansion_gradient)
from planshift.boundary.svm.qp import LSVMSolution
from planshift.boundary.svm.selection import Selection, balanced_accuracy, select_hyperparameters
from planshift.threads import serial_blas

MODEL_FORMAT = "planshift.BoundarySVM"
MODEL_VERSION = 1

# Fewer points than this in a mode and there is no boundary to speak of.
MIN_POINTS_PER_CLASS = 5


def _as_features(X, n_features: int | None = None, what: str = "X") -> np.ndarray:
    """Validate and convert a feature array; raise loudly on anything odd."""
    try:
        A = np.asarray(X, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{what} must be a numeric array: {exc}") from exc
    if A.ndim == 1 and n_features is not None and A.shape[0] == n_features:
        A = A[None, :]
    if A.ndim != 2:
        raise InvalidInputError(f"{what} must be 2-D (n_points, n_features), got shape {A.shape}")
    if A.shape[1] == 0:
        raise InvalidInputError(f"{what} has no features")
    if n_features is not None and A.shape[1] != n_features:
        raise InvalidInputError(f"{what} has {A.shape[1]} features, the model was fitted on {n_features}")
    bad = ~np.isfinite(A)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise InvalidInputError(f"{what} has a non-finite value ({A[r, c]}) at row {r}, column {c}")
    return A


def _as_labels(d, n: int) -> np.ndarray:
    try:
        y = np.asarray(d)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"d must be an array of +1/-1: {exc}") from exc
    if y.dtype == bool or y.ndim != 1 or y.shape[0] != n:
        raise InvalidInputError(f"d must be a 1-D array of +1/-1 with {n} entries, got shape {y.shape}"
                                f" and dtype {y.dtype}")
    try:
        y = y.astype(float)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"d must be numeric +1/-1: {exc}") from exc
    if not np.all(np.isfinite(y)):
        raise InvalidInputError("d has a non-finite value")
    if not np.all((y == 1.0) | (y == -1.0)):
        bad = y[(y != 1.0) & (y != -1.0)][0]
        raise InvalidInputError(f"d must contain only +1 (mode i) and -1 (mode j), found {bad}")
    return y


class BoundarySVM:
    """Gaussian-kernel Lagrangian SVM for the boundary between modes i < j.

    Parameters
    ----------
    sigma : float or None
        Kernel width of III.7 in scaled units; None = choose by validation.
    nu : float or None
        nu of III.10 (plays the role of C); None = choose by validation.
    class_weight : "balanced", None or {1: a, -1: b}
        Per-mode loss weights (diagonal of Q).  "balanced" (default) weighs
        the modes equally however few mode-j points there are.
    max_points : int or None
        At most this many points go into the QP (:mod:`planshift.boundary.svm.working_set`).
        The working set itself is as large as the set of points that can carry
        dual weight -- a few hundred on the paper's boundary data -- and only
        when that exceeds the cap is it subsampled (those nearest the zero
        set kept, the rest importance-weighted).  400 was measured to keep
        held-out balanced accuracy within 0.3 points of the 1000-point cap on
        the shell sets at a sixth of the time (bench/README.md).  None = all
        points (the paper's exact QP, O(n^3)).
    near_fraction : float in [0, 1]
        When candidates are subsampled, the share of each mode's budget kept
        nearest the zero set of F with weight 1 (the rest is an
        importance-weighted uniform sample); 0 = uniform subsampling.  Used by
        the hyperparameter search and the final fit alike.
    scaling : "isotropic", "standard" or "none"
        Feature scaling (:class:`planshift.boundary.svm.kernel.FeatureScaler`).
    bias_scale : float
        b in Q = I/nu + D(K + b^2 ee^T)D; 1 is the paper's III.10.
    cv_folds : int
        Folds of the stratified cross-validation that chooses sigma, nu
        (1 = a single held-out split of ``validation_fraction``).
    validation_fraction : float
        Share of each mode held out when ``cv_folds`` = 1.
    sigma_grid, nu_grid : sequences or None
        Search grids (defaults in :mod:`planshift.boundary.svm.selection`).
    tol : float
        OSQP eps_abs = eps_rel.
    kkt_tol : float
        Required natural KKT residual of the dual (margin units).
    max_iter : int
        OSQP iteration limit per call.
    polish : bool
        OSQP polishing.
    search : "nystroem" or "exact"
        How the (sigma, nu) grid is ranked (:mod:`planshift.boundary.svm.selection`):
        by the low-rank primal of :mod:`planshift.boundary.svm.nystrom` (default) or
        by working-set OSQP fits.  The final fit is the OSQP dual either way.
    random_state : int
        Seed of the numpy Generator used for the split and the subsampling.

    Attributes (after fit)
    ----------------------
    sigma_, nu_ : float
        The values used.
    scaler_ : FeatureScaler
    support_ : (k,) int array
        Training rows kept as support vectors (the a_k with w_k > 0).
    support_vectors_ : (k, p) array
        Those a_k, in the original units.
    dual_coef_ : (k,) array
        d_k w_k.
    intercept_ : float
        The offset b^2 sum d_k w_k.
    status_ : LSVMSolution
        The final OSQP solve with its KKT check (``status_.is_optimal()``).
        None on a model loaded with :meth:`from_arrays`.
    selection_ : Selection
        How sigma and nu were chosen, with the grid scores.
    reduction_ : dict
        n_points, n_working (points in the final QP), subsampled, rounds,
        certified (the optimum of the full QP on all points, within kkt_tol),
        n_support, left_out_violating / left_out_max_violation (left-out
        training points whose margin d F < 1: what the reduction cost).
    n_features_in_ : int

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> X = rng.uniform(-1, 1, size=(300, 2))
    >>> d = np.where(np.hypot(*X.T) < 0.5, -1, 1)
    >>> svm = BoundarySVM(sigma=0.5, nu=100.0).fit(X, d)
    >>> int(svm.predict([[0.0, 0.0]])[0]), int(svm.predict([[0.9, 0.9]])[0])
    (-1, 1)
    """

    def __init__(self, *, sigma=None, nu=None, class_weight="balanced", max_points=400,
                 near_fraction=0.5, scaling="isotropic", bias_scale=1.0, cv_folds=1,
                 validation_fraction=0.25,
                 sigma_grid=None, nu_grid=None, tol=1e-4, kkt_tol=1e-3, max_iter=10000,
                 polish=True, search="nystroem", random_state=0):
        self.sigma = sigma
        self.nu = nu
        self.class_weight = class_weight
        self.max_points = max_points
        self.near_fraction = near_fraction
        self.scaling = scaling
        self.bias_scale = bias_scale
        self.cv_folds = cv_folds
        self.validation_fraction = validation_fraction
        self.sigma_grid = sigma_grid
        self.nu_grid = nu_grid
        self.tol = tol
        self.kkt_tol = kkt_tol
        self.max_iter = max_iter
        self.polish = polish
        self.search = search
        self.random_state = random_state

    # ------------------------------------------------------------------ params
    def get_params(self, deep: bool = True) -> dict:
        """Constructor parameters (scikit-learn convention)."""
        names = [p for p in inspect.signature(type(self).__init__).parameters if p != "self"]
        return {k: getattr(self, k) for k in names}

    def set_params(self, **params) -> "BoundarySVM":
        """Set constructor parameters; returns self."""
        valid = self.get_params()
        for k, v in params.items():
            if k not in valid:
                raise InvalidInputError(f"unknown parameter {k!r} for BoundarySVM")
            setattr(self, k, v)
        return self

    def _check_params(self) -> None:
        for name in ("sigma", "nu"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, (int, float, np.floating, np.integer))
                                      and np.isfinite(v) and v > 0):
                raise InvalidInputError(f"{name} must be a positive finite number or None, got {v!r}")
        if self.max_points is not None and (int(self.max_points) != self.max_points
                                            or self.max_points < 2 * MIN_POINTS_PER_CLASS):
            raise InvalidInputError(f"max_points must be an integer >= {2 * MIN_POINTS_PER_CLASS} or None")
        try:
            near_ok = 0.0 <= float(self.near_fraction) <= 1.0
        except (TypeError, ValueError):
            near_ok = False
        if not near_ok:
            raise InvalidInputError(f"near_fraction must lie in [0, 1], got {self.near_fraction!r}")
        if not (0.0 < float(self.validation_fraction) < 1.0):
            raise InvalidInputError("validation_fraction must lie in (0, 1)")
        if int(self.cv_folds) != self.cv_folds or not 1 <= self.cv_folds <= 20:
            raise InvalidInputError("cv_folds must be an integer in 1..20")
        if not (np.isfinite(self.bias_scale) and self.bias_scale > 0):
            raise InvalidInputError("bias_scale must be positive and finite")
        for name in ("tol", "kkt_tol"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise InvalidInputError(f"{name} must be positive and finite")
        if int(self.max_iter) < 1:
            raise InvalidInputError("max_iter must be >= 1")

    def _solver_options(self) -> dict:
        return {"eps": float(self.tol), "kkt_tol": float(self.kkt_tol),
                "max_iter": int(self.max_iter), "polish": bool(self.polish)}

    # --------------------------------------------------------------------- fit
    @serial_blas
    def fit(self, X, d, *, progress=None) -> "BoundarySVM":
        """Learn F from B_ij.

        Parameters
        ----------
        X : (n, p) array
            Feature vectors a_k (concatenated observation groups).
        d : (n,) array of +1 (mode i, lower) / -1 (mode j)
        progress : callable(fraction) or None
            Told the fraction done after each sigma of the search and after the final fit.

        Returns
        -------
        self

        Raises
        ------
        InvalidInputError
            Not 2-D, non-finite values, labels other than +1/-1, only one mode
            present, or fewer than ``MIN_POINTS_PER_CLASS`` points in a mode;
            bad parameters.
        SolverError
            OSQP did not reach its tolerance (``.status`` is OSQP's status).
        """
        self._check_params()
        X = _as_features(X)
        y = _as_labels(d, X.shape[0])
        counts = {c: int(np.sum(y == c)) for c in (1.0, -1.0)}
        present = [c for c, k in counts.items() if k > 0]
        if len(present) < 2:
            raise InvalidInputError(
                f"only one mode present (all d = {int(present[0]):+d}); the boundary SVM "
                "needs points of both modes")
        for c, k in counts.items():
            if k < MIN_POINTS_PER_CLASS:
                raise InvalidInputError(
                    f"too few points: mode d = {int(c):+d} has {k}, at least "
                    f"{MIN_POINTS_PER_CLASS} are needed")
        rng = np.random.default_rng(self.random_state)
        scaler = FeatureScaler.fit(X, self.scaling)
        S = scaler.transform(X)
        max_points = None if self.max_points is None else int(self.max_points)
        selection = select_hyperparameters(
            S, y, sigma=self.sigma, nu=self.nu, sigma_grid=self.sigma_grid,
            nu_grid=self.nu_grid, class_weight=self.class_weight, cv_folds=int(self.cv_folds),
            validation_fraction=float(self.validation_fraction), max_points=max_points,
            bias_scale=float(self.bias_scale), solver_options=self._solver_options(), rng=rng,
            near_fraction=float(self.near_fraction), progress=progress, search=self.search)
        c = class_weights(y, self.class_weight)
        fit = fit_dual_path(S, y, c, selection.sigma, [selection.nu], max_points=max_points,
                            rng=rng, bias_scale=float(self.bias_scale),
                            solver_options=self._solver_options(),
                            near_fraction=float(self.near_fraction))[0]
        if progress is not None:
            progress(1.0)
        self.scaler_ = scaler
        self.sigma_ = float(selection.sigma)
        self.nu_ = float(selection.nu)
        self.selection_ = selection
        self.support_ = fit.support
        self._A = S[fit.support]
        self.support_vectors_ = X[fit.support]
        self.dual_coef_ = fit.coef
        self.intercept_ = fit.intercept
        self.status_ = fit.solution
        self.n_features_in_ = X.shape[1]
        self.reduction_ = self._reduction_report(y, fit)
        return self

    @staticmethod
    def _reduction_report(y, fit) -> dict:
        ws = fit.working_set
        return {"n_points": int(len(y)), "n_working": int(len(ws.index)),
                "subsampled": not bool(ws.exact), "rounds": int(fit.rounds),
                "certified": bool(fit.certified), "n_support": int(len(fit.support)),
                "left_out_violating": int(fit.left_out_violating),
                "left_out_max_violation": float(fit.left_out_max_violation)}

    # ------------------------------------------------------------- evaluation
    def _check_fitted(self) -> None:
        if not hasattr(self, "_A"):
            raise NotFittedError("BoundarySVM is not fitted; call fit() or from_arrays() first")

    def decision_function(self, X) -> np.ndarray:
        """F(x) of III.12 (with offset) for each row of X.

        Parameters
        ----------
        X : (m, p) array, or (p,) for one point

        Returns
        -------
        (m,) array; > 0 mode i, < 0 mode j.

        Raises
        ------
        NotFittedError, InvalidInputError (shape, non-finite)
        """
        self._check_fitted()
        X = _as_features(X, self.n_features_in_)
        S = self.scaler_.transform(X)
        return kernel_expansion(S, self._A, self.dual_coef_, self.sigma_, self.intercept_)

    def gradient(self, X) -> np.ndarray:
        """dF/dx in the original feature units, one row per point.

        Parameters
        ----------
        X : (m, p) array, or (p,)

        Returns
        -------
        (m, p) array.

        Raises
        ------
        NotFittedError, InvalidInputError
        """
        self._check_fitted()
        X = _as_features(X, self.n_features_in_)
        S = self.scaler_.transform(X)
        # chain rule through s = (x - mean) / scale
        return kernel_expansion_gradient(S, self._A, self.dual_coef_, self.sigma_) / self.scaler_.scale

    def predict(self, X) -> np.ndarray:
        """+1 (mode i) where F >= 0, else -1 (mode j); int array."""
        return np.where(self.decision_function(X) >= 0.0, 1, -1)

    def score(self, X, d) -> float:
        """Balanced accuracy on (X, d) -- the metric used to choose sigma, nu."""
        X = _as_features(X, getattr(self, "n_features_in_", None))
        y = _as_labels(d, X.shape[0])
        return balanced_accuracy(y, self.predict(X))

    # ---------------------------------------------------------------- casadi
    def casadi_expression(self, x):
        """F as a CasADi expression of a symbol ``x`` (SX or MX), one value per column.

        The kernel is written as a few matrix operations over all support
        vectors and all columns at once (``‖a‖² + ‖s‖² − 2 A s`` inside the
        exponential of III.7, then ``cᵀ K + b``, III.12): an MX graph of this
        has a handful of nodes whatever the number of support vectors, so a
        solver built from it (:mod:`planshift.boundary.nlp`) costs the same
        to build for 10 or 1,000 of them, and its derivatives are matrix
        products too.  (The squared distance by expansion differs from
        :meth:`decision_function`'s differences at round-off only: the scaled
        features are O(1).)

        Parameters
        ----------
        x : casadi.SX or casadi.MX of shape (p, N), p = ``n_features_in_``
            N points, one per column (N = 1: a column symbol).

        Returns
        -------
        casadi expression of the same type, shape (1, N).

        Raises
        ------
        NotFittedError, InvalidInputError (wrong shape)
        """
        import casadi as ca

        self._check_fitted()
        p = self.n_features_in_
        if x.shape[0] != p or x.shape[1] < 1:
            raise InvalidInputError(f"x must be a {p}xN CasADi symbol, got shape {x.shape}")
        n = x.shape[1]
        s = (x - ca.repmat(ca.DM(self.scaler_.mean), 1, n)) / ca.repmat(ca.DM(self.scaler_.scale), 1, n)
        k = self._A.shape[0]
        if k == 0:
            return self.intercept_ + 0 * s[0, :]
        # ‖s - a_j‖² = ‖a_j‖² + ‖s‖² - 2 a_j·s for every j and column as ONE product
        # [-2A | 1 | ‖a‖²] [s; ‖s‖²; 1]: a repmat of an MX row would be k nodes
        B = ca.DM(np.hstack([-2.0 * self._A, np.ones((k, 1)), np.sum(self._A * self._A, axis=1)[:, None]]))
        sq = ca.mtimes(B, ca.vertcat(s, ca.sum1(s * s), ca.DM.ones(1, n)))
        kern = ca.exp(-sq / (self.sigma_ * self.sigma_))
        return ca.mtimes(ca.DM(self.dual_coef_).T, kern) + self.intercept_

    def casadi_function(self, name: str = "F", symbolic: str = "SX"):
        """F as a ``casadi.Function`` x (p x 1) -> F(x) (1 x 1).

        Parameters
        ----------
        name : str
        symbolic : "SX" (fast for small models) or "MX" (compact for large ones)

        Returns
        -------
        casadi.Function; its value matches :meth:`decision_function` to ~1e-12.

        Raises
        ------
        NotFittedError, InvalidInputError

        Examples
        --------
        >>> rng = np.random.default_rng(1)
        >>> X = rng.uniform(-1, 1, size=(200, 2)); d = np.where(X[:, 0] > 0.2, -1, 1)
        >>> svm = BoundarySVM(sigma=0.7, nu=10.0).fit(X, d)
        >>> f = svm.casadi_function()
        >>> abs(float(f([0.1, 0.3])) - float(svm.decision_function([[0.1, 0.3]])[0])) < 1e-9
        True
        """
        import casadi as ca

        if symbolic not in ("SX", "MX"):
            raise InvalidInputError("symbolic must be 'SX' or 'MX'")
        self._check_fitted()
        x = getattr(ca, symbolic).sym("x", self.n_features_in_, 1)
        return ca.Function(name, [x], [self.casadi_expression(x)], ["x"], ["F"])

    # --------------------------------------------------------- serialisation
    def to_arrays(self) -> dict:
        """The fitted model as plain numpy arrays, floats and strings.

        Suitable for ``numpy.savez`` or JSON (``.tolist()``); never pickle.
        Support vectors are stored scaled, so a round trip is bit-exact.

        Returns
        -------
        dict with keys format, version, n_features, sigma, nu, bias_scale,
        intercept, support_vectors_scaled (k, p), dual_coef (k,), scaling,
        scale_mean (p,), scale_scale (p,).

        Raises
        ------
        NotFittedError
        """
        self._check_fitted()
        out = {
            "format": MODEL_FORMAT, "version": MODEL_VERSION,
            "n_features": int(self.n_features_in_), "sigma": float(self.sigma_),
            "nu": float(self.nu_), "bias_scale": float(self.bias_scale),
            "intercept": float(self.intercept_),
            "support_vectors_scaled": self._A.copy(), "dual_coef": self.dual_coef_.copy(),
        }
        out.update(self.scaler_.to_arrays())
        return out

    @classmethod
    def from_arrays(cls, d: dict) -> "BoundarySVM":
        """Rebuild a fitted model from :meth:`to_arrays` output (or a loaded npz).

        Parameters
        ----------
        d : mapping (a dict, or ``numpy.load(...)`` of a saved npz)

        Returns
        -------
        BoundarySVM, fitted (``status_`` is None: no solve happened here).

        Raises
        ------
        ModelFormatError
            Wrong format tag or version, missing keys, wrong shapes, non-finite numbers.
        """
        def get(key):
            try:
                return d[key]
            except (KeyError, TypeError) as exc:
                raise ModelFormatError(f"boundary SVM model: missing {key!r}") from exc

        if str(np.asarray(get("format"))) != MODEL_FORMAT:
            raise ModelFormatError(f"not a boundary SVM model (format {get('format')!r})")
        try:
            version = int(np.asarray(get("version")))
            p = int(np.asarray(get("n_features")))
            sigma = float(np.asarray(get("sigma")))
            nu = float(np.asarray(get("nu")))
            bias_scale = float(np.asarray(get("bias_scale")))
            intercept = float(np.asarray(get("intercept")))
            A = np.asarray(get("support_vectors_scaled"), dtype=float)
            coef = np.asarray(get("dual_coef"), dtype=float)
        except (TypeError, ValueError) as exc:
            raise ModelFormatError(f"boundary SVM model: {exc}") from exc
        if version != MODEL_VERSION:
            raise ModelFormatError(f"boundary SVM model version {version}, expected {MODEL_VERSION}")
        if A.ndim != 2 or A.shape[1] != p or coef.shape != (A.shape[0],) or p < 1:
            raise ModelFormatError("boundary SVM model: inconsistent shapes")
        scalars = np.array([sigma, nu, bias_scale, intercept])
        if not (np.all(np.isfinite(scalars)) and np.all(np.isfinite(A)) and np.all(np.isfinite(coef))
                and sigma > 0 and nu > 0 and bias_scale > 0):
            raise ModelFormatError("boundary SVM model: non-finite or out-of-range numbers")
        scaler = FeatureScaler.from_arrays(d)
        if scaler.mean.shape != (p,):
            raise ModelFormatError("boundary SVM model: scaler does not match n_features")
        model = cls(sigma=sigma, nu=nu, bias_scale=bias_scale, scaling=scaler.kind)
        model.scaler_ = scaler
        model.sigma_, model.nu_ = sigma, nu
        model._A, model.dual_coef_, model.intercept_ = A, coef, intercept
        model.support_vectors_ = A * scaler.scale + scaler.mean
        model.support_ = np.arange(A.shape[0])  # training rows are unknown after loading
        model.status_ = None
        model.selection_ = Selection(sigma, nu, "loaded")
        model.reduction_ = {}
        model.n_features_in_ = p
        return model

    def __repr__(self) -> str:
        params = ", ".join(f"{k}={v!r}" for k, v in self.get_params().items())
        return f"BoundarySVM({params})"


__all__ = ["BoundarySVM", "LSVMSolution", "MIN_POINTS_PER_CLASS", "MODEL_FORMAT", "MODEL_VERSION"]
