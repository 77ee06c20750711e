"""Motion mappings between groups as local linear models (paper III-D, III.11).

The paper trains a small neural network f̃_ij and uses the difference
Δy(i) = f̃_ij(y(j) + Δy(j)) − f̃_ij(y(j)) (III.11).  What III.11 needs is only
the local derivative of f̃ at the current configuration, so we estimate that
derivative directly: a Jacobian J fitted by weighted least squares to the
logged displacement pairs (Δy(j), Δy(i)) whose configurations are nearest to
the query (locally weighted regression).  Why:

* data efficiency — a few dozen pushes fit a local Jacobian; a network needs
  many more samples than the 80 mode-2 steps that babbling gives;
* no training loop, deterministic, and fitting is indexing a KD-tree (ms);
* any number of joints: for θ → hand the inverse is the damped least-squares
  step Δθ = Jᵀ(JJᵀ + λI)⁻¹Δy, the minimum-norm solution where the arm is
  redundant.

A global linear fit is the fallback where too few neighbours exist.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from planshift.errors import InvalidInputError, NotFittedError


class LocalJacobian:
    """Δout ≈ J(z) Δin, with J fitted on the ``k`` logged pairs nearest to z.

    Parameters
    ----------
    k : neighbours per query.
    ridge : Tikhonov term of the local least squares.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> z = rng.uniform(size=(200, 1)); din = rng.normal(size=(200, 1))
    >>> m = LocalJacobian().fit(z, din, 2 * din)
    >>> float(np.round(m.jacobian(z[0])[0, 0], 3))
    2.0
    """

    def __init__(self, *, k: int = 40, ridge: float = 1e-6) -> None:
        self.k = k
        self.ridge = ridge

    def fit(self, z, d_in, d_out) -> "LocalJacobian":
        z, d_in, d_out = (np.asarray(a, float) for a in (z, d_in, d_out))
        if z.ndim != 2 or d_in.ndim != 2 or d_out.ndim != 2 or not (len(z) == len(d_in) == len(d_out)):
            raise InvalidInputError("z, d_in, d_out must be 2-D with one row per sample")
        if not (np.all(np.isfinite(z)) and np.all(np.isfinite(d_in)) and np.all(np.isfinite(d_out))):
            raise InvalidInputError("mapping data must be finite")
        if len(z) < d_in.shape[1] + 1:
            raise InvalidInputError(f"need at least {d_in.shape[1] + 1} samples, got {len(z)}")
        self.scale_ = np.maximum(z.std(axis=0), 1e-9)
        self.z_, self.din_, self.dout_ = z, d_in, d_out
        self.tree_ = cKDTree(z / self.scale_)
        self.global_ = self._solve(d_in, d_out, np.ones(len(z)))
        return self

    def _solve(self, a, b, w):
        aw = a * w[:, None]
        return np.linalg.solve(aw.T @ a + self.ridge * np.eye(a.shape[1]), aw.T @ b).T

    def jacobian(self, z) -> np.ndarray:
        if not hasattr(self, "tree_"):
            raise NotFittedError("LocalJacobian is not fitted")
        z = np.asarray(z, float).reshape(-1)
        k = min(self.k, len(self.z_))
        dist, idx = self.tree_.query(z / self.scale_, k=k)
        idx = np.atleast_1d(idx)
        dist = np.atleast_1d(dist)
        a = self.din_[idx]
        if np.linalg.matrix_rank(a, tol=1e-9) < a.shape[1]:
            return self.global_
        h = max(float(np.median(dist)), 1e-9)
        w = np.exp(-(dist / h) ** 2)  # nearer pairs weigh more
        return self._solve(a, self.dout_[idx], w)

    def to_arrays(self) -> dict:
        return {"k": self.k, "ridge": self.ridge, "z": self.z_, "din": self.din_, "dout": self.dout_}

    @classmethod
    def from_arrays(cls, d: dict) -> "LocalJacobian":
        return cls(k=int(d["k"]), ridge=float(d["ridge"])).fit(d["z"], d["din"], d["dout"])


class KinematicMap:
    """θ → Y1 (the hand): forward displacement and its damped least-squares inverse."""

    def __init__(self, *, k: int = 40, damping: float = 1e-4) -> None:
        self.k = k
        self.damping = damping

    def fit(self, theta_prev, theta, hand_prev, hand) -> "KinematicMap":
        theta_prev = np.asarray(theta_prev, float)
        self.model_ = LocalJacobian(k=self.k).fit(theta_prev, np.asarray(theta) - theta_prev,
                                                  np.asarray(hand) - np.asarray(hand_prev))
        return self

    def jacobian(self, theta) -> np.ndarray:
        return self.model_.jacobian(theta)

    def dhand(self, theta, dtheta) -> np.ndarray:
        return self.jacobian(theta) @ np.asarray(dtheta, float)

    def dtheta(self, theta, dhand) -> np.ndarray:
        """The minimum-norm joint step realising ``dhand`` (III.11 down to U)."""
        j = self.jacobian(theta)
        dhand = np.asarray(dhand, float)
        return j.T @ np.linalg.solve(j @ j.T + self.damping * np.eye(j.shape[0]), dhand)

    def to_arrays(self) -> dict:
        return {"k": self.k, "damping": self.damping, "model": self.model_.to_arrays()}

    @classmethod
    def from_arrays(cls, d: dict) -> "KinematicMap":
        m = cls(k=int(d["k"]), damping=float(d["damping"]))
        m.model_ = LocalJacobian.from_arrays(d["model"])
        return m


class GroupMap:
    """Pushed group j → pusher group i: Δy(i) for a wished Δy(j) (III.11), conditioned on [y(i); y(j)]."""

    def __init__(self, *, k: int = 30) -> None:
        self.k = k

    def fit(self, y_low_prev, y_low, y_up_prev, y_up) -> "GroupMap":
        y_low_prev, y_up_prev = np.asarray(y_low_prev, float), np.asarray(y_up_prev, float)
        z = np.hstack([y_low_prev, y_up_prev])
        self.model_ = LocalJacobian(k=self.k).fit(z, np.asarray(y_up) - y_up_prev, np.asarray(y_low) - y_low_prev)
        return self

    def dlower(self, y_low, y_up, dy_up) -> np.ndarray:
        j = self.model_.jacobian(np.concatenate([np.ravel(y_low), np.ravel(y_up)]))
        return j @ np.asarray(dy_up, float).reshape(-1)

    def to_arrays(self) -> dict:
        return {"k": self.k, "model": self.model_.to_arrays()}

    @classmethod
    def from_arrays(cls, d: dict) -> "GroupMap":
        m = cls(k=int(d["k"]))
        m.model_ = LocalJacobian.from_arrays(d["model"])
        return m
