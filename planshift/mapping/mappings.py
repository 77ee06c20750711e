"""All motion mappings of a discovered structure, and the chained displacement transform (paper III-D, III.11).

:class:`MotionMappings` fits one :class:`~planshift.mapping.kinematic.KinematicMap`
(θ → hand) and one :class:`~planshift.mapping.push.PushMap` per link of the chain
(pushed group → its pusher), and chains the links' minimum-norm inverses
Δy(i) = P(x)⁺ Δy(j) down to Δθ.
"""
from __future__ import annotations

from typing import Mapping

import numpy as np

from planshift.errors import InvalidInputError, ModelFormatError, NotFittedError
from planshift.mapping.fitting import FORMAT_VERSION
from planshift.mapping.kinematic import KinematicMap
from planshift.mapping.push import PushMap
from planshift.validation import finite_vector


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
        y = finite_vector(y, y.size, "y")
        d = finite_vector(dy, len(self.groups_[group]), "dy")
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
