"""Which training points the boundary SVM's QP keeps: principled data reduction.

A dense kernel QP costs O(m^3) to factorise and O(m^2) per ADMM iteration, so
handing OSQP all of B_ij (thousands of points) is what made the prototype 400x
slower than libsvm.  But only points with margin d_k F(a_k) < 1 carry dual
weight (w_k > 0, KKT of III.9), and mode-j points are a few percent of the
data.  With more than ``max_points`` points the fit therefore runs in rounds
(:func:`planshift.boundary.svm.core.fit_dual_path`):

* **Round 0** -- :func:`select_working_set`: a stratified importance sample.
  Per class, every point is put in a stratum by the distance to its nearest
  point of the other class, in kernel widths sigma (KD-tree): 0-1/4, 1/4-1/2,
  1/2-1, 1-2, 2-3, >3 sigma.  Near strata are sampled at a higher rate
  (``STRATUM_PRIORITY``); far strata still keep a few points, because the far
  field pins the offset of F.  The budget is split evenly between the classes
  (balanced subsampling; a class with fewer points than its half gives the
  rest to the other, so the minority mode is normally kept whole), and each
  kept point is weighted by n_stratum / m_stratum, the inverse inclusion
  probability, which multiplies its loss weight c_k in the QP (the diagonal
  1/(nu c_k) of III.10): the reduced loss is an unbiased estimate of the full
  one.
* **Refinement rounds** -- :func:`refine_working_set`: the margins of *all*
  points under the previous F decide; points beyond the margin are dropped
  (their w_k = 0 whatever their weight), the candidates are kept -- all of them
  with weight 1 if they fit, which makes the QP the full one restricted to the
  points that can carry weight; if not, those nearest the zero set of F
  exactly and a weighted sample of the others -- and a few weighted anchors
  guard the rest.  During the fit's rounds
  (:func:`planshift.boundary.svm.core.fit_dual_path`) candidates that do not
  fit are first merged into weighted cells of same-mode points
  (:func:`compress_candidates`, cells of at most sigma / 4): every candidate then
  keeps its loss weight, and the subsample is the last resort.

When the last round kept every candidate, no anchor is active and no left-out
point violates its margin, the answer is *certified* to be the optimum of the
paper's QP on all n points.  With ``n <= max_points`` nothing is dropped at all.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

# Stratum edges (in kernel widths) and relative sampling intensity per stratum.
STRATUM_EDGES = (0.25, 0.5, 1.0, 2.0, 3.0)
STRATUM_PRIORITY = (1.0, 0.8, 0.6, 0.4, 0.2, 0.1)
# Share of a subsampled class's budget kept nearest the zero set of F
# (refine_working_set); 0.3-0.6 measured alike on the shell sets, 0.8 worse.
NEAR_FRACTION = 0.5


@dataclass(frozen=True)
class WorkingSet:
    """The kept points and what each stands for.

    Attributes
    ----------
    index : (m,) int array
        Rows of the training data kept, sorted.
    multiplicity : (m,) float array
        How many original points each kept point represents (>= 1).
    exact : bool
        True when no point that can carry dual weight was subsampled: the QP is
        the full one of III.9 restricted to the kept points.
    anchor : (m,) bool array or None
        Kept points that stand for many points beyond the margin (see
        :func:`refine_working_set`); None for round-0 sets.
    """

    index: np.ndarray
    multiplicity: np.ndarray
    exact: bool
    anchor: np.ndarray | None = None


def opposite_class_distance(S: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Distance from each point to its nearest point of the other class.

    Parameters
    ----------
    S : (n, p) scaled features
    d : (n,) labels +1/-1, both present

    Returns
    -------
    (n,) array.

    Examples
    --------
    >>> opposite_class_distance(np.array([[0.0], [1.0], [3.0]]), np.array([1.0, -1.0, 1.0]))
    array([1., 1., 2.])
    """
    out = np.empty(len(d))
    for cls in (1.0, -1.0):
        mine = d == cls
        out[mine] = cKDTree(S[~mine]).query(S[mine], k=1)[0]
    return out


def _allocate(sizes: np.ndarray, priority: np.ndarray, budget: int) -> np.ndarray:
    """Water-filling: budget split in proportion to size * priority, capped at size."""
    alloc = np.zeros(len(sizes))
    open_ = sizes > 0
    for _ in range(len(sizes) + 1):
        rest = budget - alloc.sum()
        if rest <= 0.5 or not open_.any():
            break
        share = sizes * priority * open_
        alloc = np.minimum(alloc + rest * share / share.sum(), sizes)
        open_ = alloc < sizes
    out = np.floor(alloc + 1e-9).astype(int)
    # hand out what flooring lost, nearest strata first
    for s in range(len(sizes)):
        extra = min(int(budget - out.sum()), int(sizes[s] - out[s]))
        if extra > 0:
            out[s] += extra
    return out


def select_working_set(S: np.ndarray, d: np.ndarray, sigma: float, max_points: int | None,
                       rng: np.random.Generator) -> WorkingSet:
    """Choose the points the QP keeps (see the module docstring).

    Parameters
    ----------
    S : (n, p) scaled features
    d : (n,) labels +1/-1
    sigma : float
        Kernel width (scaled units).
    max_points : int or None
        Budget; None keeps everything.
    rng : numpy Generator (seeded by the caller; the choice is deterministic)

    Returns
    -------
    WorkingSet

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> S = rng.normal(size=(100, 2)); d = np.where(S[:, 0] > 1.0, -1.0, 1.0)
    >>> ws = select_working_set(S, d, 0.5, 40, rng)
    >>> len(ws.index), round(float(ws.multiplicity.sum()))
    (40, 100)
    """
    n = len(d)
    if max_points is None or n <= max_points:
        return WorkingSet(np.arange(n), np.ones(n), True)
    dist = opposite_class_distance(S, d) / sigma
    stratum = np.digitize(dist, STRATUM_EDGES)
    counts = {c: int(np.sum(d == c)) for c in (1.0, -1.0)}
    budget = {c: max_points // 2 for c in (1.0, -1.0)}
    budget[1.0] += max_points - 2 * (max_points // 2)
    for c, other in ((1.0, -1.0), (-1.0, 1.0)):
        if counts[c] < budget[c]:
            budget[other] += budget[c] - counts[c]
            budget[c] = counts[c]
    prio = np.asarray(STRATUM_PRIORITY)
    keep, mult = [], []
    for c in (1.0, -1.0):
        members = [np.flatnonzero((d == c) & (stratum == s)) for s in range(len(prio))]
        sizes = np.array([len(m) for m in members], dtype=float)
        alloc = _allocate(sizes, prio, budget[c])
        for idx, k in zip(members, alloc):
            if k <= 0:
                continue
            chosen = idx if k >= len(idx) else rng.choice(idx, size=int(k), replace=False)
            keep.append(chosen)
            mult.append(np.full(len(chosen), len(idx) / len(chosen)))
    index = np.concatenate(keep)
    multiplicity = np.concatenate(mult)
    order = np.argsort(index)
    return WorkingSet(index[order], multiplicity[order], False)


def _take_by_key(idx: np.ndarray, k: int, key: np.ndarray) -> np.ndarray:
    """The k members of idx with the smallest key (all of them if k >= len)."""
    if k >= len(idx):
        return idx
    return idx[np.argsort(key[idx], kind="stable")[:k]]


def _balanced_budget(sizes: dict, total: int) -> dict:
    """Split ``total`` evenly between the classes; a class that cannot use its half passes it on."""
    budget = {c: total // 2 for c in (1.0, -1.0)}
    budget[1.0] += total - 2 * (total // 2)
    for c, other in ((1.0, -1.0), (-1.0, 1.0)):
        if sizes[c] < budget[c]:
            budget[other] += budget[c] - sizes[c]
            budget[c] = sizes[c]
    return {c: min(budget[c], sizes[c]) for c in budget}


def refine_working_set(margin: np.ndarray, d: np.ndarray, max_points: int,
                       key: np.ndarray, slack: float = 0.1,
                       anchor_fraction: float = 0.1,
                       near_fraction: float = NEAR_FRACTION) -> WorkingSet:
    """Working set for the next round, from the margins d_k F(a_k) of a provisional fit.

    A point with margin > 1 at the optimum has w_k = 0 (KKT of III.9); its
    weight in the QP then does not matter at all.  So:

    * *Candidates* -- margin < 1 + ``slack`` (the slack allows for F still
      moving) -- are kept with weight 1 if they fit into the budget; otherwise
      they are subsampled class-balanced (all of a class if it fits into half
      the budget).  Within a class, the ``near_fraction`` of its budget
      closest to the zero set (smallest |d_k F(a_k)|) is kept with weight 1,
      and the rest of the budget is a uniform sample of the other candidates,
      weighted by the inverse inclusion probability (so the loss is still
      estimated without bias).  Measured on the shell sets (bench/README.md):
      at 400 points, uniform subsampling (``near_fraction=0``) lost 0.3-0.8
      points of balanced accuracy against 1000-point sets; keeping the
      nearest half is at or above libsvm.
    * *Anchors* -- ``anchor_fraction`` of the budget, drawn class-balanced from
      the other points, weighted by the number of points each stands for.
      While F stays right there they are inactive (w = 0) and change nothing;
      if the new F drifted in a region the provisional F got right (which
      happens: with no point there, F falls back to its offset) they become
      active and carry the weight of all the points they represent.

    Subsampling uses ``key`` (one uniform random number per point, fixed for a
    whole fit, smallest keys first) so successive rounds keep the same points.

    Parameters
    ----------
    margin : (n,) array of d_k F(a_k)
    d : (n,) labels
    max_points : int
    key : (n,) array of uniform random numbers (the sampling order)
    slack : float
    anchor_fraction : float in [0, 1)
    near_fraction : float in [0, 1]
        Share of each class's candidate budget kept nearest the zero set.

    Returns
    -------
    WorkingSet; ``exact`` says no candidate was subsampled, ``anchor`` marks anchors.

    Examples
    --------
    >>> ws = refine_working_set(np.array([0.5, 3.0, 0.9, 1.05]), np.array([1.0, 1.0, -1.0, -1.0]),
    ...                         10, np.random.default_rng(0).random(4))
    >>> ws.index.tolist(), ws.exact, ws.anchor.tolist()
    ([0, 1, 2, 3], True, [False, True, False, False])
    """
    cand = margin < 1.0 + slack
    # a class without any candidate would leave the QP one-sided: keep its point
    # closest to the boundary so both modes stay represented
    for c in (1.0, -1.0):
        members = np.flatnonzero(d == c)
        if not np.any(cand[members]):
            cand[members[np.argmin(margin[members])]] = True
    non = ~cand
    n_anchor = min(int(round(anchor_fraction * max_points)), int(non.sum()))
    cand_budget = max_points - n_anchor
    cand_by = {c: np.flatnonzero(cand & (d == c)) for c in (1.0, -1.0)}
    exact = sum(len(v) for v in cand_by.values()) <= cand_budget
    keep, mult, anchor = [], [], []
    if exact:
        chosen = np.flatnonzero(cand)
        keep.append(chosen)
        mult.append(np.ones(len(chosen)))
        anchor.append(np.zeros(len(chosen), bool))
    else:
        budget = _balanced_budget({c: len(v) for c, v in cand_by.items()}, cand_budget)
        for c, idx in cand_by.items():
            # The points nearest the zero set (smallest |d_k F(a_k)|) fix where
            # F = 0 lies, and so how points are classified: they are kept
            # exactly.  The rest of the class's budget is a uniform,
            # inverse-probability-weighted sample of the others.
            n_near = min(len(idx), int(near_fraction * budget[c]))
            order = np.lexsort((key[idx], np.abs(margin[idx])))
            near, far = idx[order[:n_near]], idx[order[n_near:]]
            chosen = _take_by_key(far, budget[c] - n_near, key)
            keep += [near, chosen]
            mult += [np.ones(len(near)), np.full(len(chosen), len(far) / max(len(chosen), 1))]
            anchor += [np.zeros(len(near), bool), np.zeros(len(chosen), bool)]
    non_by = {c: np.flatnonzero(non & (d == c)) for c in (1.0, -1.0)}
    budget = _balanced_budget({c: len(v) for c, v in non_by.items()}, n_anchor)
    for c, idx in non_by.items():
        chosen = _take_by_key(idx, budget[c], key)
        if len(chosen):
            keep.append(chosen)
            mult.append(np.full(len(chosen), len(idx) / len(chosen)))
            anchor.append(np.ones(len(chosen), bool))
    index = np.concatenate(keep)
    order = np.argsort(index)
    return WorkingSet(index[order], np.concatenate(mult)[order], bool(exact),
                      np.concatenate(anchor)[order])


# Cell sizes tried by compress_candidates, in kernel widths: the finest that fits
# the budget is used.  A point moved by at most half a cell's diagonal changes
# every kernel value K = exp(-r^2/sigma^2) by at most 0.86 h sqrt(p) / 2 (its
# steepest slope is sqrt(2) e^(-1/2) / sigma), so up to sigma / 4 a cell stays a
# small part of the kernel's width; coarser than that the old subsample is used.
COMPRESS_CELLS = tuple(2.0 ** (-k / 4.0) / 4.0 for k in range(24, -1, -1))


def compress_candidates(S: np.ndarray, d: np.ndarray, c: np.ndarray, margin: np.ndarray,
                        max_points: int, sigma: float, key: np.ndarray,
                        slack: float) -> WorkingSet | None:
    """Candidates merged into weighted cell points when they do not fit the budget (ours, issue 13).

    The candidates (margin < 1 + ``slack``) of each mode are binned into a grid
    of cubes of side h sigma, for the smallest h of :data:`COMPRESS_CELLS` whose
    cells fit into ``max_points``; each cell is kept as its member nearest the
    members' mean (smallest ``key`` on ties), with the members' total loss
    weight: multiplicity sum(c) / c_rep, so that in the squared-hinge loss of
    III.9 the cell counts as all of its points (exactly so for duplicates).
    Unlike :func:`refine_working_set`'s subsample, every candidate is
    represented, so no anchors are needed (they also slowed ADMM 5x on the 4x
    paper learn's capped dual).  The set is not ``exact``: the certificate on
    all n points still decides, and the fit reports its violators.

    Parameters
    ----------
    S : (n, p) scaled features
    d : (n,) labels
    c : (n,) positive loss weights
    margin : (n,) array of d_k F(a_k)
    max_points : int
    sigma : float
    key : (n,) uniform random numbers (tie-break, as in :func:`refine_working_set`)
    slack : float

    Returns
    -------
    WorkingSet, or None when even cells of sigma / 4 do not fit.

    Examples
    --------
    >>> S = np.array([[0.0], [0.001], [0.002], [5.0]]); d = np.array([1.0, 1.0, 1.0, -1.0])
    >>> ws = compress_candidates(S, d, np.ones(4), np.zeros(4), 2, 1.0, np.arange(4.0), 0.0)
    >>> ws.index.tolist(), ws.multiplicity.tolist()
    ([1, 3], [3.0, 1.0])
    """
    cand = margin < 1.0 + slack
    for cls in (1.0, -1.0):  # both modes represented (as in refine_working_set)
        members = np.flatnonzero(d == cls)
        if not np.any(cand[members]):
            cand[members[np.argmin(margin[members])]] = True
    idx = np.flatnonzero(cand)
    for h in COMPRESS_CELLS:
        cell = np.floor(S[idx] / (h * sigma)).astype(np.int64)
        labelled = np.column_stack([(d[idx] > 0).astype(np.int64), cell])
        _, inv, counts = np.unique(labelled, axis=0, return_inverse=True, return_counts=True)
        if len(counts) <= max_points:
            break
    else:
        return None
    inv = inv.ravel()
    ncell = len(counts)
    mean = np.zeros((ncell, S.shape[1]))
    np.add.at(mean, inv, S[idx])
    mean /= counts[:, None]
    dist = np.sum((S[idx] - mean[inv]) ** 2, axis=1)
    # the member nearest its cell's mean: sort by (cell, distance, key), first of each cell
    order = np.lexsort((key[idx], dist, inv))
    first = order[np.r_[True, inv[order][1:] != inv[order][:-1]]]
    weight = np.zeros(ncell)
    np.add.at(weight, inv, c[idx])
    rep = idx[first]
    mult = weight[inv[first]] / c[rep]
    o = np.argsort(rep)
    return WorkingSet(rep[o], mult[o], False, np.zeros(len(rep), bool))
