"""The double-catcher task (paper, section IV-D): two arms catch a falling beam and carry it to a target."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

import gymnasium as gym
import numpy as np
import pymunk

from unn.envs import presets as P
from unn.envs.base import MAX_EPISODE_STEPS, BatchedTask, TaskEnv, TaskVectorEnv, check_max_episode_steps
from unn.envs.catcher import CONTACT_TOLERANCE, bar_frame, blown_up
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
from unn.robots.kinematics import wrap_angle
from unn.robots.spec import ArmSpec, resolve_arm

ARM_BASES = ((-0.6, 0.0), (0.6, 0.0))
"""Base of the arm in slot 0 (left) and slot 1 (right), task frame (m)."""
BEAM_LENGTH = 0.8
BEAM_RADIUS = 0.02
BEAM_MASS = 0.3
BEAM_ELASTICITY = 0.1
BEAM_FRICTION = 0.9
FALL_HEIGHT = 0.25
"""The episode terminates when the beam's centre is below this height (m)."""
D_MIN = 0.05
"""Floor of d_pos + d_ori in the reward, so that d = 1 / max(d_pos + d_ori, D_MIN) <= 20."""
MASK_POSITION = 0.5
MASK_ANGLE = 0.6
"""The distance mask d_m is 1 while d_pos < MASK_POSITION (m) and d_ori < MASK_ANGLE (rad)."""
CURRICULUM_LIFT = 0.35
"""At curriculum level 0 the drawn targets are this much higher (m): about where the bars catch the beam
(0.3-0.4 m above the target on average, `benchmarks/double_catcher_failures.py`), so that holding it
still already pays and carrying it down is learned a few centimetres at a time as the level rises."""
SUCCESS_STEPS = 450
SUCCESS_POSITION = 0.1
SUCCESS_ANGLE = 0.15
"""Success: both arms held the beam for more than SUCCESS_STEPS steps and it ends within
SUCCESS_POSITION (m) and SUCCESS_ANGLE (rad) of the target."""


def place_arms(robots: Sequence[str | Path | ArmSpec]) -> tuple[ArmSpec, ArmSpec]:
    """The two arms of a double-catcher, each resolved and moved onto its slot's base."""
    if isinstance(robots, (str, Path, ArmSpec)) or len(robots) != 2:
        raise ValueError(f"robots must be a pair (left arm, right arm), got {robots!r}")
    left, right = (dataclasses.replace(resolve_arm(r), base=b) for r, b in zip(robots, ARM_BASES, strict=True))
    return left, right


def point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from points ``p`` to segments ``[a, b]``, all ``(..., 2)``: ``(...)``."""
    ab = b - a
    t = np.clip(((p - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
    return np.linalg.norm(p - a - t[..., None] * ab, axis=-1)


def segment_distance(a0: np.ndarray, a1: np.ndarray, b0: np.ndarray, b1: np.ndarray) -> np.ndarray:
    """Distance between segments ``[a0, a1]`` and ``[b0, b1]``, all ``(..., 2)``: ``(...)``.

    Crossing segments are at distance 0; otherwise the closest pair of points has an end point of
    one of the two segments in it.
    """

    def cross(u, v):
        return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]

    da, db = a1 - a0, b1 - b0
    crossing = (cross(da, b0 - a0) * cross(da, b1 - a0) < 0) & (cross(db, a0 - b0) * cross(db, a1 - b0) < 0)
    ends = np.stack(
        [
            point_segment_distance(a0, b0, b1),
            point_segment_distance(a1, b0, b1),
            point_segment_distance(b0, a0, a1),
            point_segment_distance(b1, a0, a1),
        ]
    ).min(axis=0)
    return np.where(crossing, 0.0, ends)


def beam_ends(pose: np.ndarray, length: float = BEAM_LENGTH) -> tuple[np.ndarray, np.ndarray]:
    """End points of bars or beams of ``length`` at poses ``(..., 3)``: two ``(..., 2)`` arrays."""
    half = 0.5 * length * np.stack([np.cos(pose[..., 2]), np.sin(pose[..., 2])], axis=-1)
    return pose[..., :2] - half, pose[..., :2] + half


def touches_beam(bar: np.ndarray, beam: np.ndarray) -> np.ndarray:
    """Whether each effector ``(W, 4)`` (`bar_frame`) touches the beam at pose ``(W, 3)``.

    Only the bars touch the beam (the links sit behind their plane, see physics.OBJECT_FILTER).
    """
    b0, b1 = beam_ends(beam)
    half = 0.5 * BAR_LENGTH * bar[:, 2:]
    on_bar = segment_distance(bar[:, :2] - half, bar[:, :2] + half, b0, b1)
    return on_bar <= BEAM_RADIUS + BAR_RADIUS + CONTACT_TOLERANCE


def target_errors(beam: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(d_pos, d_ori)``: distance (m) and absolute wrapped angle (rad) from beam poses to targets."""
    d_pos = np.linalg.norm(beam[..., :2] - target[..., :2], axis=-1)
    d_ori = np.abs(wrap_angle(beam[..., 2] - target[..., 2]))
    return d_pos, d_ori


def beam_potential(obs: dict[str, np.ndarray]) -> np.ndarray:
    """A potential for reward shaping (`unn.algorithm.ppo.PPOConfig.shaping`), from observations
    ``{"task": (N, 13), ...}``: ``max(0, D - d_pos - d_ori)`` while both bars hold the beam, with
    ``D = MASK_POSITION + MASK_ANGLE``, and 0 otherwise. It grows as a held beam nears its target
    and is the same, 0, for a beam in free fall and after a fall (the episode's end), so shaping
    pays for carrying the beam, not for letting it drop (a potential of the distance alone did)."""
    task = np.asarray(obs["task"], dtype=np.float64)
    beam = np.stack([task[:, 0], task[:, 1], np.arctan2(task[:, 3], task[:, 2])], axis=-1)
    target = np.stack([task[:, 7], task[:, 8], np.arctan2(task[:, 10], task[:, 9])], axis=-1)
    d_pos, d_ori = target_errors(beam, target)
    held = (task[:, 11] > 0.5) & (task[:, 12] > 0.5)
    return np.where(held, np.maximum(0.0, MASK_POSITION + MASK_ANGLE - d_pos - d_ori), 0.0)


def double_catcher_reward(
    contact_0: np.ndarray, contact_1: np.ndarray, beam: np.ndarray, target: np.ndarray
) -> np.ndarray:
    """The paper's ``c1 * c2 * d_m * d`` with ``d = 1 / max(d_pos + d_ori, D_MIN)``."""
    d_pos, d_ori = target_errors(beam, target)
    mask = (d_pos < MASK_POSITION) & (d_ori < MASK_ANGLE)
    return contact_0 * contact_1 * mask / np.maximum(d_pos + d_ori, D_MIN)


class DoubleCatcherTask(BatchedTask):
    """``n_worlds`` double-catcher episodes of one pair of arms, stepped in one pymunk space.

    ``change`` is None or a pair: a `RobotChange` (or table, or TOML file) or None per arm.
    """

    n_presets = P.DOUBLE_CATCHER_PRESETS
    version = 1
    """The env id's version: bump it with the dynamics, reward or observations."""
    task_obs = (
        "beam_x", "beam_y", "beam_cos", "beam_sin", "beam_vx", "beam_vy", "beam_omega",
        "target_x", "target_y", "target_cos", "target_sin", "contact_0", "contact_1",
    )  # fmt: skip
    """Names of the task observation's entries, in order."""
    episode_arrays: tuple[str, ...] = ("target",)
    """The target pose drawn at the start of each episode is part of the episode's state."""
    has_curriculum = True
    """Below level 1 the drawn targets are lifted by (1 - level) x CURRICULUM_LIFT."""

    def __init__(
        self,
        robots: Sequence[str | Path | ArmSpec] = ("arm3", "arm4"),
        n_worlds: int = 1,
        max_episode_steps: int | None = MAX_EPISODE_STEPS,
        physics: PhysicsConfig | None = None,
        change: Sequence[RobotChange | dict | str | Path | None] | None = None,
    ) -> None:
        max_episode_steps = check_max_episode_steps(max_episode_steps)
        self.arms = place_arms(robots)
        self.n_worlds = n_worlds
        self.max_episode_steps = max_episode_steps
        if change is not None and (isinstance(change, (str, Path, RobotChange, dict)) or len(change) != 2):
            raise ValueError(f"change must be a pair (left arm's, right arm's; None for unchanged), got {change!r}")
        self.changes = ArmChanges(self.arms, change, n_worlds, max_episode_steps or MAX_EPISODE_STEPS)
        self.body_arms = self.changes.body_arms
        """The arms the physics simulates: `arms` unless a change drifted their links."""
        if self.changes.history is not None:
            self.episode_arrays = ("target", "command_history")
        self.physics = (physics or PhysicsConfig()).for_arms(self.arms)
        n0, n1 = (arm.n_joints for arm in self.arms)
        self.observation_space = gym.spaces.Dict(
            {
                "robot_0": gym.spaces.Box(-np.inf, np.inf, (2 * n0,), np.float32),
                "robot_1": gym.spaces.Box(-np.inf, np.inf, (2 * n1,), np.float32),
                "task": gym.spaces.Box(
                    np.array(
                        [-np.inf, -np.inf, -1, -1, -np.inf, -np.inf, -np.inf, -np.inf, -np.inf, -1, -1, 0, 0],
                        np.float32,
                    ),
                    np.array([np.inf, np.inf, 1, 1, np.inf, np.inf, np.inf, np.inf, np.inf, 1, 1, 1, 1], np.float32),
                ),
            }
        )
        self.action_space = gym.spaces.Box(-1.0, 1.0, (n0 + n1,), np.float32)
        self.joint_speed = np.array([self.arms[0].max_joint_speed] * n0 + [self.arms[1].max_joint_speed] * n1)
        self.worlds = BatchedWorlds(
            self.body_arms, n_worlds, self._add_beam, self.physics, space_per_world=True, changes=self.changes.changes
        )
        self.beam = n0 + n1  # index of the beam among a world's bodies
        self.target = np.zeros((n_worlds, 3))
        self.init_episodes()
        self._update(self.worlds.read())

    def _add_beam(self, space: pymunk.Space, offset: tuple[float, float]) -> list[pymunk.Body]:
        ends = (-BEAM_LENGTH / 2, 0.0), (BEAM_LENGTH / 2, 0.0)
        shape = lambda body: pymunk.Segment(body, *ends, BEAM_RADIUS)  # noqa: E731  (a shape for add_object's body)
        return add_object(space, offset, shape, BEAM_MASS, BEAM_ELASTICITY, BEAM_FRICTION)

    # ------------------------------------------------------------------ episodes
    def reset_worlds(self, worlds: np.ndarray, presets: list[int | None], rng: np.random.Generator) -> None:
        worlds = np.asarray(worlds, dtype=np.int64)
        if len(worlds) == self.n_worlds:
            self.worlds.build()  # a clean solver cache for every world
        q = [P.draw_arm_start(arm, rng, len(worlds)) for arm in self.arms]
        beam = P.draw_beam(rng, len(worlds))
        target = P.draw_target(rng, len(worlds))
        target[:, 1] += (1.0 - self.curriculum_level) * CURRICULUM_LIFT
        for k, preset in enumerate(presets):
            if preset is not None:
                beam[k], target[k] = P.double_catcher_start(preset)
                for slot, arm in enumerate(self.arms):
                    q[slot][k] = P.double_catcher_arm_start(arm, preset, slot)
        for slot in range(2):
            self.worlds.set_arms(worlds, slot, q[slot])
        self.worlds.set_bodies(worlds, self.beam, beam[:, :2], beam[:, 3:5], beam[:, 2], beam[:, 5])
        self.target[worlds] = target
        self.changes.start(worlds)
        self.start_episodes(worlds)
        self._update(self.worlds.read())

    def step(self, actions: np.ndarray):
        q = np.concatenate([q for q, _ in self.joints], axis=-1)
        self.worlds.step(self.changes.arriving(actions) * self.joint_speed, q)
        self._update(self.worlds.read())
        reward = double_catcher_reward(self.contact[0], self.contact[1], self.beam_pose, self.target)
        fallen = self.state[:, self.beam, Y] < FALL_HEIGHT
        reward, terminated, truncated = self.end_step(
            reward, self.contact[0] & self.contact[1], fallen, blown_up(self.state)
        )
        return reward, terminated, truncated, self.last_info()

    def last_info(self) -> dict[str, np.ndarray]:
        d_pos, d_ori = target_errors(self.beam_pose, self.target)
        near = (d_pos < SUCCESS_POSITION) & (d_ori < SUCCESS_ANGLE)
        return {
            "contact_0": self.contact[0].copy(),
            "contact_1": self.contact[1].copy(),
            "held": self.held.copy(),
            "success": (self.held > SUCCESS_STEPS) & near & ~self.physics_error,
            "physics_error": self.physics_error.copy(),
        }

    # ------------------------------------------------------------------ observations
    def _update(self, state: np.ndarray) -> None:
        self.state = state
        self.joints = [arm_joint_state(state, s) for s in self.worlds.link_slices]
        self.beam_pose = state[:, self.beam][:, [X, Y, ANGLE]]
        self.bars = [
            bar_frame(arm, state[:, s.stop - 1]) for arm, s in zip(self.body_arms, self.worlds.link_slices, strict=True)
        ]
        self.contact = [touches_beam(bar, self.beam_pose) for bar in self.bars]

    def observe(self) -> dict[str, np.ndarray]:
        beam = self.state[:, self.beam]
        theta, target_theta = beam[:, ANGLE], self.target[:, 2]
        task = np.stack(
            [
                beam[:, X],
                beam[:, Y],
                np.cos(theta),
                np.sin(theta),
                beam[:, VX],
                beam[:, VY],
                beam[:, OMEGA],
                self.target[:, 0],
                self.target[:, 1],
                np.cos(target_theta),
                np.sin(target_theta),
                self.contact[0],
                self.contact[1],
            ],
            axis=-1,
        )
        obs = {
            f"robot_{k}": np.concatenate([self.changes.observed_angles(k, q), qdot], axis=-1).astype(np.float32)
            for k, (q, qdot) in enumerate(self.joints)
        }
        obs["task"] = task.astype(np.float32)
        return obs

    def frame(self, world: int, size: int) -> np.ndarray:
        scene = Scene(
            arms=[(arm, q[world]) for arm, (q, _) in zip(self.body_arms, self.joints, strict=True)],
            beams=[(self.beam_pose[world], BEAM_LENGTH, BEAM_RADIUS)],
            target=(self.target[world], BEAM_LENGTH),
            view=(-1.9, 1.9, -0.3, 3.5),
        )
        return draw_scene(scene, size)

    @property
    def command_history(self) -> np.ndarray | None:
        """The commands still on their way to the motors (a delayed robot's episode state; None without delay)."""
        return self.changes.history


class DoubleCatcherEnv(TaskEnv):
    """## Description

    The paper's *double-catcher* (Mounsif et al., section IV-D). Two planar arms stand on fixed
    bases at (-0.6, 0) and (+0.6, 0) m; each may have any structure (`n_0` and `n_1` joints) and
    carries a 0.3 m bar on its tip, perpendicular to its last link, as in the catcher. A rigid
    beam (0.8 m long, radius 0.02 m, 0.3 kg) falls from about 2 m between them, slightly tilted
    and with a small initial velocity. Both arms must catch it on their bars and carry it to a
    target pose (x, y, theta) drawn at the start of each episode. Links are dynamic pymunk
    bodies driven by torque-limited velocity motors.

    ## Action space

    `Box(-1, 1, (n_0 + n_1,), float32)`: joint velocity commands of arm 0 then arm 1, each scaled
    by its arm's `max_joint_speed` (rad/s). Out-of-range actions are clipped; NaN or inf raises
    `ValueError`.

    ## Observation space

    `Dict(robot_0=Box(2 n_0), robot_1=Box(2 n_1), task=Box(13))`, float32, task frame (m, rad, s):

    | key     | index          | meaning                                               |
    |---------|----------------|-------------------------------------------------------|
    | robot_k | 0 .. n_k-1     | joint angles of arm k (joint 1 from the x axis, others relative) |
    | robot_k | n_k .. 2n_k-1  | joint velocities of arm k                             |
    | task    | 0, 1           | beam centre x, y                                      |
    | task    | 2, 3           | cos theta, sin theta of the beam's orientation        |
    | task    | 4, 5, 6        | beam velocity vx, vy and angular velocity omega       |
    | task    | 7, 8           | target x, y                                           |
    | task    | 9, 10          | cos, sin of the target orientation                    |
    | task    | 11, 12         | contact flags c_0, c_1 (1 while arm k's effector touches the beam) |

    The robot observations do not depend on the bases, so a notice sees the same layout in
    either slot. Only the bars touch the beam; the arms' links pass through it and through each
    other (they sit behind the bars' plane).

    ## Rewards

    `c_0 x c_1 x d_m x d` per step, with `d_pos` the distance (m) from the beam's centre to the
    target's, `d_ori` the wrapped angle between them (rad, in [0, pi]),
    `d = 1 / max(d_pos + d_ori, 0.05)` (bounded by 20 so that it stays finite at the target) and
    `d_m = 1` while `d_pos < 0.5` and `d_ori < 0.6`, else 0.

    ## Starting state

    Each arm in a random configuration drawn as the catcher's (link 1 between 0.5 and pi - 0.5 rad,
    each of the n - 1 other joints within +-2 / (n - 1) rad). The beam at x in [-0.1, 0.1],
    y in [2.4, 2.7], theta in [-0.15, 0.15] with vx, vy in [-0.3, 0.3] m/s and omega in
    [-0.3, 0.3] rad/s. The target at x in [-0.2, 0.2],
    y in [0.6, 1.0], theta in [-0.35, 0.35]. `reset(options={"preset": i})`, `0 <= i < 1500`,
    starts evaluation preset `i`: its beam and target are the same for every pair of robots.
    A training curriculum (`env.unwrapped.set_curriculum(level)`, `TrainConfig.curriculum_steps`)
    lifts the drawn targets by (1 - level) x 0.35 m; presets are never lifted.

    ## Episode end

    Terminates when the beam's centre falls below 0.25 m (or the physics blows up:
    `info["physics_error"]`); truncates after 500 steps of 0.02 s: the registered spec's
    `max_episode_steps`, applied by `gym.make` as a `TimeLimit` (`gym.make(..., max_episode_steps=N)`
    changes it, `-1` removes it) and passed by `gym.make_vec` to the native vector env. The class
    itself has no limit unless given `max_episode_steps`, so the limit is applied once.
    `info` carries `contact_0`, `contact_1`, `held` (steps so far with both contacts) and
    `success`: `held > 450` and the beam within 0.1 m and 0.15 rad of the target now (read it at
    the episode's end).

    ## Arguments

    `gym.make("unn/DoubleCatcher-v1", robots=("arm3", "arm4"))`: `robots` is a pair of preset
    names (`arm3`...`arm6`), TOML arm files or `ArmSpec`s (left, right; each arm's own `base` is
    replaced by its slot's). `render_mode="rgb_array"`,
    `physics=PhysicsConfig(...)`. `change=(RobotChange(...), None)` changes the left, right or both
    robots (`unn.robots.changes`; a `[change]` TOML file or a dict per robot also works).

    ## Version history

    * v0: first version (physics dt 5 ms, 4 substeps per 20 ms step; presets version 1).
    * v1: physics substeps and solver iterations grow with the longest arm's number of joints
      (4 x 10 for arm3, 8 x 20 for arm6; `PhysicsConfig`) so that long arms follow their
      joint-speed commands and stay free of tunnelling; arm3's dynamics are unchanged.
    """

    def __init__(
        self,
        robots: Sequence[str | Path | ArmSpec] = ("arm3", "arm4"),
        max_episode_steps: int | None = None,
        render_mode: str | None = None,
        physics: PhysicsConfig | None = None,
        change: Sequence[RobotChange | dict | str | Path | None] | None = None,
    ) -> None:
        super().__init__(DoubleCatcherTask(robots, 1, max_episode_steps, physics, change), render_mode)


class DoubleCatcherVectorEnv(TaskVectorEnv):
    """Many double-catcher episodes in one process, the native vector form of `DoubleCatcherEnv`.

    `gym.make_vec("unn/DoubleCatcher-v1", num_envs=64, vectorization_mode="vector_entry_point",
    robots=("arm3", "arm4"))`. All sub-envs share one pair of arms. A full `reset` rebuilds the
    pymunk space, so each sub-env starts exactly as `DoubleCatcherEnv` would; an autoreset
    sub-env keeps the solver's warm-starting impulses of its previous episode for one substep.
    """

    def __init__(
        self,
        num_envs: int = 1,
        robots: Sequence[str | Path | ArmSpec] = ("arm3", "arm4"),
        max_episode_steps: int | None = MAX_EPISODE_STEPS,
        autoreset_mode: str = "NextStep",
        render_mode: str | None = None,
        physics: PhysicsConfig | None = None,
        change: Sequence[RobotChange | dict | str | Path | None] | None = None,
    ) -> None:
        task = DoubleCatcherTask(robots, num_envs, max_episode_steps, physics, change)
        super().__init__(task, autoreset_mode, render_mode)
