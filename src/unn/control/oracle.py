"""A scripted, model-based catcher controller: the ceiling the learned agents are compared to.

`CatcherOracle` knows everything about the catcher (gravity, ball and bar sizes, the arm's
kinematics) and plays every sub-env of a batch at once, in numpy. Each control step it:

1. **Plans an interception** (before the catch). The ball flies ballistically, so for a grid of
   candidate bar heights it knows when and where the ball will be there. For each candidate it
   solves the IK of the level bar there (damped Gauss-Newton, batched over envs, heights and a
   few seeds: the current configuration and both elbow postures; warm-started from the previous
   step) and estimates the arrival time as the largest joint displacement over the joint speed
   limit plus a lag. It picks the highest candidate reached in time with some slack, or the one
   with the most slack when none is in time. Replanning every step corrects the estimate.
2. **Moves the bar there level**, in joint space: every joint runs towards its goal angle at up
   to full speed (the fastest motion under per-joint speed limits).
3. **Cushions the impact.** Shortly before contact (and once near the interception point) the bar
   switches to a feedforward+feedback bar twist through damped-least-squares
   `inverse_kinematics`: it follows the ball sideways and moves down with it (the ball's velocity
   capped to what the arm can follow), so the impact is softer and the ball lands centred.
4. **Holds and raises.** Once the ball touches the bar, a reference point glides (speed and
   acceleration limited, starting from the bar's velocity at impact, so the bar brakes smoothly)
   to a holding height high in the workspace, following the ball sideways; the bar tracks it
   with a feedback twist through `inverse_kinematics`, and is tilted a little to roll the ball
   back to its centre (a PD law on the ball's position and speed along the bar): a ball that
   lands with some horizontal speed would otherwise roll off a level bar.

The oracle keeps per-env state (whether and where it caught the ball, the moving reference), so
call `reset(worlds)` at the start of episodes, as `unn.evaluation.evaluate` does.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from unn.envs.catcher import BALL_RADIUS
from unn.envs.physics import BAR_RADIUS
from unn.robots.kinematics import bar_jacobian, bar_pose, bar_twist, inverse_kinematics
from unn.robots.spec import ArmSpec, resolve_arm

GRAVITY = 9.81
DT = 0.02
CONTACT_GAP = BALL_RADIUS + BAR_RADIUS
"""Distance from the bar's axis to the centre of a ball resting on it (m)."""


class CatcherOracle:
    """Scripted catcher controller for a batch of envs of one arm (see the module docstring).

    ``arm`` is an `ArmSpec` or a preset name (``"arm3"`` ... ``"arm6"``). The keyword arguments are
    the controller's tuning; the defaults are the ones measured on the evaluation presets.
    """

    def __init__(
        self,
        arm: ArmSpec | str | Path,
        n_heights: int = 10,
        slack: float = 0.08,
        lag: float = 0.06,
        joint_gain: float = 15.0,
        gain: float = 10.0,
        cushion_time: float = 0.1,
        cushion_speed: float = 1.0,
        ride_distance: float = 0.1,
        raise_speed: float = 0.3,
        rest_offset: float = 0.0,
        rest_tilt: float = 0.0,
        max_accel: float = 4.0,
        tilt_gains: tuple[float, float] = (2.0, 1.0),
        tilt_rate: float = 5.0,
        max_tilt: float = 0.35,
    ) -> None:
        self.arm = resolve_arm(arm)
        self.n = self.arm.n_joints
        self.slack = slack
        self.lag = lag
        self.joint_gain = joint_gain
        self.gain = gain
        self.cushion_time = cushion_time
        self.cushion_speed = cushion_speed
        self.ride_distance = ride_distance
        self.raise_speed = raise_speed
        self.rest_offset = rest_offset
        self.rest_tilt = rest_tilt
        self.max_accel = max_accel
        self.tilt_gains = tilt_gains
        self.tilt_rate = tilt_rate
        self.max_tilt = max_tilt
        # The bar is level when the last link points up, so a level bar at (x, y) puts the wrist
        # (the last link's joint) at (x, y - l_n): the other links must reach it.
        self.last_link = self.arm.link_lengths[-1]
        self.wrist_reach = self.arm.reach - self.last_link
        self.base = np.asarray(self.arm.base, dtype=np.float64)
        self.heights = self.base[1] + np.linspace(0.3, self.last_link + 0.9 * self.wrist_reach, n_heights)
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

    def _ensure_state(self, batch: int) -> dict[str, np.ndarray]:
        if self._state is None or self._state["caught"].shape[0] != batch:
            self._state = {
                "caught": np.zeros(batch, dtype=bool),
                "fresh": np.ones(batch, dtype=bool),  # first step of an episode
                "side": np.ones(batch),  # which side of the bar's centre the ball rests on
                "ref": np.zeros((batch, 2)),  # the holding phase's moving reference (x, y)
                "ref_v": np.zeros((batch, 2)),  # and its velocity
                "hold": np.zeros((batch, 2)),  # where the reference is heading
                "q_plan": np.zeros((batch, 3, len(self.heights), self.n)),  # IK warm starts
            }
        return self._state

    # ------------------------------------------------------------------ acting
    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """Joint velocity commands in [-1, 1], shape ``(B, n)``, for a batch of observations."""
        robot = np.asarray(obs["robot"], dtype=np.float64)
        task = np.asarray(obs["task"], dtype=np.float64)
        q, qdot = robot[:, : self.n], robot[:, self.n :]
        ball_p, ball_v, contact = task[:, 0:2], task[:, 2:4], task[:, 4] > 0.5
        state = self._ensure_state(q.shape[0])
        pose = bar_pose(self.arm, q)
        fresh = state["fresh"]
        if fresh.any():
            # Which side of the rest point the ball is aimed at (only matters with rest_offset).
            state["side"][fresh] = np.where(ball_v[fresh, 0] > 0, -1.0, 1.0)
            state["q_plan"][fresh] = self._seeds(q[fresh])

        bar_v = bar_twist(self.arm, q, qdot)
        newly = ~state["caught"] & (contact | self._resting(pose, ball_p, ball_v))
        if newly.any():
            state["ref"][newly] = pose[newly, :2]
            state["ref_v"][newly] = bar_v[newly, :2]
        state["caught"] |= newly

        command = inverse_kinematics(self.arm, q, self._hold_twist(pose, bar_v, ball_p, ball_v, state))
        # Planning is the expensive part: only for the envs still waiting for their ball.
        todo = np.flatnonzero(~state["caught"])
        if todo.size:
            command[todo] = self._catch_qdot(q[todo], pose[todo], ball_p[todo], ball_v[todo], todo, fresh.any())
        state["fresh"][:] = False
        return np.clip(command / self.arm.max_joint_speed, -1.0, 1.0).astype(np.float32)

    @staticmethod
    def _resting(pose: np.ndarray, ball_p: np.ndarray, ball_v: np.ndarray) -> np.ndarray:
        """Balls lying on the bar (slowly, just above it) even if the contact flag is off for a
        step: a small bounce must not send the controller back to catching."""
        rel = ball_p - pose[:, :2]
        return (np.abs(rel[:, 0]) < 0.1) & (rel[:, 1] > 0) & (rel[:, 1] < 0.1) & (np.abs(ball_v[:, 1]) < 1.5)

    # ------------------------------------------------------------------ catching
    def _catch_qdot(
        self, q: np.ndarray, pose: np.ndarray, ball_p: np.ndarray, ball_v: np.ndarray, envs: np.ndarray, fresh: bool
    ) -> np.ndarray:
        """Joint speeds that bring the bar of ``envs`` under the ball's predicted path, then cushion."""
        side = self._state["side"][envs]
        offset, tilt = side * self.rest_offset, side * self.rest_tilt
        t_hit, target, q_goal, self._state["q_plan"][envs] = self._plan(
            q, ball_p, ball_v, offset, tilt, self._state["q_plan"][envs], 12 if fresh else 4
        )
        # Far from the goal every joint runs at full speed on its own: the fastest way there under
        # per-joint speed limits (a Cartesian path would be limited by its slowest joint).
        qdot = np.clip(self.joint_gain * (q_goal - q), -self.arm.max_joint_speed, self.arm.max_joint_speed)
        # Close to impact and to the interception point: ride down under the ball, so it lands
        # softly where planned. (A bar still far away keeps its fastest, joint-space motion.)
        near = (t_hit < self.cushion_time) & (np.linalg.norm(target - pose[:, :2], axis=-1) < self.ride_distance)
        if near.any():
            gap = ball_p[:, 1] - CONTACT_GAP - pose[:, 1]
            twist = np.stack(
                [
                    ball_v[:, 0] + self.gain * (ball_p[:, 0] - offset - pose[:, 0]),
                    np.maximum(ball_v[:, 1], -self.cushion_speed) + self.gain * np.minimum(gap, 0.0),
                    self.gain * (tilt - pose[:, 2]),
                ],
                axis=-1,
            )
            qdot = np.where(near[:, None], inverse_kinematics(self.arm, q, twist), qdot)
        return qdot

    def _plan(
        self,
        q: np.ndarray,
        ball_p: np.ndarray,
        ball_v: np.ndarray,
        offset: np.ndarray,
        tilt: np.ndarray,
        q_plan: np.ndarray,
        iterations: int,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Choose where to intercept the ball.

        Returns the time to impact ``(B,)``, the bar's position ``(B, 2)`` and configuration
        ``(B, n)`` there, and the refined IK solutions ``(B, S, H, n)`` (every seed S, every
        height H) to start from next step.
        """
        h = self.heights[None, :]
        # The ball's centre reaches CONTACT_GAP above a bar at height h when (descending root)
        # y0 + vy t - g t^2 / 2 = h + CONTACT_GAP.
        drop = ball_p[:, 1:2] - (h + CONTACT_GAP)
        disc = ball_v[:, 1:2] ** 2 + 2.0 * GRAVITY * drop
        t_ball = np.where(drop > 0, (ball_v[:, 1:2] + np.sqrt(np.maximum(disc, 0.0))) / GRAVITY, -1.0)
        x_bar = ball_p[:, 0:1] + ball_v[:, 0:1] * t_ball - offset[:, None]
        goal = np.stack([x_bar, np.broadcast_to(h, x_bar.shape), np.broadcast_to(tilt[:, None], x_bar.shape)], axis=-1)
        q_plan, error = self._solve_ik(q_plan, np.broadcast_to(goal[:, None], q_plan.shape[:-1] + (3,)), iterations)
        # Joints move independently at full speed, so the slowest joint sets the arrival time;
        # of the seeds' solutions, take the quickest to reach.
        t_arm = np.abs(q_plan - q[:, None, None, :]).max(axis=-1) / self.arm.max_joint_speed + self.lag
        t_arm = np.where(error < 0.01, t_arm, np.inf)
        fastest = np.argmin(t_arm, axis=1)
        t_arm = np.take_along_axis(t_arm, fastest[:, None], axis=1)[:, 0]
        q_goal = np.take_along_axis(q_plan, fastest[:, None, :, None], axis=1)[:, 0]
        margin = np.where(np.isfinite(t_arm) & (t_ball > 0), t_ball - t_arm, -np.inf)
        in_time = margin > self.slack
        # Highest height in time, else the most slack (heights are increasing along axis 1).
        highest = h.shape[1] - 1 - np.argmax(in_time[:, ::-1], axis=1)
        k = np.where(in_time.any(axis=1), highest, np.argmax(margin, axis=1))
        rows = np.arange(q.shape[0])
        return t_ball[rows, k], goal[rows, k, :2], q_goal[rows, k], q_plan

    def _seeds(self, q: np.ndarray) -> np.ndarray:
        """IK starting points ``(B, S, H, n)``: the current configuration, and the arm leaning right
        or left with the other joints curling it back up (the two elbow postures)."""
        lean = np.array([np.pi / 4, 3 * np.pi / 4])
        rest = (np.pi / 2 - lean)[:, None] / max(self.n - 1, 1) * np.ones(self.n - 1)
        postures = np.concatenate([lean[:, None], rest], axis=-1)
        postures = np.clip(postures, self.arm.joint_lower, self.arm.joint_upper)
        seeds = np.concatenate([q[:, None], np.broadcast_to(postures, (q.shape[0],) + postures.shape)], axis=1)
        return np.repeat(seeds[:, :, None], len(self.heights), axis=2)

    def _solve_ik(self, start: np.ndarray, goal: np.ndarray, iterations: int) -> tuple[np.ndarray, np.ndarray]:
        """Configurations ``(B, H, n)`` putting the bar at each ``goal`` ``(B, H, 3)``.

        Damped Gauss-Newton from ``start`` (so the solution is a nearby one), clamped to the
        joint limits; also returns the remaining pose error ``(B, H)``.
        """
        lower, upper = np.asarray(self.arm.joint_lower), np.asarray(self.arm.joint_upper)
        sol = start.copy()
        # Aim at the goal orientation nearest to the current one (angles are unwrapped).
        goal = goal.copy()
        theta = bar_pose(self.arm, sol)[..., 2]
        goal[..., 2] = theta + _wrap(goal[..., 2] - theta)
        for _ in range(iterations):
            err = goal - bar_pose(self.arm, sol)
            jac = bar_jacobian(self.arm, sol)
            gram = jac @ np.swapaxes(jac, -1, -2) + 1e-3 * np.eye(3)
            delta = np.einsum("...ji,...j->...i", jac, np.linalg.solve(gram, err[..., None])[..., 0])
            sol = np.clip(sol + np.clip(delta, -0.5, 0.5), lower, upper)
        err = goal - bar_pose(self.arm, sol)
        return sol, np.linalg.norm(err[..., :2], axis=-1) + 0.1 * np.abs(err[..., 2])

    # ------------------------------------------------------------------ holding
    def _hold_point(self, x: np.ndarray) -> np.ndarray:
        """A holding position above the catch, high but well inside the workspace."""
        x = np.clip(x, self.base[0] - 0.3, self.base[0] + 0.3)
        rise = np.sqrt(np.maximum((0.8 * self.wrist_reach) ** 2 - (x - self.base[0]) ** 2, 0.0))
        return np.stack([x, self.base[1] + self.last_link + rise], axis=-1)

    def _hold_twist(
        self,
        pose: np.ndarray,
        bar_v: np.ndarray,
        ball_p: np.ndarray,
        ball_v: np.ndarray,
        state: dict[str, np.ndarray],
    ) -> np.ndarray:
        """Bar twist that lifts the caught ball slowly, tilting the bar to keep the ball in place."""
        # Ball position and speed along the bar, relative to it.
        u = np.stack([np.cos(pose[:, 2]), np.sin(pose[:, 2])], axis=-1)
        along = ((ball_p - pose[:, :2]) * u).sum(-1)
        # (Against the smooth reference velocity: the measured bar speed is too noisy to feed back.)
        speed = ((ball_v - state["ref_v"]) * u).sum(-1)
        # PD tilt law around the rest point ``side * rest_offset`` (the bar's centre by default):
        # a positive tilt raises the bar's +x end and rolls the ball towards -x. A nonzero
        # rest_offset / rest_tilt parks the ball against an obstacle on the bar instead.
        side = np.where(np.abs(along) > 0.02, np.sign(along), state["side"])
        state["side"] = side
        # The bar follows the ball sideways (a rolling ball is not left behind) while it rises.
        state["hold"] = self._hold_point(ball_p[:, 0] - side * self.rest_offset)
        self._advance_reference(state)
        kp, kd = self.tilt_gains
        tilt = side * self.rest_tilt + kp * (along - side * self.rest_offset) + kd * speed
        tilt = np.clip(tilt, -self.max_tilt, self.max_tilt)
        twist = np.zeros_like(pose)
        twist[:, :2] = state["ref_v"] + self.gain * (state["ref"] - pose[:, :2])
        twist[:, 2] = self.tilt_rate * (tilt - pose[:, 2])
        return twist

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
        state["ref_v"] += change * np.minimum(1.0, self.max_accel * DT / np.maximum(norm, 1e-9))
        state["ref"] += state["ref_v"] * DT


def _wrap(angle: np.ndarray) -> np.ndarray:
    """Angles reduced to [-pi, pi)."""
    return (angle + np.pi) % (2.0 * np.pi) - np.pi


def oracle_table(
    robots: Sequence[str] = ("arm3", "arm4", "arm5", "arm6"),
    presets: Sequence[int] | int | None = None,
    num_envs: int = 64,
) -> list[dict]:
    """Success counts of the oracle, `ZeroPolicy` and `RandomPolicy` on the catcher presets.

    One row per robot: ``robot, episodes, oracle, zero, random`` (successes) and
    ``oracle_mean_return``. ``presets`` is as in `unn.evaluation.evaluate` (all by default).
    """
    from unn.envs import CATCHER_ID
    from unn.evaluation import RandomPolicy, ZeroPolicy, evaluate

    rows = []
    for robot in robots:
        results = {
            name: evaluate(CATCHER_ID, policy, presets, num_envs=num_envs, robot=robot)
            for name, policy in (
                ("oracle", CatcherOracle(robot)),
                ("zero", ZeroPolicy()),
                ("random", RandomPolicy(seed=0)),
            )
        }
        rows.append(
            {
                "robot": robot,
                "episodes": int(results["oracle"].presets.size),
                "oracle": int(results["oracle"].success.sum()),
                "zero": int(results["zero"].success.sum()),
                "random": int(results["random"].success.sum()),
                "oracle_mean_return": float(results["oracle"].returns.mean()),
            }
        )
    return rows


__all__ = ["CatcherOracle", "oracle_table"]
