"""Motor babbling: random exploratory motion that logs (θ, u, y) (paper III-A, IV step 1).

Strategy (DESIGN point 2).  Uniform i.i.d. joint noise from one posture
barely touches the objects: its random walk stays near where it started.  We
instead

* start every episode from one of the scene's initial postures (chosen near
  the objects) perturbed by N(0, ``posture_jitter``) per joint, and
* drive the joints with temporally correlated noise
  Δθ_t = ρ Δθ_{t−1} + √(1−ρ²) σ ξ_t,  ξ_t ~ N(0, I),
  so that the hand sweeps distances of the order of the objects' size within
  an episode instead of dithering in place.

σ is a fraction of the scene's largest joint step; every step is clipped to
it.  Episodes last the scene's ``episode_length``.  A still period at the
start (the arm holds still, u = 0) gives the observation-noise calibration
the mode detector needs (DESIGN point 3).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from planshift.errors import InvalidInputError
from planshift.world.scene import Scene, load_scene
from planshift.world.simulator import World

_MOVE_EPS = 1e-6  # ground-truth "moved": above the simulator's numerical jitter


@dataclass
class Log:
    """A babbling (or exploration) log.

    Attributes
    ----------
    theta : (N, n) joint angles at step t.
    y : (N, ℓ) observation at step t (scene order, with noise).
    u : (N, n) action applied after observing step t (zeros on the last step of an episode).
    episode : (N,) episode index; Δy across a change is a reset, not a motion.
    calibration_y : (C, ℓ) observations while the arm holds still.
    moved : (N, ℓ) ground truth: variable truly moved between t−1 and t (tests only).
    labels : ground-truth label of each observation index (never given to the learner).
    """

    theta: np.ndarray
    y: np.ndarray
    u: np.ndarray
    episode: np.ndarray
    calibration_y: np.ndarray
    moved: np.ndarray
    labels: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.y)

    def summary(self) -> dict:
        """The JSON summary ``planshift babble`` prints."""
        return {
            "steps": int(len(self)),
            "episodes": int(len(np.unique(self.episode))),
            "moved": [int(c) for c in self.moved.sum(axis=0)],
            "observation_labels": list(self.labels),
        }

    def save(self, path) -> None:
        """Write an npz (plain arrays, no pickle)."""
        np.savez_compressed(path, theta=self.theta, y=self.y, u=self.u, episode=self.episode,
                            calibration_y=self.calibration_y, moved=self.moved,
                            labels=np.array(self.labels, dtype="U32"), format_version=np.array(1))

    @classmethod
    def load(cls, path) -> "Log":
        with np.load(path, allow_pickle=False) as z:
            return cls(theta=z["theta"], y=z["y"], u=z["u"], episode=z["episode"],
                       calibration_y=z["calibration_y"], moved=z["moved"], labels=[str(s) for s in z["labels"]])


@dataclass(frozen=True)
class BabbleConfig:
    """Parameters of the babbling strategy (see the module docstring)."""

    rho: float = 0.9
    sigma_fraction: float = 0.6
    posture_jitter: float = 0.1
    calibration_steps: int = 30


def babble(scene: "Scene | dict | str", steps: int = 3000, seed: int = 0, *,
           config: BabbleConfig | None = None, world: World | None = None) -> Log:
    """Babble for ``steps`` control steps and return the log.

    Parameters
    ----------
    scene : the scene (or preset name).
    steps : number of logged control steps (the paper uses 3000).
    seed : seeds every random choice (world resets, noise, actions).

    Raises
    ------
    InvalidInputError : a non-positive step count.

    Examples
    --------
    >>> log = babble("paper", steps=200, seed=0)
    >>> log.y.shape
    (200, 4)
    """
    if not isinstance(steps, int) or steps < 1:
        raise InvalidInputError("steps must be a positive integer")
    cfg = config or BabbleConfig()
    scene = load_scene(scene)
    world = world or World(scene)
    rng = np.random.default_rng(seed)
    n, ell = scene.arm.n_joints, scene.n_observations
    lo = np.array([lim[0] for lim in scene.arm.joint_limits])
    hi = np.array([lim[1] for lim in scene.arm.joint_limits])
    sigma = cfg.sigma_fraction * scene.max_joint_step

    obs = world.reset(seed=int(rng.integers(2**31)))
    calib = np.array([world.step(np.zeros(n)).y for _ in range(cfg.calibration_steps)])

    theta = np.empty((steps, n)); y = np.empty((steps, ell)); u = np.zeros((steps, n))
    episode = np.empty(steps, dtype=np.int64); moved = np.zeros((steps, ell), dtype=bool)
    postures = np.array(scene.arm.initial_postures, float)
    ep, prev_true, du = -1, None, np.zeros(n)
    for t in range(steps):
        if t % scene.episode_length == 0:
            ep += 1
            p = postures[rng.integers(len(postures))] + rng.normal(0.0, cfg.posture_jitter, n)
            obs = world.reset(options={"posture": np.clip(p, lo, hi), **_object_options(scene, rng)})
            prev_true, du = None, np.zeros(n)
        theta[t], y[t], episode[t] = obs.theta, obs.y, ep
        if prev_true is not None:
            moved[t] = np.abs(obs.y_true - prev_true)[_perm(scene)] > _MOVE_EPS
        prev_true = obs.y_true
        if (t + 1) % scene.episode_length == 0 or t == steps - 1:
            continue  # the next step is a reset: no action is applied
        du = cfg.rho * du + np.sqrt(1 - cfg.rho**2) * sigma * rng.standard_normal(n)
        du = np.clip(du, -scene.max_joint_step, scene.max_joint_step)
        u[t] = du
        obs = world.step(du)
    return Log(theta=theta, y=y, u=u, episode=episode, calibration_y=calib, moved=moved,
               labels=scene.observation_labels())


def _object_options(scene: Scene, rng: np.random.Generator) -> dict:
    qs = [o.initial if isinstance(o.initial, float) else float(rng.uniform(*o.initial)) for o in scene.objects]
    return {"objects": qs}


def _perm(scene: Scene) -> np.ndarray:
    return np.array(scene.observation.permutation or list(range(scene.n_observations)))
