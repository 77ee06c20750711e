"""The noise model and the motion test (paper III.1–III.2, V; DESIGN point 3).

The indicator set of a step is the set of variables that moved, "Δy ≠ 0"
(III.1, III.2).  With noisy observations that needs a noise model:

1. **Noise scale from a still period** (DESIGN 3, paper V).
   :func:`robust_noise_scale` takes observations taken while the arm holds
   still and estimates each variable's noise σ from the robust scale of its
   differences Δy (median absolute deviation, then a 4-MAD-trimmed standard
   deviation for efficiency); a constant drift of a resting object does not
   inflate it.  Thirty still samples give σ only to ±25 % per variable, so
   when Levene's test (median-centred) does not reject equal variances
   (p > 10⁻³) the variables share one pooled σ — four times the data.  A floor
   stands in for σ = 0 (noise-free simulation: DART's contact relaxation moves
   a resting object by ~10⁻⁵ per step).

2. **Motion test** (III.2 with noise, :class:`MotionTest`).  Variable j moved
   at step t when ``|Δy_j(t)| > k·√2·σ_j`` (the step test) **or** when
   ``y_j(t)`` left its *rest level* — the mean of its samples since it last
   moved — by more than ``k·σ_j·√(1 + 1/n)`` (the rest test: the paper's own
   suggestion in V, "by preceding measurement").  The rest test is √2 more
   sensitive after a rest and catches an object that is pushed slowly (a few
   millimetres per step, each step below the noise) once its displacement
   adds up; its move is then dated by the change point of the rest stretch,
   so that a slow push is attributed to the step in which it happened.
   k = 6 keeps false alarms below 10⁻⁸ per sample for Gaussian noise.  A group
   of several variables also moved when its displacement as a whole is beyond
   the noise (a χ² test with the same false-alarm rate).

3. **Persistent moves are the evidence for groups.**  A move counts as
   evidence only when the next three samples stay away from the old rest
   level (by 3σ; fewer if the episode ends first).  A noise spike or a short
   burst, which comes back, is never evidence — however often it recurs — and
   a spike of an object is undone together with its echoes.  (A pushed object
   stays where it was pushed; to come back it must be pushed from the other
   side, which takes the pusher more than three steps.)  Because of this one
   persistent move is enough to place a variable (``min_events = 1``), which
   is what finds an object that was pushed once.

No randomness is used.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
import math

import numpy as np

from planshift.errors import InvalidInputError, ModelFormatError
from planshift.modes.records import StepRecords

REST_KEEP = 1000  # samples of a rest stretch kept (bounded memory and change-point cost)
_U = 2.0 ** -53  # unit round-off of a float64


def robust_noise_scale(y_still, *, pool: bool = True, pool_pvalue: float = 1e-3) -> np.ndarray:
    """Per-variable noise σ of observations taken while nothing moves.

    σ is estimated from the differences Δy (so that a constant drift does not
    count): the median absolute deviation about the median difference gives a
    robust scale, the standard deviation of the differences within 4 MADs
    refines it, and σ = scale/√2.  With ``pool`` the variables whose σ > 0 share
    one pooled σ unless Levene's test rejects equal variances at ``pool_pvalue``.

    Parameters
    ----------
    y_still : (C, ℓ) array, C ≥ 3.
    pool : pool the estimate across variables when their noise is compatible.
    pool_pvalue : rejection level of the equal-variance test.

    Returns
    -------
    (ℓ,) array of σ (0 for a variable that never changed).

    Raises
    ------
    InvalidInputError : not finite, not 2-D, or fewer than 3 samples.

    Examples
    --------
    >>> robust_noise_scale(np.zeros((5, 2))).tolist()
    [0.0, 0.0]
    """
    try:
        y = np.asarray(y_still, dtype=float)
    except (TypeError, ValueError):
        raise InvalidInputError("calibration observations must be numbers") from None
    if y.ndim != 2 or y.shape[0] < 3 or y.shape[1] < 1:
        raise InvalidInputError("calibration observations must be a (C, ℓ) array with C >= 3")
    if not np.all(np.isfinite(y)):
        raise InvalidInputError("calibration observations must be finite (no NaN or infinity)")
    d = np.diff(y, axis=0)
    c = np.median(d, axis=0)
    r = d - c
    mad = 1.4826 * np.median(np.abs(r), axis=0)
    scale = np.zeros(y.shape[1])
    kept = []
    for j in range(y.shape[1]):
        if mad[j] <= 0:
            kept.append(None)
            continue
        rj = r[np.abs(r[:, j]) <= 4.0 * mad[j], j]
        scale[j] = np.sqrt(np.sum(rj**2) / max(len(rj) - 1, 1))
        kept.append(rj)
    live = [j for j in range(y.shape[1]) if kept[j] is not None and scale[j] > 0]
    if pool and len(live) >= 2:
        samples = [kept[j] for j in live]
        p = levene_median_pvalue(samples)
        if np.isfinite(p) and p > pool_pvalue:
            num = sum(float(np.sum(s**2)) for s in samples)
            den = sum(max(len(s) - 1, 1) for s in samples)
            scale[live] = np.sqrt(num / den)
    return scale / np.sqrt(2.0)


def step_threshold(sigma: np.ndarray, factor: float, floor: float) -> np.ndarray:
    """The step test's threshold on |Δy|: max(k·√2·σ, floor) (Δy holds two samples' noise)."""
    return np.maximum(factor * np.sqrt(2.0) * sigma, floor)


@lru_cache(maxsize=None)
def chi2_threshold(factor: float, d: int) -> float:
    """Threshold of the χ² test on a d-variable displacement with the false-alarm rate of a k-σ test."""
    from scipy.special import chdtri, ndtr  # = stats.chi2.isf, stats.norm.sf (see binomial_interval)

    return float(chdtri(d, 2.0 * ndtr(-factor)))


def levene_median_pvalue(samples: list[np.ndarray]) -> float:
    """p-value of the Brown–Forsythe test (Levene's, centred at the medians) that the samples share
    one variance: ``scipy.stats.levene(*samples, center="median").pvalue``, bit for bit, without
    importing scipy.stats (~1.5 s of CPU per learning process)."""
    from scipy.special import fdtrc

    k = len(samples)
    ni = np.array([len(s) for s in samples], float)
    n = ni.sum()
    z = [np.abs(s - np.median(s)) for s in samples]
    zi = np.array([zz.mean() for zz in z])
    zbar = np.sum(zi * ni) / n
    num = (n - k) * np.sum(ni * (zi - zbar) ** 2)
    den = (k - 1) * sum(np.sum((zz - m) ** 2) for zz, m in zip(z, zi))
    with np.errstate(divide="ignore", invalid="ignore"):  # no spread at all: NaN, as scipy.stats gives
        return float(fdtrc(k - 1, n - k, num / den))


def rest_mean(rest: list[float]) -> float:
    """``float(np.mean(rest))``, bit for bit, cheaper on short stretches.

    numpy adds fewer than 8 numbers one after the other from 0 (its pairwise summation
    unrolls by 8 above that), which is what the loop below does; longer stretches go to
    numpy's own sum.  (tests/test_learn_speed_exact.py checks both against np.mean.)
    """
    n = len(rest)
    if 0 < n < 8:
        tot = 0.0
        for v in rest:
            tot += v
        return tot / n
    return float(np.add.reduce(np.array(rest, dtype=float))) / n


def change_point(rest: list[float], current: float) -> tuple[float, float, int]:
    """Best single level change in [rest..., current]; returns (old mean, new mean, m).

    m is the index of the first sample of the new level (1 ≤ m ≤ len(rest)).
    """
    seq = np.asarray(rest + [current])
    L = len(seq)
    cs = np.cumsum(seq)
    m = np.arange(1, L)
    left = cs[m - 1] / m
    right = (cs[-1] - cs[m - 1]) / (L - m)
    score = np.abs(left - right) * np.sqrt(m * (L - m) / L)
    i = int(np.argmax(score))
    return float(left[i]), float(right[i]), int(m[i])


@dataclass
class PendingMove:
    """A move waiting for its persistence check (point 3 of the module docstring).

    Attributes
    ----------
    var, record : the variable and the record the move is dated to.
    rest_mean, rest_n : mean and size of the rest stretch before the move (the old level).
    held : samples since the move that stayed away from the old level.
    rest, rest_start : that rest stretch and the record index of its second sample, to
        resume it if the move turns out to be a spike.
    """

    var: int
    record: int
    rest_mean: float
    rest_n: int
    held: int
    rest: list[float]
    rest_start: int


class MotionTest:
    """Which variables moved in each step, and which moves persisted (III.1, III.2 with noise).

    Parameters
    ----------
    noise : (ℓ,) σ per variable.
    threshold_factor : k of the step and rest tests.
    floor : smallest threshold (observation units).
    persistence_factor, persist_steps : a move persists when the next ``persist_steps``
        samples stay this many σ away from the old rest level.

    Attributes
    ----------
    rest : per variable, its samples since it last moved (its rest stretch).
    rest_b : record index of the second sample of each rest stretch.
    pending : moves waiting for their persistence check.
    n_conf : (ℓ,) persistent moves per variable (the column counts of ``records.C``).
    fresh : the variable's last sample is the first of an episode (a move away from it
        is a motion but not evidence: that sample may itself be an outlier).
    """

    def __init__(self, noise: np.ndarray, *, threshold_factor: float, floor: float,
                 persistence_factor: float, persist_steps: int) -> None:
        self.noise = noise
        self.ell = noise.size
        self.threshold_factor = threshold_factor
        self.floor = floor
        self.persistence_factor = persistence_factor
        self.persist_steps = persist_steps
        self.rest: list[list[float]] = [[] for _ in range(self.ell)]
        self.rest_b = np.zeros(self.ell, dtype=np.int64)
        self.pending: list[PendingMove] = []
        self.n_conf = np.zeros(self.ell, dtype=np.int64)
        self.fresh = np.ones(self.ell, dtype=bool)
        # running sums of each rest stretch: (the list they belong to, its length, Σy, Σ|y|)
        self._sums: list[tuple[list[float], int, float, float] | None] = [None] * self.ell

    def _surely_at_rest(self, j: int, rest: list[float], yj: float, rest_thr: float) -> bool:
        """The rest test cannot fire: |yj − mean(rest)| ≤ rest_thr with room for round-off.

        The mean is taken from a running (sequential) sum; numpy's pairwise sum of the same
        samples differs from it by at most 2·n·u·Σ|y| (u the unit round-off), so when the
        deviation clears the threshold by more than a bound on that (and on the roundings
        of the division and the difference), the exact test — ``np.mean(rest)`` as before —
        gives the same answer.  Otherwise the caller takes the exact mean.
        """
        n = len(rest)
        c = self._sums[j]
        if c is None or c[0] is not rest or c[1] != n:
            tot = tot_abs = 0.0
            for v in rest:
                tot += v
                tot_abs += abs(v)
        else:
            tot, tot_abs = c[2], c[3]
        self._sums[j] = (rest, n, tot, tot_abs)
        dev = abs(yj - tot / n)
        return dev + 8.0 * _U * (tot_abs + abs(yj) + dev) + 1e-300 < rest_thr

    def _rest_append(self, j: int, rest: list[float], yj: float) -> None:
        """yj joins variable j's rest stretch (a long rest keeps its last ``REST_KEEP`` samples)."""
        rest.append(yj)
        c = self._sums[j]
        if c is not None and c[0] is rest and c[1] == len(rest) - 1:
            self._sums[j] = (rest, c[1] + 1, c[2] + yj, c[3] + abs(yj))
        if len(rest) > 2 * REST_KEEP:  # a long rest: its level is known well enough
            del rest[:REST_KEEP]
            self.rest_b[j] += REST_KEEP
            self._sums[j] = None

    def confirm(self, records: StepRecords, e: int, j: int, new_conf: list[int]) -> None:
        """Record j's move in record e as persistent (once)."""
        if not records.C.a[e, j]:
            records.C.a[e, j] = True
            self.n_conf[j] += 1
            new_conf.append(j)

    def start_episode(self, y: np.ndarray, records: StepRecords) -> None:
        """A reset: every variable starts a new rest stretch at ``y``."""
        # a reset ends the check: a move whose new level held at least one more sample counts
        dummy: list[int] = []
        for p in self.pending:
            if p.held >= 1:
                self.confirm(records, p.record, p.var, dummy)
        self.pending = []
        for j in range(self.ell):
            self.rest[j] = [float(y[j])]
            self.rest_b[j] = records.n
        # the first sample of an episode may itself be an outlier: a move away from it is
        # a motion (III.2) but not evidence for a group
        self.fresh = np.ones(self.ell, dtype=bool)

    def step(self, records: StepRecords, t: int, y: np.ndarray, yp: np.ndarray,
             groups: list[list[int]], var_group: np.ndarray) -> tuple[set[int], list[int]]:
        """Test the step yp → y just stored as record ``t``.

        Marks ``records.M`` (also earlier records: a slow push dated back, a spike undone)
        and ``records.C`` (moves found persistent now).

        Parameters
        ----------
        records : the step records; ``t`` is the last one.
        y, yp : y(t) and y(t−1).
        groups, var_group : the groups found so far (Y1 is groups[0]) and each variable's group.

        Returns
        -------
        (records whose moves changed, variables with a new persistent move)
        """
        ell, sig = self.ell, self.noise
        k, fl = self.threshold_factor, self.floor
        M = records.M.a
        dirty = {t}
        new_conf: list[int] = []

        # 1. persistence of earlier moves: evidence once the new level held for
        # ``persist_steps`` more samples; a return to the old level marks a spike
        keep, spiked = [], {}
        yl, sl = y.tolist(), sig.tolist()
        for p in self.pending:
            j = p.var
            if j in spiked:
                continue
            thr = max(self.persistence_factor * sl[j] * math.sqrt(1.0 + 1.0 / p.rest_n), 0.5 * fl)
            if abs(yl[j] - p.rest_mean) <= thr:
                spiked[j] = p
                continue
            p.held += 1
            if p.held >= self.persist_steps:
                self.confirm(records, p.record, j, new_conf)
            else:
                keep.append(p)
        self.pending = [p for p in keep if not (p.var in spiked and p.record >= spiked[p.var].record)]
        if not groups:
            spiked = {}  # before Y1 exists a hand coordinate may be among them: keep its motion
        for j, p in spiked.items():
            if var_group[j] == 0:
                continue  # the hand goes and comes back: real motion, only not evidence
            # an object back at its old rest level within a few steps: a spike (or burst)
            # of noise, not a push — undo it and its echoes, resume the old rest stretch
            e = p.record
            later = np.flatnonzero(M[e:t, j]) + e
            M[later, j] = False
            dirty.update(later.tolist())
            self.rest[j] = list(p.rest) + [yl[j]]
            self.rest_b[j] = p.rest_start
        skip = set(j for j in spiked if var_group[j] != 0)

        # 2. motion test (III.1, III.2 with the noise model), on Python floats: per-variable
        # numpy scalar arithmetic cost ~1 µs an operation, the same IEEE operations on floats
        # a tenth of that (math.sqrt and np.sqrt are both correctly rounded)
        step_thr = step_threshold(sig, k, fl).tolist()
        dy = np.abs(y - yp).tolist()
        fresh = self.fresh.tolist()
        for j in range(ell):
            if j in skip:
                continue
            rest = self.rest[j]
            n = len(rest)
            yj = yl[j]
            rest_thr = max(k * sl[j] * math.sqrt(1.0 + 1.0 / n), fl)
            step_hit = dy[j] > step_thr[j]
            if not step_hit and self._surely_at_rest(j, rest, yj, rest_thr):
                self._rest_append(j, rest, yj)
                continue
            rmean = rest_mean(rest)  # the level a move is measured from: np.mean's, exactly
            rest_hit = abs(yj - rmean) > rest_thr
            if not (step_hit or rest_hit):
                self._rest_append(j, rest, yj)
                continue
            e = t
            if rest_hit and not step_hit and n >= 2:
                old, new, m = change_point(rest, yj)
                e = int(self.rest_b[j]) + m - 1
                if e < t:  # dated back: the new level already held for n − m more samples
                    M[e, j] = True
                    dirty.add(e)
                    sd = sl[j] * math.sqrt(1.0 / m + 1.0 / (n + 1 - m))
                    if abs(new - old) > max(self.persistence_factor * sd, 0.5 * fl):
                        if n - m >= self.persist_steps:
                            self.confirm(records, e, j, new_conf)
                        else:
                            self.pending.append(PendingMove(j, e, old, m, n - m, rest[:m], int(self.rest_b[j])))
                    self.rest[j] = [yj]
                    self.rest_b[j] = t + 1
                    continue
            M[t, j] = True
            if not fresh[j]:
                self.pending.append(PendingMove(j, t, rmean, n, 0, rest, int(self.rest_b[j])))
            self.rest[j] = [yj]
            self.rest_b[j] = t + 1
        self.fresh[:] = False
        # 2b. a group moved when its displacement as a whole is beyond the noise (χ² test
        # with the same false-alarm rate), though no single coordinate is: a hand moving
        # 1 cm diagonally changes each coordinate by 7 mm, below the 8.5 mm threshold.
        # On floats again: numpy sums fewer than 8 numbers in order from 0, as Python does.
        mt, ypl = M[t].tolist(), yp.tolist()
        for g, vs in enumerate(groups):
            if len(vs) < 2 or any(mt[v] for v in vs) or any(sl[v] <= 0 for v in vs):
                continue
            z2 = [(yl[v] - ypl[v]) * (yl[v] - ypl[v]) / (2.0 * (sl[v] * sl[v])) for v in vs]
            tot = 0.0
            for z in z2:
                tot += z
            if len(vs) >= 8:
                tot = float(np.sum(z2))  # pairwise from 8 on
            if tot > chi2_threshold(self.threshold_factor, len(vs)):
                v = vs[z2.index(max(z2))]  # the first largest, as np.argmax
                M[t, v] = True
                mt[v] = True
        if M[t].any():
            records.n_active += 1
        return dirty, new_conf

    # ------------------------------------------------------------------ file format
    def to_arrays(self) -> dict[str, np.ndarray]:
        """The test's state as plain arrays (keys of the model file: rest_len, rest_flat, rest_b,
        fresh, pending_conf, pending_conf_mean, pending_conf_rest, n_conf)."""
        pc = np.array([[p.var, p.record, p.rest_n, p.held, len(p.rest), p.rest_start] for p in self.pending],
                      dtype=np.int64).reshape(-1, 6)
        return {
            "rest_len": np.array([len(r) for r in self.rest], dtype=np.int64),
            "rest_flat": np.array([v for r in self.rest for v in r], dtype=float),
            "rest_b": self.rest_b.copy(),
            "fresh": self.fresh.copy(),
            "pending_conf": pc,
            "pending_conf_mean": np.array([p.rest_mean for p in self.pending], dtype=float),
            "pending_conf_rest": np.array([v for p in self.pending for v in p.rest], dtype=float),
            "n_conf": self.n_conf.copy(),
        }

    def restore(self, arrays) -> None:
        """Load the state written by :meth:`to_arrays`.

        Raises
        ------
        ModelFormatError : inconsistent rest or pending state.
        KeyError, ValueError, IndexError : an array is missing or malformed.
        """
        ell = self.ell
        rl = np.asarray(arrays["rest_len"], np.int64)
        rf = np.asarray(arrays["rest_flat"], float)
        if rl.shape != (ell,) or rl.sum() != rf.size:
            raise ModelFormatError("ModeDiscovery rest state is inconsistent")
        off = np.concatenate([[0], np.cumsum(rl)])
        self.rest = [rf[off[j]:off[j + 1]].tolist() for j in range(ell)]
        self.rest_b = np.asarray(arrays["rest_b"], np.int64).copy()
        self.fresh = np.asarray(arrays["fresh"], bool).copy()
        pc = np.asarray(arrays["pending_conf"], np.int64).reshape(-1, 6)
        pcm = np.asarray(arrays["pending_conf_mean"], float)
        pcr = np.asarray(arrays["pending_conf_rest"], float)
        if pc[:, 4].sum() != pcr.size:
            raise ModelFormatError("ModeDiscovery pending state is inconsistent")
        po = np.concatenate([[0], np.cumsum(pc[:, 4])])
        self.pending = [PendingMove(int(j), int(e), float(m), int(rn), int(h), pcr[po[i]:po[i + 1]].tolist(), int(b))
                        for i, ((j, e, rn, h, _, b), m) in enumerate(zip(pc, pcm))]
        self.n_conf = np.asarray(arrays["n_conf"], np.int64).copy()
