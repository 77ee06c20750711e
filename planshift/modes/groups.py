"""Group formation and the chain (paper III.3–III.4, II; DESIGN point 4).

The groups Y1, Y2, ... are the variables that belong to one body, in the order
they are found: Y1 is what moves by itself (the hand), every later group is
what a superset transition adds (III.3), and the group that was moving before
pushes it — with the paper's assumptions (II) the groups form a chain, group k
pushing group k+1 (III.4).

**Group level, not variable level.**  A moving hand often changes one
coordinate by less than the noise threshold (the hand moves 2 cm per babbling
step; each coordinate is under 8.5 mm about 40 % of the time).  Taken
literally, III.2 would then see the modes {hand.x} and {hand.x, hand.y}, and
III.3 would make hand.y a "new group".  So groups are formed from evidence —
the persistent moves of :mod:`planshift.modes.noise` — and a step's mode is the
set of *groups* with a moving variable (:mod:`planshift.modes.labels`):

* **Y1** is formed after a warm-up (``warmup`` active steps): the most active
  variable, then, in order of activity, every variable that does not *depend*
  on Y1 — j depends on a group g when j (almost) never moves without g while g
  moves without j in most (≥ ``push_fraction``) of its moves — a pusher is out
  of contact most of the time.  Each hand coordinate moves without the other; a
  pushed object never moves without the hand.  The warm-up is long (200 steps,
  two episodes) because in a short stretch one hand coordinate can move only
  together with the other (a mostly vertical motion), and a box can be pushed
  in 40 % of the first 50 steps.
* a later variable j is placed by its dependences on the existing groups: if
  it depends on none it moves by itself, hence belongs to the robot (Y1; paper
  II: objects do not move by themselves); otherwise let g* be the deepest group
  it depends on.  j joins g* when g* (almost) never moves without it — one body
  — or a group already pushed by g* with which j mostly moves (another
  coordinate of that object), and otherwise **starts a new group pushed by
  g***: the paper's superset transition (III.3).  The rate at which g* moves
  without j is judged by its Clopper–Pearson interval and j waits while the
  interval straddles the line: for Y1, whose coordinates miss some of the
  hand's moves, the line is ``push_fraction`` (95 %); for an object it is
  ``dependence_tol`` at 99.9 %, because two objects resting against each other
  move together for a long time before one is pushed back alone (a premature
  "one body" merged two such objects after 30 moves; the scenes' objects are
  1-D anyway).  A variable waits, too, while another unplaced variable sits
  between g* and it in the chain.  Dependence on a pushed group is judged
  within ±1 step, since a slow push may be dated a step apart for two objects;
  on Y1 exactly, against a lenient (3σ) test of "Y1 moved at all".
* **with joint angles, Y1 is what θ determines** (paper III-A: Y1 is the part of
  y that the kinematic map θ → Y1 explains).  When the records hold θ, a variable
  belongs to Y1 exactly when a fit on the multilinear trigonometric basis of θ
  (:class:`~planshift.mapping.kinematic.KinematicMap`, exact for revolute arms)
  leaves residuals at the noise level — over all records, and over the records
  where the variable moved (so that an object pushed only now and then, at rest
  in most records, is not taken for a function of θ).  The activity rule above
  is the fallback without θ: at σ = 0.003 it took an object coordinate into Y1
  or left a hand coordinate out, and every later step then saw a hand group that
  was not the hand (learns that crashed in 2 of 40 random scenes).
* groups only grow; group ids never change once given, so the online answers
  stay valid.
"""
from __future__ import annotations

import numpy as np

from planshift.errors import InvalidInputError, ModelFormatError
from planshift.modes.noise import chi2_threshold, step_threshold
from planshift.modes.records import StepRecords

MAX_GROUPS = 62  # mode keys are int64 bitmasks over group ids
# θ explains a variable when its residual RMS is within this factor of its noise σ.  For a
# variable that is a function of θ the RMS estimates σ itself (θ is exact proprioception);
# with hundreds of records its relative sampling error is a few per cent, so 2σ is met
# with certainty by the hand, while an object's residual where it moved is its
# displacement, beyond the motion test's 3σ persistence by construction.
EXPLAINED_FACTOR = 2.0
# fewer records with θ than this many per basis feature: the fit cannot tell, use activity
# (at 5 the leave-one-out residual of a function of θ is about σ / (1 − 1/5), within 2σ)
MIN_RECORDS_PER_FEATURE = 5
# moves a variable needs before "θ explains it" is believed (a function of θ moves in most
# babbling steps; a χ² of 10 terms exceeds 4 times its mean with probability < 1e-9)
MIN_JUDGED_MOVES = 10
_TRIG_MAX_FEATURES = 729  # 3**6, as the kinematic map's trig basis


def _trig_basis(theta: np.ndarray) -> np.ndarray:
    """(N, 3ⁿ) the multilinear trigonometric basis {1, cos θ_k, sin θ_k}^⊗n of the kinematic map."""
    phi = np.ones((len(theta), 1))
    for k in range(theta.shape[1]):
        b = np.stack([np.ones(len(theta)), np.cos(theta[:, k]), np.sin(theta[:, k])], axis=1)
        phi = (phi[:, :, None] * b[:, None, :]).reshape(len(theta), -1)
    return phi


def binomial_interval(k: int, n: int, confidence: float) -> tuple[float, float]:
    """Two-sided Clopper–Pearson interval of a rate from k successes in n trials."""
    if n <= 0:
        return 0.0, 1.0
    # the beta quantiles through scipy.special (the very function scipy.stats.beta.ppf calls, bit for
    # bit): importing scipy.stats costs every learning process ~1.5 s of CPU
    from scipy.special import betaincinv

    a = (1.0 - confidence) / 2.0
    lo = 0.0 if k <= 0 else float(betaincinv(k, n - k + 1, a))
    hi = 1.0 if k >= n else float(betaincinv(k + 1, n - k, 1.0 - a))
    return lo, hi


class GroupStructure:
    """The groups Y1, Y2, ... and the chain, grown online from the evidence in the records.

    Parameters
    ----------
    records : the step records (read; group-level moves are added to ``records.M``).
    noise : (ℓ,) σ per variable.
    threshold_factor, floor : the motion test's k and floor (for the group χ² test).
    support_factor, min_events, warmup, dependence_tol, push_fraction, confidence :
        as in :class:`~planshift.modes.ModeDiscovery`.

    Attributes
    ----------
    groups : observation index lists Y1, Y2, ... in discovery order.
    pusher : pusher group of each group (−1 for Y1).
    var_group : (ℓ,) group of each variable (−1: not placed yet).
    """

    def __init__(self, records: StepRecords, noise: np.ndarray, *, threshold_factor: float, floor: float,
                 support_factor: float, min_events: int, warmup: int, dependence_tol: float,
                 push_fraction: float, confidence: float) -> None:
        self.records = records
        self.noise = noise
        self.ell = noise.size
        self.threshold_factor = threshold_factor
        self.floor = floor
        self.support_factor = support_factor
        self.min_events = min_events
        self.warmup = warmup
        self.dependence_tol = dependence_tol
        self.push_fraction = push_fraction
        self.confidence = confidence
        self.var_group = np.full(self.ell, -1, dtype=np.int64)
        self.groups: list[list[int]] = []
        self.pusher: list[int] = []

    def chain(self) -> list[tuple[int, int]]:
        """(pusher, pushed) group pairs (III.4 with the chain of paper II)."""
        return [(int(p), g) for g, p in enumerate(self.pusher) if p >= 0]

    # ------------------------------------------------------------------ motion of groups
    def group_masks(self) -> np.ndarray:
        """(T, G) the group has a moving variable in the record."""
        M = self.records.M.v
        G = np.zeros((len(M), len(self.groups)), dtype=bool)
        for g, vs in enumerate(self.groups):
            G[:, g] = M[:, vs].any(axis=1)
        return G

    def support(self, vs: list[int], rows=None) -> np.ndarray:
        """Records where group ``vs`` shows *some* motion: a lenient test (``support_factor``).

        "Did j move without g?" asks whether g moved at all while j surely did, so g's
        side uses a lower threshold (3σ: a false alarm only makes j look pushed).
        """
        rows = slice(None) if rows is None else rows
        R = self.records
        M = R.M.v[rows]
        sig = self.noise[vs]
        k = self.support_factor
        d = R.Y.v[rows][:, vs] - R.Yp.v[rows][:, vs]
        thr = step_threshold(sig, k, self.floor)
        out = M[:, vs].any(axis=1) | (np.abs(d) > thr).any(axis=1)
        if len(vs) >= 2 and np.all(sig > 0):
            out |= ((d**2) / (2.0 * sig**2)).sum(axis=1) > chi2_threshold(k, len(vs))
        return out

    def dilate(self, m: np.ndarray) -> np.ndarray:
        """m or its neighbour record within the same episode (±1 step)."""
        ep = self.records.ep.v
        out = m.copy()
        same = ep[1:] == ep[:-1]
        out[1:] |= m[:-1] & same
        out[:-1] |= m[1:] & same
        return out

    def depth(self, g: int) -> int:
        """Links between group g and Y1 in the chain."""
        d = 0
        while self.pusher[g] >= 0:
            g = self.pusher[g]
            d += 1
        return d

    def chi2_moves(self, vs: list[int]) -> np.ndarray:
        """Records where the group ``vs`` moved as a whole (the χ² test of the motion test)."""
        R = self.records
        sig = self.noise[vs]
        if len(vs) < 2 or np.any(sig <= 0):
            return np.zeros(R.n, dtype=bool)
        d = R.Y.v[:, vs] - R.Yp.v[:, vs]
        return ((d**2) / (2.0 * sig**2)).sum(axis=1) > chi2_threshold(self.threshold_factor, len(vs))

    def mark_group_moves(self, g: int) -> None:
        """Apply the group χ² test to every stored step of group g (after it formed or grew)."""
        vs = self.groups[g]
        R = self.records
        M = R.M.v
        hit = self.chi2_moves(vs) & ~M[:, vs].any(axis=1)
        if hit.any():
            R.n_active += int(np.count_nonzero(hit & ~M.any(axis=1)))
            rows = np.flatnonzero(hit)
            d = np.abs(R.Y.v[rows][:, vs] - R.Yp.v[rows][:, vs]) / np.maximum(self.noise[vs], 1e-300)
            M[rows, np.asarray(vs)[np.argmax(d, axis=1)]] = True

    # ------------------------------------------------------------------ Y1 by kinematics
    def theta_explained(self, vs: list[int]) -> np.ndarray | None:
        """(len(vs),) 1.0 where θ determines the variable (Y1's definition, paper III-A), 0.0
        where it does not, NaN where it looks explained but moved fewer than
        ``MIN_JUDGED_MOVES`` times (undecided).

        Fits y(vs) on the multilinear trigonometric basis of θ (exact for a revolute arm,
        :mod:`planshift.mapping.kinematic`) over every record with θ and compares each
        variable's leave-one-out residual RMS — over all those records and over the ones in
        which it moved — with ``EXPLAINED_FACTOR`` times its σ (at least the floor).
        Leave-one-out, because with a few hundred records the fit bends to an object's one
        or two moves; left out, such a move is predicted from the records where the object
        rests, and its residual is the displacement.  Returns None when the records cannot
        decide: no θ, more than ``_TRIG_MAX_FEATURES`` basis features, or fewer than
        ``MIN_RECORDS_PER_FEATURE`` records with θ per feature.
        """
        R = self.records
        if R.TH is None or not vs:
            return None
        th = R.TH.v
        ok = np.all(np.isfinite(th), axis=1)
        n_feat = 3 ** th.shape[1]
        if n_feat > _TRIG_MAX_FEATURES or np.count_nonzero(ok) < MIN_RECORDS_PER_FEATURE * n_feat:
            return None
        vs = list(vs)
        Y = R.Y.v[ok][:, vs]
        U, sv, _ = np.linalg.svd(_trig_basis(th[ok]), full_matrices=False)
        f = sv**2 / (sv**2 + 1e-10 * sv[0] ** 2)  # a ridge only against round-off
        lev = np.clip((U**2) @ f, 0.0, 0.99)
        loo = (Y - U @ (f[:, None] * (U.T @ Y))) / (1.0 - lev)[:, None]
        lim = EXPLAINED_FACTOR * np.maximum(self.noise[vs], self.floor)
        moved = R.M.v[ok][:, vs]
        out = np.sqrt(np.mean(loo**2, axis=0)) <= lim
        for k in range(len(vs)):
            if moved[:, k].any():
                out[k] &= float(np.sqrt(np.mean(loo[moved[:, k], k] ** 2))) <= lim[k]
        # "explained" needs moves to be judged on: a push's first moves have hardly displaced
        # the object (scene 14 at σ = 0.003: one move, residual 1.9σ); such a variable waits
        return np.where(out & (moved.sum(axis=0) < MIN_JUDGED_MOVES), np.nan, out)

    # ------------------------------------------------------------------ growth
    def new_group(self, vars_: list[int], pusher: int) -> None:
        """Open a group pushed by ``pusher`` (−1: Y1)."""
        if len(self.groups) >= MAX_GROUPS:
            raise InvalidInputError(f"more than {MAX_GROUPS} groups")
        self.groups.append(sorted(vars_))
        self.pusher.append(pusher)
        for j in vars_:
            self.var_group[j] = len(self.groups) - 1
        self.mark_group_moves(len(self.groups) - 1)

    def join(self, j: int, g: int) -> None:
        """Add variable j to group g."""
        self.groups[g] = sorted(self.groups[g] + [j])
        self.var_group[j] = g
        self.mark_group_moves(g)

    def update(self, n_conf: np.ndarray, new_conf: list[int]) -> bool:
        """Place the variables that gathered evidence; True if any group formed or grew.

        Parameters
        ----------
        n_conf : (ℓ,) persistent moves per variable.
        new_conf : variables with a persistent move found in this step.
        """
        changed = False
        if not self.groups:
            changed = self.try_form_y1(n_conf)
        if self.groups and (changed or any(self.var_group[j] < 0 for j in new_conf)):
            changed = self.place_pending(n_conf) or changed
        return changed

    def try_form_y1(self, n_conf: np.ndarray) -> bool:
        """Y1: grown from the most active variable by the ones that do not depend on it.

        The most active variable belongs to the robot (each hand coordinate moves in most
        babbling steps; an object moves only when pushed).  In order of activity, a variable
        joins Y1 unless it depends on Y1 as a whole: it (almost) never moves without some
        variable of Y1 while Y1 moves without it in most of its moves — a pushed object.  Testing against
        the group, not one coordinate, matters: a box pushed by the hand moves without
        ``hand.x`` whenever the hand's x change is under the noise threshold.
        """
        if self.records.n_active < self.warmup:
            return False
        cand = [j for j in range(self.ell) if n_conf[j] >= self.min_events]
        if not cand:
            return False
        cand.sort(key=lambda j: (-n_conf[j], j))
        by_theta = self.theta_explained(cand)
        if by_theta is not None:  # Y1 = what θ determines (see the module docstring)
            y1 = [j for j, e in zip(cand, by_theta) if e == 1.0]
            if not y1:
                return False  # no variable is the arm's yet: wait for more records
            self.new_group(y1, -1)
            return True
        C, M = self.records.C.v, self.records.M.v
        y1 = [cand[0]]
        for j in cand[1:]:
            G = M[:, y1].any(axis=1) | self.chi2_moves(y1)
            S = self.support(y1)
            Ej = C[:, j]
            nj, ng = int(n_conf[j]), int(np.count_nonzero(G))
            # j's side of "moves without" is its evidence (persistent moves), the other side
            # any motion of j at all: a coordinate that jiggles back still moved
            if self.rarely(np.count_nonzero(Ej & ~S), nj) and \
                    np.count_nonzero(G & ~M[:, j]) >= self.push_fraction * ng:
                continue  # depends on Y1: pushed, placed later by place
            y1.append(j)
        self.new_group(y1, -1)
        return True

    def rarely(self, a: int, n: int) -> bool:
        """a of n moves lacked the other group: "(almost) never" — the tolerance plus one
        exception, so that one move dated a step off or one sub-threshold hand step does
        not decide."""
        return a <= self.dependence_tol * n + 1

    def place_pending(self, n_conf: np.ndarray) -> bool:
        """Place unplaced variables with enough evidence, most active first; True if any was."""
        changed = False
        progress = True
        while progress:
            progress = False
            todo = [j for j in range(self.ell)
                    if self.var_group[j] < 0 and n_conf[j] >= self.min_events]
            todo.sort(key=lambda j: (-n_conf[j], j))
            for j in todo:
                if self.place(j, n_conf):
                    changed = progress = True
                    break  # group masks changed: recompute for the rest
        return changed

    def place(self, j: int, n_conf: np.ndarray) -> bool:
        """Place variable j by its dependences on the groups (see the module docstring)."""
        C = self.records.C.v
        Ej = C[:, j]
        nj = int(np.count_nonzero(Ej))
        if nj == 0:
            return False
        by_theta = self.theta_explained([j])
        robot = None if by_theta is None else by_theta[0]  # None: judge by activity
        if robot is not None and np.isnan(robot):
            return False  # looks like the robot's, on too few moves: wait
        robot = None if robot is None else bool(robot)
        if robot:
            self.join(j, 0)  # θ determines it: a coordinate of the robot (III-A)
            return True
        G = self.group_masks()
        D = []
        a1 = int(np.count_nonzero(Ej & ~self.support(self.groups[0])))
        if self.rarely(a1, nj):
            D.append(0)
        dil = {}
        for g in range(1, len(self.groups)):
            dil[g] = self.dilate(G[:, g])
            sup = self.dilate(self.support(self.groups[g]))
            if self.rarely(int(np.count_nonzero(Ej & ~sup)), nj):
                D.append(g)
        if not D:
            # moves by itself: part of the robot (paper II), once it did so a few times —
            # unless θ says it is not the robot's (then the evidence is noise: wait)
            if robot is None and a1 >= 3:  # (a1 > tol·n + 1 here, so a1 >= 2 already)
                self.join(j, 0)
                return True
            return False
        # an unplaced variable k that j depends on (and not k on j) sits between g* and j in
        # the chain: place k first, or j would be attached one link too low
        M = self.records.M.v
        for k in range(self.ell):
            if k == j or self.var_group[k] >= 0 or n_conf[k] < self.min_events:
                continue
            Ek = C[:, k]
            if self.rarely(int(np.count_nonzero(Ej & ~self.dilate(M[:, k]))), nj) and \
                    not self.rarely(int(np.count_nonzero(Ek & ~self.dilate(M[:, j]))), int(n_conf[k])):
                return False
        gs = max(D, key=lambda g: (self.depth(g), g))
        ng = int(np.count_nonzero(G[:, gs]))
        a_gj = int(np.count_nonzero(G[:, gs] & ~self.records.M.v[:, j]))
        # Same body or pushed?  A pusher moves without what it pushes (out of contact);
        # one body's coordinates move together.  Decide on the rate r = a_gj / ng at which
        # g* moves without j, by its Clopper–Pearson interval, and wait while it is unclear.
        # For the robot (Y1), whose coordinates miss some of the hand's moves, the line is
        # ``push_fraction``; for an object, "(almost) never" — dependence_tol (a push once
        # the rate is surely above half of that).
        # Two objects resting against each other move together for a long time before
        # one is pushed back alone, so "one body" among objects needs much stronger
        # evidence (99.9 %) than a push does; a scene's objects are 1-D anyway.
        lo_r, hi_r = binomial_interval(a_gj, ng, self.confidence)
        if gs == 0 and robot is None:
            if hi_r < self.push_fraction:
                self.join(j, gs)
                return True
            if lo_r < self.push_fraction:
                return False  # not clear yet: j stays pending
        elif gs != 0:  # (gs = 0 with θ saying "not the robot's": pushed by Y1, no wait)
            if binomial_interval(a_gj, ng, 0.999)[1] < self.dependence_tol:
                self.join(j, gs)
                return True
            if lo_r < 0.5 * self.dependence_tol:
                return False
        best, best_c = -1, 0
        for h in range(1, len(self.groups)):
            if self.pusher[h] != gs or h in D:
                continue
            c = int(np.count_nonzero(Ej & dil[h]))
            if c >= 0.5 * nj and c > best_c:
                best, best_c = h, c
        if best >= 0:
            self.join(j, best)  # another coordinate of an object pushed by g*
            return True
        self.new_group([j], gs)  # superset transition: a new group pushed by g* (III.3)
        return True

    # ------------------------------------------------------------------ file format
    def to_arrays(self) -> dict[str, np.ndarray]:
        """The structure as plain arrays (keys of the model file: var_group, pusher)."""
        return {"var_group": self.var_group.copy(), "pusher": np.array(self.pusher, dtype=np.int64)}

    def restore(self, arrays) -> None:
        """Load the structure written by :meth:`to_arrays` (the groups follow from var_group).

        Raises
        ------
        ModelFormatError : inconsistent groups.
        """
        vg = np.asarray(arrays["var_group"], np.int64)
        pus = np.asarray(arrays["pusher"], np.int64).reshape(-1)
        if vg.shape != (self.ell,) or (vg.max(initial=-1) >= len(pus)):
            raise ModelFormatError("ModeDiscovery groups are inconsistent")
        self.var_group = vg.copy()
        self.pusher = [int(v) for v in pus]
        self.groups = [sorted(np.flatnonzero(vg == g).tolist()) for g in range(len(pus))]
