"""The step records of mode discovery: every observation stored so far (paper III-B, III.5).

The paper stores the observation of every step, sorted by the mode the step was
in (III.5).  The mode of a step can change after the fact — a group found later
relabels the steps it moved in, a slow push is dated back — so the discovery
keeps one *record* per step and lets each part write its findings into it:

* the motion test (:mod:`planshift.modes.noise`) marks the variables that moved
  (``M``, III.2) and the moves that persisted (``C``, the evidence for groups);
* group formation (:mod:`planshift.modes.groups`) adds the moves of a group as a
  whole to ``M``;
* mode labelling (:mod:`planshift.modes.labels`) writes each record's set of
  moving groups (``key``, a bitmask over group ids) and its mode (``lab``);
* the databases O, B_ij and M_i (:mod:`planshift.modes.databases`) are views of
  the records.

A record exists for every ``observe`` call with a valid Δy (not the first
observation of an episode); ``step_modes`` has one entry per call.  The
records also hold the state of the stream between calls: the previous
observation, the episode and the number of calls.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from planshift.errors import InvalidInputError, ModelFormatError


def log_arrays(log) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, Any]:
    """The checked arrays of a log: y (N, ℓ), episode (N,), theta (N, n) or None, calibration_y.

    Raises
    ------
    InvalidInputError : y or episode missing, non-finite y, mismatched lengths.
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
    return y, ep, theta, getattr(log, "calibration_y", None)


class Buffer:
    """A growable 2-D (or 1-D) numpy buffer (amortised O(1) append).

    Parameters
    ----------
    width : row width, or None for a 1-D buffer.
    dtype : element type.
    fill : value of the not yet written rows.
    """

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
        """The written rows (a view)."""
        return self.a[: self.n]

    @classmethod
    def from_array(cls, arr: np.ndarray, width, dtype, fill=0) -> "Buffer":
        """A buffer holding the rows of ``arr`` (capacity the next power of two, at least 64)."""
        b = cls(width, dtype, fill)
        arr = np.asarray(arr, dtype=dtype)
        cap = max(64, int(2 ** np.ceil(np.log2(max(len(arr), 1)))))
        shape = (cap,) if width is None else (cap, width)
        b.a = np.full(shape, fill, dtype=dtype)
        b.a[: len(arr)] = arr
        b.n = len(arr)
        return b


class StepRecords:
    """One row per stored step, shared by the parts of :class:`~planshift.modes.ModeDiscovery`.

    Parameters
    ----------
    ell : ℓ, the length of an observation.

    Attributes
    ----------
    Y, Yp : y(t) and y(t−1) of every record.
    TH, THp : θ(t) and θ(t−1) (NaN where not given); None until a θ is first given.
    th_dim : length of θ, or None.
    M : (T, ℓ) the variable moved in the step (III.2 with the noise model).
    C : (T, ℓ) the move persisted: evidence for a group (see :mod:`planshift.modes.noise`).
    ep, step : episode and global ``observe`` call index of the record.
    key : bitmask of the groups moving in the record (0: none).
    lab : mode of the record (−1: none, or not a mode yet).
    step_modes : mode of every ``observe`` call (−1: none / reset / not a mode yet).
    n_active : steps in which some variable moved when tested — the warm-up clock of Y1.
    prev_y, prev_th : the last observation and joint angles (None before the first).
    episode, n_calls : current episode (−1 before the first) and ``observe`` calls so far.
    """

    def __init__(self, ell: int) -> None:
        self.ell = ell
        self.th_dim: int | None = None
        self.Y = Buffer(ell, float)
        self.Yp = Buffer(ell, float)
        self.TH: Buffer | None = None
        self.THp: Buffer | None = None
        self.M = Buffer(ell, bool, False)
        self.C = Buffer(ell, bool, False)
        self.ep = Buffer(None, np.int64)
        self.step = Buffer(None, np.int64)
        self.key = Buffer(None, np.int64)
        self.lab = Buffer(None, np.int64, -1)
        self.step_modes = Buffer(None, np.int64, -1)
        self.n_active = 0
        self.prev_y: np.ndarray | None = None
        self.prev_th: np.ndarray | None = None
        self.episode = -1
        self.n_calls = 0

    @property
    def n(self) -> int:
        """Number of records."""
        return self.Y.n

    def add_theta(self, dim: int) -> None:
        """Start storing joint angles of length ``dim``; the earlier records get NaN."""
        self.th_dim = dim
        self.TH = Buffer(dim, float, np.nan)
        self.THp = Buffer(dim, float, np.nan)
        for _ in range(self.n):
            self.TH.append(np.nan)
            self.THp.append(np.nan)

    def next_call(self) -> int:
        """Count one ``observe`` call; returns its index."""
        call = self.n_calls
        self.n_calls += 1
        return call

    def start_episode(self, y: np.ndarray, theta) -> None:
        """A reset before ``y``: the next record's y(t−1) is ``y``, not the last observation."""
        self.episode += 1
        self.prev_y, self.prev_th = y, theta

    def append(self, y: np.ndarray, theta, call: int) -> int:
        """Store the step prev_y → y of call ``call`` (nothing moved, no mode yet); its record index."""
        t = self.Y.n
        self.Y.append(y)
        self.Yp.append(self.prev_y)
        if self.TH is not None:
            self.TH.append(np.nan if theta is None else theta)
            self.THp.append(np.nan if self.prev_th is None else self.prev_th)
        self.ep.append(self.episode)
        self.step.append(call)
        # M, C, key and lab start as their buffers' fill (False, False, 0, −1): a new row
        # only needs counting, unless a buffer must grow (one call a step, 4 appends saved)
        for b in (self.M, self.C, self.key, self.lab):
            if b.n == len(b.a):
                b.append(b.fill)
            else:
                b.n += 1
        self.prev_y, self.prev_th = y, theta
        return t

    # ------------------------------------------------------------------ file format
    def to_arrays(self) -> dict[str, np.ndarray]:
        """The records and the stream state as plain arrays (keys of the model file: Y, Yp, M, C,
        ep, step, key, lab, step_modes, counters, prev_y, has_prev and, once a θ was given, TH,
        THp, prev_theta)."""
        out = {"Y": self.Y.v.copy(), "Yp": self.Yp.v.copy(), "M": self.M.v.copy(),
               "C": self.C.v.copy(), "ep": self.ep.v.copy(), "step": self.step.v.copy(),
               "key": self.key.v.copy(), "lab": self.lab.v.copy(),
               "step_modes": self.step_modes.v.copy(),
               "counters": np.array([self.n_calls, self.episode, self.n_active,
                                     -1 if self.th_dim is None else self.th_dim], dtype=np.int64),
               "prev_y": np.full(self.ell, np.nan) if self.prev_y is None else self.prev_y.copy(),
               "has_prev": np.array(self.prev_y is not None)}
        if self.TH is not None:
            out["TH"] = self.TH.v.copy()
            out["THp"] = self.THp.v.copy()
            out["prev_theta"] = (np.full(self.th_dim, np.nan) if self.prev_th is None
                                 else np.asarray(self.prev_th, float).copy())
        return out

    @classmethod
    def from_arrays(cls, arrays, ell: int) -> "StepRecords":
        """Records from :meth:`to_arrays` output.

        Raises
        ------
        ModelFormatError : the record arrays have different lengths.
        KeyError, ValueError : an array is missing or not numeric.
        """
        r = cls(ell)
        Y = np.asarray(arrays["Y"], float)
        r.Y = Buffer.from_array(Y, ell, float)
        r.Yp = Buffer.from_array(arrays["Yp"], ell, float)
        r.M = Buffer.from_array(arrays["M"], ell, bool, False)
        r.C = Buffer.from_array(arrays["C"], ell, bool, False)
        r.ep = Buffer.from_array(arrays["ep"], None, np.int64)
        r.step = Buffer.from_array(arrays["step"], None, np.int64)
        r.key = Buffer.from_array(arrays["key"], None, np.int64)
        r.lab = Buffer.from_array(arrays["lab"], None, np.int64, -1)
        r.step_modes = Buffer.from_array(arrays["step_modes"], None, np.int64, -1)
        for b in (r.Yp, r.M, r.C, r.ep, r.step, r.key, r.lab):
            if b.n != len(Y):
                raise ModelFormatError("ModeDiscovery record arrays have different lengths")
        n_calls, episode, n_active, th_dim = (int(v) for v in np.asarray(arrays["counters"]))
        r.n_calls, r.episode, r.n_active = n_calls, episode, n_active
        r.th_dim = None if th_dim < 0 else th_dim
        if r.th_dim is not None:
            r.TH = Buffer.from_array(arrays["TH"], r.th_dim, float, np.nan)
            r.THp = Buffer.from_array(arrays["THp"], r.th_dim, float, np.nan)
            pt = np.asarray(arrays["prev_theta"], float)
            r.prev_th = None if np.all(np.isnan(pt)) else pt.copy()
        r.prev_y = np.asarray(arrays["prev_y"], float).copy() if bool(arrays["has_prev"]) else None
        return r
