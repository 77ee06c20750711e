"""A learned boundary between neighbouring modes: its SVM and its curves per bin (III-C, III-E).

For modes i ⊂ j that differ by one pushed group, x = [y(pusher); y(pushed)].
The SVM's F separates them (F > 0: mode i).  For every discretised value of
the pushed group (bins of width ``bin_width``, III-E "for each discretized
y(j)"), the boundary in the pusher's space is parameterised by node curves
z_ij(s) — one per component — or by a point when the pusher's space is 1-D.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from planshift.boundary.fit import boundary_from_arrays, boundary_stats, fit_boundary
from planshift.errors import PlanshiftError, SolverError
from planshift.learning.reach import bin_centre, bin_label
from planshift.boundary.svm.estimator import BoundarySVM
from planshift.boundary.svm.kernel import kernel_expansion_cols, matvec
from planshift.mapping.adapters import GroupMap

# push_normal's memo: entries per boundary (a map's refit changes the key, so old
# entries are only dead weight; a bound keeps them few).
_NORMALS_MAX = 256


@dataclass
class Boundary:
    """Boundary between mode ``lower`` and mode ``upper`` (= lower + group ``pushed``)."""

    lower: int
    upper: int
    pusher: int
    pushed: int
    pusher_cols: list[int]
    pushed_cols: list[int]
    svm: BoundarySVM
    f_range: float
    bin_width: float
    curves: dict[str, list] = field(default_factory=dict)
    curve_errors: dict[str, str] = field(default_factory=dict)
    contacts: dict[str, np.ndarray] = field(default_factory=dict)  # mode-j pusher positions per bin
    contact_x: np.ndarray | None = None  # every mode-j sample x = [pusher; pushed]
    contact_dv: np.ndarray | None = None  # the pushed group's displacement in that step
    contact_du: np.ndarray | None = None  # the pusher's displacement in that step
    _fc: object = None
    _normals: dict = field(default_factory=dict, repr=False, compare=False)
    uid: str = field(default_factory=lambda: __import__("uuid").uuid4().hex)  # solver-cache key

    # -- F on x = [y(pusher); y(pushed)] ---------------------------------------------
    def x_of(self, y: np.ndarray) -> np.ndarray:
        return np.concatenate([y[self.pusher_cols], y[self.pushed_cols]])

    def F(self, x: np.ndarray) -> float:
        return float(self.svm.decision_function(np.asarray(x, float)[None, :])[0])

    def F_rows(self, X: np.ndarray) -> np.ndarray:
        """F (III.12) for each row of X (m, p) that the planner built itself — finite floats of the
        SVM's width — without ``decision_function``'s input checks (the same arithmetic, bit for bit;
        the via-point scans evaluate ~10-40 rows a call, where the checks were a fifth of the cost)."""
        svm = self.svm
        if not hasattr(svm, "_A"):  # not a fitted BoundarySVM: its own method says what is wrong
            return svm.decision_function(X)
        return kernel_expansion_cols(svm.scaler_.transform(X), self._svs_by_feature(), svm.dual_coef_,
                                     svm.sigma_, svm.intercept_)

    def _svs_by_feature(self) -> np.ndarray:
        """The SVM's expansion points by feature (p, n_sv), contiguous; kept per fit (a refit's
        new ``_A`` makes a new copy).  F_rows and F_line read them a feature at a time."""
        A = self.svm._A
        cols = self.__dict__.get("_F_cols")
        if cols is None or cols[0] is not A:
            cols = self._F_cols = (A, np.ascontiguousarray(A.T))
        return cols[1]

    def F_line(self, p0: np.ndarray, n: np.ndarray, rest: np.ndarray):
        """t ↦ F([p0 + t·n; rest]) for a 1-D array t: :meth:`F_rows` of those rows, bit for bit.

        The via-point projection evaluates F along one line a few times a plan.  On it the pushed
        group's features are the same in every row, so their squared differences to the support
        vectors are computed once for the line and added to every row (the same numbers, added in
        the same order: the pusher's features first, then each of the pushed group's), and the
        rows are not assembled and scaled as a matrix first: each pusher feature is
        ((p0_f + t·n_f) − mean_f) / scale_f, :meth:`F_rows`' arithmetic on each element.
        """
        svm = self.svm
        p0, n, rest = (np.asarray(v, float).reshape(-1) for v in (p0, n, rest))
        if not hasattr(svm, "_A"):  # not a fitted BoundarySVM: F_rows says what is wrong
            return lambda t: self.F_rows(np.column_stack([p0[None, :] + t[:, None] * n[None, :],
                                                          np.tile(rest, (len(t), 1))]))
        A, mean, scale, d = self._svs_by_feature(), svm.scaler_.mean, svm.scaler_.scale, len(p0)
        const = []
        for j in range(len(rest)):
            c = (rest[j] - mean[d + j]) / scale[d + j] - A[d + j]
            c *= c
            const.append(c)
        gain, coef, b0 = -1.0 / (svm.sigma_ * svm.sigma_), svm.dual_coef_, svm.intercept_

        def F(t):
            K = tmp = None
            for f in range(d):
                x = t * n[f]
                x += p0[f]
                x -= mean[f]
                x /= scale[f]
                if K is None:
                    K = np.subtract.outer(x, A[f])
                    K *= K
                else:
                    tmp = np.subtract.outer(x, A[f], out=tmp)
                    tmp *= tmp
                    K += tmp
            for c in const:
                K += c
            K *= gain
            np.exp(K, out=K)
            out = matvec(K, coef)
            out += b0
            return out
        return F

    def gradF(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(self.svm.gradient(np.asarray(x, float)[None, :])[0], float)

    def casadi(self):
        """F (III.12) as an SX ``casadi.Function`` of x = [y(pusher); y(pushed)], made once."""
        if self._fc is None:
            self._fc = self.svm.casadi_function()
        return self._fc

    # -- curves ---------------------------------------------------------------------------
    def fit_curves(self, X: np.ndarray, d: np.ndarray, *, n_nodes: int = 9, min_points: int = 4,
                   progress=None) -> None:
        """Fit z_ij(s) for every bin of the pushed group that holds enough mode-j data (III.21–III.24).

        ``progress(fraction)``, if given, is told the share of bins done after each bin.
        """
        nl = len(self.pusher_cols)
        if self.contact_x is None:
            self.contact_x = X[d < 0].copy()
        upper = X[:, nl:]
        labels = np.array([bin_label(u, self.bin_width) for u in upper])
        todo = sorted(set(labels[d < 0]))
        for k_bin, lab in enumerate(todo):
            if progress is not None and k_bin:
                progress(k_bin / len(todo))
            m = (labels == lab) & (d < 0)
            if m.sum() < min_points:
                continue
            centre = bin_centre(lab, self.bin_width)
            self.contacts[lab] = X[m, :nl].copy()
            try:
                # the SVM itself, not its SX Function: the NLPs are then built from its vectorised
                # kernel expansion, at a cost that does not grow with its support vectors
                parts = fit_boundary(self.svm, centre, X[m, :nl], n_nodes=n_nodes, f_range=self.f_range)
            except (SolverError, PlanshiftError) as exc:
                self.curve_errors[lab] = str(exc)
                continue
            # III-E's check: a curve whose nodes are not on F = 0 (|F| ≥ 5 % of F's range)
            # does not parameterise the boundary; it is rejected and reported, not kept
            bad = [p for p in parts if not p.ok]
            if bad:
                worst = max(p.rel_F_max for p in bad)
                self.curve_errors[lab] = f"rejected: node |F| up to {worst:.1%} of F's range"
                parts = [p for p in parts if p.ok]
            if parts:
                self.curves[lab] = parts

    def parts_near(self, y_pushed: np.ndarray) -> tuple[str, list]:
        """The curves of the bin nearest to the pushed group's value (Alg. II (b): k†)."""
        if not self.curves:
            raise PlanshiftError(f"boundary {self.lower}-{self.upper} has no fitted curve")
        y_pushed = np.asarray(y_pushed, float).reshape(-1)
        best = min(self.curves, key=lambda lab: float(np.linalg.norm(bin_centre(lab, self.bin_width) - y_pushed)))
        return best, self.curves[best]

    def contacts_now(self, y_pushed_now: np.ndarray, group_map) -> np.ndarray:
        """Every observed contact, moved to where the pushed group is now with the mapping (III.11):
        carried along as the mapping's contacts moved with their object (``follow_``, see
        :class:`planshift.mapping.adapters.GroupMap`)."""
        if self.contact_x is None or not len(self.contact_x):
            return np.empty((0, len(self.pusher_cols)))
        nl = len(self.pusher_cols)
        now = np.asarray(y_pushed_now, float).reshape(-1)
        # moved with the mapping's global linear fit: a local Jacobian extrapolates badly
        # over the long shifts between where a contact was seen and where the object is now
        X = self.contact_x
        follow = getattr(group_map, "follow_", None)
        if follow is None:  # a map without the follow slope: its P⁺
            return np.array([x[:nl] + group_map.dlower_global(now - x[nl:]) for x in X])
        return X[:, :nl] + (now[None, :] - X[:, nl:]) @ follow.T

    def supported(self, x: np.ndarray, radius: float = 0.08) -> bool:
        """Is there observed contact data within ``radius`` of x?  Where there is none, F
        extrapolates, and Algorithm I must not steer by its gradient."""
        if self.contact_x is None or not len(self.contact_x):
            return False
        return bool(np.min(np.linalg.norm(self.contact_x - np.ravel(x), axis=1)) <= radius)

    def set_contacts(self, y_prev: np.ndarray, y: np.ndarray) -> None:
        """Store the steps of mode j: where the pusher touched, and how both moved."""
        self.contact_x = np.hstack([y[:, self.pusher_cols], y[:, self.pushed_cols]])
        self.contact_du = y[:, self.pusher_cols] - y_prev[:, self.pusher_cols]
        self.contact_dv = y[:, self.pushed_cols] - y_prev[:, self.pushed_cols]

    def push_normal(self, group_map, dv: np.ndarray) -> np.ndarray:
        """Outward contact normal for a push that moves the pushed group by ``dv``: −P⁺dv, unit.

        Taken from the observed push, not from ∇F, which extrapolates where contacts are few.
        """
        sign = np.sign(np.asarray(dv, float))
        # It depends on dv only through its sign pattern (3^d_j of them) and on the map only
        # through its global fit, yet exploration asks it for every stored contact at every
        # choice (6,462 calls in a paper learn, each a damped pseudo-inverse): memoised on
        # exactly what the answer is computed from, so the answer is the same bits.
        key = None
        if type(group_map).dlower_global is GroupMap.dlower_global:
            P = np.asarray(group_map.P_global_, float)
            key = (P.shape, P.tobytes(), float(group_map.damping), sign.shape, sign.tobytes())
            hit = self._normals.get(key)
            if hit is not None:
                return hit.copy()
        d = group_map.dlower_global(sign)
        out = -d / (np.linalg.norm(d) + 1e-12)
        if key is not None:
            if len(self._normals) >= _NORMALS_MAX:
                self._normals.clear()
            self._normals[key] = out.copy()
        return out

    def label_of(self, y: np.ndarray, *, s_step: float = 1.0) -> tuple[str, str]:
        """Identification (ℓ_s, ℓ_y) of a transition observed at y (III.27–III.28)."""
        y_pushed = y[self.pushed_cols]
        lab_y = bin_label(y_pushed, self.bin_width)
        try:
            _, parts = self.parts_near(y_pushed)
        except PlanshiftError:
            return "c0:0", lab_y
        p = y[self.pusher_cols]
        # one nearest-point search per curve (it was run twice for the chosen one)
        ss = [float(part.closest_s(p)) for part in parts]
        best = min(range(len(parts)), key=lambda c: float(np.linalg.norm(parts[c].z(ss[c]) - p)))
        s = ss[best]
        return f"c{best}:{int(round(s / s_step))}", lab_y

    def stats(self) -> dict:
        per_bin = {lab: boundary_stats(parts) for lab, parts in sorted(self.curves.items())}
        max_rel = max((st["max_rel_F"] for st in per_bin.values()), default=None)
        return {
            "lower": self.lower, "upper": self.upper, "pusher": self.pusher, "pushed": self.pushed,
            "svm": {"n_support": int(len(self.svm.support_)), "sigma": float(self.svm.sigma_), "nu": float(self.svm.nu_)},
            "f_range": self.f_range,
            "curves": {"bins": len(per_bin), "max_rel_F_at_nodes": max_rel,
                       "E_int_total": float(sum(st["E_int_total"] for st in per_bin.values())),
                       "all_nodes_within_5pct": bool(all(st["ok"] for st in per_bin.values())),
                       "per_bin": per_bin, "failed_bins": self.curve_errors},
        }

    # -- serialisation ------------------------------------------------------------------------
    def to_tree(self) -> dict:
        return {
            "lower": self.lower, "upper": self.upper, "pusher": self.pusher, "pushed": self.pushed,
            "pusher_cols": list(self.pusher_cols), "pushed_cols": list(self.pushed_cols),
            "f_range": self.f_range, "bin_width": self.bin_width, "svm": self.svm.to_arrays(),
            "curves": {lab: {f"p{k}": part.to_arrays() for k, part in enumerate(parts)} for lab, parts in self.curves.items()},
            "curve_errors": dict(self.curve_errors),
            "contacts": dict(self.contacts),
            "contact_x": self.contact_x if self.contact_x is not None else np.empty((0, 0)),
            "contact_du": self.contact_du if self.contact_du is not None else np.empty((0, 0)),
            "contact_dv": self.contact_dv if self.contact_dv is not None else np.empty((0, 0)),
        }

    @classmethod
    def from_tree(cls, t: dict) -> "Boundary":
        b = cls(lower=int(t["lower"]), upper=int(t["upper"]), pusher=int(t["pusher"]), pushed=int(t["pushed"]),
                pusher_cols=[int(c) for c in t["pusher_cols"]], pushed_cols=[int(c) for c in t["pushed_cols"]],
                svm=BoundarySVM.from_arrays(t["svm"]), f_range=float(t["f_range"]), bin_width=float(t["bin_width"]))
        for lab, parts in t["curves"].items():
            b.curves[lab] = [boundary_from_arrays(parts[f"p{k}"]) for k in range(len(parts))]
        b.curve_errors = dict(t.get("curve_errors", {}))
        b.contacts = {lab: np.asarray(v, float) for lab, v in t.get("contacts", {}).items()}
        b.contact_x = np.asarray(t["contact_x"], float) if "contact_x" in t else None
        b.contact_du = np.asarray(t["contact_du"], float) if "contact_du" in t else None
        b.contact_dv = np.asarray(t["contact_dv"], float) if "contact_dv" in t else None
        return b
