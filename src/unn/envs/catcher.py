"""The catcher task (paper, section IV-B): an arm catches a falling ball on its bar and lifts it."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pymunk

from unn.envs import presets as P
from unn.envs.base import MAX_EPISODE_STEPS, BatchedTask, TaskEnv, TaskVectorEnv, check_max_episode_steps
from unn.envs.changes import ArmChanges
from unn.envs.physics import (
    ANGLE,
    BAR_LENGTH,
    BAR_RADIUS,
    OMEGA,
    VX,
    VY,
    BatchedWorlds,
    PhysicsConfig,
    X,
    Y,
    add_object,
    arm_joint_state,
)
from unn.envs.render import Scene, draw_scene
from unn.robots.changes import RobotChange
from unn.robots.kinematics import BAR_ANGLE_OFFSET
from unn.robots.spec import ArmSpec, resolve_arm

BALL_RADIUS = 0.05
BALL_MASS = 0.1
BALL_ELASTICITY = 0.2
BALL_FRICTION = 0.9
FALL_HEIGHT = 0.25
"""The episode terminates when the ball's centre is below this height (m)."""
CONTACT_TOLERANCE = 0.005
"""Ball and bar touch when their surfaces are closer than this (m), about twice the solver's slop."""
SUCCESS_STEPS = 450
MAX_SPEED = 50.0
MAX_SPIN = 1000.0
"""A body faster than MAX_SPEED (m/s) or spinning faster than MAX_SPIN (rad/s) means the
simulation blew up; the episode ends."""


class CatcherTask(BatchedTask):
    """``n_worlds`` catcher episodes of one arm, stepped in one pymunk space.

    ``change`` (a `RobotChange`, a table of its fields, a TOML file or None) makes the simulated
    robot differ from ``arm``, the model it reports (`unn.robots.changes`).
    """

    n_presets = P.CATCHER_PRESETS
    version = 1
    """The env id's version: bump it with the dynamics, reward or observations."""
    task_obs = ("ball_x", "ball_y", "ball_vx", "ball_vy", "contact")
    """Names of the task observation's entries, in order."""

    def __init__(
        self,
        robot: str | Path | ArmSpec = "arm3",
        n_worlds: int = 1,
        max_episode_steps: int | None = MAX_EPISODE_STEPS,
        physics: PhysicsConfig | None = None,
        change: RobotChange | dict | str | Path | None = None,
    ) -> None:
        max_episode_steps = check_max_episode_steps(max_episode_steps)
        self.arm = resolve_arm(robot)
        self.arms = (self.arm,)
        self.n_worlds = n_worlds
        self.max_episode_steps = max_episode_steps
        self.changes = ArmChanges([self.arm], [change], n_worlds, max_episode_steps or MAX_EPISODE_STEPS)
        self.body_arm = self.changes.body_arms[0]
        """The arm the physics simulates: `arm` unless the change drifted its links."""
        if self.changes.history is not None:
            self.episode_arrays = ("command_history",)
        self.physics = (physics or PhysicsConfig()).for_arms([self.arm])
        n = self.arm.n_joints
        self.observation_space = gym.spaces.Dict(
            {
                "robot": gym.spaces.Box(-np.inf, np.inf, (2 * n,), np.float32),
                "task": gym.spaces.Box(
                    np.array([-np.inf] * 4 + [0.0], np.float32),
                    np.array([np.inf] * 4 + [1.0], np.float32),
                ),
            }
        )
        self.action_space = gym.spaces.Box(-1.0, 1.0, (n,), np.float32)
        self.worlds = BatchedWorlds(
            [self.body_arm], n_worlds, self._add_ball, self.physics, changes=self.changes.changes
        )
        # The bar tracker's lever: from the last link's centre of gravity to its bar (body frame).
        last = self.worlds.bodies[0][n - 1]
        self._bar_lever = np.array([self.body_arm.link_lengths[-1], 0.0]) - np.array(last.center_of_gravity)
        self.ball = n  # index of the ball among a world's bodies
        self.init_episodes()
        self._update(self.worlds.read())

    def _add_ball(self, space: pymunk.Space, offset: tuple[float, float]) -> list[pymunk.Body]:
        shape = lambda body: pymunk.Circle(body, BALL_RADIUS)  # noqa: E731  (a shape for add_object's body)
        return add_object(space, offset, shape, BALL_MASS, BALL_ELASTICITY, BALL_FRICTION)

    # ------------------------------------------------------------------ episodes
    def reset_worlds(self, worlds: np.ndarray, presets: list[int | None], rng: np.random.Generator) -> None:
        worlds = np.asarray(worlds, dtype=np.int64)
        if len(worlds) == self.n_worlds:
            self.worlds.build()  # a clean solver cache for every world
        q = P.draw_arm_start(self.arm, rng, len(worlds))
        ball = P.draw_ball(rng, len(worlds))
        for k, preset in enumerate(presets):
            if preset is not None:
                q[k], ball[k] = P.catcher_arm_start(self.arm, preset), P.catcher_ball(preset)
        self.worlds.set_arms(worlds, 0, q)
        self.worlds.set_bodies(worlds, self.ball, ball[:, :2], ball[:, 2:])
        self.changes.start(worlds)
        self.start_episodes(worlds)
        self._update(self.worlds.read())

    def change_robot(self, change: RobotChange | dict | str | Path | None) -> None:
        """The robot changes now, mid-episode, and stays so: `BatchedTask.change_robots` for one arm."""
        self.change_robots([change])

    @property
    def change(self) -> RobotChange | None:
        """The robot's change now (None: as built), whether made at construction or mid-episode."""
        return self.changes.changes[0]

    def step(self, actions: np.ndarray):
        self.worlds.step(self.changes.arriving(actions) * self.arm.max_joint_speed, self.q)
        self._update(self.worlds.read())
        height = self.state[:, self.ball, Y]
        reward, terminated, truncated = self.end_step(
            self.contact * height, self.contact, height < FALL_HEIGHT, blown_up(self.state)
        )
        return reward, terminated, truncated, self.last_info()

    def last_info(self) -> dict[str, np.ndarray]:
        return {
            "contact": self.contact.copy(),
            "held": self.held.copy(),
            "success": self.held > SUCCESS_STEPS,
            "physics_error": self.physics_error.copy(),
        }

    # ------------------------------------------------------------------ observations
    def _update(self, state: np.ndarray) -> None:
        self.state = state
        self.q, self.qdot = arm_joint_state(state, self.worlds.link_slices[0])
        self.bar = bar_frame(self.body_arm, state[:, self.arm.n_joints - 1])
        self.contact = touches_bar(self.bar, state[:, self.ball, X : Y + 1], BALL_RADIUS)

    def observe(self) -> dict[str, np.ndarray]:
        ball = self.state[:, self.ball]
        task = np.stack([ball[:, X], ball[:, Y], ball[:, VX], ball[:, VY], self.contact], axis=-1)
        robot = np.concatenate([self.changes.observed_angles(0, self.q), self.qdot], axis=-1)
        return {"robot": robot.astype(np.float32), "task": task.astype(np.float32)}

    @property
    def command_history(self) -> np.ndarray | None:
        """The commands still on their way to the motors (a delayed robot's episode state; None without delay)."""
        return self.changes.history

    def tracked_bar(self) -> np.ndarray:
        """The bar's true pose and twist, as an external tracker (a camera) measures them: ``(W, 6)``,
        ``x, y, theta, vx, vy, omega`` (theta in the kinematics' convention, unwrapped).

        Read from the physics, not from a model: what self-supervised bases are fitted to.
        """
        last = self.state[:, self.arm.n_joints - 1]
        phi, omega = last[:, ANGLE], last[:, OMEGA]
        cos, sin = np.cos(phi), np.sin(phi)
        lever = self._bar_lever
        rx, ry = cos * lever[0] - sin * lever[1], sin * lever[0] + cos * lever[1]
        # The bar centre's velocity: the centre of gravity's plus omega x (bar - centre of gravity).
        vx, vy = last[:, VX] - omega * ry, last[:, VY] + omega * rx
        return np.stack([self.bar[:, 0], self.bar[:, 1], phi + BAR_ANGLE_OFFSET, vx, vy, omega], axis=-1)

    def frame(self, world: int, size: int) -> np.ndarray:
        scene = Scene(
            arms=[(self.body_arm, self.q[world])], balls=[(self.state[world, self.ball, X : Y + 1], BALL_RADIUS)]
        )
        return draw_scene(scene, size)


_SPEED_LIMITS = np.array([MAX_SPEED, MAX_SPEED, MAX_SPIN])
"""Limits of the state columns VX, VY, OMEGA, in that order."""
assert (VY, OMEGA) == (VX + 1, VX + 2), "blown_up reads VX, VY, OMEGA as one slice of adjacent columns"


def blown_up(state: np.ndarray) -> np.ndarray:
    """Worlds whose body states ``(W, B, 6)`` are not finite or move impossibly fast."""
    too_fast = (np.abs(state[..., VX : OMEGA + 1]) > _SPEED_LIMITS).any(axis=(1, 2))
    return ~np.isfinite(state).all(axis=(1, 2)) | too_fast


def bar_frame(arm: ArmSpec, last_link: np.ndarray) -> np.ndarray:
    """Bar centre and direction ``(W, 4)``: x, y, ux, uy, from the last link's body states."""
    phi = last_link[:, ANGLE]
    cos, sin = np.cos(phi), np.sin(phi)
    length = arm.link_lengths[-1]
    return np.stack([last_link[:, X] + length * cos, last_link[:, Y] + length * sin, -sin, cos], axis=-1)


def touches_bar(bar: np.ndarray, point: np.ndarray, radius: float) -> np.ndarray:
    """Whether a disc of ``radius`` at ``point`` touches each bar ``(W, 4)``, within the tolerance."""
    d = point - bar[:, :2]
    along = np.clip((d * bar[:, 2:]).sum(-1), -BAR_LENGTH / 2, BAR_LENGTH / 2)
    off = d - along[:, None] * bar[:, 2:]
    gap = np.sqrt((off * off).sum(-1))  # np.linalg.norm's own arithmetic, without its overhead
    return gap <= radius + BAR_RADIUS + CONTACT_TOLERANCE


class CatcherEnv(TaskEnv):
    """## Description

    The paper's *catcher* (Mounsif et al., section IV-B). A planar arm of `n` revolute joints
    stands on a fixed base at the origin; a bar of 0.3 m is fixed on its tip, perpendicular to
    the last link. A ball of radius 0.05 m falls from 2.2-2.6 m with an initial velocity. The
    arm must catch the ball on the bar and raise it as high as it can. Links are dynamic pymunk
    bodies; each joint is driven by a velocity motor whose torque is limited, so commands are
    tracked only approximately.

    ## Action space

    `Box(-1, 1, (n,), float32)`: joint velocity commands, scaled by the arm's
    `max_joint_speed` (rad/s). Out-of-range actions are clipped; NaN or inf raises `ValueError`.

    ## Observation space

    `Dict(robot=Box(2n), task=Box(5))`, float32, in the task frame (m, rad, s):

    | key   | index      | meaning                                             |
    |-------|------------|-----------------------------------------------------|
    | robot | 0 .. n-1   | joint angles q (joint 1 from the x axis, others relative) |
    | robot | n .. 2n-1  | joint velocities                                    |
    | task  | 0, 1       | ball position x, y                                  |
    | task  | 2, 3       | ball velocity vx, vy                                |
    | task  | 4          | contact flag (1 while ball and bar touch)           |

    ## Rewards

    `contact x h` per step, `h` the ball's height (m).

    ## Starting state

    A random arm configuration (link 1 between 0.5 and pi - 0.5 rad, each of the n - 1 other
    joints within +-2 / (n - 1) rad, so every arm bends by up to 2 rad in all) and a ball at
    x in [-0.35, 0.35], y in [2.2, 2.6] with vx, vy in [-0.5, 0.5] m/s.
    `reset(options={"preset": i})`, `0 <= i < 2000`, starts evaluation preset `i` instead.

    ## Episode end

    Terminates when the ball falls below 0.25 m (or the physics blows up:
    `info["physics_error"]`); truncates after 500 steps of 0.02 s: the registered spec's
    `max_episode_steps`, applied by `gym.make` as a `TimeLimit` (`gym.make(..., max_episode_steps=N)`
    changes it, `-1` removes it) and passed by `gym.make_vec` to the native vector env. The class
    itself has no limit unless given `max_episode_steps`, so the limit is applied once.
    `info` carries `contact`, `held` (steps in contact so far) and `success` (`held > 450`,
    the paper's success criterion).

    ## Arguments

    `gym.make("unn/Catcher-v1", robot="arm5")`: `robot` is a preset name (`arm3`...`arm6`),
    a path to a TOML arm file, or an `ArmSpec`. `render_mode="rgb_array"`, `physics=PhysicsConfig(...)`.
    `change=RobotChange(torque_loss={1: 0.6})` (or a TOML file with a `[change]` table, or a dict)
    simulates a changed robot: weaker motors, locked joints, friction, a payload, drifted links,
    encoder offsets, an actuation delay (`unn.robots.changes`). The observation keeps its layout;
    the presets stay the same episodes (ball and start configuration of the nominal arm).

    ## Version history

    * v0: first version (physics dt 5 ms, 4 substeps per 20 ms step; presets version 3: ball
      from 2.2-2.6 m, arm starts sharing a 2 rad total bend).
    * v1: physics substeps and solver iterations grow with the longest arm's number of joints
      (4 x 10 for arm3, 8 x 20 for arm6; `PhysicsConfig`) so that long arms follow their
      joint-speed commands and stay free of tunnelling; arm3's dynamics are unchanged.
    """

    def __init__(
        self,
        robot: str | Path | ArmSpec = "arm3",
        max_episode_steps: int | None = None,
        render_mode: str | None = None,
        physics: PhysicsConfig | None = None,
        change: RobotChange | dict | str | Path | None = None,
    ) -> None:
        super().__init__(CatcherTask(robot, 1, max_episode_steps, physics, change), render_mode)


class CatcherVectorEnv(TaskVectorEnv):
    """Many catcher episodes in one process, the native vector form of `CatcherEnv`.

    `gym.make_vec("unn/Catcher-v1", num_envs=64, vectorization_mode="vector_entry_point",
    robot="arm3")`. All sub-envs share one arm. A full `reset` rebuilds the pymunk space, so
    each sub-env starts exactly as `CatcherEnv` would; an autoreset sub-env keeps the solver's
    warm-starting impulses of its previous episode for one substep.
    """

    def __init__(
        self,
        num_envs: int = 1,
        robot: str | Path | ArmSpec = "arm3",
        max_episode_steps: int | None = MAX_EPISODE_STEPS,
        autoreset_mode: str = "NextStep",
        render_mode: str | None = None,
        physics: PhysicsConfig | None = None,
        change: RobotChange | dict | str | Path | None = None,
    ) -> None:
        task = CatcherTask(robot, num_envs, max_episode_steps, physics, change)
        super().__init__(task, autoreset_mode, render_mode)
