"""A scripted model-based controller for the double-catcher: the ceiling on its presets.

Both arms follow one plan for the beam, batched over sub-envs in numpy. An episode has two
phases.

**Catching.** At the episode's start the oracle predicts (ballistically) where the beam will be
when its centre comes down to each of `CATCH_HEIGHTS`, and solves, once, the configurations
that put each bar under its grip point there (-GRIP or +GRIP along the beam, the bar parallel
to it and `GRIP_DEPTH` under its axis: only the bars touch the beam). Several IK seeds are
tried (the current configuration, the mirrored elbow, upright postures); each arm commits to
the one with the smallest largest joint move plus a penalty for nearing a joint limit (or a
straight, singular elbow), both at the catch and at the target pose it will carry the beam to,
reached by continuing on the same branch: a three-joint arm has no redundancy, so the elbow
branch chosen for the catch is the one it carries with. The catch height is the highest that
both arms reach. Later steps only refine the committed configuration (warm-started Newton
steps, as the prediction sharpens). Every joint runs toward its goal, braking in time to stop
there; just before the impact the bars give way downward with part of the beam's speed.

**Carrying.** Once both bars touch the beam, a reference beam pose starts at the caught pose,
at rest, and glides to the target with limited speed and acceleration (the beam rests on the
bars by friction only: a jerk slides it along them and shifts the grips out of reach). Once the
reference has arrived, a slow integrator adds the real beam's remaining error to its goal. Each bar tracks the
point of the reference beam where it holds the real one (the grips, measured along the beam,
drift slowly and symmetrically back toward +-GRIP, which leaves the beam in place) with the
reference's twist as feed-forward and a low feedback gain, through damped-least-squares
`inverse_kinematics`; redundant arms also pull toward the middle of their joint ranges in the
Jacobian's null space.

Every joint command is then ramped (limited joint accelerations, gentler for longer chains):
each motor's reaction loads the joints below it, and a long chain tracks sudden jumps badly.
The oracle keeps per-env state, so call ``reset(worlds)`` whenever episodes start (as
`unn.evaluation.evaluate` does).

Told of robot changes (``change=``, one `unn.robots.changes.RobotChange` or None per arm), each
arm plans with its own (`unn.control.told.ToldModel`): on its drifted links, from the true angles
behind an encoder offset, without its locked joints, and under an actuation delay from the joint
angles at which its command will arrive (the beam itself is not predicted). Without changes the
commands are bit for bit the untold oracle's.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from unn.control.told import ToldModel
from unn.envs.double_catcher import BEAM_RADIUS, place_arms
from unn.envs.physics import BAR_RADIUS, PhysicsConfig
from unn.robots.changes import RobotChange
from unn.robots.kinematics import (
    bar_jacobian,
    bar_pose,
    inverse_kinematics,
    joint_limits,
    limit_joint_speed,
    null_space_project,
    wrap_angle,
)
from unn.robots.spec import ArmSpec

GRAVITY = 9.81
CATCH_HEIGHTS = (1.0, 0.95, 0.9, 0.85, 0.8)
"""Candidate heights (m) of the beam's centre where the bars wait for it, highest first."""
GRIP = 0.25
"""Distance (m) from the beam's centre, along it, to each arm's grip point."""
GRIP_DEPTH = BEAM_RADIUS + BAR_RADIUS
"""The bar's axis sits this far (m) under the beam's axis when the beam rests on it."""
LEAD = np.array([0.1, 0.1, 0.3])
"""Largest correction (m, m, rad) the integrator adds to the reference's goal."""


class DoubleCatcherOracle:
    """Catches the beam with both bars and carries it to the target (see the module docstring).

    ``act(obs)`` takes a batch of `DoubleCatcherEnv` observations and returns actions in [-1, 1];
    ``reset(worlds)`` starts new episodes in those sub-envs (call it whenever one starts).
    """

    def __init__(
        self,
        robots: Sequence[str | Path | ArmSpec] = ("arm3", "arm4"),
        dt: float = PhysicsConfig().dt,
        gain: float = 2.0,
        joint_gain: float = 15.0,
        ik_iterations: int = 4,
        cushion: float = 0.5,
        carry_speed: float = 0.3,
        carry_accel: float = 2.0,
        carry_spin: float = 0.6,
        carry_spin_accel: float = 3.0,
        integral: float = 1.0,
        regrip: float = 0.05,
        posture_gain: float = 0.5,
        joint_accel: float | None = None,
        hold_accel: float = 60.0,
        limit_weight: float = 3.0,
        limit_margin: float = 0.2,
        change: Sequence[RobotChange | None] | None = None,
    ) -> None:
        placed = place_arms(robots)
        changes = [None] * len(placed) if change is None else list(change)
        if len(changes) != len(placed):
            raise ValueError(f"give the oracle one change (or None) per arm: {len(placed)} arms, {len(changes)} given")
        self.models = [ToldModel(arm, c) for arm, c in zip(placed, changes, strict=True)]
        """What each arm plans with (module docstring)."""
        self.arms = [model.arm for model in self.models]
        self.dt = dt
        """The env's control period (s)."""
        self.gain = gain
        """Bar pose feedback while carrying (1/s): higher gains oscillate around the arms' lag."""
        self.joint_gain = joint_gain
        """Joint-space feedback toward the catching configuration (1/s)."""
        self.ik_iterations = ik_iterations
        """IK iterations per step refining the committed catching configuration (warm-started)."""
        self.cushion = cushion
        """Fraction of the beam's fall speed at which the bars give way just before the impact."""
        self.carry_speed, self.carry_accel = carry_speed, carry_accel
        """Largest speed (m/s) and acceleration (m/s^2) of the reference beam."""
        self.carry_spin, self.carry_spin_accel = carry_spin, carry_spin_accel
        """Largest spin (rad/s) and angular acceleration (rad/s^2) of the reference beam."""
        self.integral = integral
        """Rate (1/s) at which the real beam's error is added to the reference's goal."""
        self.regrip = regrip
        """Fraction of the grip spacing error corrected per step while carrying."""
        self.posture_gain = posture_gain
        """Null-space pull (1/s) of redundant arms toward the middle of their joint ranges."""
        # Longer chains track fast joint motions worse, so they get gentler command ramps. The
        # beam falls for only about 0.55 s, so the ramps are steeper than the catcher oracle's
        # (25 (3/n)^1.6, kept as a floor): measured on 256 presets, 80 rad/s^2 for arm3 and
        # 25 for arm4 catch more often than 25 and 16 (arm3+arm4: 89 % against 85 %).
        self.joint_accel = [
            max(80.0 * (3.0 / arm.n_joints) ** 4, 25.0 * (3.0 / arm.n_joints) ** 1.6)
            if joint_accel is None
            else joint_accel
            for arm in self.arms
        ]
        """Largest change of the joint commands (rad/s^2) while catching, per arm."""
        self.hold_accel = hold_accel
        """Largest change of the joint commands (rad/s^2) while carrying."""
        self.limit_weight = limit_weight
        """Weight (s/rad) of the joint-limit clearance in the choice of the catching branch."""
        self.limit_margin = limit_margin
        """Joint-limit clearance (rad) below which a catching branch is penalized."""
        self._resize(0)

    def _resize(self, size: int) -> None:
        self.caught = np.zeros(size, dtype=bool)
        self.fresh = np.ones(size, dtype=bool)
        self.ref = np.zeros((size, 3))  # the carrying phase's reference beam pose
        self.ref_v = np.zeros((size, 3))  # and its twist
        self.bias = np.zeros((size, 3))  # the integrator's correction of the reference's goal
        self.height = np.full(size, CATCH_HEIGHTS[0])  # the committed catch height
        self.goals = [np.zeros((size, arm.n_joints)) for arm in self.arms]
        self.cmd = [np.zeros((size, arm.n_joints)) for arm in self.arms]
        self.sent = [np.zeros((size, m.delay, m.arm.n_joints)) for m in self.models]  # commands in flight

    def reset(self, worlds: np.ndarray) -> None:
        """Forget the episodes of ``worlds``: they start anew."""
        worlds = np.asarray(worlds, dtype=np.int64)
        if worlds.size and worlds.max() >= self.caught.size:
            self._resize(int(worlds.max()) + 1)
        self.caught[worlds] = False
        self.fresh[worlds] = True
        self.bias[worlds] = 0.0
        for cmd, sent in zip(self.cmd, self.sent, strict=True):
            cmd[worlds] = 0.0
            sent[worlds] = 0.0

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """Joint velocity commands in [-1, 1], shape ``(B, n_0 + n_1)``, for a batch of observations."""
        task = np.asarray(obs["task"], dtype=np.float64)
        if self.caught.size != task.shape[0]:
            self._resize(task.shape[0])
        beam = np.stack([task[:, 0], task[:, 1], np.arctan2(task[:, 3], task[:, 2])], axis=-1)
        velocity = task[:, 4:7]
        target = np.stack([task[:, 7], task[:, 8], np.arctan2(task[:, 10], task[:, 9])], axis=-1)
        q = []
        for k, model in enumerate(self.models):
            robot = np.asarray(obs[f"robot_{k}"], dtype=np.float64)
            n = model.arm.n_joints
            angles = model.angles(robot[:, :n])
            q.append(model.ahead(angles, robot[:, n:], self.sent[k], self.dt)[0])
        bars = [bar_pose(arm, qk) for arm, qk in zip(self.arms, q, strict=True)]

        newly = ~self.caught & (task[:, 11] > 0.5) & (task[:, 12] > 0.5)
        self.ref[newly] = beam[newly]
        self.ref_v[newly] = 0.0
        self.caught |= newly
        if self.fresh.any():
            self._commit(np.flatnonzero(self.fresh), q, beam, velocity, target)
        carry_plan, carry_twist = self._carry_plan(beam, target)
        catch_plan, catch_twist = self._catch_plan(beam, velocity)
        caught = self.caught[:, None]
        plan = np.where(caught, carry_plan, catch_plan)
        plan_twist = np.where(caught, carry_twist, catch_twist)
        u = np.stack([np.cos(plan[:, 2]), np.sin(plan[:, 2])], axis=-1)
        normal = np.stack([-u[:, 1], u[:, 0]], axis=-1)

        # Where each bar holds the real beam, along it; carrying, the spacing of the two grips
        # drifts back toward 2 GRIP, symmetrically so that friction leaves the beam in place.
        beam_u = np.stack([np.cos(beam[:, 2]), np.sin(beam[:, 2])], axis=-1)
        along = [((bar[:, :2] - beam[:, :2]) * beam_u).sum(-1) for bar in bars]
        middle, half = 0.5 * (along[0] + along[1]), 0.5 * (along[1] - along[0])
        half = half + self.regrip * (GRIP - half)

        actions = []
        for slot, arm in enumerate(self.arms):
            side = 2 * slot - 1
            grip = np.where(self.caught, middle + side * half, side * GRIP)
            offset = grip[:, None] * u - GRIP_DEPTH * normal
            wanted = np.concatenate([plan[:, :2] + offset, plan[:, 2:]], axis=-1)
            feed = plan_twist.copy()  # the planned beam motion, seen at the grip point
            feed[:, 0] -= plan_twist[:, 2] * offset[:, 1]
            feed[:, 1] += plan_twist[:, 2] * offset[:, 0]

            # Catching: run to the committed configuration that puts the bar at its grip, every
            # joint on its own (a Cartesian path is slower from a far start), braking in time
            # to stop there under the command ramp.
            model = self.models[slot]
            self.goals[slot] = goal = solve_pose(arm, self.goals[slot], wanted, self.ik_iterations, free=model.free)
            error = goal - q[slot]
            accel = self.joint_accel[slot]
            speed = np.minimum(self.joint_gain * np.abs(error), np.sqrt(2.0 * accel * np.abs(error)))
            reach = np.sign(error) * np.minimum(speed, arm.max_joint_speed)
            jac = model.jacobian(q[slot])
            reach += inverse_kinematics(arm, q[slot], feed, jac=jac)

            # Carrying: track the reference beam's grip point, its twist as feed-forward.
            pose_error = wanted - bars[slot]
            pose_error[:, 2] = wrap_angle(pose_error[:, 2])
            hold = inverse_kinematics(arm, q[slot], feed + self.gain * pose_error, jac=jac)
            if arm.n_joints > 3:
                middle_q = 0.5 * (np.asarray(arm.joint_lower) + np.asarray(arm.joint_upper))
                hold += model.hold_locked(null_space_project(jac, self.posture_gain * (middle_q - q[slot])))

            command = model.hold_locked(np.where(caught, hold, reach))  # a locked joint is commanded 0
            step = np.where(caught, self.hold_accel, accel) * self.dt
            command = self.cmd[slot] + np.clip(command - self.cmd[slot], -step, step)
            self.cmd[slot] = command = np.clip(command, -arm.max_joint_speed, arm.max_joint_speed)
            if model.delay:
                self.sent[slot] = np.concatenate([self.sent[slot][:, 1:], command[:, None]], axis=1)
            actions.append(command / arm.max_joint_speed)
        self.fresh[:] = False
        return np.clip(np.concatenate(actions, axis=-1), -1.0, 1.0).astype(np.float32)

    def _commit(
        self, envs: np.ndarray, q: list[np.ndarray], beam: np.ndarray, velocity: np.ndarray, target: np.ndarray
    ) -> None:
        """At an episode's start, choose the catch height and each arm's configuration (branch).

        At every candidate height each arm takes, among the IK seeds that reach its grip, the
        one with the smallest largest joint move plus ``limit_weight`` times its
        `catch_candidates` penalty (joint limits, a singular elbow, reaching the target on the
        same branch). The height is the highest of `CATCH_HEIGHTS` that both arms reach.
        (Arrival-time estimates were tried for the choice: the beam falls for only about 0.55 s,
        less than most arms' estimated travel, yet they mostly catch it: the choice by time
        picked the quickest branches, which then fail while carrying.)
        """
        k, rows = envs.size, np.arange(envs.size)
        reachable, configs = [], []
        for height in CATCH_HEIGHTS:
            plan, _ = catch_point(beam[envs], velocity[envs], np.full(k, height))
            both = np.ones(k, dtype=bool)
            found = []
            for slot, arm in enumerate(self.arms):
                side = 2 * slot - 1
                config, travel, reached, penalty = catch_candidates(
                    arm,
                    slot,
                    q[slot][envs],
                    grip_pose(plan, side * GRIP),
                    grip_pose(target[envs], side * GRIP),
                    self.limit_margin,
                    free=self.models[slot].free,
                )
                best = (travel + self.limit_weight * penalty + 100.0 * ~reached).argmin(axis=0)
                both &= reached[best, rows]
                found.append(config[best, rows])
            reachable.append(both)
            configs.append(found)
        choice = np.argmax(np.stack(reachable), axis=0)  # the highest reached (else the first)
        self.height[envs] = np.asarray(CATCH_HEIGHTS)[choice]
        for slot in range(2):
            self.goals[slot][envs] = np.stack([found[slot] for found in configs])[choice, rows]

    def _carry_plan(self, beam: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Move the reference beam one step toward the target: its pose and twist ``(B, 3)``.

        The reference cruises at `carry_speed` (`carry_spin`), accelerating and braking within
        `carry_accel` (`carry_spin_accel`). Its goal is the target plus an integral of the real
        beam's error (bounded by `LEAD`), so contact offsets and sag leave no steady error.
        """
        caught = self.caught[:, None]
        error = target - beam
        error[:, 2] = wrap_angle(error[:, 2])
        arrived = np.linalg.norm(target[:, :2] - self.ref[:, :2], axis=-1, keepdims=True) < 0.05
        self.bias = np.where(
            caught & arrived, np.clip(self.bias + self.integral * self.dt * error, -LEAD, LEAD), self.bias
        )
        to_go = target + self.bias - self.ref
        to_go[:, 2] = wrap_angle(to_go[:, 2])
        wanted = np.empty_like(to_go)
        distance = np.linalg.norm(to_go[:, :2], axis=-1, keepdims=True)
        speed = np.minimum(self.carry_speed, np.sqrt(2.0 * self.carry_accel * distance))
        wanted[:, :2] = to_go[:, :2] / np.maximum(distance, 1e-9) * speed
        spin = np.minimum(self.carry_spin, np.sqrt(2.0 * self.carry_spin_accel * np.abs(to_go[:, 2])))
        wanted[:, 2] = np.sign(to_go[:, 2]) * spin
        change = wanted - self.ref_v
        norm = np.linalg.norm(change[:, :2], axis=-1, keepdims=True)
        change[:, :2] *= np.minimum(1.0, self.carry_accel * self.dt / np.maximum(norm, 1e-9))
        change[:, 2] = np.clip(change[:, 2], -self.carry_spin_accel * self.dt, self.carry_spin_accel * self.dt)
        self.ref_v = np.where(caught, self.ref_v + change, 0.0)
        self.ref = np.where(caught, self.ref + self.ref_v * self.dt, self.ref)
        return self.ref.copy(), self.ref_v.copy()

    def _catch_plan(self, beam: np.ndarray, velocity: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Where the falling beam crosses its catch height, and the bars' give-way twist near it."""
        plan, t = catch_point(beam, velocity, self.height)
        # Just before the impact the bars move down with part of the beam's speed, to soften it.
        arrival = np.minimum(velocity[:, 1] - GRAVITY * t, 0.0)
        twist = np.zeros_like(beam)
        twist[:, 1] = np.where(t < 0.06, self.cushion * arrival, 0.0)
        return plan, twist


def catch_point(beam: np.ndarray, velocity: np.ndarray, height: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pose ``(B, 3)`` of the ballistic beam when its centre comes down to ``height`` ``(B,)``, and
    the time (s) until then (0 once below it: the pose is then the current one)."""
    drop = np.maximum(beam[:, 1] - height, 0.0)
    vy = velocity[:, 1]
    t = (vy + np.sqrt(vy**2 + 2 * GRAVITY * drop)) / GRAVITY
    t = np.where(drop > 0, t, 0.0)
    plan = beam + velocity * t[:, None]
    plan[:, 1] = np.minimum(beam[:, 1], height)
    return plan, t


def grip_pose(beam: np.ndarray, grip: float | np.ndarray) -> np.ndarray:
    """Bar poses ``(B, 3)`` holding beams at poses ``(B, 3)`` at ``grip`` (m) along them."""
    u = np.stack([np.cos(beam[:, 2]), np.sin(beam[:, 2])], axis=-1)
    normal = np.stack([-u[:, 1], u[:, 0]], axis=-1)
    point = beam[:, :2] + np.asarray(grip)[..., None] * u - GRIP_DEPTH * normal
    return np.concatenate([point, beam[:, 2:]], axis=-1)


def solve_pose(
    arm: ArmSpec, q: np.ndarray, pose: np.ndarray, iterations: int, step: float = 0.5, free: np.ndarray | None = None
) -> np.ndarray:
    """Configurations near ``q`` ``(W, n)`` that put the bar at ``pose`` ``(W, 3)``, by damped Newton steps;
    only the joints ``free`` ``(n,)`` move (all by default)."""
    lower, upper = joint_limits(arm)
    locked = free is not None and not free.all()
    for _ in range(iterations):
        error = pose - bar_pose(arm, q)
        error[:, 2] = wrap_angle(error[:, 2])
        dq = inverse_kinematics(arm, q, error, jac=bar_jacobian(arm, q) * free if locked else None)
        q = np.clip(q + limit_joint_speed(dq, step), lower, upper)
    return q


def pose_miss(arm: ArmSpec, q: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """How far configurations ``q`` leave the bar from ``pose``: m + 0.2 rad, ``(W,)``."""
    error = pose - bar_pose(arm, q)
    return np.linalg.norm(error[:, :2], axis=-1) + 0.2 * np.abs(wrap_angle(error[:, 2]))


def limit_clearance(arm: ArmSpec, q: np.ndarray) -> np.ndarray:
    """Smallest distance (rad) of configurations ``q`` ``(W, n)`` to a joint limit, ``(W,)``."""
    return np.minimum(q - np.asarray(arm.joint_lower), np.asarray(arm.joint_upper) - q).min(axis=-1)


def catch_candidates(
    arm: ArmSpec,
    slot: int,
    q: np.ndarray,
    pose: np.ndarray,
    carry_pose: np.ndarray,
    margin: float = 0.3,
    iterations: int = 30,
    free: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Configurations that put the bar at ``pose`` ``(W, 3)``, from several IK seeds.

    IK from the current configuration ``q`` ``(W, n)`` can end in a local minimum at a joint
    limit or in the far elbow solution, so it also starts from the mirrored elbow and from a few
    upright postures. Each candidate is continued (same branch) to ``carry_pose``, the bar's pose
    at the target. Returns, for ``S`` seeds: the candidates ``(S, W, n)``, their largest joint
    moves from ``q`` ``(S, W)`` (rad), whether they reach ``pose`` ``(S, W)``, and a penalty
    ``(S, W)`` for missing ``carry_pose`` and for coming within ``margin`` (rad) of a joint limit
    (or, for three joints, of a straight and singular elbow) at either pose. Only the joints ``free``
    ``(n,)`` move (all by default): a locked one keeps its angle in every seed.
    """
    n, k = arm.n_joints, q.shape[0]
    mirrored = q.copy()
    mirrored[:, 1:] *= -1.0
    starts = [q, mirrored]
    for first in (0.6, 1.2, 1.9, 2.5):
        rest = (np.pi / 2 - first) / max(n - 1, 1)
        upright = np.array([first] + [rest] * (n - 1)) if slot == 0 else np.array([np.pi - first] + [-rest] * (n - 1))
        starts.append(np.broadcast_to(upright, (k, n)))
    if free is not None and not free.all():
        starts = [np.where(free, start, q) for start in starts]
    s = len(starts)
    candidates = solve_pose(arm, np.concatenate(starts), np.tile(pose, (s, 1)), iterations, free=free)
    carried = solve_pose(arm, candidates, np.tile(carry_pose, (s, 1)), iterations, step=0.1, free=free)
    travel = np.abs(candidates - np.tile(q, (s, 1))).max(axis=-1)
    reached = pose_miss(arm, candidates, np.tile(pose, (s, 1))) < 0.01
    penalty = 10.0 * np.maximum(pose_miss(arm, carried, np.tile(carry_pose, (s, 1))) - 0.01, 0.0)
    for config in (candidates, carried):
        clearance = limit_clearance(arm, config)
        if n == 3:
            clearance = np.minimum(clearance, np.abs(config[:, 1:]).min(axis=-1))
        penalty += np.maximum(margin - clearance, 0.0)
    return candidates.reshape(s, k, n), travel.reshape(s, k), reached.reshape(s, k), penalty.reshape(s, k)
