"""Mode discovery from motion synchronousness (paper III-A, III-B; DESIGN points 3, 4).

The agent sees a flat observation vector ``y`` whose entries it cannot name.
From motion alone it finds

* the **indicator set** of every step — which variables moved (III.1, III.2);
* the **groups** Y1, Y2, ... of variables that belong to one body, in the order
  they are found (III.3, III.4): Y1 is what moves by itself (the hand), every
  later group is what a superset transition adds;
* the **chain** — which group pushes which (paper II: with its assumptions a
  chain, group k pushes group k+1);
* the **modes** — distinct indicator sets, i.e. sets of groups moving together,
  in discovery order;
* the stored observations ``O`` (III.5), the boundary databases ``B_ij`` (III.6)
  and the transition sets ``M_i``.

Where the paper says "Δy ≠ 0" we need a noise model; where it says "a new
mode" we need robustness to noise.  The choices, and why:

1. **Noise scale from a still period** (DESIGN 3, paper V).  ``calibrate``
   takes observations taken while the arm holds still and estimates each
   variable's noise σ from the robust scale of its differences Δy (median
   absolute deviation, then a 4-MAD-trimmed standard deviation for
   efficiency); a constant drift of a resting object does not inflate it.
   Thirty still samples give σ only to ±25 % per variable, so when Levene's
   test (median-centred) does not reject equal variances (p > 10⁻³) the
   variables share one pooled σ — four times the data.  A floor stands in for
   σ = 0 (noise-free simulation: DART's contact relaxation moves a resting
   object by ~10⁻⁵ per step).

2. **Motion test** (III.2 with noise).  Variable j moved at step t when
   ``|Δy_j(t)| > k·√2·σ_j`` (the step test) **or** when ``y_j(t)`` left its
   *rest level* — the mean of its samples since it last moved — by more than
   ``k·σ_j·√(1 + 1/n)`` (the rest test: the paper's own suggestion in V, "by
   preceding measurement").  The rest test is √2 more sensitive after a rest
   and catches an object that is pushed slowly (a few millimetres per step,
   each step below the noise) once its displacement adds up; its move is then
   dated by the change point of the rest stretch, so that a slow push is
   attributed to the step in which it happened.  k = 6 keeps false alarms
   below 10⁻⁸ per sample for Gaussian noise.

3. **Group level, not variable level.**  A moving hand often changes one
   coordinate by less than the noise threshold (the hand moves 2 cm per
   babbling step; each coordinate is under 8.5 mm about 40 % of the time).
   Taken literally, III.2 would then see the modes {hand.x} and {hand.x,
   hand.y}, and III.3 would make hand.y a "new group".  So a step's mode is
   the set of *groups* with at least one moving variable, and its indicator
   set is the union of their variables.  Groups are formed from evidence:

   * a variable's moves count as evidence only when **persistent**: the next
     three samples stay away from the old rest level (by 3σ; fewer if the
     episode ends first).  A noise spike or a short burst, which comes back,
     is never evidence — however often it recurs.  (A pushed object stays
     where it was pushed; to come back it must be pushed from the other side,
     which takes the pusher more than three steps.)  Because of this
     one persistent move is enough (``min_events = 1``), which is what finds
     an object that was pushed once (object 2 in some babbling logs).
   * **Y1** is formed after a warm-up (``warmup`` active steps): the most
     active variable, then, in order of activity, every variable that does not
     *depend* on Y1 — j depends on a group g when j (almost) never moves
     without g while g moves without j in most (≥ ``push_fraction``) of its
     moves — a pusher is out of contact most of the time.  Each hand
     coordinate moves without the other; a pushed object never moves without
     the hand.  The
     warm-up is long (200 steps, two episodes) because in a short stretch one
     hand coordinate can move only together with the other (a mostly vertical
     motion), and a box can be pushed in 40 % of the first 50 steps.
   * a later variable j is placed by its dependences on the existing groups:
     if it depends on none it moves by itself, hence belongs to the robot (Y1;
     paper II: objects do not move by themselves); otherwise let g* be the
     deepest group it depends on.  j joins g* when g* (almost) never moves
     without it — one body — or a group already pushed by g* with which j
     mostly moves (another coordinate of that object), and otherwise **starts
     a new group pushed by g***: the paper's superset transition (III.3).  The rate at which g*
     moves without j is judged by its Clopper–Pearson interval and j waits
     while the interval straddles the line: for Y1, whose coordinates miss
     some of the hand's moves, the line is ``push_fraction`` (95 %); for an
     object it is ``dependence_tol`` at 99.9 %, because two objects resting
     against each other move together for a long time before one is pushed
     back alone (a premature "one body" merged two such objects after 30
     moves; the scenes' objects are 1-D anyway).  A variable waits, too,
     while another unplaced variable sits between g* and it in the chain.
     Dependence on a pushed group is judged within ±1 step, since a slow push
     may be dated a step apart for two objects; on Y1 exactly, against a
     lenient (3σ) test of "Y1 moved at all".
   * groups only grow; group ids and mode ids never change once given, so the
     online answers stay valid.

4. **Modes.**  A set of moving groups that is closed under "pushed by" (every
   moving group's pusher moves too) is registered the first time it is seen —
   the paper's rule.  Any other set (an object moving with its pusher still)
   contradicts the paper's assumptions and is registered only after it recurs
   ``min_mode_count`` times.  The empty set (nothing moved) is not a mode, and
   the difference across an episode reset is not a motion.

Everything is deterministic: no randomness is used at all.

Examples
--------
>>> import numpy as np
>>> md = ModeDiscovery(warmup=20).calibrate(np.zeros((10, 3)))
>>> ys = [[0.01 * t, 0.02 * t, 0.0 if t < 60 else 0.01 * (t - 59)] for t in range(65)]
>>> _ = [md.observe(y) for y in ys]
>>> md.groups_, md.chain_
([[0, 1], [2]], [(0, 1)])
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
from scipy import stats

from planshift.errors import InvalidInputError, ModelFormatError, NotFittedError

FORMAT_VERSION = 1
_MAX_GROUPS = 62  # mode keys are int64 bitmasks over group ids
_REST_KEEP = 1000  # samples of a rest stretch kept (bounded memory and change-point cost)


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


class _Buf:
    """A growable 2-D (or 1-D) numpy buffer (amortised O(1) append)."""

    def __init__(self, width: int | None, dtype, fill=0) -> None:
        self.width, self.dtype, self.fill = width, dtype, fill
        shape = (64,) if width is None else (64, width)
        self.a = np.full(shape, fill, dtype=dtype)
        self.n = 0

    def append(self, row) -> None:
        if self.n == len(self.a):
            shape = (2 * len(self.a),) + self.a.shape[1:]
            new = np.full(shape, self.fill, dtype=self.dtype)
            new[: self.n] = self.a[: self.n]
            self.a = new
        self.a[self.n] = row
        self.n += 1

    @property
    def v(self) -> np.ndarray:
        return self.a[: self.n]

    @classmethod
    def from_array(cls, arr: np.ndarray, width, dtype, fill=0) -> "_Buf":
        b = cls(width, dtype, fill)
        arr = np.asarray(arr, dtype=dtype)
        cap = max(64, int(2 ** np.ceil(np.log2(max(len(arr), 1)))))
        shape = (cap,) if width is None else (cap, width)
        b.a = np.full(shape, fill, dtype=dtype)
        b.a[: len(arr)] = arr
        b.n = len(arr)
        return b


def _binomial_interval(k: int, n: int, confidence: float) -> tuple[float, float]:
    """Two-sided Clopper–Pearson interval of a rate from k successes in n trials."""
    if n <= 0:
        return 0.0, 1.0
    a = (1.0 - confidence) / 2.0
    lo = 0.0 if k <= 0 else float(stats.beta.ppf(a, k, n - k + 1))
    hi = 1.0 if k >= n else float(stats.beta.ppf(1.0 - a, k + 1, n - k))
    return lo, hi


def _as_vector(v, name: str, size: int | None = None) -> np.ndarray:
    try:
        arr = np.asarray(v, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise InvalidInputError(f"{name} must be a vector of numbers") from None
    if size is not None and arr.shape != (size,):
        raise InvalidInputError(f"{name} must have {size} entries, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{name} must be finite (no NaN or infinity)")
    return arr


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
        p = stats.levene(*samples, center="median").pvalue
        if np.isfinite(p) and p > pool_pvalue:
            num = sum(float(np.sum(s**2)) for s in samples)
            den = sum(max(len(s) - 1, 1) for s in samples)
            scale[live] = np.sqrt(num / den)
    return scale / np.sqrt(2.0)


class ModeDiscovery:
    """Online discovery of groups, chain and modes from motion synchronousness (III-B).

    Parameters
    ----------
    threshold_factor : k; a variable moved when |Δy| > k·√2·σ or it left its rest level by k·σ.
    floor : smallest threshold (observation units); stands in for σ = 0 (noise-free data).
    persistence_factor, persist_steps : a move is evidence for a new group only if the next
        ``persist_steps`` samples stay this many σ away from the old rest level (a spike
        comes back; a pushed object stays where it was pushed).
    min_events : persistent moves a variable needs before it is placed in a group.
    warmup : active steps (some variable moved) before Y1 is formed.
    dependence_tol : j "never moves without" g when at most this fraction of j's moves lack g.
    push_fraction : ... and g pushes j (rather than being the same body) when g moves without j
        in at least this fraction of g's moves (a pusher moves mostly without contact).
    support_factor : the lenient threshold (in σ) for "g moved at all" when j surely moved.
    confidence : level of the interval on "how often g moves without j" that decides between
        one body and a push; while the interval straddles the line, j waits (absence of
        independent motion needs evidence; a push is clear after a few moves).
    min_mode_count : occurrences a non-push-closed set of moving groups needs to become a mode.
    pool_noise : pool the calibrated σ across variables when compatible (see
        :func:`robust_noise_scale`).
    noise_sigma : optional known σ (scalar or (ℓ,)); then ``calibrate`` is not needed.

    Attributes (after ``calibrate``/``fit``)
    ----------------------------------------
    noise_ : (ℓ,) σ per variable.
    thresholds_ : (ℓ,) step thresholds max(k·√2·σ, floor).
    groups_ : list of observation index lists Y1, Y2, ... in discovery order.
    pushers_ : pusher group of each group (None for Y1).
    chain_ : list of (pusher, pushed) group pairs.
    modes_ : indicator set (sorted observation indices) of each mode, discovery order.
    mode_groups_ : moving groups of each mode.
    mode_counts_ : stored steps per mode.
    step_modes_ : (N,) mode of every ``observe`` call (−1: none / reset / not a mode yet).
    O_ : {(mode, group): (n, |group|) array} stored observations y(group) (III.5).
    B_ : {(i, j): BoundaryData} boundary databases (III.6).
    M_ : {i: sorted list of modes reached from i in one step} (transition sets).
    transitions_ : {(i, j): count} observed direct transitions i → j.

    Raises
    ------
    InvalidInputError : a parameter out of range.

    Examples
    --------
    >>> md = ModeDiscovery(noise_sigma=0.0)
    >>> md.observe([0.0, 0.0]) is None  # first observation of an episode: no Δy yet
    True
    """

    def __init__(self, *, threshold_factor: float = 6.0, floor: float = 1e-4,
                 persistence_factor: float = 3.0, persist_steps: int = 3, min_events: int = 1,
                 warmup: int = 200,
                 dependence_tol: float = 0.1, push_fraction: float = 0.5, support_factor: float = 3.0,
                 confidence: float = 0.95, min_mode_count: int = 3, pool_noise: bool = True,
                 noise_sigma=None) -> None:
        self.threshold_factor = threshold_factor
        self.floor = floor
        self.persistence_factor = persistence_factor
        self.persist_steps = persist_steps
        self.min_events = min_events
        self.warmup = warmup
        self.dependence_tol = dependence_tol
        self.push_fraction = push_fraction
        self.support_factor = support_factor
        self.confidence = confidence
        self.min_mode_count = min_mode_count
        self.pool_noise = pool_noise
        self.noise_sigma = noise_sigma
        self._check_params()
        self._ell: int | None = None
        self.noise_: np.ndarray | None = None
        if noise_sigma is not None:
            sig = np.atleast_1d(np.asarray(noise_sigma, dtype=float)).reshape(-1)
            if not np.all(np.isfinite(sig)) or np.any(sig < 0):
                raise InvalidInputError("noise_sigma must be finite and >= 0")
            self.noise_ = sig
            if sig.size > 1:
                self._reset_state(sig.size)

    # ------------------------------------------------------------------ parameters
    def _check_params(self) -> None:
        for name in ("threshold_factor", "floor", "persistence_factor", "dependence_tol", "push_fraction",
                     "support_factor"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not np.isfinite(v) or v <= 0:
                raise InvalidInputError(f"{name} must be a positive finite number")
        if self.dependence_tol >= 0.5:
            raise InvalidInputError("dependence_tol must be below 0.5")
        if not 0 < self.push_fraction < 1:
            raise InvalidInputError("push_fraction must be in (0, 1)")
        if not (isinstance(self.confidence, (int, float)) and 0.5 <= self.confidence < 1):
            raise InvalidInputError("confidence must be in [0.5, 1)")
        for name in ("min_events", "warmup", "min_mode_count", "persist_steps"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise InvalidInputError(f"{name} must be a positive integer")

    # ------------------------------------------------------------------ state
    def _reset_state(self, ell: int) -> None:
        if self.noise_ is not None and self.noise_.size not in (1, ell):
            raise InvalidInputError(f"noise_sigma has {self.noise_.size} entries but y has {ell}")
        if self.noise_ is not None and self.noise_.size == 1:
            self.noise_ = np.full(ell, float(self.noise_[0]))
        self._ell = ell
        self._th_dim: int | None = None
        # records: one per step with a valid Δy (not the first of an episode)
        self._Y = _Buf(ell, float)
        self._Yp = _Buf(ell, float)
        self._TH: _Buf | None = None
        self._THp: _Buf | None = None
        self._M = _Buf(ell, bool, False)      # raw "moved" mask (III.2 with thresholds)
        self._C = _Buf(ell, bool, False)      # persistent (confirmed) moves: group evidence
        self._ep = _Buf(None, np.int64)
        self._step = _Buf(None, np.int64)     # global observe-call index of the record
        self._key = _Buf(None, np.int64)      # bitmask of moving groups
        self._lab = _Buf(None, np.int64, -1)  # mode id or -1
        self._step_modes = _Buf(None, np.int64, -1)
        self._n_calls = 0
        self._episode = -1
        self._prev_y: np.ndarray | None = None
        self._prev_th: np.ndarray | None = None
        # per-variable rest stretch: samples since the variable last moved
        self._rest: list[list[float]] = [[] for _ in range(ell)]
        self._rest_b = np.zeros(ell, dtype=np.int64)  # record index of the stretch's second sample
        # pending confirmations: [var, record, rest mean before, rest count before, samples held,
        # rest stretch before, its start index]
        self._pending_conf: list[list] = []
        self._n_conf = np.zeros(ell, dtype=np.int64)
        self._n_active = 0
        self._fresh = np.ones(ell, dtype=bool)
        self._chi2_cache: dict[int, float] = {}
        # structure
        self._var_group = np.full(ell, -1, dtype=np.int64)
        self._groups: list[list[int]] = []
        self._pusher: list[int] = []
        self._mode_keys: list[int] = []
        self._mode_of_key: dict[int, int] = {}

    def _require_ready(self) -> None:
        if self.noise_ is None:
            raise NotFittedError("call calibrate(y_still) first (or pass noise_sigma)")

    # ------------------------------------------------------------------ calibration
    def calibrate(self, y_still) -> "ModeDiscovery":
        """Estimate the noise scale and thresholds from a still period (DESIGN 3).

        Resets everything learned so far.

        Parameters
        ----------
        y_still : (C, ℓ) observations taken while the arm holds still, C ≥ 3.

        Returns
        -------
        self

        Raises
        ------
        InvalidInputError : not a finite (C, ℓ) array with C ≥ 3.

        Examples
        --------
        >>> ModeDiscovery().calibrate(np.zeros((4, 2))).thresholds_.tolist()
        [0.0001, 0.0001]
        """
        sig = robust_noise_scale(y_still, pool=self.pool_noise)
        self.noise_ = sig
        self._reset_state(sig.size)
        return self

    @property
    def thresholds_(self) -> np.ndarray:
        self._require_ready()
        return np.maximum(self.threshold_factor * np.sqrt(2.0) * self.noise_, self.floor)

    # ------------------------------------------------------------------ online
    def observe(self, y, *, theta=None, new_episode: bool = False) -> int | None:
        """Take one observation; return the mode of the step that led to it.

        Parameters
        ----------
        y : (ℓ,) observation at this step.
        theta : optional (n,) joint angles, stored for the motion mappings.
        new_episode : a reset happened before this observation (Δy across it is ignored).

        Returns
        -------
        The mode id of the motion from the previous observation to this one, or
        None when nothing moved (the empty set is not a mode), on the first
        observation of an episode, or while the motion is not (yet) a mode
        (before Y1 is formed; a set that must recur first).

        Raises
        ------
        NotFittedError : neither calibrated nor given ``noise_sigma``.
        InvalidInputError : ``y``/``theta`` not finite or of the wrong length.

        Examples
        --------
        >>> md = ModeDiscovery(noise_sigma=0.0, warmup=2)
        >>> [md.observe([0.1 * t, 0.0]) for t in range(8)]  # Y1 needs evidence first
        [None, None, None, None, None, 0, 0, 0]
        >>> md.step_modes_.tolist()  # ... then the earlier steps are labelled too
        [-1, 0, 0, 0, 0, 0, 0, 0]
        """
        self._require_ready()
        if self._ell is None:  # a scalar noise_sigma: ℓ comes from the first observation
            self._reset_state(_as_vector(y, "y").size)
        y = _as_vector(y, "y", self._ell)
        th = None
        if theta is not None:
            th = _as_vector(theta, "theta", self._th_dim)
            if self._th_dim is None:
                self._th_dim = th.size
                self._TH = _Buf(th.size, float, np.nan)
                self._THp = _Buf(th.size, float, np.nan)
                # earlier records had no theta
                for _ in range(self._Y.n):
                    self._TH.append(np.nan)
                    self._THp.append(np.nan)
        call = self._n_calls
        self._n_calls += 1
        if new_episode or self._prev_y is None:
            self._start_episode(y, th)
            self._step_modes.append(-1)
            return None
        t = self._record(y, th, call)
        lab = int(self._lab.v[t])
        self._step_modes.append(lab)
        # the label of this step may have been changed by a retro-dated move: keep step_modes in sync
        return None if lab < 0 else lab

    def _start_episode(self, y: np.ndarray, th) -> None:
        self._episode += 1
        self._prev_y, self._prev_th = y, th
        # a reset ends the check: a move whose new level held at least one more sample counts
        dummy: list[int] = []
        for j, e, _, _, held, _, _ in self._pending_conf:
            if held >= 1:
                self._confirm(e, j, dummy)
        self._pending_conf = []
        for j in range(self._ell):
            self._rest[j] = [float(y[j])]
            self._rest_b[j] = self._Y.n
        # the first sample of an episode may itself be an outlier: a move away from it is
        # a motion (III.2) but not evidence for a group
        self._fresh = np.ones(self._ell, dtype=bool)

    def _record(self, y: np.ndarray, th, call: int) -> int:
        ell, sig = self._ell, self.noise_
        k, fl = self.threshold_factor, self.floor
        t = self._Y.n
        yp = self._prev_y
        self._Y.append(y)
        self._Yp.append(yp)
        if self._TH is not None:
            self._TH.append(np.nan if th is None else th)
            self._THp.append(np.nan if self._prev_th is None else self._prev_th)
        self._ep.append(self._episode)
        self._step.append(call)
        self._M.append(False)
        self._C.append(False)
        self._key.append(0)
        self._lab.append(-1)
        self._prev_y, self._prev_th = y, th
        M = self._M.a
        dirty = {t}
        new_conf: list[int] = []

        # 1. persistence of earlier moves: evidence once the new level held for
        # ``persist_steps`` more samples; a return to the old level marks a spike
        keep, spiked = [], {}
        for item in self._pending_conf:
            j, e, rmean, rn, held = item[:5]
            if j in spiked:
                continue
            thr = max(self.persistence_factor * sig[j] * np.sqrt(1.0 + 1.0 / rn), 0.5 * fl)
            if abs(y[j] - rmean) <= thr:
                spiked[j] = item
                continue
            item[4] = held + 1
            if item[4] >= self.persist_steps:
                self._confirm(e, j, new_conf)
            else:
                keep.append(item)
        self._pending_conf = [it for it in keep if not (it[0] in spiked and it[1] >= spiked[it[0]][1])]
        if not self._groups:
            spiked = {}  # before Y1 exists a hand coordinate may be among them: keep its motion
        for j, item in spiked.items():
            if self._var_group[j] == 0:
                continue  # the hand goes and comes back: real motion, only not evidence
            # an object back at its old rest level within a few steps: a spike (or burst)
            # of noise, not a push — undo it and its echoes, resume the old rest stretch
            e = item[1]
            M = self._M.a
            later = np.flatnonzero(M[e:t, j]) + e
            M[later, j] = False
            dirty.update(later.tolist())
            self._rest[j] = list(item[5]) + [float(y[j])]
            self._rest_b[j] = item[6]
        skip = set(j for j in spiked if self._var_group[j] != 0)

        # 2. motion test (III.1, III.2 with the noise model)
        step_thr = np.maximum(k * np.sqrt(2.0) * sig, fl)
        dy = np.abs(y - yp)
        for j in range(ell):
            if j in skip:
                continue
            rest = self._rest[j]
            n = len(rest)
            rmean = float(np.mean(rest))
            rest_thr = max(k * sig[j] * np.sqrt(1.0 + 1.0 / n), fl)
            step_hit = dy[j] > step_thr[j]
            rest_hit = abs(y[j] - rmean) > rest_thr
            if not (step_hit or rest_hit):
                rest.append(float(y[j]))
                if len(rest) > 2 * _REST_KEEP:  # a long rest: its level is known well enough
                    del rest[:_REST_KEEP]
                    self._rest_b[j] += _REST_KEEP
                continue
            e = t
            if rest_hit and not step_hit and n >= 2:
                old, new, m = self._change_point(rest, float(y[j]))
                e = int(self._rest_b[j]) + m - 1
                if e < t:  # dated back: the new level already held for n − m more samples
                    M[e, j] = True
                    dirty.add(e)
                    sd = sig[j] * np.sqrt(1.0 / m + 1.0 / (n + 1 - m))
                    if abs(new - old) > max(self.persistence_factor * sd, 0.5 * fl):
                        if n - m >= self.persist_steps:
                            self._confirm(e, j, new_conf)
                        else:
                            self._pending_conf.append([j, e, old, m, n - m, rest[:m], int(self._rest_b[j])])
                    self._rest[j] = [float(y[j])]
                    self._rest_b[j] = t + 1
                    continue
            M[t, j] = True
            if not self._fresh[j]:
                self._pending_conf.append([j, t, rmean, n, 0, rest, int(self._rest_b[j])])
            self._rest[j] = [float(y[j])]
            self._rest_b[j] = t + 1
        self._fresh[:] = False
        # 2b. a group moved when its displacement as a whole is beyond the noise (χ² test
        # with the same false-alarm rate), though no single coordinate is: a hand moving
        # 1 cm diagonally changes each coordinate by 7 mm, below the 8.5 mm threshold.
        for g, vs in enumerate(self._groups):
            if len(vs) < 2 or M[t, vs].any() or np.any(sig[vs] <= 0):
                continue
            z2 = (y[vs] - yp[vs]) ** 2 / (2.0 * sig[vs] ** 2)
            if z2.sum() > self._chi2(len(vs)):
                M[t, vs[int(np.argmax(z2))]] = True
        if M[t].any():
            self._n_active += 1

        # 3. structure: place variables that gathered evidence
        changed = False
        if not self._groups:
            changed = self._try_form_y1()
        if self._groups and (changed or any(self._var_group[j] < 0 for j in new_conf)):
            changed = self._place_pending() or changed
        if changed:
            self._relabel_all()
        else:
            for r in sorted(dirty):
                self._relabel_record(r)
        return t

    def _chi2(self, d: int) -> float:
        q = self._chi2_cache.get(d)
        if q is None:
            p = 2.0 * stats.norm.sf(self.threshold_factor)
            q = self._chi2_cache[d] = float(stats.chi2.isf(p, d))
        return q

    @staticmethod
    def _change_point(rest: list[float], current: float):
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

    def _confirm(self, e: int, j: int, new_conf: list[int]) -> None:
        if not self._C.a[e, j]:
            self._C.a[e, j] = True
            self._n_conf[j] += 1
            new_conf.append(j)

    # ------------------------------------------------------------------ structure
    def _group_masks(self) -> np.ndarray:
        M = self._M.v
        G = np.zeros((len(M), len(self._groups)), dtype=bool)
        for g, vs in enumerate(self._groups):
            G[:, g] = M[:, vs].any(axis=1)
        return G

    def _support(self, vs: list[int], rows=None) -> np.ndarray:
        """Records where group ``vs`` shows *some* motion: a lenient test (``support_factor``).

        "Did j move without g?" asks whether g moved at all while j surely did, so g's
        side uses a lower threshold (3σ: a false alarm only makes j look pushed).
        """
        rows = slice(None) if rows is None else rows
        M = self._M.v[rows]
        sig = self.noise_[vs]
        k = self.support_factor
        d = self._Y.v[rows][:, vs] - self._Yp.v[rows][:, vs]
        thr = np.maximum(k * np.sqrt(2.0) * sig, self.floor)
        out = M[:, vs].any(axis=1) | (np.abs(d) > thr).any(axis=1)
        if len(vs) >= 2 and np.all(sig > 0):
            q = float(stats.chi2.isf(2.0 * stats.norm.sf(k), len(vs)))
            out |= ((d**2) / (2.0 * sig**2)).sum(axis=1) > q
        return out

    def _dilate(self, m: np.ndarray) -> np.ndarray:
        """m or its neighbour record within the same episode (±1 step)."""
        ep = self._ep.v
        out = m.copy()
        same = ep[1:] == ep[:-1]
        out[1:] |= m[:-1] & same
        out[:-1] |= m[1:] & same
        return out

    def _depth(self, g: int) -> int:
        d = 0
        while self._pusher[g] >= 0:
            g = self._pusher[g]
            d += 1
        return d

    def _chi2_moves(self, vs: list[int]) -> np.ndarray:
        """Records where the group ``vs`` moved as a whole (χ² test, see ``_record``)."""
        T = self._Y.n
        sig = self.noise_[vs]
        if len(vs) < 2 or np.any(sig <= 0):
            return np.zeros(T, dtype=bool)
        d = self._Y.v[:, vs] - self._Yp.v[:, vs]
        return ((d**2) / (2.0 * sig**2)).sum(axis=1) > self._chi2(len(vs))

    def _mark_group_moves(self, g: int) -> None:
        """Apply the group χ² test to every stored step of group g (after it formed or grew)."""
        vs = self._groups[g]
        M = self._M.v
        hit = self._chi2_moves(vs) & ~M[:, vs].any(axis=1)
        if hit.any():
            self._n_active += int(np.count_nonzero(hit & ~M.any(axis=1)))
            rows = np.flatnonzero(hit)
            d = np.abs(self._Y.v[rows][:, vs] - self._Yp.v[rows][:, vs]) / np.maximum(self.noise_[vs], 1e-300)
            M[rows, np.asarray(vs)[np.argmax(d, axis=1)]] = True

    def _new_group(self, vars_: list[int], pusher: int) -> None:
        if len(self._groups) >= _MAX_GROUPS:
            raise InvalidInputError(f"more than {_MAX_GROUPS} groups")
        self._groups.append(sorted(vars_))
        self._pusher.append(pusher)
        for j in vars_:
            self._var_group[j] = len(self._groups) - 1
        self._mark_group_moves(len(self._groups) - 1)

    def _join(self, j: int, g: int) -> None:
        self._groups[g] = sorted(self._groups[g] + [j])
        self._var_group[j] = g
        self._mark_group_moves(g)

    def _try_form_y1(self) -> bool:
        """Y1: grown from the most active variable by the ones that do not depend on it.

        The most active variable belongs to the robot (each hand coordinate moves in most
        babbling steps; an object moves only when pushed).  In order of activity, a variable
        joins Y1 unless it depends on Y1 as a whole: it (almost) never moves without some
        variable of Y1 while Y1 moves without it in most of its moves — a pushed object.  Testing against
        the group, not one coordinate, matters: a box pushed by the hand moves without
        ``hand.x`` whenever the hand's x change is under the noise threshold.
        """
        if self._n_active < self.warmup:
            return False
        cand = [j for j in range(self._ell) if self._n_conf[j] >= self.min_events]
        if not cand:
            return False
        cand.sort(key=lambda j: (-self._n_conf[j], j))
        C, M = self._C.v, self._M.v
        y1 = [cand[0]]
        for j in cand[1:]:
            G = M[:, y1].any(axis=1) | self._chi2_moves(y1)
            S = self._support(y1)
            Ej = C[:, j]
            nj, ng = int(self._n_conf[j]), int(np.count_nonzero(G))
            # j's side of "moves without" is its evidence (persistent moves), the other side
            # any motion of j at all: a coordinate that jiggles back still moved
            if self._rarely(np.count_nonzero(Ej & ~S), nj) and \
                    np.count_nonzero(G & ~M[:, j]) >= self.push_fraction * ng:
                continue  # depends on Y1: pushed, placed later by _place
            y1.append(j)
        self._new_group(y1, -1)
        return True

    def _rarely(self, a: int, n: int) -> bool:
        """a of n moves lacked the other group: "(almost) never" — the tolerance plus one
        exception, so that one move dated a step off or one sub-threshold hand step does
        not decide."""
        return a <= self.dependence_tol * n + 1

    def _place_pending(self) -> bool:
        changed = False
        progress = True
        while progress:
            progress = False
            todo = [j for j in range(self._ell)
                    if self._var_group[j] < 0 and self._n_conf[j] >= self.min_events]
            todo.sort(key=lambda j: (-self._n_conf[j], j))
            for j in todo:
                if self._place(j):
                    changed = progress = True
                    break  # group masks changed: recompute for the rest
        return changed

    def _place(self, j: int) -> bool:
        """Place variable j by its dependences on the groups (see the module docstring)."""
        C = self._C.v
        Ej = C[:, j]
        nj = int(np.count_nonzero(Ej))
        if nj == 0:
            return False
        G = self._group_masks()
        D = []
        a1 = int(np.count_nonzero(Ej & ~self._support(self._groups[0])))
        if self._rarely(a1, nj):
            D.append(0)
        dil = {}
        for g in range(1, len(self._groups)):
            dil[g] = self._dilate(G[:, g])
            sup = self._dilate(self._support(self._groups[g]))
            if self._rarely(int(np.count_nonzero(Ej & ~sup)), nj):
                D.append(g)
        if not D:
            # moves by itself: part of the robot (paper II), once it did so a few times
            if a1 >= 3:  # (a1 > tol·n + 1 here, so a1 >= 2 already)
                self._join(j, 0)
                return True
            return False
        # an unplaced variable k that j depends on (and not k on j) sits between g* and j in
        # the chain: place k first, or j would be attached one link too low
        M = self._M.v
        for k in range(self._ell):
            if k == j or self._var_group[k] >= 0 or self._n_conf[k] < self.min_events:
                continue
            Ek = C[:, k]
            if self._rarely(int(np.count_nonzero(Ej & ~self._dilate(M[:, k]))), nj) and \
                    not self._rarely(int(np.count_nonzero(Ek & ~self._dilate(M[:, j]))), int(self._n_conf[k])):
                return False
        gs = max(D, key=lambda g: (self._depth(g), g))
        ng = int(np.count_nonzero(G[:, gs]))
        a_gj = int(np.count_nonzero(G[:, gs] & ~self._M.v[:, j]))
        # Same body or pushed?  A pusher moves without what it pushes (out of contact);
        # one body's coordinates move together.  Decide on the rate r = a_gj / ng at which
        # g* moves without j, by its Clopper–Pearson interval, and wait while it is unclear.
        # For the robot (Y1), whose coordinates miss some of the hand's moves, the line is
        # ``push_fraction``; for an object, "(almost) never" — dependence_tol (a push once
        # the rate is surely above half of that).
        # Two objects resting against each other move together for a long time before
        # one is pushed back alone, so "one body" among objects needs much stronger
        # evidence (99.9 %) than a push does; a scene's objects are 1-D anyway.
        lo_r, hi_r = _binomial_interval(a_gj, ng, self.confidence)
        if gs == 0:
            if hi_r < self.push_fraction:
                self._join(j, gs)
                return True
            if lo_r < self.push_fraction:
                return False  # not clear yet: j stays pending
        else:
            if _binomial_interval(a_gj, ng, 0.999)[1] < self.dependence_tol:
                self._join(j, gs)
                return True
            if lo_r < 0.5 * self.dependence_tol:
                return False
        best, best_c = -1, 0
        for h in range(1, len(self._groups)):
            if self._pusher[h] != gs or h in D:
                continue
            c = int(np.count_nonzero(Ej & dil[h]))
            if c >= 0.5 * nj and c > best_c:
                best, best_c = h, c
        if best >= 0:
            self._join(j, best)  # another coordinate of an object pushed by g*
            return True
        self._new_group([j], gs)  # superset transition: a new group pushed by g* (III.3)
        return True

    # ------------------------------------------------------------------ labels
    def _closed(self, key: int) -> bool:
        """Every moving group's pusher moves too (a chain prefix under the paper's assumptions)."""
        g = 0
        while key >> g:
            if (key >> g) & 1 and self._pusher[g] >= 0 and not (key >> self._pusher[g]) & 1:
                return False
            g += 1
        return True

    def _key_of(self, t: int) -> int:
        mrow = self._M.a[t]
        gs = self._var_group[mrow & (self._var_group >= 0)]
        key = 0
        for g in np.unique(gs):
            key |= 1 << int(g)
        return self._close_keys(np.array([key], dtype=np.int64), np.array([t]))[0]

    def _close_keys(self, keys: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """Add a moving group's pusher when it shows some motion (the lenient test).

        A pushed object moved, its pusher's step was just under the strict threshold:
        physically the pusher moved (paper II), so the step belongs to the push mode
        rather than to a spurious "object moves alone" mode.
        """
        keys = keys.copy()
        for _ in range(len(self._groups)):
            grew = False
            for g, p in enumerate(self._pusher):
                if p < 0:
                    continue
                need = ((keys >> g) & 1).astype(bool) & ~((keys >> p) & 1).astype(bool)
                if need.any():
                    idx = np.flatnonzero(need)
                    ok = self._support(self._groups[p], rows[idx])
                    if ok.any():
                        keys[idx[ok]] |= np.int64(1) << p
                        grew = True
            if not grew:
                break
        return keys

    def _register(self, key: int) -> int:
        mid = len(self._mode_keys)
        self._mode_keys.append(key)
        self._mode_of_key[key] = mid
        return mid

    def _relabel_record(self, t: int) -> None:
        key = self._key_of(t) if self._groups else 0
        self._key.a[t] = key
        lab = self._label_for(key, t)
        self._lab.a[t] = lab
        s = int(self._step.a[t])
        if s < self._step_modes.n:
            self._step_modes.a[s] = lab

    def _label_for(self, key: int, t: int) -> int:
        if key == 0:
            return -1
        mid = self._mode_of_key.get(key)
        if mid is not None:
            return mid
        if self._closed(key):
            return self._register(key)
        keys = self._key.v
        idx = np.flatnonzero(keys == key)
        if len(idx) >= self.min_mode_count:
            mid = self._register(key)
            self._lab.a[idx] = mid
            steps = self._step.a[idx]
            ok = steps < self._step_modes.n
            self._step_modes.a[steps[ok]] = mid
            return mid
        return -1

    def _relabel_all(self) -> None:
        T = self._Y.n
        if not self._groups or T == 0:
            return
        G = self._group_masks()
        keys = np.zeros(T, dtype=np.int64)
        for g in range(G.shape[1]):
            keys |= G[:, g].astype(np.int64) << g
        keys = self._close_keys(keys, np.arange(T))
        self._key.a[:T] = keys
        # register new keys in discovery order: closed keys at their first occurrence,
        # others at their min_mode_count-th
        uniq, first = np.unique(keys, return_index=True)
        events = []
        for key, f in zip(uniq.tolist(), first.tolist()):
            if key == 0 or key in self._mode_of_key:
                continue
            if self._closed(key):
                events.append((f, key))
            else:
                idx = np.flatnonzero(keys == key)
                if len(idx) >= self.min_mode_count:
                    events.append((int(idx[self.min_mode_count - 1]), key))
        for _, key in sorted(events):
            self._register(key)
        lut = self._mode_of_key
        lab = np.array([lut.get(k, -1) if k else -1 for k in keys.tolist()], dtype=np.int64)
        self._lab.a[:T] = lab
        steps = self._step.a[:T]
        ok = steps < self._step_modes.n
        self._step_modes.a[steps[ok]] = lab[ok]

    # ------------------------------------------------------------------ batch
    def fit(self, log) -> "ModeDiscovery":
        """Batch discovery over a log: ``calibrate(log.calibration_y)`` then ``observe`` every step.

        Parameters
        ----------
        log : any object with ``y`` (N, ℓ), ``episode`` (N,) and ``calibration_y`` (C, ℓ),
            optionally ``theta`` (N, n) — e.g. :class:`planshift.world.babble.Log`.  Without
            ``calibration_y`` (or with fewer than 3 rows) ``noise_sigma`` must have been given.

        Returns
        -------
        self

        Raises
        ------
        InvalidInputError : missing or non-finite arrays, mismatched lengths.

        Examples
        --------
        >>> from types import SimpleNamespace
        >>> y = np.array([[0.01 * t, -0.01 * t] for t in range(80)])
        >>> log = SimpleNamespace(y=y, episode=np.zeros(80, int), calibration_y=np.zeros((5, 2)))
        >>> ModeDiscovery(warmup=20).fit(log).groups_
        [[0, 1]]
        """
        y = getattr(log, "y", None)
        ep = getattr(log, "episode", None)
        if y is None or ep is None:
            raise InvalidInputError("a log needs y and episode")
        y = np.asarray(y, dtype=float)
        ep = np.asarray(ep).reshape(-1)
        if y.ndim != 2 or len(ep) != len(y):
            raise InvalidInputError("log.y must be (N, ℓ) and log.episode (N,)")
        if not np.all(np.isfinite(y)):
            raise InvalidInputError("log.y must be finite (no NaN or infinity)")
        theta = getattr(log, "theta", None)
        if theta is not None:
            theta = np.asarray(theta, dtype=float)
            if theta.ndim != 2 or len(theta) != len(y):
                raise InvalidInputError("log.theta must be (N, n)")
        cal = getattr(log, "calibration_y", None)
        if cal is not None and len(cal) >= 3:
            self.calibrate(cal)
        elif self.noise_ is not None:
            self._reset_state(y.shape[1])
        else:
            raise NotFittedError("the log has no calibration_y and noise_sigma was not given")
        for t in range(len(y)):
            self.observe(y[t], theta=None if theta is None else theta[t],
                         new_episode=bool(t == 0 or ep[t] != ep[t - 1]))
        return self

    # ------------------------------------------------------------------ learned structure
    def _ready_struct(self) -> None:
        self._require_ready()
        if self._ell is None:
            self._reset_state(self.noise_.size)

    @property
    def groups_(self) -> list[list[int]]:
        self._ready_struct()
        return [list(g) for g in self._groups]

    @property
    def pushers_(self) -> list[int | None]:
        self._ready_struct()
        return [None if p < 0 else int(p) for p in self._pusher]

    @property
    def chain_(self) -> list[tuple[int, int]]:
        self._ready_struct()
        return [(int(p), g) for g, p in enumerate(self._pusher) if p >= 0]

    def _groups_of_key(self, key: int) -> list[int]:
        return [g for g in range(len(self._groups)) if (key >> g) & 1]

    @property
    def mode_groups_(self) -> list[list[int]]:
        self._ready_struct()
        return [self._groups_of_key(k) for k in self._mode_keys]

    @property
    def modes_(self) -> list[list[int]]:
        self._ready_struct()
        return [sorted(v for g in gs for v in self._groups[g]) for gs in self.mode_groups_]

    @property
    def mode_counts_(self) -> list[int]:
        self._ready_struct()
        lab = self._lab.v
        return [int(c) for c in np.bincount(lab[lab >= 0], minlength=len(self._mode_keys))]

    @property
    def step_modes_(self) -> np.ndarray:
        self._ready_struct()
        return self._step_modes.v.copy()

    @property
    def n_steps_(self) -> int:
        """Stored steps (observe calls with a valid Δy)."""
        self._ready_struct()
        return self._Y.n

    def group_of(self, index: int) -> int | None:
        """Group id of observation variable ``index``, or None if it never moved (yet)."""
        self._ready_struct()
        if not 0 <= index < self._ell:
            raise InvalidInputError(f"observation index {index} out of range 0..{self._ell - 1}")
        g = int(self._var_group[index])
        return None if g < 0 else g

    def mode_of_groups(self, groups) -> int | None:
        """Mode id whose moving groups are exactly ``groups``, or None."""
        self._ready_struct()
        key = 0
        for g in groups:
            key |= 1 << int(g)
        return self._mode_of_key.get(key)

    def tip_mode(self, group: int) -> int | None:
        """The mode in which ``group`` moves at the tip: it and its pushers down to Y1."""
        self._ready_struct()
        if not 0 <= group < len(self._groups):
            raise InvalidInputError(f"no group {group}")
        gs, g = [], group
        while g >= 0:
            gs.append(g)
            g = self._pusher[g]
        return self.mode_of_groups(gs)

    def mode_data(self, mode: int) -> dict[str, np.ndarray]:
        """The stored steps of one mode.

        Returns
        -------
        dict with ``y_prev`` (n, ℓ) y(t−1), ``y`` (n, ℓ) y(t), ``theta_prev``/``theta``
        (n, n_joints; NaN where not given; absent if no theta was ever given) and
        ``step`` (n,) the global step index.

        Raises
        ------
        InvalidInputError : no such mode.
        """
        self._ready_struct()
        if not 0 <= mode < len(self._mode_keys):
            raise InvalidInputError(f"no mode {mode}")
        idx = np.flatnonzero(self._lab.v == mode)
        out = {"y_prev": self._Yp.v[idx].copy(), "y": self._Y.v[idx].copy(),
               "step": self._step.v[idx].copy()}
        if self._TH is not None:
            out["theta_prev"] = self._THp.v[idx].copy()
            out["theta"] = self._TH.v[idx].copy()
        return out

    def all_data(self) -> dict[str, np.ndarray]:
        """Every stored step (any mode or none): same keys as :meth:`mode_data` plus ``mode``."""
        self._ready_struct()
        out = {"y_prev": self._Yp.v.copy(), "y": self._Y.v.copy(), "step": self._step.v.copy(),
               "mode": self._lab.v.copy(), "episode": self._ep.v.copy()}
        if self._TH is not None:
            out["theta_prev"] = self._THp.v.copy()
            out["theta"] = self._TH.v.copy()
        return out

    @property
    def O_(self) -> dict[tuple[int, int], np.ndarray]:
        """Stored observations y(group)(t) of every moving group of every mode (III.5)."""
        self._ready_struct()
        out = {}
        Y, lab = self._Y.v, self._lab.v
        for mid, key in enumerate(self._mode_keys):
            rows = Y[lab == mid]
            for g in self._groups_of_key(key):
                out[(mid, g)] = rows[:, self._groups[g]].copy()
        return out

    def _transition_flags(self) -> tuple[dict[tuple[int, int], int], np.ndarray]:
        """Direct transitions between consecutive labelled records of one episode."""
        lab, ep = self._lab.v, self._ep.v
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

    @property
    def transitions_(self) -> dict[tuple[int, int], int]:
        self._ready_struct()
        return self._transition_flags()[0]

    @property
    def M_(self) -> dict[int, list[int]]:
        """Transition sets: modes reached from each mode in one step."""
        self._ready_struct()
        out: dict[int, list[int]] = {i: [] for i in range(len(self._mode_keys))}
        for (i, j) in sorted(self._transition_flags()[0]):
            out[i].append(j)
        return out

    def neighbours(self) -> list[tuple[int, int, int, int]]:
        """(lower, upper, pusher, pushed) for every pair of modes i ⊂ j differing by one pushed group."""
        self._ready_struct()
        out = []
        for i, ki in enumerate(self._mode_keys):
            for j, kj in enumerate(self._mode_keys):
                extra = kj & ~ki
                if i == j or (ki & ~kj) or extra == 0 or extra & (extra - 1):
                    continue
                h = int(extra).bit_length() - 1
                p = self._pusher[h]
                if p >= 0 and (ki >> p) & 1:
                    out.append((i, j, p, h))
        return out

    @property
    def B_(self) -> dict[tuple[int, int], BoundaryData]:
        """Boundary databases B_ij between neighbouring modes (III.6)."""
        self._ready_struct()
        _, flags = self._transition_flags()
        Y, lab, step = self._Y.v, self._lab.v, self._step.v
        out = {}
        for i, j, p, h in self.neighbours():
            cols = tuple(self._groups[p] + self._groups[h])
            sel = (lab == i) | (lab == j)
            out[(i, j)] = BoundaryData(
                lower=i, upper=j, pusher=p, pushed=h, columns=cols,
                x=Y[sel][:, list(cols)].copy(),
                d=np.where(lab[sel] == i, 1, -1).astype(np.int64),
                at_transition=flags[sel].copy(), step=step[sel].copy())
        return out

    def summary(self) -> dict[str, Any]:
        """The learned structure as plain JSON-ready data.

        Returns
        -------
        dict with ``groups`` (index lists, discovery order), ``modes`` (per mode: ``id``,
        ``indicator_set``, ``groups``, ``count``), ``chain`` ([pusher, pushed] pairs),
        ``boundaries`` (per neighbouring pair: ``lower``, ``upper``, ``pusher``, ``pushed``,
        ``n_lower``, ``n_upper``, ``n_transitions``), ``transitions`` ([i, j, count]),
        ``thresholds``, ``noise_sigma``, ``steps``, ``still_steps``, ``unlabelled_steps``
        and ``never_moved`` (indices never placed in a group).
        """
        self._ready_struct()
        counts = self.mode_counts_
        modes = [{"id": m, "indicator_set": ind, "groups": gs, "count": counts[m]}
                 for m, (ind, gs) in enumerate(zip(self.modes_, self.mode_groups_))]
        trans = self.transitions_
        bounds = []
        for (i, j), b in sorted(self.B_.items()):
            bounds.append({"lower": i, "upper": j, "pusher": b.pusher, "pushed": b.pushed,
                           "n_lower": b.n_lower, "n_upper": b.n_upper,
                           "n_transitions": int(trans.get((i, j), 0) + trans.get((j, i), 0))})
        key = self._key.v
        return {
            "groups": self.groups_,
            "modes": modes,
            "chain": [list(c) for c in self.chain_],
            "boundaries": bounds,
            "transitions": [[i, j, c] for (i, j), c in sorted(trans.items())],
            "thresholds": [float(v) for v in self.thresholds_],
            "noise_sigma": [float(v) for v in self.noise_],
            "steps": int(self._Y.n),
            "still_steps": int(np.count_nonzero(~self._M.v.any(axis=1))),
            "unlabelled_steps": int(np.count_nonzero((self._lab.v < 0) & (key != 0))),
            "never_moved": [int(j) for j in np.flatnonzero(self._var_group < 0)],
        }

    # ------------------------------------------------------------------ serialisation
    _PARAMS = ("threshold_factor", "floor", "persistence_factor", "persist_steps", "min_events", "warmup",
               "dependence_tol", "push_fraction", "support_factor", "confidence", "min_mode_count",
               "pool_noise")

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Everything learned (and the online state) as plain numpy arrays — npz-safe, no pickle.

        Returns
        -------
        dict of name -> ndarray (numeric or fixed-width unicode only).
        """
        self._ready_struct()
        ell = self._ell
        rest_len = np.array([len(r) for r in self._rest], dtype=np.int64)
        rest_flat = np.array([v for r in self._rest for v in r], dtype=float)
        pc = np.array([[j, e, rn, held, len(r), b] for j, e, _, rn, held, r, b in self._pending_conf],
                      dtype=np.int64).reshape(-1, 6)
        pcm = np.array([it[2] for it in self._pending_conf], dtype=float)
        pcr = np.array([v for it in self._pending_conf for v in it[5]], dtype=float)
        out = {
            "format_version": np.array(FORMAT_VERSION),
            "kind": np.array("ModeDiscovery"),
            "params": np.array([float(getattr(self, p)) for p in self._PARAMS]),
            "noise": self.noise_.copy(),
            "Y": self._Y.v.copy(), "Yp": self._Yp.v.copy(), "M": self._M.v.copy(),
            "C": self._C.v.copy(), "ep": self._ep.v.copy(), "step": self._step.v.copy(),
            "key": self._key.v.copy(), "lab": self._lab.v.copy(),
            "step_modes": self._step_modes.v.copy(),
            "counters": np.array([self._n_calls, self._episode, self._n_active,
                                  -1 if self._th_dim is None else self._th_dim], dtype=np.int64),
            "prev_y": np.full(ell, np.nan) if self._prev_y is None else self._prev_y.copy(),
            "has_prev": np.array(self._prev_y is not None),
            "rest_len": rest_len, "rest_flat": rest_flat, "rest_b": self._rest_b.copy(),
            "fresh": self._fresh.copy(),
            "pending_conf": pc, "pending_conf_mean": pcm, "pending_conf_rest": pcr, "n_conf": self._n_conf.copy(),
            "var_group": self._var_group.copy(),
            "pusher": np.array(self._pusher, dtype=np.int64),
            "mode_keys": np.array(self._mode_keys, dtype=np.int64),
        }
        if self._TH is not None:
            out["TH"] = self._TH.v.copy()
            out["THp"] = self._THp.v.copy()
            out["prev_theta"] = (np.full(self._th_dim, np.nan) if self._prev_th is None
                                 else np.asarray(self._prev_th, float).copy())
        return out

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray]) -> "ModeDiscovery":
        """Rebuild a discovery from :meth:`to_arrays` output; online observing can continue.

        Raises
        ------
        ModelFormatError : wrong kind or version, missing or inconsistent arrays.
        """
        try:
            if int(np.asarray(arrays["format_version"])) != FORMAT_VERSION or \
                    str(np.asarray(arrays["kind"])) != "ModeDiscovery":
                raise ModelFormatError("not a ModeDiscovery of format version 1")
            p = np.asarray(arrays["params"], float)
            if p.shape != (len(cls._PARAMS),):
                raise ModelFormatError("ModeDiscovery params have the wrong length")
            kw = dict(zip(cls._PARAMS, p.tolist()))
            for name in ("min_events", "warmup", "min_mode_count", "persist_steps"):
                kw[name] = int(kw[name])
            kw["pool_noise"] = bool(kw["pool_noise"])
            noise = np.asarray(arrays["noise"], float)
            md = cls(**kw, noise_sigma=noise if noise.size > 1 else float(noise[0]))
            md.noise_ = noise.copy()
            ell = noise.size
            md._reset_state(ell)
            Y = np.asarray(arrays["Y"], float)
            T = len(Y)
            md._Y = _Buf.from_array(Y, ell, float)
            md._Yp = _Buf.from_array(arrays["Yp"], ell, float)
            md._M = _Buf.from_array(arrays["M"], ell, bool, False)
            md._C = _Buf.from_array(arrays["C"], ell, bool, False)
            md._ep = _Buf.from_array(arrays["ep"], None, np.int64)
            md._step = _Buf.from_array(arrays["step"], None, np.int64)
            md._key = _Buf.from_array(arrays["key"], None, np.int64)
            md._lab = _Buf.from_array(arrays["lab"], None, np.int64, -1)
            md._step_modes = _Buf.from_array(arrays["step_modes"], None, np.int64, -1)
            for b in (md._Yp, md._M, md._C, md._ep, md._step, md._key, md._lab):
                if b.n != T:
                    raise ModelFormatError("ModeDiscovery record arrays have different lengths")
            n_calls, episode, n_active, th_dim = (int(v) for v in np.asarray(arrays["counters"]))
            md._n_calls, md._episode, md._n_active = n_calls, episode, n_active
            md._th_dim = None if th_dim < 0 else th_dim
            if md._th_dim is not None:
                md._TH = _Buf.from_array(arrays["TH"], md._th_dim, float, np.nan)
                md._THp = _Buf.from_array(arrays["THp"], md._th_dim, float, np.nan)
                pt = np.asarray(arrays["prev_theta"], float)
                md._prev_th = None if np.all(np.isnan(pt)) else pt.copy()
            md._prev_y = np.asarray(arrays["prev_y"], float).copy() if bool(arrays["has_prev"]) else None
            rl = np.asarray(arrays["rest_len"], np.int64)
            rf = np.asarray(arrays["rest_flat"], float)
            if rl.shape != (ell,) or rl.sum() != rf.size:
                raise ModelFormatError("ModeDiscovery rest state is inconsistent")
            off = np.concatenate([[0], np.cumsum(rl)])
            md._rest = [rf[off[j]:off[j + 1]].tolist() for j in range(ell)]
            md._rest_b = np.asarray(arrays["rest_b"], np.int64).copy()
            md._fresh = np.asarray(arrays["fresh"], bool).copy()
            pc = np.asarray(arrays["pending_conf"], np.int64).reshape(-1, 6)
            pcm = np.asarray(arrays["pending_conf_mean"], float)
            pcr = np.asarray(arrays["pending_conf_rest"], float)
            if pc[:, 4].sum() != pcr.size:
                raise ModelFormatError("ModeDiscovery pending state is inconsistent")
            po = np.concatenate([[0], np.cumsum(pc[:, 4])])
            md._pending_conf = [[int(j), int(e), float(m), int(rn), int(h), pcr[po[k]:po[k + 1]].tolist(), int(b)]
                                for k, ((j, e, rn, h, _, b), m) in enumerate(zip(pc, pcm))]
            md._n_conf = np.asarray(arrays["n_conf"], np.int64).copy()
            vg = np.asarray(arrays["var_group"], np.int64)
            pus = np.asarray(arrays["pusher"], np.int64).reshape(-1)
            if vg.shape != (ell,) or (vg.max(initial=-1) >= len(pus)):
                raise ModelFormatError("ModeDiscovery groups are inconsistent")
            md._var_group = vg.copy()
            md._pusher = [int(v) for v in pus]
            md._groups = [sorted(np.flatnonzero(vg == g).tolist()) for g in range(len(pus))]
            md._mode_keys = [int(k) for k in np.asarray(arrays["mode_keys"], np.int64).reshape(-1)]
            md._mode_of_key = {k: i for i, k in enumerate(md._mode_keys)}
            return md
        except ModelFormatError:
            raise
        except (KeyError, ValueError, TypeError, IndexError, InvalidInputError) as exc:
            raise ModelFormatError(f"not a valid ModeDiscovery: {exc}") from None
