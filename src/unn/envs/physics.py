"""Many independent copies of a scene (arms plus free objects) simulated in one pymunk space.

The worlds sit far apart on the x axis, so the broadphase never pairs shapes of different
worlds, and one ``space.step`` advances all of them. Their state is read in one call with
``pymunk.batch``; the only per-world Python work in a step is writing motor rates.

Chipmunk's solver visits constraints in the order they were added, and removing one reorders
the others; so bodies and constraints are never removed. A scene whose bodies can touch several
others at once uses one space per world instead (see `BatchedWorlds`). A full reset builds a new space (every
world starts from a clean solver cache); resetting some worlds only writes their bodies' states,
which leaves the solver's warm-starting impulses of the previous episode in place for the first
substep (a perturbation of order 1e-6 m, documented in the envs).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import pymunk
import pymunk.batch
from pymunk._chipmunk import lib as _chipmunk_lib

from unn.robots.changes import RobotChange
from unn.robots.kinematics import joint_positions
from unn.robots.spec import ArmSpec

WORLD_SPACING = 100.0
"""Distance between neighbouring worlds (m): far beyond anything that moves in an episode."""
_ORIGIN = 8192.0 + WORLD_SPACING
_PER_ROW = 80
MAX_WORLDS = _PER_ROW * _PER_ROW
"""Worlds sit on a grid whose coordinates all lie in [8192, 16384): one binary exponent, so
floats have the same spacing (1.8e-12 m) in every world and world w computes exactly what a
lone world computes (a world at x = 0 would round differently from one at x = 100)."""

LINK_RADIUS = 0.03
BAR_LENGTH = 0.3
BAR_RADIUS = 0.015
BAR_MASS = 0.1

LINK_CATEGORY, BAR_CATEGORY, OBJECT_CATEGORY = 0b001, 0b010, 0b100
LINK_MASK, BAR_MASK = 0, OBJECT_CATEGORY
OBJECT_FILTER = pymunk.ShapeFilter(categories=OBJECT_CATEGORY, mask=BAR_CATEGORY | OBJECT_CATEGORY)
"""What collides: free objects (ball, beam) touch the arms' bars, and nothing touches the links.
The links sit behind the bars' plane, like an arm holding a paddle in front of it, so arms pass
through each other and through the objects. This also keeps a ball to one contact pair, which is
what makes a world sharing a space compute exactly what a lone world computes: Chipmunk solves
the contacts of a body in an order that depends on the whole space."""

_FIELDS = (
    pymunk.batch.BodyFields.ANGLE
    | pymunk.batch.BodyFields.POSITION
    | pymunk.batch.BodyFields.VELOCITY
    | pymunk.batch.BodyFields.ANGULAR_VELOCITY
)
# Columns of a body state row, in pymunk.batch's packing order.
ANGLE, X, Y, VX, VY, OMEGA = range(6)


@dataclass(frozen=True)
class PhysicsConfig:
    """Time stepping and solver settings shared by the tasks."""

    dt: float = 0.02
    """Control period (s): one env step. 500 steps are 10 s."""
    substeps: int | None = None
    """Physics steps per env step; None: `chain_scaled(4, n)` for the space's longest arm of n
    joints (4 for arm3, 8 for arm6). pymunk has no continuous collision detection: per physics
    step the fastest ball may move only about ball radius + bar radius relative to a bar at full
    speed, or it tunnels (tests/test_catcher.py; README, Measurement notes)."""
    iterations: int | None = None
    """Chipmunk solver iterations per physics step; None: `chain_scaled(10, n)` (10 for arm3,
    20 for arm6). A chain of n velocity motors needs about n^2 solver iterations per env step to
    follow its commands (tests/test_catcher.py checks the tracking; README, Measurement notes)."""
    collision_slop: float = 0.002
    """Allowed penetration (m); pymunk's default 0.1 is meant for pixels."""
    gravity: float = 9.81

    def for_arms(self, arms: Sequence[ArmSpec]) -> PhysicsConfig:
        """This config with the defaults (None) of substeps and iterations resolved for ``arms``."""
        n = max(arm.n_joints for arm in arms)
        substeps = self.substeps if self.substeps is not None else chain_scaled(4, n)
        iterations = self.iterations if self.iterations is not None else chain_scaled(10, n)
        return dataclasses.replace(self, substeps=substeps, iterations=iterations)

    @property
    def solver_steps(self) -> tuple[int, int]:
        """``(substeps, iterations)``, once `for_arms` has resolved them."""
        if self.substeps is None or self.iterations is None:
            raise ValueError("substeps and iterations are not resolved yet: use PhysicsConfig.for_arms(arms)")
        return self.substeps, self.iterations

    @property
    def physics_dt(self) -> float:
        if self.substeps is None:
            raise ValueError("substeps is not resolved yet: use PhysicsConfig.for_arms(arms)")
        return self.dt / self.substeps


def chain_scaled(value_for_arm3: int, n_joints: int) -> int:
    """``value_for_arm3`` scaled in proportion to the number of joints (rounded up), never below it."""
    return max(value_for_arm3, math.ceil(value_for_arm3 * n_joints / 3))


AddObjects = Callable[[pymunk.Space, tuple[float, float]], list[pymunk.Body]]
"""Adds a world's free objects (ball, beam) at a world offset and returns their bodies."""


def add_object(
    space: pymunk.Space,
    offset: tuple[float, float],
    make_shape: Callable[[pymunk.Body], pymunk.Shape],
    mass: float,
    elasticity: float,
    friction: float,
) -> list[pymunk.Body]:
    """A free body of one shape, 2 m above the world's origin (a reset moves it), touching only bars."""
    body = pymunk.Body()
    shape = make_shape(body)
    shape.mass = mass
    shape.elasticity = elasticity
    shape.friction = friction
    shape.filter = OBJECT_FILTER
    body.position = (offset[0], offset[1] + 2.0)
    space.add(body, shape)
    return [body]


class BatchedWorlds:
    """``n_worlds`` copies of a scene: the given arms, then the objects that ``add_objects`` makes.

    Bodies of world ``w`` are, in order: every link of arm 0, every link of arm 1, ..., then the
    objects. `read` returns their states in each world's own frame, shape
    ``(n_worlds, bodies_per_world, 6)`` with columns `ANGLE, X, Y, VX, VY, OMEGA`.

    All worlds share one space (fastest) unless ``space_per_world``: a scene where one body
    touches several others at once (the double-catcher's beam on two bars) needs its own space
    to compute exactly what a lone world computes, since Chipmunk solves a body's contacts in
    an order that depends on the whole space.

    ``changes`` (one `RobotChange` or None per arm) are the physical parts of a changed robot:
    weaker motors, joint friction, a payload and locked joints (see `_apply_change`). The arms
    given are the ones simulated, so link drift is already in them.
    """

    def __init__(
        self,
        arms: Sequence[ArmSpec],
        n_worlds: int,
        add_objects: AddObjects,
        config: PhysicsConfig,
        arm_elasticity: float = 0.2,
        arm_friction: float = 0.9,
        space_per_world: bool = False,
        changes: Sequence[RobotChange | None] | None = None,
    ) -> None:
        if n_worlds < 1:
            raise ValueError(f"n_worlds must be at least 1, got {n_worlds}")
        self.arms = tuple(arms)
        self.n_worlds = n_worlds
        self.add_objects = add_objects
        self.config = config.for_arms(self.arms)
        self.arm_elasticity = arm_elasticity
        self.arm_friction = arm_friction
        self.space_per_world = space_per_world
        if n_worlds > MAX_WORLDS and not space_per_world:
            raise ValueError(f"n_worlds must be at most {MAX_WORLDS} per space, got {n_worlds}")
        index = np.arange(n_worlds) * (not space_per_world)
        self.offsets = _ORIGIN + WORLD_SPACING * np.stack([index % _PER_ROW, index // _PER_ROW], axis=-1)
        # The same, as a (W, 1, 6) row of body states, so that `read` shifts every body in one subtraction.
        self._state_offsets = np.zeros((n_worlds, 1, 6))
        self._state_offsets[:, 0, X], self._state_offsets[:, 0, Y] = self.offsets[:, 0], self.offsets[:, 1]
        self.link_slices = []
        start = 0
        for arm in self.arms:
            self.link_slices.append(slice(start, start + arm.n_joints))
            start += arm.n_joints
        self.n_links = start
        self._lower = np.concatenate([arm.joint_lower for arm in self.arms])
        self._upper = np.concatenate([arm.joint_upper for arm in self.arms])
        self.set_changes(changes)
        self._buffer = pymunk.batch.Buffer()
        self.build()

    def set_changes(self, changes: Sequence[RobotChange | None] | None) -> None:
        """The arms' physical changes (one `RobotChange` or None each), used from the next `build` on
        (`restore` builds: a robot that changes mid-episode, `unn.envs.base.BatchedTask.change_robots`)."""
        changes = tuple(changes) if changes is not None else (None,) * len(self.arms)
        if len(changes) != len(self.arms):
            raise ValueError(f"give one change (or None) per arm: {len(self.arms)} arms, {len(changes)} changes")
        self.changes = changes
        self._locked = np.concatenate(
            [
                np.zeros(a.n_joints, bool) if c is None else c.locked_mask(a)
                for a, c in zip(self.arms, changes, strict=True)
            ]
        )

    # ------------------------------------------------------------------ building
    def build(self) -> None:
        """Make new space(s) holding every world, arms at rest in their zero configuration."""
        self.spaces: list[pymunk.Space] = []
        self.bodies: list[list[pymunk.Body]] = []
        self.motors: list[pymunk.SimpleMotor] = []
        self.limits: list[pymunk.RotaryLimitJoint] = []
        for w in range(self.n_worlds):
            if w == 0 or self.space_per_world:
                self.spaces.append(self._new_space())
            space = self.spaces[-1]
            offset = (float(self.offsets[w, 0]), float(self.offsets[w, 1]))
            world_bodies = []
            for a, arm in enumerate(self.arms):
                links, motors, limits = self._add_arm(space, arm, offset, group=1 + w * len(self.arms) + a)
                change = self.changes[a]
                if change is not None:
                    _apply_change(space, arm, change, links, motors)
                world_bodies += links
                self.motors += motors
                self.limits += limits
            world_bodies += self.add_objects(space, offset)
            self.bodies.append(world_bodies)
        self.space = self.spaces[0]
        self.bodies_per_world = len(self.bodies[0])
        self._chipmunk = ChipmunkSetters(self.motors, self.bodies)
        # pymunk.batch also lists a space's static body once a joint holds on to it; find where
        # our bodies sit in its output once, so that `read` is a slice (or one gather).
        self._buffer.clear()
        for space in self.spaces:
            pymunk.batch.get_space_bodies(space, pymunk.batch.BodyFields.BODY_ID, self._buffer)
        row_of = {int(i): r for r, i in enumerate(np.frombuffer(self._buffer.int_buf(), dtype=np.uintp))}
        rows = np.array([row_of[b.id] for world in self.bodies for b in world])
        contiguous = np.array_equal(rows, np.arange(rows[0], rows[0] + rows.size))
        self._rows = slice(int(rows[0]), int(rows[0]) + rows.size) if contiguous else rows

    def _new_space(self) -> pymunk.Space:
        space = pymunk.Space()
        space.gravity = (0.0, -self.config.gravity)
        space.iterations = self.config.solver_steps[1]
        space.collision_slop = self.config.collision_slop
        return space

    def _add_arm(
        self, space: pymunk.Space, arm: ArmSpec, offset: tuple[float, float], group: int
    ) -> tuple[list[pymunk.Body], list[pymunk.SimpleMotor], list[pymunk.RotaryLimitJoint]]:
        q = np.clip(np.zeros(arm.n_joints), arm.joint_lower, arm.joint_upper)
        points = joint_positions(arm, q) + offset
        phi = np.cumsum(q)
        previous = space.static_body
        links, motors, limits = [], [], []
        for i, (length, mass) in enumerate(zip(arm.link_lengths, arm.link_masses, strict=True)):
            body = pymunk.Body()
            body.angle = float(phi[i])
            body.position = (float(points[i, 0]), float(points[i, 1]))
            link = pymunk.Segment(body, (0.0, 0.0), (length, 0.0), LINK_RADIUS)
            link.mass = mass
            link.filter = pymunk.ShapeFilter(group=group, categories=LINK_CATEGORY, mask=LINK_MASK)
            shapes = [link]
            if i == arm.n_joints - 1:
                bar = pymunk.Segment(body, (length, -BAR_LENGTH / 2), (length, BAR_LENGTH / 2), BAR_RADIUS)
                bar.mass = BAR_MASS
                bar.filter = pymunk.ShapeFilter(group=group, categories=BAR_CATEGORY, mask=BAR_MASK)
                shapes.append(bar)
            for shape in shapes:
                shape.elasticity = self.arm_elasticity
                shape.friction = self.arm_friction
            pivot = pymunk.PivotJoint(previous, body, (float(points[i, 0]), float(points[i, 1])))
            limit = pymunk.RotaryLimitJoint(previous, body, arm.joint_lower[i], arm.joint_upper[i])
            motor = pymunk.SimpleMotor(previous, body, 0.0)
            motor.max_force = arm.max_torque
            space.add(body, *shapes, pivot, limit, motor)
            links.append(body)
            motors.append(motor)
            limits.append(limit)
            previous = body
        return links, motors, limits

    # ------------------------------------------------------------------ state
    def read(self) -> np.ndarray:
        """Every body's (angle, x, y, vx, vy, omega) in its world's frame: ``(W, B, 6)``."""
        self._buffer.clear()
        for space in self.spaces:
            pymunk.batch.get_space_bodies(space, _FIELDS, self._buffer)
        rows = np.frombuffer(self._buffer.float_buf(), dtype=np.float64).reshape(-1, 6)[self._rows]
        # A new array (the buffer is reused); x - 0.0 == x exactly, so the other columns are untouched.
        return rows.reshape(self.n_worlds, self.bodies_per_world, 6) - self._state_offsets

    def set_arms(self, worlds: np.ndarray, arm_index: int, q: np.ndarray) -> None:
        """Put arm ``arm_index`` of each of ``worlds`` at rest in configuration ``q[k]``: ``(k, n)``."""
        arm = self.arms[arm_index]
        points = (joint_positions(arm, q)[:, :-1] + self.offsets[worlds, None]).tolist()
        phi = np.cumsum(q, axis=-1).tolist()
        # Chipmunk clears forces after every step, so positions and velocities are the whole state.
        first = self.link_slices[arm_index].start
        for k, w in enumerate(worlds.tolist()):
            for i, (angle, point) in enumerate(zip(phi[k], points[k], strict=True)):
                self._chipmunk.place(w, first + i, point, (0.0, 0.0), angle, 0.0)
        self._close_locked(worlds, arm_index, q)

    def _close_locked(self, worlds: np.ndarray, arm_index: int, q: np.ndarray) -> None:
        """A seized joint holds the angle it starts at: its limit closes on that angle, ``q[k]``."""
        change = self.changes[arm_index]
        if change is None or not change.locked_joints:
            return
        start = self.link_slices[arm_index].start
        for k, w in enumerate(np.asarray(worlds).tolist()):
            for j in change.locked_joints:
                limit = self.limits[w * self.n_links + start + j]
                limit.min = limit.max = float(q[k, j])

    def set_bodies(
        self,
        worlds: np.ndarray,
        index: int,
        position: np.ndarray,
        velocity: np.ndarray,
        angle: np.ndarray | None = None,
        angular_velocity: np.ndarray | None = None,
    ) -> None:
        """Place body ``index`` (counted among a world's bodies) of each of ``worlds``, world frame."""
        k = len(worlds)
        angle = np.zeros(k) if angle is None else angle
        angular_velocity = np.zeros(k) if angular_velocity is None else angular_velocity
        position = (position + self.offsets[worlds]).tolist()
        rows = zip(
            worlds.tolist(),
            position,
            velocity.tolist(),
            angle.tolist(),
            angular_velocity.tolist(),
            strict=True,
        )
        for w, p, v, a, omega in rows:
            self._chipmunk.place(w, index, p, v, a, omega)

    def restore(self, bodies: np.ndarray) -> None:
        """Build new space(s) and put every body in the state ``bodies`` (``(W, B, 6)``, as `read` gives)."""
        self.build()
        worlds = np.arange(self.n_worlds)
        for b in range(self.bodies_per_world):
            row = bodies[:, b]
            self.set_bodies(worlds, b, row[:, [X, Y]], row[:, [VX, VY]], row[:, ANGLE], row[:, OMEGA])
        for a, link_slice in enumerate(self.link_slices):
            self._close_locked(worlds, a, arm_joint_state(bodies, link_slice)[0])

    def step(self, joint_speeds: np.ndarray, q: np.ndarray | None = None) -> None:
        """Drive every joint motor at ``joint_speeds`` (rad/s, ``(W, n_links)``) for one env step.

        Given the current joint angles ``q``, a joint is not asked to cover more than half its
        remaining distance to a limit within the step: a soft stop in front of the hard one
        (pymunk's limit joints alone let a joint at full speed overshoot by up to 0.16 rad).
        """
        if q is not None:
            joint_speeds = soft_stop(joint_speeds, q, self._lower, self._upper, self.config.dt)
        if self._locked.any():
            joint_speeds = np.where(self._locked, 0.0, joint_speeds)  # a seized joint ignores its commands
        # SimpleMotor holds b.angular_velocity - a.angular_velocity at -rate, hence the sign.
        self._chipmunk.set_motor_rates((-joint_speeds).ravel().tolist())
        h = self.config.physics_dt
        for _ in range(self.config.solver_steps[0]):
            for space in self.spaces:
                space.step(h)


def soft_stop(joint_speeds: np.ndarray, q: np.ndarray, lower: np.ndarray, upper: np.ndarray, dt: float) -> np.ndarray:
    """The joint speeds (rad/s) `BatchedWorlds.step` lets through at angles ``q``: none covers more
    than half its remaining distance to a limit (``lower``, ``upper``) within a control step ``dt``."""
    horizon = 2.0 * dt
    return np.clip(joint_speeds, (lower - q) / horizon, (upper - q) / horizon)


# ---------------------------------------------------------------------- robot changes
def _apply_change(
    space: pymunk.Space, arm: ArmSpec, change: RobotChange, links: list[pymunk.Body], motors: list[pymunk.SimpleMotor]
) -> None:
    """The physical parts of a `RobotChange` on one arm just built (`BatchedWorlds._add_arm`).

    A weaker motor gets a lower torque limit. Dry friction is a second motor held at zero relative
    speed whose torque limit is the friction torque (Chipmunk's own idiom for joint friction): it
    resists any motion with up to that torque and stops the joint when less drives it. The payload
    is added to the bar's mass (centred on the bar). Locked joints are closed in `set_arms`.
    """
    for motor, torque in zip(motors, change.torque_limits(arm), strict=True):
        motor.max_force = float(torque)
    previous = space.static_body
    for body, torque in zip(links, change.friction_torques(arm), strict=True):
        if torque > 0.0:
            friction = pymunk.SimpleMotor(previous, body, 0.0)
            friction.max_force = float(torque)
            space.add(friction)
        previous = body
    if change.payload > 0.0:
        bar = next(shape for shape in links[-1].shapes if shape.filter.categories == BAR_CATEGORY)
        bar.mass = BAR_MASS + change.payload


class ChipmunkSetters:
    """The only code that reaches past pymunk's public API: Chipmunk's own setters on pymunk's
    handles, the calls pymunk's ``SimpleMotor.rate`` and ``Body`` setters make, without their
    Python layers (a third of the cost; the step writes every motor, a reset every body it places).
    """

    def __init__(self, motors: Sequence[pymunk.SimpleMotor], bodies: Sequence[Sequence[pymunk.Body]]) -> None:
        self._motors = [motor._constraint for motor in motors]
        self._bodies = [[body._body for body in world] for world in bodies]
        self._rates = [motor.rate for motor in motors]

    def set_motor_rates(self, rates: list[float]) -> None:
        """Every motor's rate, in the order given at construction (unchanged ones are not written)."""
        set_rate = _chipmunk_lib.cpSimpleMotorSetRate
        for handle, rate, old in zip(self._motors, rates, self._rates, strict=True):
            if rate != old:
                set_rate(handle, rate)
        self._rates = rates

    def place(
        self, world: int, body: int, position: Sequence[float], velocity: Sequence[float], angle: float, omega: float
    ) -> None:
        """Set the state of body ``body`` of ``world`` (space coordinates). Angle first: Chipmunk
        rotates a body about its centre of gravity."""
        handle = self._bodies[world][body]
        _chipmunk_lib.cpBodySetAngle(handle, angle)
        _chipmunk_lib.cpBodySetPosition(handle, position)
        _chipmunk_lib.cpBodySetVelocity(handle, velocity)
        _chipmunk_lib.cpBodySetAngularVelocity(handle, omega)


def arm_joint_state(state: np.ndarray, link_slice: slice) -> tuple[np.ndarray, np.ndarray]:
    """Joint angles and velocities ``(W, n)`` of one arm from body states ``(W, B, 6)``."""
    q = state[:, link_slice, ANGLE].copy()
    q[:, 1:] -= state[:, link_slice, ANGLE][:, :-1]
    qdot = state[:, link_slice, OMEGA].copy()
    qdot[:, 1:] -= state[:, link_slice, OMEGA][:, :-1]
    return q, qdot
