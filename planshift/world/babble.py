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

import json
import zipfile
from dataclasses import dataclass, field

import numpy as np

from planshift.errors import InvalidInputError
from planshift.world.scene import Scene, load_scene
from planshift.world.simulator import World

_MOVE_EPS = 1e-6  # ground-truth "moved": above the simulator's numerical jitter


LOG_VERSION = 2


@dataclass
class Log:
    """A babbling (or exploration) log, and its file format.

    The file (``planshift babble --out log.npz``, read by ``planshift learn --log log.npz``) is a
    NumPy ``.npz`` of plain arrays, loaded with ``allow_pickle=False``:

    ============== ========= ===================================================================
    array          shape     meaning
    ============== ========= ===================================================================
    theta          (N, n)    joint angles at step t [rad]
    y              (N, ℓ)    observation at step t (the scene's order, with its noise)
    u              (N, n)    joint displacement applied after step t (0 on an episode's last step)
    episode        (N,)      integer episode index; a change is a reset, not a motion
    calibration_y  (C, ℓ)    observations while the arm holds still (C ≥ 3): the noise level
    moved          (N, ℓ)    optional, bool: ground truth "truly moved" (simulation only; tests)
    labels         (ℓ,)      optional, str: ground-truth name of each observation index
    scene          (bytes,)  optional, uint8: the scene as UTF-8 JSON (``planshift scene show``)
    format_version ()        2 (1: written before ``scene`` was recorded)
    ============== ========= ===================================================================

    A real robot's log needs only ``theta``, ``y``, ``episode`` and ``calibration_y``; learning
    never reads ``u``, ``moved`` or ``labels``.

    Attributes
    ----------
    theta, y, u, episode, calibration_y, moved, labels : as in the table.
    scene : the scene babbled in, when known (a dict as :func:`planshift.world.scene.parse_scene` takes).
    """

    theta: np.ndarray
    y: np.ndarray
    u: np.ndarray
    episode: np.ndarray
    calibration_y: np.ndarray
    moved: np.ndarray
    labels: list[str] = field(default_factory=list)
    scene: dict | None = None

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
        """Write the npz described in the class docstring (plain arrays, no pickle)."""
        extra = {}
        if self.scene is not None:
            extra["scene"] = np.frombuffer(json.dumps(self.scene).encode(), dtype=np.uint8)
        np.savez_compressed(path, theta=self.theta, y=self.y, u=self.u, episode=self.episode,
                            calibration_y=self.calibration_y, moved=self.moved,
                            labels=np.array(self.labels, dtype="U32"), format_version=np.array(LOG_VERSION),
                            **extra)

    @classmethod
    def load(cls, path) -> "Log":
        """Read a log file, checking every array.

        Raises
        ------
        InvalidInputError : the file cannot be read, is not an npz of a babbling log, or an array is
            missing, of the wrong shape or not finite (one sentence naming the file and the array).
        """
        name = str(path)
        try:
            with open(path, "rb") as f:
                head = f.read(4)
        except OSError as exc:
            raise InvalidInputError(f"cannot read the log {name}: {exc.strerror}") from None
        if head != b"PK\x03\x04":  # an npz is a zip file; anything else is not a log
            raise InvalidInputError(f"{name} is not a planshift babbling log (not an .npz file)")
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile):
            raise InvalidInputError(f"{name} is not a readable babbling log (damaged, or holds object arrays)") from None
        if "__meta__" in arrays:
            raise InvalidInputError(f"{name} is a planshift model, not a babbling log")
        return cls.from_arrays(arrays, name=name)

    @classmethod
    def from_arrays(cls, a: dict, *, name: str = "the log") -> "Log":
        """A log from its arrays (as in the file), validated; see :meth:`load`."""
        for k in ("theta", "y", "episode", "calibration_y"):
            if k not in a:
                raise InvalidInputError(f"{name} is not a babbling log: it has no array {k!r}")

        def floats(k, ndim):
            v = np.asarray(a[k])
            if v.dtype.kind not in "fiu" or v.ndim != ndim:
                raise InvalidInputError(f"{name}: {k} must be a {ndim}-D array of numbers")
            v = v.astype(float)
            if not np.all(np.isfinite(v)):
                raise InvalidInputError(f"{name}: {k} must be finite (no NaN or infinity)")
            return v

        theta, y, cal = floats("theta", 2), floats("y", 2), floats("calibration_y", 2)
        n_steps, ell = y.shape
        episode = np.asarray(a["episode"])
        if episode.dtype.kind not in "iu" or episode.shape != (n_steps,):
            raise InvalidInputError(f"{name}: episode must be {n_steps} integers, one per row of y")
        if len(theta) != n_steps:
            raise InvalidInputError(f"{name}: theta has {len(theta)} rows but y has {n_steps}")
        if cal.shape[1] != ell or len(cal) < 3:
            raise InvalidInputError(f"{name}: calibration_y must have at least 3 rows of {ell} values")
        u = floats("u", 2) if "u" in a else np.zeros_like(theta)
        moved = np.asarray(a["moved"], bool) if "moved" in a else np.zeros((n_steps, ell), bool)
        if u.shape != theta.shape or moved.shape != (n_steps, ell):
            raise InvalidInputError(f"{name}: u must be shaped like theta and moved like y")
        labels = [str(s) for s in a["labels"]] if "labels" in a else []
        scene = None
        if "scene" in a:
            try:
                scene = json.loads(np.asarray(a["scene"], np.uint8).tobytes().decode())
            except (UnicodeDecodeError, json.JSONDecodeError, ValueError):
                raise InvalidInputError(f"{name}: its scene is not valid JSON") from None
        return cls(theta=theta, y=y, u=u, episode=episode.astype(np.int64), calibration_y=cal, moved=moved,
                   labels=labels, scene=scene)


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
    perm, m = _perm(scene), scene.max_joint_step
    innov = np.sqrt(1 - cfg.rho**2) * sigma  # the AR(1) innovation's scale, as before
    for t in range(steps):
        if t % scene.episode_length == 0:
            ep += 1
            p = postures[rng.integers(len(postures))] + rng.normal(0.0, cfg.posture_jitter, n)
            obs = world.reset(options={"posture": np.clip(p, lo, hi), **_object_options(scene, rng)})
            prev_true, du = None, np.zeros(n)
        theta[t], y[t], episode[t] = obs.theta, obs.y, ep
        if prev_true is not None:
            moved[t] = np.abs(obs.y_true - prev_true)[perm] > _MOVE_EPS
        prev_true = obs.y_true
        if (t + 1) % scene.episode_length == 0 or t == steps - 1:
            continue  # the next step is a reset: no action is applied
        du = cfg.rho * du + innov * rng.standard_normal(n)
        du = np.minimum(np.maximum(du, -m), m)  # = np.clip(du, -m, m) on finite values
        u[t] = du
        obs = world.step(du)
    return Log(theta=theta, y=y, u=u, episode=episode, calibration_y=calib, moved=moved,
               labels=scene.observation_labels(), scene=scene.model_dump())


def _object_options(scene: Scene, rng: np.random.Generator) -> dict:
    qs = [o.initial if isinstance(o.initial, float) else float(rng.uniform(*o.initial)) for o in scene.objects]
    return {"objects": qs}


def _perm(scene: Scene) -> np.ndarray:
    return np.array(scene.observation.permutation or list(range(scene.n_observations)))
