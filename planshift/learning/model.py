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

    # -- structure (what the planner and ChainMotion ask) ------------------------------------
    @property
    def groups(self) -> list[list[int]]:
        return self.discovery.groups_

    def pusher_of(self, g: int) -> int | None:
        p = self.discovery.pushers_[g]
        return None if p is None or p < 0 else int(p)

    def pushed_by(self, g: int) -> list[int]:
        return [h for h in range(len(self.groups)) if self.pusher_of(h) == g]

    def boundary_between(self, pusher: int, pushed: int) -> Boundary | None:
        return self.boundaries.get((pusher, pushed))

    def chain(self, tip: int) -> list[int]:
        out = [tip]
        while self.pusher_of(out[-1]) is not None:
            out.append(self.pusher_of(out[-1]))
        return out[::-1]

    def tip_mode(self, group: int) -> int | None:
        return self.discovery.tip_mode(group)

    def mode_groups(self, mode: int) -> list[int]:
        return list(self.discovery.mode_groups_[mode])

    def mode_size(self, mode: int) -> int:
        return len(self.discovery.modes_[mode])

    def tip_of_mode(self, mode: int) -> int:
        gs = self.mode_groups(mode)
        return max(gs, key=lambda g: len(self.chain(g)))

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
            "modes": d["modes"],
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
            return cls(
                scene=parse_scene(t["scene"]),
                seed=int(t["seed"]),
                settings=Settings.from_tree(t["settings"]),
                discovery=ModeDiscovery.from_arrays(t["discovery"]),
                kin=Kinematics.from_arrays(t["kin"]),
                maps={int(g): GroupMap.from_arrays(m) for g, m in t["maps"].items()},
                boundaries={tuple(int(x) for x in k.split("-")): Boundary.from_tree(b) for k, b in t["boundaries"].items()},
                reach=ReachDatabase.from_arrays(t["reach"]["meta"], t["reach"]["arrays"]),
                stats=dict(t["stats"]),
                timings=dict(t["timings"]),
            )
        except ModelFormatError:
            raise
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise ModelFormatError(f"model file is incomplete or inconsistent: {exc}") from None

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
