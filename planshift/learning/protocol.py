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

Links are the chain's (each group's pusher) and the direct pushes beside it
(:mod:`planshift.learning.links`); a link's mapping and boundary pool every chain it can end.

Mode discovery runs online through every phase, so a group first moved in
any phase is taken in then.  ``progress(stage, fraction)`` reports progress.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from planshift.world.babble import babble
from planshift.errors import InvalidInputError, PlanshiftError, SolverError
from planshift.learning.explore import Explorer
from planshift.learning.frontier import FrontierExplorer, sweep_joints
from planshift.learning.links import direct_links
from planshift.boundary.learned import Boundary
from planshift.mapping.adapters import GroupMap, Kinematics
from planshift.learning.model import Model, Settings
from planshift.modes.discovery import ModeDiscovery
from planshift.learning.reach import ReachDatabase
from planshift.learning.replay import replay_reach
from planshift.world.scene import Scene, load_scene
from planshift.boundary.svm.estimator import BoundarySVM
from planshift.boundary.svm.selection import NU_GRID, SIGMA_GRID
from planshift.world.simulator import World
from planshift.learning.budget import MAX_STEPS, MIN_BABBLE_STEPS, Budget  # noqa: F401  (re-exported)
from planshift.threads import serial_blas

# Working-set cap of the boundary SVMs fitted during learning (see _fit).  A dense OSQP dual of m
# points costs O(m^2) per ADMM iteration and O(m^3) per factorisation (set-up, adaptive rho, polish):
# ~5 ms and ~0.6 s at 1,000 points, ~1 ms and ~0.1 s at 500.  At 1,000 a learn at 4x the default
# budget solved duals of 800-1,000 points (10-21 s of its ~40 s CPU, paper seeds 0-2), so its cost
# grew ~5x for 4x the data.  Most 1x learns stay under 500 (paper seeds 0-9: duals of 157-495 points
# but for seeds 5 and 7, 524 and 950).  Beyond the cap the candidates are merged into weighted cells
# (svm.core.COMPRESS: every candidate keeps its loss weight).  500 (issue 13) was measured on the
# tasks at 1x and 4x, the scene family and the robustness runs (bench/README.md, "Learning time",
# "the working-set cap 1,000 -> 500").
LEARN_MAX_POINTS = 500

# What each phase costs, measured on the paper scene with the default budget (learn seeds 0-2,
# 2 cores): babbling and exploration per step, each fit as a whole (the SVMs are capped at
# LEARN_MAX_POINTS points, so a fit hardly grows with the data).  progress() spreads its
# fraction by these, so that it moves evenly in time rather than in phases.  fit2 was 7.0 until
# refits searched only the grid next to the previous choice (issue 13: fit 2 took 195 -> 111 s).
_COST_S = {"babble_step": 2.5e-4, "explore_step": 2.0e-3, "fit1": 4.0, "fit2": 4.0, "reach": 0.5}


class _Progress:
    """progress(stage, fraction) over phases weighted by their cost; never goes backwards."""

    def __init__(self, report, phases: list[tuple[str, float]]) -> None:
        self.report, self.phases = report, phases
        self.total = sum(w for _, w in phases) or 1.0
        self.k, self.last = -1, 0.0

    def start(self, k: int) -> Callable[[float], None]:
        """Enter phase ``k``; returns the callback for the fraction done within it."""
        self.k = k
        base = sum(w for _, w in self.phases[:k])
        stage, w = self.phases[k]

        def within(f: float) -> None:
            v = min(1.0, (base + w * min(max(float(f), 0.0), 1.0)) / self.total)
            self.last = max(self.last, v)
            self.report(stage, self.last)

        within(0.0)
        return within


@serial_blas
def learn(scene: "Scene | dict | str | None" = "paper", *, seed: int = 0, budget=None,
          progress: Callable[[str, float], None] | None = None, settings: Settings | None = None,
          log=None, explore: bool = True) -> Model:
    """Run the Section IV protocol and return the learned model.

    Parameters
    ----------
    scene : the scene (preset name, JSON path, dict or Scene).  With ``log`` and ``scene=None``
        the scene recorded in the log is used.
    seed : seeds every random choice.
    budget : :class:`Budget` or a dict of its fields (``Budget.LIMITS`` gives their ranges).
    progress : ``progress(stage, fraction)``; ``fraction`` rises monotonically from 0 to 1,
        spread over the phases by their measured cost, and moves inside the fits (per
        boundary, per sigma of the SVM search, per bin of the curves).
    settings : discretisation and control settings.
    log : a :class:`planshift.world.babble.Log` recorded earlier (``planshift babble --out``):
        step 1 learns from it instead of babbling, and ``budget.babble_steps`` is ignored.
    explore : run exploration steps 3 and 5 in the scene's DART world.  False: steps 1, 2 and
        the reach database only, from the log's steps — what a log alone supports (no world to
        act in); the model then knows only the pushes the log shows.

    Raises
    ------
    InvalidInputError : a bad budget, seed or log.
    SceneError : a bad scene.
    PlanshiftError : learning found nothing to learn from (e.g. the hand never moved).
    """
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise InvalidInputError("seed must be a non-negative integer")
    if scene is None:
        if log is None or log.scene is None:
            raise InvalidInputError("no scene: the log records none, so give one")
        scene = log.scene
    scene = load_scene(scene)
    budget = Budget.parse(budget)
    if log is not None:
        _check_log(log, scene)
    if not explore:
        budget = Budget(babble_steps=budget.babble_steps, explore2_steps=0, explore3_steps=0, frontier_steps=0)
    settings = settings or Settings()
    from_log = log is not None
    n_babble = len(log) if log is not None else budget.babble_steps
    c = _COST_S
    bar = _Progress(progress or (lambda stage, fraction: None), [
        ("babble", c["babble_step"] * n_babble), ("fit", c["fit1"]),
        ("explore2", c["explore_step"] * budget.explore2_steps), ("fit", c["fit2"] if explore else 0.0),
        ("explore3" if explore else "reach", c["explore_step"] * budget.explore3_steps + c["reach"]),
        # step 6's refit adds only boundaries first seen there: mostly none, so its cost is the pushes'
        ("frontier", c["explore_step"] * budget.frontier_steps * 2 * len(scene.objects) if explore else 0.0)])
    timings: dict[str, float] = {}
    t_start = time.perf_counter()
    rng = np.random.default_rng(seed)
    world = World(scene) if explore else None

    # 1. babbling (or the recorded log)
    t0 = time.perf_counter()
    bar.start(0)
    babble_seed = int(rng.integers(2**31))  # drawn either way: the later phases see the same stream
    if log is None:
        log = babble(scene, budget.babble_steps, babble_seed, world=world)
    disc = ModeDiscovery().fit(log)
    if explore:
        sweep_joints(world, disc, rng)  # (ours) every joint to both ends of its range
    timings["babble_s"] = time.perf_counter() - t0
    if not disc.groups_:
        raise PlanshiftError(_nothing_found(log, disc))
    defect = hand_defect(disc)
    if defect is not None:
        # a model that cannot plan must still be a model: the learn finishes and every plan
        # refuses with the reason (exploring with a wrong hand group crashed the explorer)
        model = _refusing_model(scene, seed, settings, disc, defect)
        timings["total_s"] = time.perf_counter() - t_start
        model.timings = {k: round(v, 3) for k, v in timings.items()}
        model.stats["steps"] = {"babble": n_babble, "explore2": 0, "explore3": 0, "frontier": 0}
        if progress is not None:
            progress("done", 1.0)
        return model

    # 2. mappings, boundaries, curves
    t0 = time.perf_counter()
    model = _fit(scene, seed, settings, disc, None, progress=bar.start(1))
    timings["fit1_s"] = time.perf_counter() - t0
    keep2 = keep3 = None
    if explore:
        # 3. explore mode 2 with mode keeping
        t0 = time.perf_counter()
        bar.start(2)
        ex = Explorer(world, model, disc, rng)
        keep2 = ex.run(budget.explore2_steps, deepest=False)
        timings["explore2_s"] = time.perf_counter() - t0

        # 4. refit with the new data (boundary 2–3 appears if the disc moved)
        t0 = time.perf_counter()
        model = _fit(scene, seed, settings, disc, model, progress=bar.start(3))
        timings["fit2_s"] = time.perf_counter() - t0

    # 5. explore modes 2 and 3, then the reach database
    t0 = time.perf_counter()
    within = bar.start(4)
    if explore:
        ex = Explorer(world, model, disc, rng)
        keep3 = ex.run(budget.explore3_steps, deepest=True)
        within(0.8)
        model = _fit(scene, seed, settings, disc, model, refit_boundaries="new")
    model.reach, replayed = replay_reach(model)
    timings["explore3_s" if explore else "reach_s"] = time.perf_counter() - t0

    # 6. (ours) planned pushes to the frontier of every group's reach, and where pushes stop
    frontier = {"pushes": 0, "reached": 0, "stops": 0}
    if explore and budget.frontier_steps > 0:
        t0 = time.perf_counter()
        within = bar.start(5)
        fx = FrontierExplorer(world, model, disc, rng)
        frontier = fx.run(budget.frontier_steps, progress=lambda f: within(0.9 * f))
        model = _fit(scene, seed, settings, disc, model, refit_boundaries="new+directions",
                     progress=lambda f: within(0.9 + 0.09 * f))
        # the replay resumes where step 5's ended when step 6 changed nothing it labels by
        model.reach, _ = replay_reach(model, resume=replayed)
        model.reach.add_stops(fx.stops)
        timings["frontier_s"] = time.perf_counter() - t0

    timings["total_s"] = time.perf_counter() - t_start
    model.timings = {k: round(v, 3) for k, v in timings.items()}
    model.stats = {**({"defects": model.stats["defects"]} if "defects" in model.stats else {}),
                   "mode_keeping": {"explore2": keep2, "explore3": keep3}, "frontier": frontier,
                   "steps": {"babble": n_babble, "explore2": budget.explore2_steps,
                             "explore3": budget.explore3_steps, "frontier": budget.frontier_steps},
                   "source": ("log" if from_log else "babble") + (" + exploration" if explore else " only")}
    if progress is not None:
        progress("done", 1.0)
    return model


# The hand moves in the arm's plane: the planner's geometry (approach routes around the objects'
# polygons, reach of the hand) is in two coordinates.
HAND_DIM = 2


def hand_defect(disc: ModeDiscovery) -> str | None:
    """Why the discovered robot group Y1 cannot be the hand, or None when it can.

    Y1 must have the planar hand's two coordinates; with any other number, the
    discovery mis-identified the robot's variables (e.g. a noisy log without joint
    angles), and nothing planned in the hand's space would make sense.
    """
    hand = disc.groups_[0]
    if len(hand) == HAND_DIM:
        return None
    return (f"mode discovery found the robot's group Y1 as {len(hand)} observation variable(s) "
            f"{hand}, not the hand's {HAND_DIM} coordinates, so nothing can be planned: "
            "learn again with another seed or a larger budget")


def _refusing_model(scene, seed, settings, disc: ModeDiscovery, reason: str) -> Model:
    """The model of a learn whose structure cannot be planned with: every plan refuses with ``reason``."""
    data = disc.all_data()
    hand = disc.groups_[0]
    ok = np.all(np.isfinite(data["theta"]), axis=1)
    kin = Kinematics().fit(data["theta"][ok], data["y"][ok][:, hand])
    return Model(scene=scene, seed=seed, settings=settings, discovery=disc, kin=kin, maps={}, boundaries={},
                 reach=ReachDatabase(radius={g: settings.reach_radius for g in range(len(disc.groups_))}),
                 stats={"defects": {"hand": reason}})


def _check_log(log, scene: Scene) -> None:
    """A log must fit the scene the model is for: as many joints and observed variables."""
    n, ell = scene.arm.n_joints, scene.n_observations
    if log.theta.shape[1] != n or log.y.shape[1] != ell:
        raise InvalidInputError(
            f"the log has {log.theta.shape[1]} joints and {log.y.shape[1]} observed variables, "
            f"the scene {scene.name!r} {n} and {ell}")
    if log.labels and list(log.labels) != scene.observation_labels():
        raise InvalidInputError("the log's observation order differs from the scene's "
                                f"({', '.join(log.labels)} vs {', '.join(scene.observation_labels())})")


def _nothing_found(log, disc: ModeDiscovery) -> str:
    """Why discovery found no group: nothing moved, or too few moving steps for its warm-up."""
    y, ep = np.asarray(log.y), np.asarray(log.episode)
    same = ep[1:] == ep[:-1]
    moving = int(np.count_nonzero(same & np.any(np.abs(np.diff(y, axis=0)) > disc.thresholds_, axis=1)))
    if moving == 0:
        return "babbling found no moving variable: nothing to learn"
    return (f"babbling moved something in only {moving} of {len(y)} steps; mode discovery needs "
            f"{disc.warmup} moving steps (its warm-up) before it forms the robot's group, "
            f"so babble at least {MIN_BABBLE_STEPS} steps")


def _fit(scene, seed, settings, disc: ModeDiscovery, prev: Model | None, *, refit_boundaries: "bool | str" = True,
         progress: Callable[[float], None] | None = None) -> Model:
    """Mappings and boundaries from everything the discovery has stored.

    ``progress(fraction)``: the share done, each boundary weighted by its number of points
    (the SVM's cost), 85 % of it the SVM and 15 % the curves (measured on the paper scene).
    """
    report = progress or (lambda f: None)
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
    todo = []
    for p, h in pairs:
        # (lower, upper) modes: p at the tip of one of its chains, then that chain pushing h
        ctx = [(disc.mode_of_groups(c), disc.mode_of_groups(c + [h])) for c in skeleton.chains(p)]
        ctx = [(lo, up) for lo, up in ctx if lo is not None and up is not None]
        if not ctx:
            continue
        ups = np.isin(lab, [up for _, up in ctx])
        if np.count_nonzero(ups) < 5:
            continue
        before = None if prev is None else (prev.links.get((p, h)) if (p, h) in direct else prev.maps.get(h))
        gm = _group_map(before, data["y_prev"][ups][:, groups[p]], data["y"][ups][:, groups[p]],
                        data["y_prev"][ups][:, groups[h]], data["y"][ups][:, groups[h]])
        if (p, h) in direct:
            links[(p, h)] = gm
        else:
            maps[h] = gm
        if not refit_boundaries:
            continue
        if refit_boundaries in ("new", "new+directions") and (p, h) in boundaries:
            # step 5 only adds boundaries first seen there (e.g. box–disc); step 6 also those pushed a new way
            if not (refit_boundaries == "new+directions"
                    and _new_direction(boundaries[(p, h)], data, ups, groups[h])):
                continue
        lows = np.isin(lab, [lo for lo, _ in ctx])
        sel = lows | ups
        d = np.where(lows[sel], 1, -1)
        if np.count_nonzero(d > 0) >= 5 and np.count_nonzero(d < 0) >= 5:
            todo.append((ctx[0], p, h, data["y"][sel][:, groups[p] + groups[h]], d,
                         (data["y_prev"][ups], data["y"][ups])))
    report(0.02)
    failed = dict(prev.stats.get("defects", {}).get("boundaries", {})) if prev is not None else {}
    weight = [float(len(t[3])) for t in todo]
    total = sum(weight) or 1.0
    done = 0.0
    for (modes, p, h, x, d, contacts), w in zip(todo, weight):
        def part(f, *, _base=done, _w=w):
            report(0.02 + 0.98 * (_base + _w * 0.85 * f) / total)

        def curves(f, *, _base=done, _w=w):
            report(0.02 + 0.98 * (_base + _w * (0.85 + 0.15 * f)) / total)

        try:
            boundaries[(p, h)] = _fit_boundary(disc, settings, seed, modes, p, h, x, d, contacts, part, curves,
                                               prev=boundaries.get((p, h)))
            failed.pop(f"{p}-{h}", None)
        except SolverError as exc:
            # a boundary whose SVM did not converge is not learned (an earlier fit of it is kept):
            # the learn goes on, and a plan that needs it refuses with this reason
            failed[f"{p}-{h}"] = str(exc)
        done += w
        report(0.02 + 0.98 * done / total)
    report(1.0)
    return Model(scene=scene, seed=seed, settings=settings, discovery=disc, kin=kin, maps=maps, links=links,
                 boundaries=boundaries, reach=prev.reach if prev is not None else ReachDatabase(radius={}),
                 stats={"defects": {"boundaries": failed}} if failed else {})


def _group_map(before: GroupMap | None, y_low_prev, y_low, y_up_prev, y_up) -> GroupMap:
    """``GroupMap().fit_steps(...)``, or ``before`` when it was fitted on these very steps.

    A refit whose link saw no new pushing step (step 6's after frontier pushes that moved
    nothing new, or step 5's for a link explored no further) would repeat the previous fit on
    the same numbers; the fit is deterministic, so the previous map is the same bits.  It was a
    quarter of the mapping fits' cost at 4x the budget (two of eight fits, 831 and 282 steps).
    """
    if before is not None and before.X_ is not None:
        x = np.hstack([np.asarray(y_low_prev, float), np.asarray(y_up_prev, float)])
        du = np.asarray(y_low, float) - np.asarray(y_low_prev, float)
        dv = np.asarray(y_up, float) - np.asarray(y_up_prev, float)
        if all(a.shape == b.shape and a.tobytes() == b.tobytes()
               for a, b in ((x, before.X_), (du, before.du_), (dv, before.dv_))):
            return before
    return GroupMap().fit_steps(y_low_prev, y_low, y_up_prev, y_up)


NEW_FACE = 5  # contacts of a push direction that make it new to a boundary fitted with fewer than MIN_FACE


def _new_direction(b: Boundary, data: dict, ups: np.ndarray, pushed_cols) -> bool:
    """Whether the data now push the pushed group a way boundary ``b`` had (almost) no contact for.

    Step 6 pushes objects from the face never pushed (:mod:`planshift.learning.frontier`):
    the planner's via points come from the boundary's contacts, so a boundary fitted before
    is refitted when a direction it held fewer than ``MIN_FACE`` contacts of now has
    ``NEW_FACE``; the others keep their fit (the refit is most of a step's cost).
    """
    from planshift.planning.planner import MIN_FACE

    if b.contact_dv is None:
        return True
    now = np.sign(data["y"][ups][:, pushed_cols[0]] - data["y_prev"][ups][:, pushed_cols[0]])
    before = np.sign(b.contact_dv[:, 0])
    return any(np.count_nonzero(before == s) < MIN_FACE and np.count_nonzero(now == s) >= NEW_FACE for s in (1.0, -1.0))


def _near(grid, value) -> list[float]:
    """The grid value nearest ``value`` (in log scale) and its two neighbours."""
    i = int(np.argmin(np.abs(np.log(np.asarray(grid, float)) - np.log(value))))
    return [float(v) for v in grid[max(0, i - 1):i + 2]]


def _fit_boundary(disc, settings, seed, modes, pusher, pushed, x, d, contacts, part, curves,
                  prev: Boundary | None = None) -> Boundary:
    """The SVM, the contacts and the curves of one boundary B_ij (III.6–III.9, III-E).

    ``modes`` is the (lower, upper) pair of the link's own chain; ``x``, ``d`` and ``contacts``
    (y_prev, y of the upper modes' steps) pool every chain the link can end.  ``part`` and
    ``curves`` report the progress of the SVM and of the curves.  ``prev``: the same boundary
    as the previous fit learned it; its refit searches sigma and nu only next to the previous
    choice (3 x 3 of the 6 x 4 grid: issue 13, the search is most of a refit's cost, and the
    data of step 4 are those of step 2 plus exploration's few hundred steps).
    """
    grids = {}
    if prev is not None and getattr(prev.svm, "sigma_", None) is not None:
        grids = {"sigma_grid": _near(SIGMA_GRID, prev.svm.sigma_), "nu_grid": _near(NU_GRID, prev.svm.nu_)}
    groups = disc.groups_
    # The planner and mode keeping use F's shape near the contacts, which
    # held-out accuracy does not measure: with the SVM's faster defaults
    # (400 points, nearest-first subsampling) random disc targets
    # succeeded 48-49 / 60 instead of 55 / 60 over seeds 0-19
    # (bench/README.md), so learning keeps the validated working sets.
    svm = BoundarySVM(random_state=seed, max_points=LEARN_MAX_POINTS, near_fraction=0.0,
                      **grids).fit(x, d, progress=part)
    F = svm.decision_function(x)
    b = Boundary(lower=modes[0], upper=modes[1], pusher=pusher, pushed=pushed,
                 pusher_cols=list(groups[pusher]), pushed_cols=list(groups[pushed]), svm=svm,
                 f_range=float(np.percentile(F, 99) - np.percentile(F, 1)), bin_width=settings.bin_width)
    b.set_contacts(*contacts)
    b.fit_curves(x, d, n_nodes=settings.n_nodes, progress=curves)
    return b
