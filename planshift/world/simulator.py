"""The DART world built from a scene, stepped quasi-statically (paper II, DESIGN 1).

The arm is a DART skeleton of revolute joints driven by velocity actuators;
its links carry no collision shape (they pass over the objects) and its last
link carries the hand disc.  Each object is its own skeleton on a prismatic
joint (its rail) with the rail limits enforced.  Gravity is off: the table is
seen from above.  Only the hand and the objects have collision shapes, so the
only colliding pairs are hand–object and object–object (paper II, footnote 2).
Contacts are frictionless, so an object moves only through the rail
component of the push.

Quasi-static stepping: velocities are not state (paper II, footnote 1).  A
control step clips Δθ to the largest step and the joint limits, commands the
joint velocities Δθ / (substeps·dt) for ``substeps`` physics steps, then zeroes
every velocity, so an object that is not being pushed stops dead.

The API follows Gymnasium: ``reset(*, seed=None, options=None)`` and
``step(dtheta)``, every random choice through the world's own generator.
"""
from __future__ import annotations

from dataclasses import dataclass

import dartpy as dart
import numpy as np

from planshift.validation import finite_vector
from planshift.world.scene import Box, Scene, load_scene

# A force-limited velocity servo (DART's SERVO actuator): the VELOCITY actuator is
# kinematic — infinite force — and drives the hand through a box held at its
# rail limit; with a bounded servo the contact wins.  The bound is well above
# what free motion needs (unit link masses), so commanded steps are tracked.
_SERVO_FORCE = 5000.0


@dataclass(frozen=True)
class Observation:
    """What one step yields.

    Attributes
    ----------
    theta : (n,) joint angles (the agent's own proprioception).
    y : (ℓ,) observation vector, in the scene's observation order, with its noise.
    y_true : (ℓ,) noise-free, unpermuted [hand x, hand y, q_1..q_m] — ground truth only.
    step : control steps since the last reset.
    """

    theta: np.ndarray
    y: np.ndarray
    y_true: np.ndarray
    step: int


def _iso(translation) -> "dart.math.Isometry3":
    t = dart.math.Isometry3()
    t.set_translation(list(translation))
    return t


class World:
    """A scene simulated in DART.

    Parameters
    ----------
    scene : Scene, dict or preset name.

    Examples
    --------
    >>> w = World("paper")
    >>> obs = w.reset(seed=0)
    >>> obs = w.step(np.array([0.01, -0.01]))
    >>> obs.y.shape
    (4,)
    """

    def __init__(self, scene: "Scene | dict | str" = "paper") -> None:
        self.scene = load_scene(scene)
        self._rng = np.random.default_rng()
        self._build()
        self._t = 0

    # -- construction -------------------------------------------------------------
    def _build(self) -> None:
        s = self.scene
        w = dart.simulation.World()
        w.setGravity([0.0, 0.0, 0.0])
        w.setTimeStep(s.physics.dt)
        # DART's own detector handles sphere-sphere and sphere-box exactly and is the
        # fastest of those dartpy ships; hand and discs are spheres in the plane z = 0.
        w.getConstraintSolver().setCollisionDetector(dart.collision.DARTCollisionDetector())
        arm = dart.dynamics.Skeleton("arm")
        parent = None
        offsets = [list(s.arm.base) + [0.0]] + [[length, 0.0, 0.0] for length in s.arm.links[:-1]]
        for i, (off, (lo, hi)) in enumerate(zip(offsets, s.arm.joint_limits)):
            jp = dart.dynamics.RevoluteJointProperties()
            jp.mName = f"joint{i}"
            jp.mAxis = [0.0, 0.0, 1.0]
            jp.mT_ParentBodyToJoint = _iso(off)
            bp = dart.dynamics.BodyNodeProperties(dart.dynamics.BodyNodeAspectProperties(f"link{i}"))
            joint, body = arm.createRevoluteJointAndBodyNodePair(parent, jp, bp)
            body.setMass(1.0)
            joint.setActuatorType(dart.dynamics.ActuatorType.SERVO)
            joint.setPositionLowerLimit(0, lo)
            joint.setPositionUpperLimit(0, hi)
            joint.setLimitEnforcement(True)
            joint.setForceLowerLimit(0, -_SERVO_FORCE)
            joint.setForceUpperLimit(0, _SERVO_FORCE)
            parent = body
        hand = parent.createShapeNode(dart.dynamics.SphereShape(s.arm.hand_radius))
        hand.setRelativeTranslation([s.arm.links[-1], 0.0, 0.0])
        hand.createCollisionAspect()
        hand.createDynamicsAspect().setFrictionCoeff(0.0)
        arm.disableSelfCollisionCheck()
        w.addSkeleton(arm)
        self._arm, self._hand = arm, hand
        self._objects = []
        for obj in s.objects:
            sk = dart.dynamics.Skeleton(obj.name)
            pp = dart.dynamics.PrismaticJointProperties()
            pp.mName = f"{obj.name}_rail"
            d = obj.rail.direction
            pp.mAxis = [d[0], d[1], 0.0]
            pp.mT_ParentBodyToJoint = _iso(list(obj.rail.origin) + [0.0])
            bp = dart.dynamics.BodyNodeProperties(dart.dynamics.BodyNodeAspectProperties(obj.name))
            joint, body = sk.createPrismaticJointAndBodyNodePair(None, pp, bp)
            body.setMass(1.0)
            joint.setPositionLowerLimit(0, obj.rail.limits[0])
            joint.setPositionUpperLimit(0, obj.rail.limits[1])
            joint.setLimitEnforcement(True)
            if isinstance(obj.shape, Box):
                # The box is aligned with its rail: rotate the shape so width lies along it.
                shape = dart.dynamics.BoxShape([obj.shape.width, obj.shape.height, 2 * obj.shape.height])
                node = body.createShapeNode(shape)
                ang = np.arctan2(d[1], d[0])
                c, sn = np.cos(ang), np.sin(ang)
                node.setRelativeRotation(np.array([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]]))
            else:
                node = body.createShapeNode(dart.dynamics.SphereShape(obj.shape.radius))
            node.createCollisionAspect()
            node.createDynamicsAspect().setFrictionCoeff(0.0)
            w.addSkeleton(sk)
            self._objects.append(sk)
        self._world = w
        self._lo = np.array([lim[0] for lim in s.arm.joint_limits])
        self._hi = np.array([lim[1] for lim in s.arm.joint_limits])
        self._perm = np.array(s.observation.permutation or list(range(s.n_observations)))

    # -- Gymnasium-style API -------------------------------------------------------------
    @property
    def n_joints(self) -> int:
        return self.scene.arm.n_joints

    @property
    def observation_labels(self) -> list[str]:
        return self.scene.observation_labels()

    @property
    def np_random(self) -> np.random.Generator:
        return self._rng

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> Observation:
        """Reset arm and objects; returns the first observation.

        Parameters
        ----------
        seed : reseeds the world's generator (posture choice, object ranges, noise).
        options : optional ``{"posture": [...], "objects": [q_1, ...]}`` to set the state exactly.

        Raises
        ------
        InvalidInputError : an option of the wrong length or not finite.
        """
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        options = dict(options or {})
        s = self.scene
        if "posture" in options:
            theta = finite_vector(options["posture"], self.n_joints, "posture")
        else:
            theta = np.array(s.arm.initial_postures[self._rng.integers(len(s.arm.initial_postures))], float)
        theta = np.clip(theta, self._lo, self._hi)
        if "objects" in options:
            qs = finite_vector(options["objects"], len(s.objects), "objects")
        else:
            qs = np.array([o.initial if isinstance(o.initial, float) else self._rng.uniform(*o.initial)
                           for o in s.objects], float)
        for sk in [self._arm, *self._objects]:
            sk.resetVelocities()
        self._arm.setPositions(theta)
        for sk, q, o in zip(self._objects, qs, s.objects):
            sk.setPositions([float(np.clip(q, *o.rail.limits))])
        self._world.getConstraintSolver().clearLastCollisionResult()
        self._t = 0
        return self._observe()

    def step(self, dtheta) -> Observation:
        """Apply Δθ quasi-statically (clipped to the largest step and the joint limits).

        Raises
        ------
        InvalidInputError : Δθ of the wrong length or not finite.
        """
        dtheta = finite_vector(dtheta, self.n_joints, "dtheta")
        m = self.scene.max_joint_step
        theta = self._arm.getPositions()
        # np.clip's values by its two ufuncs (finite inputs), without its per-call wrapper
        target = np.minimum(np.maximum(theta + np.minimum(np.maximum(dtheta, -m), m), self._lo), self._hi)
        ph = self.scene.physics
        vel = (target - theta) / (ph.substeps * ph.dt)
        arm, world = self._arm, self._world
        for _ in range(ph.substeps):
            arm.setCommands(vel)
            world.step()
        arm.resetVelocities()
        for sk in self._objects:
            sk.resetVelocities()
        self._t += 1
        return self._observe()

    # -- state ------------------------------------------------------------------------
    def hand_position(self) -> np.ndarray:
        return np.asarray(self._hand.getWorldTransform().translation()[:2], float)

    def object_positions(self) -> np.ndarray:
        return np.array([sk.getPositions()[0] for sk in self._objects], float)

    def joint_angles(self) -> np.ndarray:
        return np.asarray(self._arm.getPositions(), float)

    def _observe(self) -> Observation:
        y_true = np.array([*self._hand.getWorldTransform().translation()[:2],
                           *(sk.getPositions()[0] for sk in self._objects)], float)
        y = y_true[self._perm]
        sigma = self.scene.observation.noise_sigma
        if sigma > 0:
            y = y + self._rng.normal(0.0, sigma, size=y.shape)
        return Observation(theta=self.joint_angles(), y=y, y_true=y_true, step=self._t)
