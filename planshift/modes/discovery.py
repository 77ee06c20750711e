"""Mode discovery from motion synchronousness (paper III-A, III-B; DESIGN points 3, 4).

The agent sees a flat observation vector ``y`` whose entries it cannot name.
From motion alone :class:`ModeDiscovery`, the one entry point, finds — each in a
part of its own, run in this order at every step:

* which variables moved, the **indicator set** of the step (III.1, III.2), with
  a noise model: :mod:`planshift.modes.noise`;
* the **groups** Y1, Y2, ... of variables that belong to one body, in the order
  they are found (III.3, III.4): Y1 is what moves by itself (the hand), every
  later group is what a superset transition adds; and the **chain** — which
  group pushes which (paper II: with its assumptions a chain, group k pushes
  group k+1): :mod:`planshift.modes.groups`;
* the **modes** — distinct indicator sets, i.e. sets of groups moving together,
  in discovery order: :mod:`planshift.modes.labels`;
* the stored observations ``O`` (III.5), the boundary databases ``B_ij``
  (III.6) and the transition sets ``M_i``: :mod:`planshift.modes.databases`.

The parts share one record per step (:mod:`planshift.modes.records`); their
arrays in the model file are named in :mod:`planshift.modes.fileformat`.
Where the paper says "Δy ≠ 0" we need a noise model; where it says "a new
mode" we need robustness to noise: each part's docstring gives its choices and
why.  Everything is deterministic: no randomness is used at all.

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

from typing import Any, Mapping

import numpy as np

from planshift.errors import InvalidInputError, ModelFormatError, NotFittedError
from planshift.modes import databases, fileformat
from planshift.modes.databases import BoundaryData
from planshift.modes.groups import GroupStructure
from planshift.modes.labels import ModeLabels
from planshift.modes.noise import MotionTest, robust_noise_scale, step_threshold
from planshift.modes.records import StepRecords, log_arrays

__all__ = ["BoundaryData", "ModeDiscovery", "robust_noise_scale"]


def _as_vector(v, name: str, size: int | None = None) -> np.ndarray:
    try:
        arr = np.asarray(v, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise InvalidInputError(f"{name} must be a vector of numbers") from None
    if size is not None and arr.shape != (size,):
        raise InvalidInputError(f"{name} must have {size} entries, got {arr.size}")
    if not np.isfinite(arr).all():
        raise InvalidInputError(f"{name} must be finite (no NaN or infinity)")
    return arr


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
    def _reset_state(self, ell: int, records: StepRecords | None = None) -> None:
        """Forget everything observed; build the parts for observations of length ℓ."""
        if self.noise_ is not None and self.noise_.size not in (1, ell):
            raise InvalidInputError(f"noise_sigma has {self.noise_.size} entries but y has {ell}")
        if self.noise_ is not None and self.noise_.size == 1:
            self.noise_ = np.full(ell, float(self.noise_[0]))
        self._ell = ell
        self._records = StepRecords(ell) if records is None else records
        self._motion = MotionTest(self.noise_, threshold_factor=self.threshold_factor, floor=self.floor,
                                  persistence_factor=self.persistence_factor,
                                  persist_steps=self.persist_steps)
        self._structure = GroupStructure(
            self._records, self.noise_, threshold_factor=self.threshold_factor, floor=self.floor,
            support_factor=self.support_factor, min_events=self.min_events, warmup=self.warmup,
            dependence_tol=self.dependence_tol, push_fraction=self.push_fraction,
            confidence=self.confidence)
        self._labels = ModeLabels(self._records, self._structure, min_mode_count=self.min_mode_count)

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
        return step_threshold(self.noise_, self.threshold_factor, self.floor)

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
        R = self._records
        y = _as_vector(y, "y", self._ell)
        th = None
        if theta is not None:
            th = _as_vector(theta, "theta", R.th_dim)
            if R.th_dim is None:
                R.add_theta(th.size)  # earlier records had no theta
        call = R.next_call()
        if new_episode or R.prev_y is None:
            R.start_episode(y, th)
            self._motion.start_episode(y, R)
            R.step_modes.append(-1)
            return None
        t = self._step(y, th, call)
        # the label of this step may have been changed by a retro-dated move: keep step_modes in sync
        lab = int(R.lab.a[t])
        R.step_modes.append(lab)
        return None if lab < 0 else lab

    def _step(self, y: np.ndarray, th, call: int) -> int:
        """One step through the parts: store, test motion, grow groups, label; the record index."""
        R = self._records
        yp = R.prev_y
        t = R.append(y, th, call)
        S = self._structure
        dirty, new_conf = self._motion.step(R, t, y, yp, S.groups, S.var_group)  # III.1, III.2
        if S.update(self._motion.n_conf, new_conf):  # III.3, III.4
            self._labels.relabel_all()  # a group formed or grew: every step may change its mode
        else:
            for r in sorted(dirty):
                self._labels.relabel_record(r)
        return t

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
        y, ep, theta, cal = log_arrays(log)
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
        return [list(g) for g in self._structure.groups]

    @property
    def pushers_(self) -> list[int | None]:
        self._ready_struct()
        return [None if p < 0 else int(p) for p in self._structure.pusher]

    def pusher_of(self, g: int) -> int | None:
        """``pushers_[g]`` without building the whole list (the planner asks it a few dozen times a plan)."""
        self._ready_struct()
        p = self._structure.pusher[g]
        return None if p < 0 else int(p)

    @property
    def chain_(self) -> list[tuple[int, int]]:
        self._ready_struct()
        return self._structure.chain()

    @property
    def mode_groups_(self) -> list[list[int]]:
        self._ready_struct()
        return self._labels.mode_groups()

    def mode_groups_of(self, mode: int) -> list[int]:
        """``mode_groups_[mode]`` without building every mode's list (a plan asks for each mode of its τ)."""
        self._ready_struct()
        return self._labels.groups_of_key(self._labels.mode_keys[mode])

    @property
    def modes_(self) -> list[list[int]]:
        self._ready_struct()
        return self._labels.indicator_sets()

    @property
    def mode_counts_(self) -> list[int]:
        self._ready_struct()
        return self._labels.counts()

    @property
    def step_modes_(self) -> np.ndarray:
        self._ready_struct()
        return self._records.step_modes.v.copy()

    @property
    def n_steps_(self) -> int:
        """Stored steps (observe calls with a valid Δy)."""
        self._ready_struct()
        return self._records.n

    def group_of(self, index: int) -> int | None:
        """Group id of observation variable ``index``, or None if it never moved (yet)."""
        self._ready_struct()
        if not 0 <= index < self._ell:
            raise InvalidInputError(f"observation index {index} out of range 0..{self._ell - 1}")
        g = int(self._structure.var_group[index])
        return None if g < 0 else g

    def mode_of_groups(self, groups) -> int | None:
        """Mode id whose moving groups are exactly ``groups``, or None."""
        self._ready_struct()
        key = 0
        for g in groups:
            key |= 1 << int(g)
        return self._labels.mode_of_key.get(key)

    def tip_mode(self, group: int) -> int | None:
        """The mode in which ``group`` moves at the tip: it and its pushers down to Y1."""
        self._ready_struct()
        pusher = self._structure.pusher
        if not 0 <= group < len(pusher):
            raise InvalidInputError(f"no group {group}")
        gs, g = [], group
        while g >= 0:
            gs.append(g)
            g = pusher[g]
        return self.mode_of_groups(gs)

    # ------------------------------------------------------------------ databases (III.5, III.6)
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
        if not 0 <= mode < len(self._labels.mode_keys):
            raise InvalidInputError(f"no mode {mode}")
        return databases.mode_data(self._records, mode)

    def all_data(self) -> dict[str, np.ndarray]:
        """Every stored step (any mode or none): same keys as :meth:`mode_data` plus ``mode``."""
        self._ready_struct()
        return databases.all_data(self._records)

    @property
    def O_(self) -> dict[tuple[int, int], np.ndarray]:
        """Stored observations y(group)(t) of every moving group of every mode (III.5)."""
        self._ready_struct()
        return databases.observations(self._records, self._structure, self._labels)

    @property
    def transitions_(self) -> dict[tuple[int, int], int]:
        self._ready_struct()
        return databases.transition_flags(self._records)[0]

    @property
    def M_(self) -> dict[int, list[int]]:
        """Transition sets: modes reached from each mode in one step."""
        self._ready_struct()
        return databases.transition_sets(self._records, len(self._labels.mode_keys))

    def neighbours(self) -> list[tuple[int, int, int, int]]:
        """(lower, upper, pusher, pushed) for every pair of modes i ⊂ j differing by one pushed group."""
        self._ready_struct()
        return databases.neighbours(self._structure, self._labels)

    @property
    def B_(self) -> dict[tuple[int, int], BoundaryData]:
        """Boundary databases B_ij between neighbouring modes (III.6)."""
        self._ready_struct()
        return databases.boundary_databases(self._records, self._structure, self._labels)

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
        return databases.summary(self._records, self._structure, self._labels,
                                 thresholds=self.thresholds_, noise=self.noise_)

    # ------------------------------------------------------------------ serialisation
    def to_arrays(self) -> dict[str, np.ndarray]:
        """Everything learned (and the online state) as plain numpy arrays — npz-safe, no pickle.

        Each part contributes its own arrays; :mod:`planshift.modes.fileformat` names them.

        Returns
        -------
        dict of name -> ndarray (numeric or fixed-width unicode only).
        """
        self._ready_struct()
        return fileformat.in_file_order({
            **fileformat.header(self, self.noise_),
            **self._records.to_arrays(),
            **self._motion.to_arrays(),
            **self._structure.to_arrays(),
            **self._labels.to_arrays(),
        })

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, np.ndarray]) -> "ModeDiscovery":
        """Rebuild a discovery from :meth:`to_arrays` output; online observing can continue.

        Raises
        ------
        ModelFormatError : wrong kind or version, missing or inconsistent arrays.
        """
        try:
            kw, noise = fileformat.read_header(arrays)
            md = cls(**kw, noise_sigma=noise if noise.size > 1 else float(noise[0]))
            md.noise_ = noise.copy()
            md._reset_state(noise.size, StepRecords.from_arrays(arrays, noise.size))
            for part in (md._motion, md._structure, md._labels):
                part.restore(arrays)
            return md
        except ModelFormatError:
            raise
        except (KeyError, ValueError, TypeError, IndexError, InvalidInputError) as exc:
            raise ModelFormatError(f"not a valid ModeDiscovery: {exc}") from None
