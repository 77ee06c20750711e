"""The learning protocol of paper Section IV, as one call.

1. babble (default 3000 steps) and discover groups and modes from the log; then (ours)
   drive each joint to both ends of its range, since the hand's reach is the kinematics
   over the joint range seen;
2. fit θ → hand and the group mappings, the SVM of every boundary found, and its curves;
3. explore mode 2 (default 200 steps) with mode keeping — where the disc is usually first moved;
4. refit mappings and boundaries (boundary 2–3 is a point);
5. explore modes 2 and 3 (default 200 steps), then fill the reach database;
6. (ours) planned pushes past every group's observed reach, both ways (default up to 150
   steps each, :mod:`planshift.learning.frontier`): data to the frontier, a further object
   found, and where pushes stop; then refit and fill the reach database again.

Mode discovery runs online through every phase, so a group first moved in
any phase is taken in then.  ``progress(stage, fraction)`` reports progress.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from planshift.world.babble import babble
from planshift.errors import InvalidInputError, PlanshiftError
from planshift.learning.explore import Explorer
from planshift.learning.frontier import FrontierExplorer, sweep_joints
from planshift.learning.links import direct_links
from planshift.boundary.learned import Boundary
from planshift.mapping.adapters import GroupMap, Kinematics
from planshift.learning.model import Model, Settings
from planshift.modes.discovery import ModeDiscovery
from planshift.learning.reach import ReachDatabase, TransitionTracker
from planshift.world.scene import Scene, load_scene
from planshift.boundary.svm.estimator import BoundarySVM
from planshift.world.simulator import World

MAX_STEPS = 100_000
# Working-set cap of the boundary SVMs fitted during learning (see _fit).
LEARN_MAX_POINTS = 1000


@dataclass(frozen=True)
class Budget:
    """Steps per phase (the paper: 3000 + 200 + 200)."""

    babble_steps: int = 3000
    explore2_steps: int = 200
    explore3_steps: int = 200
    frontier_steps: int = 150   # per object group and direction (ours, step 6)

    @classmethod
    def parse(cls, b: "Budget | dict | None") -> "Budget":
        if b is None:
            return cls()
        if isinstance(b, Budget):
            return b
        if not isinstance(b, dict):
            raise InvalidInputError("budget must be an object")
        unknown = set(b) - set(cls.__dataclass_fields__)
        if unknown:
            raise InvalidInputError(f"unknown budget field(s): {', '.join(sorted(unknown))}")
        out = cls(**b)
        for name in cls.__dataclass_fields__:
            v = getattr(out, name)
            if not isinstance(v, int) or isinstance(v, bool) or not 0 <= v <= MAX_STEPS:
                raise InvalidInputError(f"budget.{name} must be an integer in [0, {MAX_STEPS}]")
        if out.babble_steps < 100:
            raise InvalidInputError("budget.babble_steps must be at least 100")
        return out


def learn(scene: "Scene | dict | str" = "paper", *, seed: int = 0, budget=None,
          progress: Callable[[str, float], None] | None = None, settings: Settings | None = None) -> Model:
    """Run the Section IV protocol and return the learned model.

    Raises
    ------
    InvalidInputError : a bad budget or seed.
    SceneError : a bad scene.
    PlanshiftError : learning found nothing to learn from (e.g. the hand never moved).
    """
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise InvalidInputError("seed must be a non-negative integer")
    scene = load_scene(scene)
    budget = Budget.parse(budget)
    settings = settings or Settings()
    report = progress or (lambda stage, fraction: None)
    total = budget.babble_steps + budget.explore2_steps + budget.explore3_steps + budget.frontier_steps
    timings: dict[str, float] = {}
    t_start = time.perf_counter()
    rng = np.random.default_rng(seed)
    world = World(scene)

    # 1. babbling
    t0 = time.perf_counter()
    report("babble", 0.0)
    log = babble(scene, budget.babble_steps, int(rng.integers(2**31)), world=world)
    disc = ModeDiscovery().fit(log)
    sweep_joints(world, disc, rng)  # (ours) every joint to both ends of its range
    timings["babble_s"] = time.perf_counter() - t0
    if not disc.groups_:
        raise PlanshiftError("babbling found no moving variable: nothing to learn")

    # 2. mappings, boundaries, curves
    t0 = time.perf_counter()
    report("fit", budget.babble_steps / total * 0.9)
    model = _fit(scene, seed, settings, disc, None)
    timings["fit1_s"] = time.perf_counter() - t0

    # 3. explore mode 2 with mode keeping
    t0 = time.perf_counter()
    report("explore2", budget.babble_steps / total)
    ex = Explorer(world, model, disc, rng)
    keep2 = ex.run(budget.explore2_steps, deepest=False)
    timings["explore2_s"] = time.perf_counter() - t0

    # 4. refit with the new data (boundary 2–3 appears if the disc moved)
    t0 = time.perf_counter()
    report("fit", (budget.babble_steps + budget.explore2_steps) / total)
    model = _fit(scene, seed, settings, disc, model)
    timings["fit2_s"] = time.perf_counter() - t0

    # 5. explore modes 2 and 3, then the reach database
    t0 = time.perf_counter()
    report("explore3", (budget.babble_steps + budget.explore2_steps) / total)
    ex = Explorer(world, model, disc, rng)
    keep3 = ex.run(budget.explore3_steps, deepest=True)
    model = _fit(scene, seed, settings, disc, model, refit_boundaries="new")
    model.reach = _reach(model)
    timings["explore3_s"] = time.perf_counter() - t0

    # 6. (ours) planned pushes to the frontier of every group's reach, and where pushes stop
    t0 = time.perf_counter()
    frontier = {"pushes": 0, "reached": 0, "stops": 0}
    if budget.frontier_steps > 0:
        report("frontier", (total - budget.frontier_steps) / total)
        fx = FrontierExplorer(world, model, disc, rng)
        frontier = fx.run(budget.frontier_steps)
        model = _fit(scene, seed, settings, disc, model, refit_boundaries="new")
        model.reach = _reach(model)
        model.reach.add_stops(fx.stops)
    timings["frontier_s"] = time.perf_counter() - t0

    timings["total_s"] = time.perf_counter() - t_start
    model.timings = {k: round(v, 3) for k, v in timings.items()}
    model.stats = {"mode_keeping": {"explore2": keep2, "explore3": keep3}, "frontier": frontier,
                   "steps": {"babble": budget.babble_steps, "explore2": budget.explore2_steps,
                             "explore3": budget.explore3_steps, "frontier": budget.frontier_steps}}
    report("done", 1.0)
    return model


def _fit(scene, seed, settings, disc: ModeDiscovery, prev: Model | None, *, refit_boundaries: "bool | str" = True) -> Model:
    """Mappings and boundaries from everything the discovery has stored."""
    groups = disc.groups_
    hand = groups[0]
    data = disc.all_data()
    ok = np.all(np.isfinite(data["theta"]), axis=1)  # the hand is a function of θ in every mode
    kin = Kinematics().fit(data["theta"][ok], data["y"][ok][:, hand])
    # the links: each group's pusher in the chain, and the direct pushes beside it
    # (planshift.learning.links); a link's data are those of every chain it can end
    direct = [(q, h) for q, h, _ in direct_links(disc)]
    pairs = [(int(disc.pushers_[h]), h) for h in range(1, len(groups))
             if disc.pushers_[h] is not None and disc.pushers_[h] >= 0] + direct
    skeleton = Model(scene=scene, seed=seed, settings=settings, discovery=disc, kin=kin, maps={},
                     boundaries={}, reach=ReachDatabase(radius={}), links={k: None for k in direct})
    lab = data["mode"]
    maps: dict[int, GroupMap] = {}
    links: dict[tuple[int, int], GroupMap] = {}
    boundaries = dict(prev.boundaries) if prev is not None else {}
    for p, h in pairs:
        # (lower, upper) modes: p at the tip of one of its chains, then that chain pushing h
        ctx = [(disc.mode_of_groups(c), disc.mode_of_groups(c + [h])) for c in skeleton.chains(p)]
        ctx = [(lo, up) for lo, up in ctx if lo is not None and up is not None]
        if not ctx:
            continue
        ups = np.isin(lab, [up for _, up in ctx])
        if np.count_nonzero(ups) < 5:
            continue
        gm = GroupMap().fit_steps(data["y_prev"][ups][:, groups[p]], data["y"][ups][:, groups[p]],
                                  data["y_prev"][ups][:, groups[h]], data["y"][ups][:, groups[h]])
        if (p, h) in direct:
            links[(p, h)] = gm
        else:
            maps[h] = gm
        if not refit_boundaries or (refit_boundaries == "new" and (p, h) in boundaries):
            continue  # step 5 only adds boundaries first seen there (e.g. box–disc)
        lows = np.isin(lab, [lo for lo, _ in ctx])
        sel = lows | ups
        d = np.where(lows[sel], 1, -1)
        if np.count_nonzero(d > 0) < 5 or np.count_nonzero(d < 0) < 5:
            continue
        x = data["y"][sel][:, groups[p] + groups[h]]
        boundaries[(p, h)] = _fit_boundary(disc, settings, seed, ctx[0], p, h, x, d,
                                           (data["y_prev"][ups], data["y"][ups]))
    return Model(scene=scene, seed=seed, settings=settings, discovery=disc, kin=kin, maps=maps, links=links,
                 boundaries=boundaries, reach=prev.reach if prev is not None else ReachDatabase(radius={}))


def _fit_boundary(disc, settings, seed, modes, pusher, pushed, x, d, contacts) -> Boundary:
    """The SVM, the contacts and the curves of one boundary B_ij (III.6–III.9, III-E).

    ``modes`` is the (lower, upper) pair of the link's own chain; ``x``, ``d`` and ``contacts``
    (y_prev, y of the upper modes' steps) pool every chain the link can end.
    """
    groups = disc.groups_
    # The planner and mode keeping use F's shape near the contacts, which
    # held-out accuracy does not measure: with the SVM's faster defaults
    # (400 points, nearest-first subsampling) random disc targets
    # succeeded 48-49 / 60 instead of 55 / 60 over seeds 0-19
    # (bench/README.md), so learning keeps the validated working sets.
    svm = BoundarySVM(random_state=seed, max_points=LEARN_MAX_POINTS, near_fraction=0.0).fit(x, d)
    F = svm.decision_function(x)
    b = Boundary(lower=modes[0], upper=modes[1], pusher=pusher, pushed=pushed,
                 pusher_cols=list(groups[pusher]), pushed_cols=list(groups[pushed]), svm=svm,
                 f_range=float(np.percentile(F, 99) - np.percentile(F, 1)), bin_width=settings.bin_width)
    b.set_contacts(*contacts)
    b.fit_curves(x, d, n_nodes=settings.n_nodes)
    return b


def _reach(model: Model) -> ReachDatabase:
    """Replay every stored step through the transition tracker (III.26–III.29)."""
    disc = model.discovery
    db = ReachDatabase(radius={g: model.settings.reach_radius for g in range(len(model.groups))})
    modes = range(len(disc.modes_))
    sizes = {m: model.mode_size(m) for m in modes}

    chains = {m: model.chain_of_mode(m) for m in modes}

    def label(i, j, y):
        c = chains[j]
        b = model.boundary_between(c[-2], c[-1]) if c is not None and len(c) > 1 else None
        if b is None:
            return ("c0:0", "0")
        return b.label_of(y, s_step=model.settings.s_step)

    tracker = TransitionTracker(db, tip_group={m: model.tip_of_mode(m) for m in modes},
                                group_values=lambda g, y: y[model.groups[g]], sizes=sizes,
                                label_transition=label, base_mode=model.tip_mode(0),
                                consistent=lambda m: chains[m] is not None)
    data = disc.all_data()
    ep_prev = None
    for y, mode, ep in zip(data["y"], data["mode"], data["episode"]):
        if ep != ep_prev:
            tracker.reset()
            ep_prev = ep
        tracker.observe(None if mode < 0 else int(mode), y)
    return db
