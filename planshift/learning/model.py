"""The learned model: everything planning needs, and its safe file format.

Holds the discovered structure (groups, modes, chain), the motion mappings,
the boundaries (SVM + curves per bin), the reach database, the settings used,
and the learning statistics.  ``save``/``load`` go through
:mod:`planshift.learning.modelio` (npz of plain arrays + a versioned JSON header with a
checksum; never pickle).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from planshift.learning import modelio
from planshift.errors import ModelFormatError
from planshift.boundary.learned import Boundary
from planshift.mapping.adapters import GroupMap, Kinematics
from planshift.modes.discovery import ModeDiscovery
from planshift.learning.reach import ReachDatabase
from planshift.world.scene import Scene, parse_scene


@dataclass
class Settings:
    """Discretisation and control settings of a model (kept with it, so plans are reproducible)."""

    bin_width: float = 0.1        # III-E / III-F: bins of an upper group's observation (the paper's 0.1)
    s_step: float = 1.0           # III-F: discretised boundary parameter (one per node)
    reach_radius: float = 0.05    # R_r of III.29–III.30 (two exploratory push steps)
    hand_step: float = 0.02       # β of Alg. II (c)-i in the hand's planning space
    object_step: float = 0.015    # β in an object's planning space
    n_nodes: int = 9              # L, the nodes of each boundary curve (III-E: "L denote the number of nodes"; Fig. 11: L = 9)

    def to_tree(self) -> dict:
        return dict(self.__dict__)

    @classmethod
    def from_tree(cls, t: dict) -> "Settings":
        return cls(**{k: type(getattr(cls, k))(v) for k, v in t.items() if hasattr(cls, k)})


@dataclass
class Model:
    scene: Scene
    seed: int
    settings: Settings
    discovery: ModeDiscovery
    kin: Kinematics
    maps: dict[int, GroupMap]
    boundaries: dict[tuple[int, int], Boundary]
    reach: ReachDatabase
    stats: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    links: dict[tuple[int, int], GroupMap] = field(default_factory=dict)  # direct pushes beside the chain

    # -- structure (what the planner and ChainMotion ask) ------------------------------------
    @property
    def groups(self) -> list[list[int]]:
        return self.discovery.groups_

    def pusher_of(self, g: int) -> int | None:
        p = self.discovery.pusher_of(g)
        return None if p is None or p < 0 else int(p)

    def pushers(self, h: int) -> list[int]:
        """Every group seen pushing ``h``: its pusher in the chain, then any direct ones
        (:mod:`planshift.learning.links`)."""
        p = self.pusher_of(h)
        return ([] if p is None else [p]) + sorted(q for (q, g) in self.links if g == h)

    def pushed_by(self, g: int) -> list[int]:
        chain = [h for h in range(len(self.groups)) if self.pusher_of(h) == g]
        return chain + sorted(h for (q, h) in self.links if q == g and h not in chain)

    def map_between(self, pusher: int, pushed: int) -> GroupMap | None:
        """The motion mapping of ``pusher`` pushing ``pushed`` (III.11), or None if not learned."""
        if self.pusher_of(pushed) == pusher:
            return self.maps.get(pushed)
        return self.links.get((pusher, pushed))

    def boundary_between(self, pusher: int, pushed: int) -> Boundary | None:
        return self.boundaries.get((pusher, pushed))

    def chain(self, tip: int) -> list[int]:
        """The discovery's chain from the hand to ``tip`` (paper II)."""
        out = [tip]
        while self.pusher_of(out[-1]) is not None:
            out.append(self.pusher_of(out[-1]))
        return out[::-1]

    def chains(self, tip: int) -> list[list[int]]:
        """Every chain from the hand to ``tip`` through the chain's and the direct links, shortest first."""
        if self.pusher_of(tip) is None:
            return [[tip]]
        out = [c + [tip] for q in self.pushers(tip) for c in self.chains(q) if tip not in c]
        return sorted(out, key=lambda c: (len(c), c != self.chain(tip)))

    def chain_modes(self, chain: list[int]) -> tuple:
        """τ of a chain: the mode of each of its prefixes (None where never seen)."""
        return tuple(self.discovery.mode_of_groups(chain[: k + 1]) for k in range(len(chain)))

    def tip_mode(self, group: int) -> int | None:
        return self.discovery.tip_mode(group)

    def mode_groups(self, mode: int) -> list[int]:
        return self.discovery.mode_groups_of(mode)

    def mode_size(self, mode: int) -> int:
        return len(self.discovery.modes_[mode])

    def tip_of_mode(self, mode: int) -> int:
        gs = self.mode_groups(mode)
        return max(gs, key=lambda g: len(self.chain(g)))

    def chain_of_mode(self, mode: int) -> list[int] | None:
        """The chain whose groups are exactly the mode's (None: the mode contradicts every chain)."""
        gs = set(self.mode_groups(mode))
        for c in self.chains(self.tip_of_mode(mode)):
            if set(c) == gs:
                return c
        return None

    def group_of(self, index: int) -> int | None:
        return self.discovery.group_of(index)

    def classify(self, y_prev: np.ndarray, y: np.ndarray) -> int | None:
        """The mode of one step from its Δy (III.1–III.2), with the learned noise thresholds."""
        moved = np.abs(np.asarray(y) - np.asarray(y_prev)) > self.discovery.thresholds_
        gs = [k for k, idx in enumerate(self.groups) if np.any(moved[idx])]
        if not gs:
            return None
        return self.discovery.mode_of_groups(gs)

    # -- summary ----------------------------------------------------------------------
    def summary(self) -> dict:
        d = self.discovery.summary()
        return {
            "scene": self.scene.name,
            "seed": self.seed,
            "groups": d["groups"],
            "modes": [{**md, "kept": self.chain_of_mode(md["id"]) is not None} for md in d["modes"]],
            "links": [list(k) for k in sorted(self.links)],
            "chain": d["chain"],
            "transitions": [list(t) for t in sorted(self.reach.transitions)],
            "boundaries": [b.stats() for b in self.boundaries.values()],
            "reach": self.reach.sizes(),
            "settings": self.settings.to_tree(),
            **{k: v for k, v in self.stats.items()},
            "timings": self.timings,
        }

    # -- file format ------------------------------------------------------------------
    def to_tree(self) -> dict:
        reach_meta, reach_arrays = self.reach.to_arrays()
        return {
            "scene": self.scene.model_dump(),
            "seed": self.seed,
            "settings": self.settings.to_tree(),
            "discovery": self.discovery.to_arrays(),
            "kin": self.kin.to_arrays(),
            "maps": {str(g): m.to_arrays() for g, m in self.maps.items()},
            "links": {f"{q}-{h}": m.to_arrays() for (q, h), m in self.links.items()},
            "boundaries": {f"{p}-{q}": b.to_tree() for (p, q), b in self.boundaries.items()},
            "reach": {"meta": reach_meta, "arrays": reach_arrays},
            "stats": self.stats,
            "timings": self.timings,
        }

    def to_bytes(self) -> bytes:
        return modelio.dumps(self.to_tree())

    @classmethod
    def from_bytes(cls, data: bytes) -> "Model":
        t = modelio.loads(data)
        try:
            model = cls(
                scene=parse_scene(t["scene"]),
                seed=int(t["seed"]),
                settings=Settings.from_tree(t["settings"]),
                discovery=ModeDiscovery.from_arrays(t["discovery"]),
                kin=Kinematics.from_arrays(t["kin"]),
                maps={int(g): GroupMap.from_arrays(m) for g, m in t["maps"].items()},
                links={tuple(int(x) for x in k.split("-")): GroupMap.from_arrays(m)
                       for k, m in t.get("links", {}).items()},
                boundaries={tuple(int(x) for x in k.split("-")): Boundary.from_tree(b) for k, b in t["boundaries"].items()},
                reach=ReachDatabase.from_arrays(t["reach"]["meta"], t["reach"]["arrays"]),
                stats=dict(t["stats"]),
                timings=dict(t["timings"]),
            )
        except ModelFormatError:
            raise
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise ModelFormatError(f"model file is incomplete or inconsistent: {exc}") from None
        return model.prepare()

    def prepare(self) -> "Model":
        """Build the planner's per-model caches now, so that the first plan costs what a later one does.

        They are the hand's reach (a sample of the observed joint range through the learned
        kinematics and its KD-tree, :func:`planshift.learning.reach_chain.hand_reach`) and, for
        every object the hand pushes, the hand positions seen moving freely beside it
        (:func:`planshift.planning.approach.free_hand_base`) and the object's polygon at q = 0 with
        its sides, which :func:`planshift.planning.approach.object_polygon` and
        :func:`~planshift.planning.approach.object_halfplanes` move to where the object is; and each
        transition sequence's reach cells concatenated (:func:`planshift.planning.planner._concatenated`;
        the hand's cell alone was ~0.13 ms of a loaded model's first hand plan).  :meth:`from_bytes` (and so
        :meth:`load`) calls it; a model straight from ``learn`` builds them on first use.

        Returns
        -------
        self
        """
        from planshift.learning.reach_chain import hand_reach
        from planshift.learning.reach import parse_key
        from planshift.planning.approach import free_hand_base, object_halfplanes, object_polygon
        from planshift.planning.planner import _CELLS_CAT_MAX, _concatenated

        if self.kin is not None and getattr(self.kin, "theta_min_", None) is not None:
            hr = hand_reach(self)
            # one solve: the KD-tree query and the Gauss–Newton path have first-call costs in the
            # process (~10 ms measured on a plan after load), which belong to loading, not planning
            hr.solve_many(hr.points[:1])
        # each transition sequence's reach cells in one array (the planner's nearest-cell distance)
        for tau in sorted({parse_key(k)[0] for k in self.reach.cells})[:_CELLS_CAT_MAX // 2]:
            _concatenated([pts for _, pts in self.reach.cells_of(tau)])
        y = np.zeros(len(self.discovery.noise_)) if getattr(self.discovery, "noise_", None) is not None else None
        for h in self.pushed_by(0):
            b = self.boundary_between(0, h)
            if b is not None and self.map_between(0, h) is not None:
                free_hand_base(self, b)
                if y is not None and b.contact_x is not None and len(b.contact_x):
                    for certain in (False, True):  # the polygons at q = 0 (object_polygon's cache)
                        object_polygon(self, b, y, certain=certain)
                    object_halfplanes(self, b, y, certain=True)  # and the sides inside_object asks for
        return self

    def save(self, path) -> None:
        """Write atomically (temp file, fsync, rename), so a crash never leaves half a model."""
        import os
        import tempfile

        path = Path(path)
        data = self.to_bytes()
        fd, tmp = tempfile.mkstemp(dir=path.parent or ".", prefix=".tmp-", suffix=".npz")
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)

    @classmethod
    def load(cls, path) -> "Model":
        try:
            data = Path(path).read_bytes()
        except OSError as exc:
            raise ModelFormatError(f"cannot read model {path}: {exc.strerror}") from None
        try:
            return cls.from_bytes(data)
        except ModelFormatError as exc:
            raise ModelFormatError(f"{path}: {exc}") from None
