"""A scripted, model-based catcher controller: the ceiling the learned agents are compared to.

`CatcherOracle` knows everything about the catcher (gravity, ball and bar sizes, the arm's
kinematics) and plays every sub-env of a batch at once, in numpy. Each control step it:

1. **Plans an interception, once** (at the episode's start). The ball flies ballistically, so
   for a grid of candidate bar heights it knows when and where the ball will be there. For each
   candidate it solves the IK of the level bar there (damped Gauss-Newton, batched over envs,
   heights and three seeds: the current configuration and both elbow postures; on redundant
   arms the null space evens out the joint displacements, since the joint with the farthest to
   go sets the arrival time). The arrival time is that joint's travel under the command ramp and
   speed limit (a trapezoidal profile) plus a lag. It commits to the highest height reached in
   time with some slack (or the one with the most slack) and to that IK branch: switching
   between two about equally quick branches from step to step throws a long arm back and forth.
   Later steps refine the committed branch's solutions and fall back to another height only
   when the committed one becomes too late.
2. **Moves the bar there level**, in joint space: every joint runs towards its goal angle, up to
   full speed and braking in time to stop there.
3. **Cushions the impact.** Shortly before contact (and once near the interception point) the bar
   switches to a feedforward+feedback bar twist through damped-least-squares
   `inverse_kinematics`: it follows the ball sideways and moves down with it (the ball's velocity
   capped to what the arm can follow), so the impact is softer and the ball lands centred.
4. **Holds and lowers or raises** the ball to one holding point for every arm, centred above
   the base at ``hold_height`` (0.85 m: comfortably inside even arm3's workspace). A reference
   point glides there (speed and acceleration limited, starting from the bar's velocity at
   impact, bounded, so the bar brakes smoothly), following the ball sideways; the bar tracks it
   with a gentle feedback twist through `inverse_kinematics`, and is tilted a little to roll the
   ball back to its centre (a PD law on the ball's position and speed along the bar). On
   redundant arms (arm4 and longer) the null space of the bar's Jacobian pulls the joints
   towards a holding posture solved at the catch, away from the joint limits, without moving
   the bar: long chains otherwise fold up against their limits and pull the bar away.

Every command is then ramped (limited joint accelerations, gentler for longer arms). The
simulated arm tracks fast joint motions imperfectly: each motor's reaction loads the joints
below it, so a six-link chain whose joints all jump to full speed overshoots at its base by
0.4 rad. The low feedback gains of the holding phase have the same cause: a stiffer loop around
that lag oscillates and tosses the ball.

The oracle keeps per-env state (the committed plan, whether it caught the ball, the moving
reference, the last command), so call `reset(worlds)` at the start of episodes, as
`unn.evaluation.evaluate` does.

**Told of a robot change** (``change=``, `unn.robots.changes.RobotChange`), it plans with it
(`unn.control.told.ToldModel`): on the drifted links, from the true angles behind an encoder
offset, without the locked joints and, under an actuation delay, from the state (joints and free
ball) at which its command will arrive. An arm left with fewer than three free joints (arm3 with a
joint locked) reaches a level bar only along a curve: it catches where the ball's path meets it (a
finer grid of heights) and holds the ball where it caught it. Weak
motors, friction and a payload are outside its kinematic model. Without a change the commands are
bit for bit the untold oracle's.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from unn.control.told import ToldModel
from unn.envs.catcher import BALL_RADIUS
from unn.envs.physics import BAR_RADIUS, PhysicsConfig
from unn.robots.changes import RobotChange
from unn.robots.kinematics import (
    bar_pose,
    bar_twist,
    damped_least_squares,
    inverse_kinematics,
    limit_joint_speed,
    null_space_project,
    wrap_angle,
)
from unn.robots.spec import ArmSpec, resolve_arm

GRAVITY = 9.81
DT = PhysicsConfig().dt
"""The env's control step (s), by default."""
CONTACT_GAP = BALL_RADIUS + BAR_RADIUS
"""Distance from the bar's axis to the centre of a ball resting on it (m)."""
UNDERACTUATED_GRID = 4
"""How many times more candidate heights an arm with fewer than three free joints plans over."""


class CatcherOracle:
    """Scripted catcher controller for a batch of envs of one arm (see the module docstring).

    ``arm`` is an `ArmSpec` or a preset name (``"arm3"`` ... ``"arm6"``). The keyword arguments are
    the controller's tuning; the defaults are the ones measured on the evaluation presets:

    * planning: ``n_heights`` candidate heights from 0.3 m to ``l_n + top_fraction * wrist reach``
      (0.9, or 0.75 for six joints and more); ``slack`` (s) spare time wanted, ``lag`` (s) added
      to the arm's travel time;
    * catching: ``joint_gain`` (1/s) of the joint-space approach, ``joint_accel`` (rad/s^2) its
      command ramp (``25 (3/n)^1.6`` by default); ``gain`` (1/s) of the cushioning twist, which
      starts ``cushion_time`` (s) before impact within ``ride_distance`` (m) of the target and
      descends at most at ``cushion_speed`` (m/s);
    * holding: ``hold_height`` (m) of the holding point, reached at up to ``raise_speed`` (m/s) and
      ``max_accel`` (m/s^2), starting from the bar's velocity clipped to ``catch_speed`` (m/s),
      following the ball sideways within ``hold_follow`` (m); ``hold_gain`` (1/s) of the bar's
      feedback, ``posture_gain`` (1/s) of the null-space posture pull, ``hold_accel`` (rad/s^2)
      of the command ramp; the tilt law's ``tilt_gains`` (rad/m, rad s/m), ``tilt_rate`` (1/s)
      and ``max_tilt`` (rad);
    * ``change``: the robot change it is told of (module docstring; None: it plans on the nominal arm),
      ``dt`` (s) the env's control step.
    """

    def __init__(
        self,
        arm: ArmSpec | str | Path,
        n_heights: int = 10,
        top_fraction: float | None = None,
        slack: float = 0.08,
        lag: float = 0.06,
        joint_gain: float = 15.0,
        gain: float = 10.0,
        cushion_time: float = 0.1,
        cushion_speed: float = 1.0,
        ride_distance: float = 0.1,
        hold_height: float = 0.85,
        raise_speed: float = 0.3,
        max_accel: float = 4.0,
        hold_gain: float = 2.0,
        catch_speed: float = 0.5,
        hold_follow: float = 0.3,
        posture_gain: float = 0.5,
        joint_accel: float | None = None,
        hold_accel: float = 60.0,
        tilt_gains: tuple[float, float] = (2.0, 1.0),
        tilt_rate: float = 7.0,
        max_tilt: float = 0.35,
        change: RobotChange | None = None,
        dt: float = DT,
    ) -> None:
        self.model = ToldModel(resolve_arm(arm), change)
        self.arm = self.model.arm  # the arm it plans on (the drifted one, when told)
        self.n = self.arm.n_joints
        self.dt = dt
        self.slack = slack
        self.lag = lag
        self.joint_gain = joint_gain
        self.gain = gain
        self.cushion_time = cushion_time
        self.cushion_speed = cushion_speed
        self.ride_distance = ride_distance
        self.raise_speed = raise_speed
        self.max_accel = max_accel
        self.hold_gain = hold_gain
        self.catch_speed = catch_speed
        self.hold_follow = hold_follow
        self.posture_gain = posture_gain
        # Longer chains track fast joint motions worse (each motor's reaction loads the joints
        # below it; measured with sinusoidal commands), so they get gentler command ramps.
        self.joint_accel = 25.0 * (3.0 / self.n) ** 1.6 if joint_accel is None else joint_accel
        self.hold_accel = hold_accel
        self.tilt_gains = tilt_gains
        self.tilt_rate = tilt_rate
        self.max_tilt = max_tilt
        self.lower = np.asarray(self.arm.joint_lower, dtype=np.float64)
        self.upper = np.asarray(self.arm.joint_upper, dtype=np.float64)
        # The bar is level when the last link points up, so a level bar at (x, y) puts the wrist
        # (the last link's joint) at (x, y - l_n): the other links must reach it.
        self.last_link = self.arm.link_lengths[-1]
        self.wrist_reach = self.arm.reach - self.last_link
        self.base = np.asarray(self.arm.base, dtype=np.float64)
        # Candidate interception heights, from low to high in the workspace. Long chains track their
        # planned poses worst near full stretch (README, measurement notes), so six joints and more
        # stop lower.
        if top_fraction is None:
            top_fraction = 0.9 if self.n < 6 else 0.75
        # An arm with fewer than three free joints reaches a level bar only along a curve: a finer grid
        # finds where the ball's path meets it.
        n_heights *= UNDERACTUATED_GRID if self.model.underactuated else 1
        self.heights = self.base[1] + np.linspace(0.3, self.last_link + top_fraction * self.wrist_reach, n_heights)
        # One holding point for every arm: centred over the base and low enough that even the
        # shortest wrist reach (arm3: 0.8 m) keeps its elbow well bent, away from the limits.
        self.hold_point = self.base + np.array([0.0, hold_height])
        self._state: dict[str, np.ndarray] | None = None

    # ------------------------------------------------------------------ state
    def reset(self, worlds: Sequence[int] | np.ndarray | None = None) -> None:
        """Forget the episodes of ``worlds`` (all of them by default)."""
        if self._state is None:
            return
        if worlds is None:
            self._state = None
            return
        worlds = np.asarray(worlds, dtype=np.int64)
        self._state["caught"][worlds] = False
        self._state["fresh"][worlds] = True
        self._state["cmd"][worlds] = 0.0
        self._state["sent"][worlds] = 0.0

    def _ensure_state(self, batch: int) -> dict[str, np.ndarray]:
        if self._state is None or self._state["caught"].shape[0] != batch:
            self._state = {
                "caught": np.zeros(batch, dtype=bool),
                "fresh": np.ones(batch, dtype=bool),  # first step of an episode
                "ref": np.zeros((batch, 2)),  # the holding phase's moving reference (x, y)
                "ref_v": np.zeros((batch, 2)),  # and its velocity
                "hold": np.zeros((batch, 2)),  # where the reference is heading
                "cmd": np.zeros((batch, self.n)),  # the last joint speed command (rad/s)
                "q_rest": np.zeros((batch, self.n)),  # the holding posture the null space pulls to
                "seed": np.zeros(batch, dtype=np.int64),  # the committed IK branch (seed index)
                "height": np.zeros(batch, dtype=np.int64),  # the committed interception height
                "q_plan": np.zeros((batch, 3, len(self.heights), self.n)),  # IK solutions (warm starts)
                "sent": np.zeros((batch, self.model.delay, self.n)),  # commands in flight (a told delay)
                "anchor": np.zeros((batch, 2)),  # where the ball was caught (an underactuated arm holds it there)
            }
        return self._state

    @property
    def caught(self) -> np.ndarray:
        """Per env of the last batch: whether the ball was caught (the holding phase), ``(B,)``."""
        if self._state is None:
            raise ValueError("the oracle has not acted yet: call act() first")
        return self._state["caught"].copy()

    # ------------------------------------------------------------------ acting
    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """Joint velocity commands in [-1, 1], shape ``(B, n)``, for a batch of observations."""
        robot = np.asarray(obs["robot"], dtype=np.float64)
        task = np.asarray(obs["task"], dtype=np.float64)
        q, qdot = self.model.angles(robot[:, : self.n]), robot[:, self.n :]
        ball_p, ball_v, contact = task[:, 0:2], task[:, 2:4], task[:, 4] > 0.5
        state = self._ensure_state(q.shape[0])
        if self.model.delay:
            # Plan for the moment this command arrives: the joints after the commands in flight, the
            # free ball after as long a flight (a ball on the bar moves with it: left where it is).
            q, qdot = self.model.ahead(q, qdot, state["sent"], self.dt)
            t = self.model.delay * self.dt
            ball_p = np.where(contact[:, None], ball_p, ball_p + ball_v * t - [0.0, 0.5 * GRAVITY * t * t])
            ball_v = np.where(contact[:, None], ball_v, ball_v - [0.0, GRAVITY * t])
        pose = bar_pose(self.arm, q)
        fresh = state["fresh"].copy()
        if fresh.any():
            self._commit(np.flatnonzero(fresh), q[fresh], ball_p[fresh], ball_v[fresh], state)

        bar_v = bar_twist(self.arm, q, qdot)
        newly = ~state["caught"] & (contact | self._resting(pose, ball_p, ball_v))
        if newly.any():
            state["ref"][newly] = state["anchor"][newly] = pose[newly, :2]
            # Start with the bar's velocity, so it brakes smoothly under the ball, but bounded: a
            # bar still swinging sideways must not drag the reference (and the ball) away.
            state["ref_v"][newly] = np.clip(bar_v[newly, :2], -self.catch_speed, self.catch_speed)
            goal = np.broadcast_to(np.append(self.hold_point, 0.0), (int(newly.sum()), 3))
            state["q_rest"][newly] = self._solve_ik(q[newly], goal, 40, prefer=True)[0]
        state["caught"] |= newly

        command = self._hold_qdot(q, pose, ball_p, ball_v, state)
        # Planning is the expensive part: only for the envs still waiting for their ball.
        todo = np.flatnonzero(~state["caught"])
        if todo.size:
            command[todo] = self._catch_qdot(q[todo], pose[todo], ball_p[todo], ball_v[todo], todo, state)
        # Ramp the commands: every motor's reaction torque loads the joints below it, so a long
        # chain whose joints all jump to full speed at once overpowers its base motor (measured:
        # arm6's joint 1 overshooting its goal by 0.4 rad). Limited joint accelerations keep the
        # torques, and the tracking errors, small.
        # A locked joint is commanded 0: it is out of every plan, but its measured angle jitters.
        command = self.model.hold_locked(command)
        accel = np.where(state["caught"], self.hold_accel, self.joint_accel)[:, None] * self.dt
        command = state["cmd"] + np.clip(command - state["cmd"], -accel, accel)
        command = np.clip(command, -self.arm.max_joint_speed, self.arm.max_joint_speed)
        state["cmd"] = command
        if self.model.delay:
            state["sent"] = np.concatenate([state["sent"][:, 1:], command[:, None]], axis=1)
        state["fresh"][:] = False
        return np.clip(command / self.arm.max_joint_speed, -1.0, 1.0).astype(np.float32)

    @staticmethod
    def _resting(pose: np.ndarray, ball_p: np.ndarray, ball_v: np.ndarray) -> np.ndarray:
        """Balls lying on the bar (slowly, just above it) even if the contact flag is off for a
        step: a small bounce must not send the controller back to catching."""
        rel = ball_p - pose[:, :2]
        return (np.abs(rel[:, 0]) < 0.1) & (rel[:, 1] > 0) & (rel[:, 1] < 0.1) & (np.abs(ball_v[:, 1]) < 1.5)

    # ------------------------------------------------------------------ catching
    def _targets(self, ball_p: np.ndarray, ball_v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Time ``(B, H)`` until the ball reaches each candidate bar height, and the level-bar
        pose there ``(B, H, 3)`` (time -1 for heights the ball is already below)."""
        h = self.heights[None, :]
        # The ball's centre reaches CONTACT_GAP above a bar at height h when (descending root)
        # y0 + vy t - g t^2 / 2 = h + CONTACT_GAP.
        drop = ball_p[:, 1:2] - (h + CONTACT_GAP)
        disc = ball_v[:, 1:2] ** 2 + 2.0 * GRAVITY * drop
        t_ball = np.where(drop > 0, (ball_v[:, 1:2] + np.sqrt(np.maximum(disc, 0.0))) / GRAVITY, -1.0)
        x_bar = ball_p[:, 0:1] + ball_v[:, 0:1] * t_ball
        goal = np.stack([x_bar, np.broadcast_to(h, x_bar.shape), np.zeros_like(x_bar)], axis=-1)
        return t_ball, goal

    def _margins(self, q: np.ndarray, q_goal: np.ndarray, error: np.ndarray, t_ball: np.ndarray) -> np.ndarray:
        """Spare time of each plan ``q_goal`` ``(B, ..., H, n)``: the ball's arrival time minus the
        arm's (its slowest joint at full speed, plus a lag); -inf for failed IK or passed heights."""
        shape = (q.shape[0],) + (1,) * (q_goal.ndim - 2) + (self.n,)
        t_arm = self._travel_time(np.abs(q_goal - q.reshape(shape)).max(axis=-1)) + self.lag
        t_ball = t_ball.reshape(t_ball.shape[:1] + (1,) * (q_goal.ndim - 3) + t_ball.shape[1:])
        return np.where((error < 0.01) & (t_ball > 0), t_ball - t_arm, -np.inf)

    def _travel_time(self, distance: np.ndarray) -> np.ndarray:
        """Time for a joint at rest to cover ``distance`` (rad) and stop, under the command ramp
        (``joint_accel``) and the speed limit: a triangular or trapezoidal speed profile."""
        v, a = self.arm.max_joint_speed, self.joint_accel
        return np.where(distance < v * v / a, 2.0 * np.sqrt(distance / a), distance / v + v / a)

    def _pick_height(self, margin: np.ndarray) -> np.ndarray:
        """Highest height reached with ``slack`` to spare, else the one with the most: ``(B,)``."""
        in_time = margin > self.slack
        highest = margin.shape[-1] - 1 - np.argmax(in_time[:, ::-1], axis=1)
        return np.where(in_time.any(axis=1), highest, np.argmax(margin, axis=1))

    def _commit(
        self, envs: np.ndarray, q: np.ndarray, ball_p: np.ndarray, ball_v: np.ndarray, state: dict[str, np.ndarray]
    ) -> None:
        """At an episode's start, solve the interception thoroughly and commit to one plan.

        Every seed (IK branch) is solved for every height; the chosen height is the highest in time
        for the quickest branch there. Committing matters: two branches (elbow left or right) can
        be about as quick, and switching between them from one step to the next throws a long arm
        back and forth without ever arriving.
        """
        t_ball, goal = self._targets(ball_p, ball_v)
        seeds = self._seeds(q)
        q_plan, error = self._solve_ik(
            seeds, np.broadcast_to(goal[:, None], seeds.shape[:-1] + (3,)), 30, origin=q[:, None, None]
        )
        margin = self._margins(q, q_plan, error, t_ball)  # (B, S, H)
        k = self._pick_height(margin.max(axis=1))
        rows = np.arange(envs.size)
        state["height"][envs] = k
        state["seed"][envs] = np.argmax(margin[rows, :, k], axis=1)
        state["q_plan"][envs] = q_plan

    def _catch_qdot(
        self,
        q: np.ndarray,
        pose: np.ndarray,
        ball_p: np.ndarray,
        ball_v: np.ndarray,
        envs: np.ndarray,
        state: dict[str, np.ndarray],
    ) -> np.ndarray:
        """Joint speeds that bring the bar of ``envs`` under the ball's predicted path, then cushion."""
        rows = np.arange(envs.size)
        t_ball, goal = self._targets(ball_p, ball_v)
        # Refine the committed branch at every height (warm-started: a few iterations suffice).
        seed = state["seed"][envs]
        q_plan, error = self._solve_ik(state["q_plan"][envs, seed], goal, 4)
        state["q_plan"][envs, seed] = q_plan
        margin = self._margins(q, q_plan, error, t_ball)  # (B, H)
        # Keep the committed height while it is still reachable in time; else fall back lower.
        k = state["height"][envs]
        late = margin[rows, k] < 0.0
        k = np.where(late, self._pick_height(margin), k)
        state["height"][envs] = k
        q_goal, target, t_hit = q_plan[rows, k], goal[rows, k, :2], t_ball[rows, k]
        # Far from the goal every joint runs at full speed on its own: the fastest way there under
        # per-joint speed limits (a Cartesian path would be limited by its slowest joint).
        # Each joint brakes in time to stop at its goal under the ramped commands (see `act`).
        error = q_goal - q
        speed = np.minimum(self.joint_gain * np.abs(error), np.sqrt(2.0 * self.joint_accel * np.abs(error)))
        qdot = np.sign(error) * np.minimum(speed, self.arm.max_joint_speed)
        # Close to impact and to the interception point: ride down under the ball, so it lands
        # softly where planned. (A bar still far away keeps its fastest, joint-space motion.)
        near = (t_hit < self.cushion_time) & (np.linalg.norm(target - pose[:, :2], axis=-1) < self.ride_distance)
        if near.any():
            gap = ball_p[:, 1] - CONTACT_GAP - pose[:, 1]
            twist = np.stack(
                [
                    ball_v[:, 0] + self.gain * (ball_p[:, 0] - pose[:, 0]),
                    np.maximum(ball_v[:, 1], -self.cushion_speed) + self.gain * np.minimum(gap, 0.0),
                    self.gain * (0.0 - pose[:, 2]),
                ],
                axis=-1,
            )
            cushion = inverse_kinematics(self.arm, q, twist, jac=self.model.jacobian(q))
            qdot = np.where(near[:, None], cushion, qdot)
        return qdot

    def _seeds(self, q: np.ndarray) -> np.ndarray:
        """IK starting points ``(B, S, H, n)``: the current configuration, and the arm leaning right
        or left with the other joints curling it back up (the two elbow postures)."""
        lean = np.array([np.pi / 4, 3 * np.pi / 4])
        rest = (np.pi / 2 - lean)[:, None] / max(self.n - 1, 1) * np.ones(self.n - 1)
        postures = np.concatenate([lean[:, None], rest], axis=-1)
        postures = np.clip(postures, self.lower, self.upper)
        postures = np.broadcast_to(postures, (q.shape[0],) + postures.shape)
        if self.model.locked:  # a locked joint stays where it is in every seed
            postures = np.where(self.model.free, postures, q[:, None])
        seeds = np.concatenate([q[:, None], postures], axis=1)
        return np.repeat(seeds[:, :, None], len(self.heights), axis=2)

    def _solve_ik(
        self,
        start: np.ndarray,
        goal: np.ndarray,
        iterations: int,
        prefer: bool = False,
        origin: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Configurations ``(..., n)`` putting the bar at each ``goal`` ``(..., 3)``.

        Damped Gauss-Newton from ``start`` (so the solution is a nearby one), clamped to the
        joint limits; also returns the remaining pose error ``(...)``. With ``prefer`` each step
        also moves the redundant joints (in the Jacobian's null space) towards the middle of
        their ranges, so the solution keeps its distance from the limits. With ``origin`` (the
        current configuration, broadcastable to ``start``) they move instead to even out the joint
        displacements from it: the arrival time is set by the joint that has the farthest to go.
        """
        sol = start.copy()
        # Aim at the goal orientation nearest to the current one (angles are unwrapped).
        goal = goal.copy()
        theta = bar_pose(self.arm, sol)[..., 2]
        goal[..., 2] = theta + wrap_angle(goal[..., 2] - theta)
        middle = 0.5 * (self.lower + self.upper)
        for _ in range(iterations):
            err = goal - bar_pose(self.arm, sol)
            jac = self.model.jacobian(sol)
            delta = damped_least_squares(jac, err, 1e-3)
            if prefer:
                delta += null_space_project(jac, 0.3 * (middle - sol))
            if origin is not None:
                # A descent direction of a soft maximum of |sol - origin| (the largest dominate).
                d = sol - origin
                weight = (np.abs(d) / np.maximum(np.abs(d).max(axis=-1, keepdims=True), 1e-9)) ** 4
                delta += null_space_project(jac, -0.5 * d * weight)
            delta = self.model.hold_locked(delta)
            sol = np.clip(sol + np.clip(delta, -0.5, 0.5), self.lower, self.upper)
        err = goal - bar_pose(self.arm, sol)
        return sol, np.linalg.norm(err[..., :2], axis=-1) + 0.1 * np.abs(err[..., 2])

    # ------------------------------------------------------------------ holding
    def _hold_qdot(
        self,
        q: np.ndarray,
        pose: np.ndarray,
        ball_p: np.ndarray,
        ball_v: np.ndarray,
        state: dict[str, np.ndarray],
    ) -> np.ndarray:
        """Joint speeds that carry the caught ball to the holding point, keeping it on the bar.

        The bar follows a smooth reference (`_advance_reference`) with a feedback twist through
        `inverse_kinematics`, and is tilted a little to roll the ball back to its centre (a PD law
        on the ball's position and speed along the bar): a ball that lands with some horizontal
        speed would otherwise roll off a level bar. The arm's redundancy (arm4 and longer) pulls
        the joints towards the holding posture ``q_rest`` in the Jacobian's null space, which does
        not move the bar: long chains stay away from their limits instead of folding up.
        """
        # Ball position and speed along the bar, relative to it.
        u = np.stack([np.cos(pose[:, 2]), np.sin(pose[:, 2])], axis=-1)
        along = ((ball_p - pose[:, :2]) * u).sum(-1)
        # (Against the smooth reference velocity: the measured bar speed is too noisy to feed back.)
        speed = ((ball_v - state["ref_v"]) * u).sum(-1)
        # The reference heads for the holding point, but sideways it follows the ball (within
        # hold_follow of the centre): a rolling ball is caught up with instead of left behind.
        state["hold"][:, 0] = np.clip(
            ball_p[:, 0], self.hold_point[0] - self.hold_follow, self.hold_point[0] + self.hold_follow
        )
        state["hold"][:, 1] = self.hold_point[1]
        if self.model.underactuated:  # a level bar reaches only a curve: hold the ball where it was caught
            state["hold"][:] = state["anchor"]
        self._advance_reference(state)
        kp, kd = self.tilt_gains
        # A positive tilt raises the bar's +x end and rolls the ball towards -x.
        tilt = np.clip(kp * along + kd * speed, -self.max_tilt, self.max_tilt)
        twist = np.zeros_like(pose)
        twist[:, :2] = state["ref_v"] + self.hold_gain * (state["ref"] - pose[:, :2])
        twist[:, 2] = self.tilt_rate * (tilt - pose[:, 2])
        jac = self.model.jacobian(q)
        qdot = inverse_kinematics(self.arm, q, twist, jac=jac)
        posture = self.model.hold_locked(null_space_project(jac, self.posture_gain * (state["q_rest"] - q)))
        return limit_joint_speed(qdot + posture, self.arm.max_joint_speed)

    def _advance_reference(self, state: dict[str, np.ndarray]) -> None:
        """Move the holding reference one step towards the holding point.

        Its velocity changes by at most ``max_accel``: it starts with the bar's velocity at the
        catch, so the bar brakes smoothly under the ball instead of stopping dead and tossing it.
        """
        to_go = state["hold"] - state["ref"]
        distance = np.linalg.norm(to_go, axis=-1, keepdims=True)
        # Cruise at raise_speed, slowing down to stop at the holding point.
        speed = np.minimum(self.raise_speed, np.sqrt(2.0 * self.max_accel * distance))
        wanted = to_go / np.maximum(distance, 1e-9) * speed
        change = wanted - state["ref_v"]
        norm = np.linalg.norm(change, axis=-1, keepdims=True)
        state["ref_v"] += change * np.minimum(1.0, self.max_accel * self.dt / np.maximum(norm, 1e-9))
        state["ref"] += state["ref_v"] * self.dt


__all__ = ["CatcherOracle"]
