"""Exploration memory: transition sequences T and reachable regions R_τ(g) (paper III-F).

* T (III.26): the mode-transition sequences seen, kept only while every
  transition adds moving variables (separations are not remembered).
* g_τ = [g^s; g^y] (III.27–III.28): for each transition i → j of τ, the bin of
  the newly moving group's observation y^(j) at the moment of transition, and
  the discretised boundary parameter s of the transition point on z_ij for that
  bin (a boundary with several components labels s with its component).
* D_τ(g) (III.29): observations of the tip group while in the last mode of τ,
  each new one kept only if farther than R_r from every kept one.
* R_τ(g) (III.30): the union of the R_r-balls around D_τ(g).
* stops (ours, :mod:`planshift.learning.frontier`): where a group was seen stopped while
  pushed one way with the arm blocked — the end of its travel that way.

The database is plain arrays and strings, so a model file stores it without
pickle.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from typing import Iterable

import numpy as np

from planshift.errors import InvalidInputError

Tau = tuple[int, ...]
#: one transition's identification: (boundary-parameter label, bin of the new group's observation)
Step = tuple[str, str]
G = tuple[Step, ...]


def key(tau: Tau, g: G) -> str:
    """A stable string for a (τ, g) cell: ``"1-2|c0:3@7"`` (bins of several coordinates join with ";")."""
    return "-".join(map(str, tau)) + "|" + ",".join(f"{s}@{b}" for s, b in g)


def bin_label(value: np.ndarray, width: float) -> str:
    """The discretised value of a group's observation (III.27): its nearest grid point, as a label."""
    v = np.asarray(value, float).reshape(-1)
    if np.isfinite(v).all():
        # Python's round is numpy's (half to even) and the division the same IEEE one; a
        # paper learn labels ~6,600 points one at a time, where numpy's per-call cost dominated
        return ";".join([str(round(x / width)) for x in v.tolist()])
    idx = np.round(v / width).astype(int)
    return ";".join(str(int(i)) for i in idx)


def bin_centre(label: str, width: float) -> np.ndarray:
    return np.array([int(i) for i in label.split(";")], float) * width


@lru_cache(maxsize=4096)
def parse_key(k: str) -> tuple[Tau, G]:
    """The (τ, g) of a :func:`key` string (kept: a plan asks for every cell of its τ, ~20 of them,
    and the parse was ~5 µs a key; the answer is a tuple of strings and ints, so sharing it is safe)."""
    t, _, rest = k.partition("|")
    tau = tuple(int(x) for x in t.split("-"))
    g = tuple((s, b) for s, b in (item.rsplit("@", 1) for item in rest.split(",") if item))
    return tau, g


@dataclass
class ReachDatabase:
    """T and the D_τ(g) sets, with per-group radii R_r.

    Parameters
    ----------
    radius : R_r per group index (the group that is the tip of the last mode of τ).

    Examples
    --------
    >>> db = ReachDatabase(radius={0: 0.05})
    >>> db.add((1,), (), 0, np.array([0.3, 0.2]))
    True
    >>> db.contains((1,), (), np.array([0.32, 0.2]))
    True
    """

    radius: dict[int, float]
    transitions: set[Tau] = field(default_factory=set)
    cells: dict[str, np.ndarray] = field(default_factory=dict)
    cell_group: dict[str, int] = field(default_factory=dict)
    stops: dict[str, float] = field(default_factory=dict)  # "group:+1" / "group:-1" -> value
    _buffers: dict[str, np.ndarray] = field(default_factory=dict, init=False, repr=False, compare=False)
    _last_key: tuple | None = field(default=None, init=False, repr=False, compare=False)
    _of_tau: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def add_stops(self, stops) -> None:
        """Record (group, direction, value) stops; several for one group and direction give their median."""
        by: dict[str, list[float]] = {}
        for g, sign, v in stops:
            if not np.isfinite(v):
                raise InvalidInputError("a stop must be finite")
            by.setdefault(f"{int(g)}:{'+1' if sign > 0 else '-1'}", []).append(float(v))
        for k, vs in by.items():
            self.stops[k] = float(np.median(vs))

    def stop(self, group: int, sign: float) -> float | None:
        """Where group ``group`` was seen stopped pushed in direction ``sign`` (None: never)."""
        return self.stops.get(f"{int(group)}:{'+1' if sign > 0 else '-1'}")

    def add_sequence(self, tau: Tau, sizes: dict[int, int]) -> None:
        """III.26: remember τ if each transition increases the number of moving variables."""
        if all(sizes[a] < sizes[b] for a, b in zip(tau, tau[1:])):
            self.transitions.add(tuple(tau))

    def add(self, tau: Tau, g: G, group: int, y: np.ndarray) -> bool:
        """III.29: store ``y`` in D_τ(g) unless a stored point lies within R_r. Returns whether stored."""
        y = np.asarray(y, float).reshape(-1)
        if not np.isfinite(y).all():
            raise InvalidInputError("reach observations must be finite")
        # the tracker asks for one (τ, g) many steps in a row: reuse its key string
        last = self._last_key
        if last is not None and last[0] is tau and last[1] is g:
            k = last[2]
        else:
            k = key(tau, g)
            self._last_key = (tau, g, k)
        r = self.radius[group]
        pts = self.cells.get(k)
        if pts is None:
            self.cells[k] = y[None, :].copy()
            self.cell_group[k] = group
            return True
        d = pts - y
        # = np.linalg.norm(d, axis=1), which is exactly this, without its per-call checks
        if np.sqrt(np.add.reduce(d * d, axis=1)).min() <= r:
            return False
        # D_τ(g) grows in a buffer of doubling capacity (np.vstack copied it on every store);
        # the cell is the buffer's first rows, so readers see the same (n, d) array
        n = len(pts)
        buf = self._buffers.get(k)
        if buf is None or pts.base is not buf or len(buf) == n or buf.shape[1] != y.size:
            buf = np.empty((max(8, 2 * (n + 1)), y.size))
            buf[:n] = pts
            self._buffers[k] = buf
        buf[n] = y
        self.cells[k] = buf[: n + 1]
        return True

    def points(self, tau: Tau, g: G) -> np.ndarray:
        return self.cells.get(key(tau, g), np.empty((0, 0)))

    def distance(self, tau: Tau, g: G, y: np.ndarray) -> float:
        """Distance from ``y`` to the nearest point of D_τ(g) (inf if empty)."""
        pts = self.cells.get(key(tau, g))
        if pts is None:
            return float("inf")
        return float(np.min(np.linalg.norm(pts - np.asarray(y, float).reshape(-1), axis=1)))

    def contains(self, tau: Tau, g: G, y: np.ndarray) -> bool:
        """III.30: is ``y`` in R_τ(g)?"""
        k = key(tau, g)
        return k in self.cells and self.distance(tau, g, y) <= self.radius[self.cell_group[k]]

    def cells_of(self, tau: Tau) -> list[tuple[G, np.ndarray]]:
        """Every (g, D_τ(g)) stored for τ, in the order of :attr:`cells`.

        Kept per τ with the arrays it found: a plan asks once for its τ's cells, and scanning every
        key for the prefix was ~40 µs of a plan (issue 13).  The list is the answer while the database
        holds as many cells and each of them is still the same array: cells are only ever added or
        grown, and a stored point makes its cell a new array (:meth:`add`), so a new or grown cell
        anywhere makes it look again.
        """
        cells = self.cells
        hit = self._of_tau.get(tau)
        if hit is not None and hit[0] == len(cells) and all(cells.get(k) is pts for k, pts in hit[2]):
            return list(hit[1])
        prefix = "-".join(map(str, tau)) + "|"
        found = [(k, pts) for k, pts in cells.items() if k.startswith(prefix)]
        out = [(parse_key(k)[1], pts) for k, pts in found]
        self._of_tau[tau] = (len(cells), out, found)
        return list(out)

    def sizes(self) -> dict[str, int]:
        """Number of cells and stored points per transition sequence (for the learn summary)."""
        out: dict[str, int] = {}
        for k, pts in self.cells.items():
            t = k.split("|")[0]
            out[f"{t}.cells"] = out.get(f"{t}.cells", 0) + 1
            out[f"{t}.points"] = out.get(f"{t}.points", 0) + len(pts)
        return dict(sorted(out.items()))

    # -- serialisation (no pickle) -----------------------------------------------------
    def to_arrays(self) -> tuple[dict, dict[str, np.ndarray]]:
        meta = {"radius": {str(k): v for k, v in self.radius.items()},
                "transitions": sorted(list(t) for t in self.transitions),
                "cells": sorted(self.cells), "cell_group": self.cell_group, "stops": dict(self.stops)}
        arrays = {f"cell{i}": self.cells[k] for i, k in enumerate(sorted(self.cells))}
        return meta, arrays

    @classmethod
    def from_arrays(cls, meta: dict, arrays: dict[str, np.ndarray]) -> "ReachDatabase":
        db = cls(radius={int(k): float(v) for k, v in meta["radius"].items()})
        db.transitions = {tuple(int(x) for x in t) for t in meta["transitions"]}
        for i, k in enumerate(meta["cells"]):
            db.cells[k] = np.asarray(arrays[f"cell{i}"], float)
            db.cell_group[k] = int(meta["cell_group"][k])
        db.stops = {str(k): float(v) for k, v in meta.get("stops", {}).items()}
        return db


class TransitionTracker:
    """Follows τ(t) and g_τ(t) along an observation stream and fills a ReachDatabase.

    Parameters
    ----------
    db : the database to fill.
    tip_group : mode id -> index of the group at the tip of that mode's chain.
    group_values : (group index, y) -> that group's observation vector.
    sizes : mode id -> |I_C| of the mode.
    label_transition : (i, j, y) -> Step, the identification of a transition i → j (III.27–III.28).
    base_mode : the mode an episode starts in (the hand alone).
    consistent : mode id -> whether its moving groups are a prefix of the chain (the hand and
        every pusher of every moving group).  A step in any other mode contradicts the chain
        — under noise, an object seen moving while its pusher's step was lost in the noise —
        and is skipped: it would otherwise end τ and restart it from that mode, and every
        transition after it in the episode would be filed under a sequence the planner
        never asks for (DESIGN 13; ours).  Default: every mode is consistent.
    """

    def __init__(self, db: ReachDatabase, *, tip_group, group_values, sizes, label_transition, base_mode: int,
                 consistent=None) -> None:
        self.db, self.tip_group, self.group_values = db, tip_group, group_values
        self.sizes, self.label_transition, self.base_mode = sizes, label_transition, base_mode
        self.consistent = consistent or (lambda mode: True)
        self.reset()

    def reset(self) -> None:
        """A new episode: τ = [base mode], g empty."""
        self.tau: Tau = (self.base_mode,)
        self.g: G = ()
        self.db.add_sequence(self.tau, self.sizes)

    def observe(self, mode: int | None, y: np.ndarray) -> None:
        """One step: update τ on a mode change (III.26) and store the tip group's y (III.29)."""
        if mode is None or not self.consistent(mode):  # nothing moved, or a step against the chain
            return
        current = self.tau[-1]
        if mode != current:
            if self.sizes[mode] > self.sizes[current]:
                self.g = self.g + (self.label_transition(current, mode, y),)
                self.tau = self.tau + (mode,)
            else:  # a separation: fall back to the prefix that ends in this mode, if any
                if mode in self.tau:
                    cut = self.tau.index(mode)
                    self.tau, self.g = self.tau[: cut + 1], self.g[:cut]
                else:
                    self.tau, self.g = (mode,), ()
            self.db.add_sequence(self.tau, self.sizes)
        group = self.tip_group[mode]
        self.db.add(self.tau, self.g, group, self.group_values(group, y))
