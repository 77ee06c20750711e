"""The databases of mode discovery: O(k), B_ij and M_i (paper III.5–III.6).

All three are views of the step records (:mod:`planshift.modes.records`),
computed when asked for, so that they always reflect the latest labels:

* **O(k)** (III.5): the stored observations y(k)(t) of group k in every step of
  a mode in which k moves;
* **B_ij** (III.6): between neighbouring modes i ⊂ j — mode j is mode i plus one
  group ℓ pushed by the group k at the tip of mode i — the samples
  x = [y(k); y(ℓ)] of every stored step of either mode, labelled d = +1 for
  mode i and −1 for mode j (the d_k of III.8), for the SVM of III-C;
* **M_i**: the transition set, the modes reached from mode i in one step
  (observed direct transitions between consecutive labelled steps of one
  episode; the paper's M_i = {j | B_ij ≠ ∅} restricted to what was seen).

:func:`summary` reports them with the groups and modes as JSON-ready data.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from planshift.modes.groups import GroupStructure
from planshift.modes.labels import ModeLabels
from planshift.modes.records import StepRecords


@dataclass(frozen=True)
class BoundaryData:
    """The boundary database B_ij between neighbouring modes i ⊂ j (III.6).

    Mode ``upper`` = mode ``lower`` plus one group, ``pushed``, moved by the
    group ``pusher`` at the tip of the lower mode.  Every stored step of either
    mode gives one sample ``x = [y(pusher); y(pushed)]`` taken after the step
    (III.5: the observation of a step in that mode).

    Attributes
    ----------
    lower, upper : mode ids i, j.
    pusher, pushed : group ids.
    columns : indices into ``y`` of the entries of ``x``.
    x : (M, d) samples.
    d : (M,) +1 for a mode-i sample, −1 for a mode-j sample (the paper's d_k, III.8).
    at_transition : (M,) the sample is on either side of an observed i↔j transition.
    step : (M,) global step index (order of ``observe`` calls) of the sample.
    """

    lower: int
    upper: int
    pusher: int
    pushed: int
    columns: tuple[int, ...]
    x: np.ndarray
    d: np.ndarray
    at_transition: np.ndarray
    step: np.ndarray

    @property
    def n_lower(self) -> int:
        return int(np.count_nonzero(self.d > 0))

    @property
    def n_upper(self) -> int:
        return int(np.count_nonzero(self.d < 0))


def mode_data(records: StepRecords, mode: int) -> dict[str, np.ndarray]:
    """The stored steps of one mode: y_prev, y, step and, if θ was ever given, theta_prev, theta."""
    R = records
    idx = np.flatnonzero(R.lab.v == mode)
    out = {"y_prev": R.Yp.v[idx].copy(), "y": R.Y.v[idx].copy(), "step": R.step.v[idx].copy()}
    if R.TH is not None:
        out["theta_prev"] = R.THp.v[idx].copy()
        out["theta"] = R.TH.v[idx].copy()
    return out


def all_data(records: StepRecords) -> dict[str, np.ndarray]:
    """Every stored step (any mode or none): the keys of :func:`mode_data` plus mode and episode."""
    R = records
    out = {"y_prev": R.Yp.v.copy(), "y": R.Y.v.copy(), "step": R.step.v.copy(),
           "mode": R.lab.v.copy(), "episode": R.ep.v.copy()}
    if R.TH is not None:
        out["theta_prev"] = R.THp.v.copy()
        out["theta"] = R.TH.v.copy()
    return out


def observations(records: StepRecords, structure: GroupStructure,
                 labels: ModeLabels) -> dict[tuple[int, int], np.ndarray]:
    """O: {(mode, group): (n, |group|) y(group)(t)} for every moving group of every mode (III.5)."""
    out = {}
    Y, lab = records.Y.v, records.lab.v
    for mid, key in enumerate(labels.mode_keys):
        rows = Y[lab == mid]
        for g in labels.groups_of_key(key):
            out[(mid, g)] = rows[:, structure.groups[g]].copy()
    return out


def transition_flags(records: StepRecords) -> tuple[dict[tuple[int, int], int], np.ndarray]:
    """Direct transitions between consecutive labelled records of one episode.

    Returns
    -------
    ({(i, j): count}, (T,) the record is on either side of a transition)
    """
    lab, ep = records.lab.v, records.ep.v
    idx = np.flatnonzero(lab >= 0)
    flags = np.zeros(len(lab), dtype=bool)
    counts: dict[tuple[int, int], int] = {}
    if len(idx) > 1:
        a, b = idx[:-1], idx[1:]
        ch = (ep[a] == ep[b]) & (lab[a] != lab[b])
        for i, j in zip(lab[a[ch]].tolist(), lab[b[ch]].tolist()):
            counts[(i, j)] = counts.get((i, j), 0) + 1
        flags[a[ch]] = True
        flags[b[ch]] = True
    return counts, flags


def transition_sets(records: StepRecords, n_modes: int) -> dict[int, list[int]]:
    """M: {i: sorted modes reached from mode i in one step}."""
    out: dict[int, list[int]] = {i: [] for i in range(n_modes)}
    for (i, j) in sorted(transition_flags(records)[0]):
        out[i].append(j)
    return out


def neighbours(structure: GroupStructure, labels: ModeLabels) -> list[tuple[int, int, int, int]]:
    """(lower, upper, pusher, pushed) for every pair of modes i ⊂ j differing by one pushed group."""
    out = []
    keys = labels.mode_keys
    for i, ki in enumerate(keys):
        for j, kj in enumerate(keys):
            extra = kj & ~ki
            if i == j or (ki & ~kj) or extra == 0 or extra & (extra - 1):
                continue
            h = int(extra).bit_length() - 1
            p = structure.pusher[h]
            if p >= 0 and (ki >> p) & 1:
                out.append((i, j, p, h))
    return out


def boundary_databases(records: StepRecords, structure: GroupStructure,
                       labels: ModeLabels) -> dict[tuple[int, int], BoundaryData]:
    """B: {(i, j): BoundaryData} for every pair of neighbouring modes (III.6)."""
    _, flags = transition_flags(records)
    Y, lab, step = records.Y.v, records.lab.v, records.step.v
    out = {}
    for i, j, p, h in neighbours(structure, labels):
        cols = tuple(structure.groups[p] + structure.groups[h])
        sel = (lab == i) | (lab == j)
        out[(i, j)] = BoundaryData(
            lower=i, upper=j, pusher=p, pushed=h, columns=cols,
            x=Y[sel][:, list(cols)].copy(),
            d=np.where(lab[sel] == i, 1, -1).astype(np.int64),
            at_transition=flags[sel].copy(), step=step[sel].copy())
    return out


def summary(records: StepRecords, structure: GroupStructure, labels: ModeLabels, *,
            thresholds: np.ndarray, noise: np.ndarray) -> dict[str, Any]:
    """The learned structure as plain JSON-ready data (see :meth:`ModeDiscovery.summary`)."""
    counts = labels.counts()
    modes = [{"id": m, "indicator_set": ind, "groups": gs, "count": counts[m]}
             for m, (ind, gs) in enumerate(zip(labels.indicator_sets(), labels.mode_groups()))]
    trans = transition_flags(records)[0]
    bounds = []
    for (i, j), b in sorted(boundary_databases(records, structure, labels).items()):
        bounds.append({"lower": i, "upper": j, "pusher": b.pusher, "pushed": b.pushed,
                       "n_lower": b.n_lower, "n_upper": b.n_upper,
                       "n_transitions": int(trans.get((i, j), 0) + trans.get((j, i), 0))})
    key = records.key.v
    return {
        "groups": [list(g) for g in structure.groups],
        "modes": modes,
        "chain": [list(c) for c in structure.chain()],
        "boundaries": bounds,
        "transitions": [[i, j, c] for (i, j), c in sorted(trans.items())],
        "thresholds": [float(v) for v in thresholds],
        "noise_sigma": [float(v) for v in noise],
        "steps": int(records.n),
        "still_steps": int(np.count_nonzero(~records.M.v.any(axis=1))),
        "unlabelled_steps": int(np.count_nonzero((records.lab.v < 0) & (key != 0))),
        "never_moved": [int(j) for j in np.flatnonzero(structure.var_group < 0)],
    }
