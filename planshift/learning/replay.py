"""The reach database from every stored step (III.26–III.29), resumable where it left off.

The learn fills the reach database twice: after step 5 and, after step 6's frontier pushes
and refit, again from every stored step.  The second replay walks the first one's steps again,
with the same labels and the same boundaries unless step 6 changed them; on the paper scene it
nearly always does not (step 6's refit adds only boundaries first seen there or pushed a new
way), so the second replay repeated the first one's ~3,500 steps (~12,000 at 4x the budget) for
the same answer.  :func:`replay_reach` returns, beside the database, where its replay ended
(:class:`ReachReplay`); given that, a later replay whose every input over those steps is the
same — the steps' observations, modes and episodes, each mode's size, tip and chain, the
boundary that labels a transition into it, the groups, the radii and ``s_step`` — starts from
a copy of that state and replays only the steps stored since.  Anything else replays all.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planshift.learning.reach import ReachDatabase, TransitionTracker


@dataclass
class ReachReplay:
    """Where a replay of the stored steps ended, and what it was computed from.

    Attributes
    ----------
    db : the database as the replay left it (not to be changed: a resumed replay copies it).
    n : records replayed.
    y, mode, episode : those records' observations, modes and episodes.
    tau, g, ep_prev : the tracker's τ and g after them, and the last record's episode.
    context : what the replay's labels came from (:func:`_context`).
    start : the record it began at: 0 for a whole replay, the resumed one's ``n`` otherwise.
    """

    db: ReachDatabase
    n: int
    y: np.ndarray
    mode: np.ndarray
    episode: np.ndarray
    tau: tuple
    g: tuple
    ep_prev: object
    context: tuple
    start: int = 0


def _context(model) -> tuple:
    """Everything the tracker's answers depend on besides the steps: per mode its size, tip and
    chain and the boundary of its chain's last link (the object itself: labels come from its
    curves), the groups, the base mode, the radii and the label step."""
    disc = model.discovery
    per_mode = []
    for m in range(len(disc.modes_)):
        c = model.chain_of_mode(m)
        b = model.boundary_between(c[-2], c[-1]) if c is not None and len(c) > 1 else None
        per_mode.append((model.mode_size(m), model.tip_of_mode(m), None if c is None else tuple(c), b))
    st = model.settings
    return (tuple(per_mode), tuple(tuple(g) for g in model.groups), model.tip_mode(0),
            float(st.reach_radius), float(st.s_step))


def _same_context(a: tuple, b: tuple) -> bool:
    """``a`` of the earlier replay holds for ``b``: each of a's modes the same in b (b may have
    more, first seen later), the boundaries the same objects, the rest equal."""
    modes_a, modes_b = a[0], b[0]
    if len(modes_b) < len(modes_a) or a[1:] != b[1:]:
        return False
    return all(x[:3] == y[:3] and x[3] is y[3] for x, y in zip(modes_a, modes_b))


def _copy_db(db: ReachDatabase) -> ReachDatabase:
    out = ReachDatabase(radius=dict(db.radius))
    out.transitions = set(db.transitions)
    out.cells = {k: v.copy() for k, v in db.cells.items()}
    out.cell_group = dict(db.cell_group)
    return out  # without stops: they are added after the last replay, and a fresh one has none


def _same_prefix(rep: ReachReplay, data: dict) -> bool:
    n = rep.n
    if len(data["mode"]) < n:
        return False
    # bit for bit (tobytes is of the logical order, whatever the layout)
    return all(getattr(rep, k).shape == data[k][:n].shape and getattr(rep, k).tobytes() == data[k][:n].tobytes()
               for k in ("y", "mode", "episode"))


def replay_reach(model, resume: ReachReplay | None = None, *,
                 upto: int | None = None) -> tuple[ReachDatabase, ReachReplay]:
    """Replay every stored step through the transition tracker (III.26–III.29).

    Parameters
    ----------
    model : the learned model whose discovery holds the steps.
    resume : an earlier replay of the same learn; used when its steps and context still hold.
    upto : replay only the first ``upto`` stored steps (None: all of them).

    Returns
    -------
    (db, replay) : the reach database, and where this replay ended (to resume a later one).
    """
    disc = model.discovery
    context = _context(model)
    data = disc.all_data()
    if upto is not None:
        data = {k: v[:upto] for k, v in data.items()}
    modes = range(len(disc.modes_))
    chains = {m: context[0][m][2] for m in modes}
    tips = {m: context[0][m][1] for m in modes}
    sizes = {m: context[0][m][0] for m in modes}
    bounds = {m: context[0][m][3] for m in modes}
    s_step = model.settings.s_step
    groups = model.groups

    def label(i, j, y):
        b = bounds[j]
        if b is None:
            return ("c0:0", "0")
        return b.label_of(y, s_step=s_step)

    start = 0
    if resume is not None and _same_context(resume.context, context) and _same_prefix(resume, data):
        db = _copy_db(resume.db)
        start = resume.n
    else:
        db = ReachDatabase(radius={g: model.settings.reach_radius for g in range(len(groups))})
        resume = None
    tracker = TransitionTracker(db, tip_group=tips, group_values=lambda g, y: y[groups[g]], sizes=sizes,
                                label_transition=label, base_mode=context[2],
                                consistent=lambda m: chains[m] is not None)
    ep_prev = None
    if resume is not None:
        tracker.tau, tracker.g, ep_prev = resume.tau, resume.g, resume.ep_prev
    ys, ms, eps = data["y"], data["mode"], data["episode"]
    for y, mode, ep in zip(ys[start:], ms[start:], eps[start:]):
        if ep != ep_prev:
            tracker.reset()
            ep_prev = ep
        tracker.observe(None if mode < 0 else int(mode), y)
    n = len(ms)
    state = ReachReplay(db=db, n=n, y=ys.copy(), mode=ms.copy(), episode=eps.copy(),
                        tau=tracker.tau, g=tracker.g, ep_prev=ep_prev, context=context, start=start)
    return db, state
