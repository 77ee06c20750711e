"""Mode labelling: from the moving groups of a step to its mode (paper III-B after III.2; DESIGN 3, 4).

A mode is a distinct indicator set (III-B, after III.2: "mode k + 1 is newly
created" the first time an indicator set is seen).  Since the indicator set of a step
is the union of the variables of its moving groups (see
:mod:`planshift.modes.groups`), a mode is a set of groups moving together,
kept here as a bitmask ``key`` over group ids; modes get ids in discovery
order.

* A step's moving groups are those with a moving variable, plus the pusher of
  a moving group when the pusher shows some motion under the lenient test: a
  pushed object moved while its pusher's step was just under the strict
  threshold — physically the pusher moved (paper II).
* A set of moving groups that is closed under "pushed by" (every moving
  group's pusher moves too) is registered the first time it is seen — the
  paper's rule.  Any other set (an object moving with its pusher still)
  contradicts the paper's assumptions and is registered only after it recurs
  ``min_mode_count`` times.
* The empty set (nothing moved) is not a mode, and the difference across an
  episode reset is not a motion (it has no record).
* Mode ids never change once given; when a group forms or grows, every stored
  step is relabelled, so that earlier steps get the modes found later.
"""
from __future__ import annotations

import numpy as np

from planshift.modes.groups import GroupStructure
from planshift.modes.records import StepRecords


class ModeLabels:
    """The modes found so far and the label of every stored step.

    Parameters
    ----------
    records : the step records (``key``, ``lab`` and ``step_modes`` are written here).
    structure : the groups and the chain.
    min_mode_count : occurrences a non-push-closed set of moving groups needs to become a mode.

    Attributes
    ----------
    mode_keys : bitmask of the moving groups of each mode, in discovery order.
    mode_of_key : the inverse of ``mode_keys``.
    """

    def __init__(self, records: StepRecords, structure: GroupStructure, *, min_mode_count: int) -> None:
        self.records = records
        self.structure = structure
        self.min_mode_count = min_mode_count
        self.mode_keys: list[int] = []
        self.mode_of_key: dict[int, int] = {}

    def groups_of_key(self, key: int) -> list[int]:
        """The group ids in the bitmask ``key``."""
        return [g for g in range(len(self.structure.groups)) if (key >> g) & 1]

    def mode_groups(self) -> list[list[int]]:
        """The moving groups of each mode."""
        return [self.groups_of_key(k) for k in self.mode_keys]

    def indicator_sets(self) -> list[list[int]]:
        """The indicator set (sorted observation indices) of each mode."""
        groups = self.structure.groups
        return [sorted(v for g in gs for v in groups[g]) for gs in self.mode_groups()]

    def counts(self) -> list[int]:
        """Stored steps per mode."""
        lab = self.records.lab.v
        return [int(c) for c in np.bincount(lab[lab >= 0], minlength=len(self.mode_keys))]

    def closed(self, key: int) -> bool:
        """Every moving group's pusher moves too (a chain prefix under the paper's assumptions)."""
        pusher = self.structure.pusher
        g = 0
        while key >> g:
            if (key >> g) & 1 and pusher[g] >= 0 and not (key >> pusher[g]) & 1:
                return False
            g += 1
        return True

    def key_of(self, t: int) -> int:
        """The moving groups of record t (closed by :meth:`close_keys`)."""
        # one record, every step: plain ints (the numpy version was ~0.13 ms a call), the
        # same passes as close_keys makes over one row
        S = self.structure
        vg = S.var_group.tolist()
        key = 0
        for j, moved in enumerate(self.records.M.a[t].tolist()):
            if moved and vg[j] >= 0:
                key |= 1 << vg[j]
        row = None
        for _ in range(len(S.groups)):
            grew = False
            for g, p in enumerate(S.pusher):
                if p < 0 or not (key >> g) & 1 or (key >> p) & 1:
                    continue
                if row is None:
                    row = np.array([t])
                if S.support(S.groups[p], row)[0]:
                    key |= 1 << int(p)
                    grew = True
            if not grew:
                break
        return key

    def close_keys(self, keys: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """Add a moving group's pusher when it shows some motion (the lenient test).

        A pushed object moved, its pusher's step was just under the strict threshold:
        physically the pusher moved (paper II), so the step belongs to the push mode
        rather than to a spurious "object moves alone" mode.
        """
        S = self.structure
        keys = keys.copy()
        for _ in range(len(S.groups)):
            grew = False
            for g, p in enumerate(S.pusher):
                if p < 0:
                    continue
                need = ((keys >> g) & 1).astype(bool) & ~((keys >> p) & 1).astype(bool)
                if need.any():
                    idx = np.flatnonzero(need)
                    ok = S.support(S.groups[p], rows[idx])
                    if ok.any():
                        keys[idx[ok]] |= np.int64(1) << p
                        grew = True
            if not grew:
                break
        return keys

    def register(self, key: int) -> int:
        """Give the set of moving groups ``key`` the next mode id."""
        mid = len(self.mode_keys)
        self.mode_keys.append(key)
        self.mode_of_key[key] = mid
        return mid

    def relabel_record(self, t: int) -> None:
        """Label record t again (its moves changed)."""
        R = self.records
        key = self.key_of(t) if self.structure.groups else 0
        R.key.a[t] = key
        lab = self.label_for(key, t)
        R.lab.a[t] = lab
        s = int(R.step.a[t])
        if s < R.step_modes.n:
            R.step_modes.a[s] = lab

    def label_for(self, key: int, t: int) -> int:
        """Mode id of the set of moving groups ``key`` seen in record t, registering it when due."""
        if key == 0:
            return -1
        mid = self.mode_of_key.get(key)
        if mid is not None:
            return mid
        if self.closed(key):
            return self.register(key)
        R = self.records
        keys = R.key.v
        idx = np.flatnonzero(keys == key)
        if len(idx) >= self.min_mode_count:
            mid = self.register(key)
            R.lab.a[idx] = mid
            steps = R.step.a[idx]
            ok = steps < R.step_modes.n
            R.step_modes.a[steps[ok]] = mid
            return mid
        return -1

    def relabel_all(self) -> None:
        """Label every record again (a group formed or grew)."""
        R = self.records
        T = R.n
        if not self.structure.groups or T == 0:
            return
        G = self.structure.group_masks()
        keys = np.zeros(T, dtype=np.int64)
        for g in range(G.shape[1]):
            keys |= G[:, g].astype(np.int64) << g
        keys = self.close_keys(keys, np.arange(T))
        R.key.a[:T] = keys
        # register new keys in discovery order: closed keys at their first occurrence,
        # others at their min_mode_count-th
        uniq, first = np.unique(keys, return_index=True)
        events = []
        for key, f in zip(uniq.tolist(), first.tolist()):
            if key == 0 or key in self.mode_of_key:
                continue
            if self.closed(key):
                events.append((f, key))
            else:
                idx = np.flatnonzero(keys == key)
                if len(idx) >= self.min_mode_count:
                    events.append((int(idx[self.min_mode_count - 1]), key))
        for _, key in sorted(events):
            self.register(key)
        lut = self.mode_of_key
        lab = np.array([lut.get(k, -1) if k else -1 for k in keys.tolist()], dtype=np.int64)
        R.lab.a[:T] = lab
        steps = R.step.a[:T]
        ok = steps < R.step_modes.n
        R.step_modes.a[steps[ok]] = lab[ok]

    # ------------------------------------------------------------------ file format
    def to_arrays(self) -> dict[str, np.ndarray]:
        """The modes as plain arrays (key of the model file: mode_keys)."""
        return {"mode_keys": np.array(self.mode_keys, dtype=np.int64)}

    def restore(self, arrays) -> None:
        """Load the modes written by :meth:`to_arrays`."""
        self.mode_keys = [int(k) for k in np.asarray(arrays["mode_keys"], np.int64).reshape(-1)]
        self.mode_of_key = {k: i for i, k in enumerate(self.mode_keys)}
