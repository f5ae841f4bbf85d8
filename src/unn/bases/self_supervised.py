"""Type S bases: fitted from the robot's own motion, with no task reward and no analytical model.

The B recipe with data in place of the formulas. The robot babbles: it sends random smooth
joint-speed commands (`babble`) while an external tracker (a camera; here the bar's true pose
and twist read from the physics, `CatcherTask.tracked_bar`) measures its bar. From that log:

* the input base (`SelfSupervisedInputBase`) is B's forward model — a network from the observed
  joint angles to the bar pose, whose time derivative along the observed joint speeds is the bar
  twist — fitted to the tracked poses instead of to forward kinematics;
* the output base (`SelfSupervisedOutputBase`) learns the robot's measured forward response, a
  Jacobian ``M(q)`` with ``twist(t + 1) ~ M(q) command``, and inverts it with A's inverse
  kinematics. It inverts the *measured* behaviour: weak motors, friction, a payload, drifted links,
  offset encoders are inside it. An actuation delay is measured first (`measured_latency`: the lag
  at which commands best explain the joint speeds) and the command paired with a twist is the one
  sent that many steps before. On a delayed robot the base also compensates the delay, as a Smith
  predictor does: it remembers the commands it sent that are still in flight, predicts the joint
  state at which the command it chooses now will arrive (per-joint gains fitted on the same log,
  `unn.bases.prediction`) and solves the inverse kinematics there; the policy gives the
  robot's input base that predicted state too (`predicted_observation`), so the notice instructs
  for where the bar will be. With no delay measured the base is stateless, as before.

What the fit knows of the robot beyond the log: its joint count, joint ranges and top speed
(from its datasheet, `ArmSpec`), used to scale inputs and keep the babbling inside the ranges.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, cast

import gymnasium as gym
import numpy as np
import torch

from unn.bases.interface import FEATURES, INSTRUCTION, split_robot_obs
from unn.bases.learned import JacobianOutputBase, LearnedInputBase, regress, rmse
from unn.bases.prediction import CommandsInFlight, datasheet_gains, fit_joint_gains, predicted_joint_state
from unn.envs.physics import PhysicsConfig
from unn.robots.changes import RobotChange
from unn.robots.spec import ArmSpec

MAX_LATENCY = 10
"""Longest actuation delay `measured_latency` looks for (control steps)."""
HELD_OUT = 0.1
"""Fraction of the babbling worlds kept out of the fit to measure its error."""


@dataclass(frozen=True)
class BabblingConfig:
    """Motor babbling: independent Ornstein-Uhlenbeck joint-speed commands in every world."""

    samples: int = 32_768
    """Transitions to log (env steps summed over the worlds); robot time is samples x 0.02 s."""
    num_envs: int = 64
    """Worlds babbling at once."""
    time_constant: float = 0.3
    """Correlation time of the commands (s): smooth, but several changes per second."""
    limit_margin: float = 0.3
    """A command towards a joint limit closer than this (rad) is reversed, keeping motion inside the ranges."""
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("samples", "num_envs"):
            if not 1 <= getattr(self, name) <= 10_000_000:
                raise ValueError(f"BabblingConfig.{name} must be in 1 .. 10,000,000, got {getattr(self, name)}")
        if not self.time_constant > 0:
            raise ValueError(f"BabblingConfig.time_constant must be > 0 s, got {self.time_constant}")


@dataclass
class MotionLog:
    """What babbling recorded, step-major: arrays ``(T + 1, W, ...)`` of states, ``(T, W, ...)`` of commands."""

    robot_obs: np.ndarray
    """Observed ``[q, qdot]`` (through the encoders, offsets and all)."""
    bar: np.ndarray
    """Tracked bar ``x, y, theta, vx, vy, omega``."""
    command: np.ndarray
    """Actions sent, in [-1, 1]."""
    ended: np.ndarray
    """``ended[t]``: the episode ended at step t (the next state is a new episode's start)."""
    episode_step: np.ndarray
    """Steps since the episode started, for every state."""
    dt: float
    """Control period (s)."""
    seconds: float = 0.0
    """Wall time of the babbling."""

    @property
    def samples(self) -> int:
        return int(self.command.shape[0] * self.command.shape[1])

    @property
    def robot_seconds(self) -> float:
        """How long the robot babbled, summed over the worlds (s)."""
        return self.samples * self.dt


def babble(arm: ArmSpec, change: RobotChange | None = None, config: BabblingConfig | None = None) -> MotionLog:
    """Let ``arm`` (with ``change`` applied) babble in the catcher env and log what the tracker sees.

    The ball keeps falling and the episodes keep restarting from random configurations (a robot
    homing at random poses): transitions across a restart are marked in `MotionLog.ended`.
    """
    from unn.envs import CATCHER_ID, CatcherTask
    from unn.envs.base import native_env

    config = config or BabblingConfig()
    n, worlds = arm.n_joints, config.num_envs
    steps = -(-config.samples // worlds)
    env = gym.make_vec(
        CATCHER_ID,
        num_envs=worlds,
        vectorization_mode="vector_entry_point",
        autoreset_mode="SameStep",
        robot=arm,
        change=change,
    )
    task = cast(CatcherTask, native_env(env).task)  # CATCHER_ID's task
    dt = task.physics.dt
    rng = np.random.default_rng(config.seed)
    obs, _ = env.reset(seed=config.seed)
    robot_obs = np.zeros((steps + 1, worlds, 2 * n))
    bar = np.zeros((steps + 1, worlds, 6))
    command = np.zeros((steps, worlds, n))
    ended = np.zeros((steps, worlds), dtype=bool)
    episode_step = np.zeros((steps + 1, worlds), dtype=np.int64)
    lower, upper = np.asarray(arm.joint_lower), np.asarray(arm.joint_upper)
    decay = np.exp(-dt / config.time_constant)
    noise = np.sqrt(1.0 - decay**2)  # keeps the process's stationary spread at 1
    u = rng.normal(size=(worlds, n))
    amplitude = _amplitudes(rng, worlds)
    start = time.perf_counter()
    for t in range(steps):
        robot_obs[t], bar[t] = obs["robot"], task.tracked_bar()
        q = obs["robot"][:, :n]
        u = decay * u + noise * rng.normal(size=(worlds, n))
        # Away from the limits: a command towards a near one is mirrored (the OU state too, so it stays away).
        towards = ((q < lower + config.limit_margin) & (u < 0)) | ((q > upper - config.limit_margin) & (u > 0))
        u = np.where(towards, -u, u)
        command[t] = np.clip(amplitude * u, -1.0, 1.0)
        obs, _, terminated, truncated, _ = env.step(command[t].astype(np.float32))
        ended[t] = terminated | truncated
        episode_step[t + 1] = np.where(ended[t], 0, episode_step[t] + 1)
        amplitude = np.where(ended[t][:, None], _amplitudes(rng, worlds), amplitude)
    robot_obs[steps], bar[steps] = obs["robot"], task.tracked_bar()
    env.close()
    return MotionLog(robot_obs, bar, command, ended, episode_step, dt, time.perf_counter() - start)


def _amplitudes(rng: np.random.Generator, worlds: int) -> np.ndarray:
    """Per-episode command sizes, log-uniform from 5 % to 100 % of the top speed: a notice's
    instructions are mostly small, so small motions must be in the log too."""
    return 10.0 ** rng.uniform(np.log10(0.05), 0.0, (worlds, 1))


def measured_latency(log: MotionLog, max_latency: int = MAX_LATENCY) -> int:
    """The actuation delay seen in the log: the lag (control steps) at which the commands best
    explain the next joint speeds (largest mean correlation over the joints that move)."""
    n = log.command.shape[-1]
    scores = []
    for lag in range(max_latency + 1):
        valid = _lagged_transitions(log, lag)[lag:]  # transitions t >= lag, paired with the command of t - lag
        sent = log.command[: len(log.command) - lag][valid]
        speed = log.robot_obs[1 + lag :, :, n:][valid]
        if len(sent) < 10:
            break
        corr = [np.corrcoef(sent[:, j], speed[:, j])[0, 1] for j in range(n) if speed[:, j].std() > 1e-6]
        scores.append(np.nanmean(corr) if corr else 0.0)
    return int(np.argmax(scores))


def _lagged_transitions(log: MotionLog, lag: int) -> np.ndarray:
    """``(T, W)``: transition t -> t + 1 stays in one episode, and the command of step t - lag was
    sent in that episode too."""
    return ~log.ended & (log.episode_step[:-1] >= lag)


def _worlds_split(log: MotionLog) -> tuple[np.ndarray, np.ndarray]:
    worlds = log.command.shape[1]
    held = max(1, int(round(HELD_OUT * worlds))) if worlds > 1 else 0
    train = np.zeros(worlds, dtype=bool)
    train[: worlds - held] = True
    return train, ~train if held else train


class SelfSupervisedInputBase(LearnedInputBase):
    """Type S input base: B's learned forward model, fitted to tracked bar poses instead of to
    forward kinematics. Its bar twist is the network's own derivative along the observed speeds.

    Its initial weights come from a generator seeded with ``seed`` and its fit from the fit's seed
    alone (the global torch generator is neither read nor changed), so a fit does not depend on what
    ran before it.
    """

    kind = "S"

    def __init__(self, arm: ArmSpec, hidden: tuple[int, ...] = (30, 30), seed: int = 0) -> None:
        super().__init__(arm, hidden, generator=torch.Generator().manual_seed(seed))

    def fit_log(self, log: MotionLog, steps: int = 3000, seed: int = 0) -> dict[str, float]:
        """Fit to ``log``; returns (and keeps) the RMSE of every feature on held-out worlds, twist included."""
        n = self.arm.n_joints
        train, held = _worlds_split(log)
        # Position scale from the data (where the tracker saw the bar), not from the arm's model.
        reach = float(np.abs(log.bar[..., :2]).max())
        self.out_scale.copy_(torch.as_tensor([reach, reach, 1.0, 1.0]))
        x, y = _pose_pairs(log, train)
        regress(self.pose, lambda z: (z[:, :n],), x, y, steps, seed, self)
        x_held = log.robot_obs[:, held].reshape(-1, 2 * n)
        self.fit_error = rmse(self.forward, lambda z: (z,), x_held, _features(log.bar[:, held]), FEATURES)
        return self.fit_error


def _features(bar: np.ndarray) -> np.ndarray:
    """Tracked ``(x, y, theta, vx, vy, omega)`` -> the feature layout ``(x, y, cos, sin, vx, vy, omega)``."""
    bar = bar.reshape(-1, 6)
    return np.concatenate([bar[:, :2], np.cos(bar[:, 2:3]), np.sin(bar[:, 2:3]), bar[:, 3:]], axis=-1)


def _pose_pairs(log: MotionLog, worlds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = log.command.shape[-1]
    return log.robot_obs[:, worlds].reshape(-1, 2 * n), _features(log.bar[:, worlds])[:, :4]


class SelfSupervisedOutputBase(JacobianOutputBase):
    """Type S output base: the robot's *measured* Jacobian, inverted as A inverts the analytical one.

    The network ``M(q)`` of `JacobianOutputBase` (joint angles -> 3 x n) gives the tracked bar twist per unit
    joint command, ``twist(t + 1) ~ M(q(t)) command(t - latency)``, fitted by least squares on the babbling
    log: a forward model of the robot's response, so reduced motor gains, friction, a payload and drifted
    links are inside it. The A output base's inverse kinematics then inverts ``M(q) / top speed``: on a
    redundant arm it picks the minimum-norm command among those that give the twist, where regressing
    command on twist averaged over the null space (the first S design: median cosine 0.49 with A's
    commands, 1 success of 200 on arm5).

    With a measured latency ``k > 0`` the base is stateful (module docstring): ``memory`` (a
    `CommandsInFlight`) holds each world's last ``k`` commands, every `joint_actions` call is one
    control step of those worlds (it sends its commands into the memory), and the caller must
    ``memory.reset(worlds)`` when their episodes start (`unn.policy.agents.ModularPolicy.reset` does).
    The memory is not part of the base's file (``state_dict``): it is per episode, not per robot.
    """

    kind = "S"
    latency: torch.Tensor
    joint_gains: torch.Tensor

    def __init__(self, arm: ArmSpec, hidden: tuple[int, ...] = (64, 64), seed: int = 0) -> None:
        # S files have one layout: the version of the B base it builds on is not theirs
        super().__init__(arm, hidden, generator=torch.Generator().manual_seed(seed), version=None)
        n = arm.n_joints
        self.register_buffer("latency", torch.zeros((), dtype=torch.int64))
        """The actuation delay measured in the log (control steps)."""
        gains = datasheet_gains(n, PhysicsConfig().dt, arm.max_joint_speed)
        self.register_buffer("joint_gains", torch.as_tensor(gains, dtype=torch.float64))
        """Joint motion per unit of arriving command over one control step, ``(2, n)``: angle (rad), speed
        (rad/s) (`unn.bases.prediction.fit_joint_gains`)."""
        self._memory = CommandsInFlight(0, n)
        self.register_load_state_dict_pre_hook(_datasheet_gains_if_missing)

    @property
    def memory(self) -> CommandsInFlight:
        """The commands in flight of each world (inactive, and the base stateless, with no latency)."""
        if self._memory.latency != int(self.latency):  # a fit or a load changed the latency: a new memory
            self._memory = CommandsInFlight(int(self.latency), self.arm.n_joints)
        return self._memory

    def predicted_twist(self, q: torch.Tensor, command: torch.Tensor) -> torch.Tensor:
        """``M(q) command``: the twist the log says ``command`` gives at ``q``."""
        return torch.einsum("...ij,...j->...i", self.unit_jacobian(q), command)

    def view_lags(self, n_worlds: int) -> np.ndarray:
        """How many control steps ahead `predicted_observation` looks: the measured latency, in every world
        (`unn.bases.interface.observations_for_inputs` keeps a pair's views in step)."""
        return np.full(n_worlds, int(self.latency), dtype=np.int64)

    def predicted_observation(self, robot_obs: np.ndarray) -> np.ndarray:
        """The robot observation ``[q, qdot]`` expected when the command chosen now reaches the motors:
        the joint gains run through the commands in flight. ``robot_obs`` itself with no latency."""
        memory = self.memory
        if not memory.active:
            return robot_obs
        q, qdot = split_robot_obs(robot_obs, self.arm.n_joints)
        q, qdot = predicted_joint_state(self.joint_gains.numpy(), q, qdot, memory.pending(len(q)))
        return np.concatenate([q, qdot], axis=-1)

    def joint_actions(self, instruction: np.ndarray, robot_obs: np.ndarray) -> np.ndarray:
        """The inverse of the measured Jacobian at the predicted state (the observed one with no latency);
        with a latency, the commands also join the memory (one control step of these worlds)."""
        if not self.memory.active:
            return self.inverse.joint_actions(instruction, robot_obs)
        action = self.inverse.joint_actions(instruction, self.predicted_observation(robot_obs))
        # What reaches the motors: the env's float32 action, clipped to the action range.
        self.memory.send(np.clip(action, -1.0, 1.0).astype(np.float32))
        return action

    def fit_log(self, log: MotionLog, steps: int = 3000, seed: int = 0) -> dict[str, float]:
        """Fit to ``log``; returns (and keeps) the held-out twist RMSE of ``M(q) command`` and the latency found."""
        latency = measured_latency(log)
        self.latency.fill_(latency)
        train, held = _worlds_split(log)
        x, y = _response_pairs(log, latency, train)
        self.twist_scale.copy_(torch.as_tensor(y.std(0) + 1e-6, dtype=torch.float32))
        n = self.arm.n_joints
        split = lambda z: (z[:, :n], z[:, n:])  # noqa: E731  (joint angles, command)
        regress(self.predicted_twist, split, x, y, steps, seed, self)
        self.fit_error = rmse(self.predicted_twist, split, *_response_pairs(log, latency, held), INSTRUCTION)
        self.fit_error["latency_steps"] = float(latency)
        self.joint_gains.copy_(torch.as_tensor(fit_joint_gains(*_joint_steps(log, latency, train))))
        self.fit_error["prediction_rad"] = _prediction_error(self.joint_gains.numpy(), log, latency, held)
        return self.fit_error


def _datasheet_gains_if_missing(
    base: SelfSupervisedOutputBase, state_dict: dict[str, Any], prefix: str, *_: Any
) -> None:
    """Files saved before the joint gains were fitted load with the datasheet's motors (a load pre-hook)."""
    state_dict.setdefault(prefix + "joint_gains", base.joint_gains.clone())


def _response_pairs(log: MotionLog, latency: int, worlds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inputs ``[q of step t, command sent at step t - latency]`` and targets (the tracked twist of
    step t + 1), over the transitions that stay in one episode."""
    n = log.command.shape[-1]
    valid = _lagged_transitions(log, latency)[:, worlds]
    sent = np.zeros_like(log.command[:, worlds])
    sent[latency:] = log.command[: len(log.command) - latency, worlds]
    x = np.concatenate([log.robot_obs[:-1, worlds, :n], sent], axis=-1)[valid]
    return x, log.bar[1:, worlds, 3:][valid]


def _joint_steps(log: MotionLog, latency: int, worlds: np.ndarray) -> tuple[np.ndarray, ...]:
    """`fit_joint_gains`'s samples: the command arriving (sent ``latency`` steps before), the joint-angle
    change and the next joint speeds, over the transitions that stay in one episode."""
    n = log.command.shape[-1]
    valid = _lagged_transitions(log, latency)[:, worlds]
    arriving = np.zeros_like(log.command[:, worlds])
    arriving[latency:] = log.command[: len(log.command) - latency, worlds]
    q, qdot = log.robot_obs[:, worlds, :n], log.robot_obs[:, worlds, n:]
    return arriving[valid], (q[1:] - q[:-1])[valid], qdot[1:][valid]


def _prediction_error(gains: np.ndarray, log: MotionLog, latency: int, worlds: np.ndarray) -> float:
    """RMSE (rad, over joints and samples) of the joint angles predicted ``latency`` steps ahead through the
    commands in flight, on the log's ``worlds``; 0 with no latency (nothing is predicted)."""
    if latency == 0:
        return 0.0
    n = log.command.shape[-1]
    steps = len(log.command)
    # A prediction from step t needs steps t .. t + latency - 1 in one episode, with their commands sent in it.
    ok = np.ones((steps - latency + 1, int(worlds.sum())), dtype=bool)
    for i in range(latency):
        ok &= _lagged_transitions(log, latency)[i : steps - latency + 1 + i, worlds]
    t, w = np.nonzero(ok)
    commands = log.command[:, worlds]
    pending = np.stack([commands[t + i - latency, w] for i in range(latency)], axis=1)
    obs = log.robot_obs[:, worlds]
    q, _ = predicted_joint_state(gains, obs[t, w, :n], obs[t, w, n:], pending)
    return float(np.sqrt(((q - obs[t + latency, w, :n]) ** 2).mean()))


def fit_self_supervised_bases(
    arm: ArmSpec,
    change: RobotChange | None = None,
    babbling: BabblingConfig | None = None,
    fit_steps: int = 3000,
    seed: int = 0,
) -> tuple[SelfSupervisedInputBase, SelfSupervisedOutputBase, MotionLog]:
    """Babble on ``arm`` (changed by ``change``), then fit both S bases to the log."""
    babbling = babbling or BabblingConfig(seed=seed)
    log = babble(arm, change, babbling)
    forward, inverse = SelfSupervisedInputBase(arm, seed=seed), SelfSupervisedOutputBase(arm, seed=seed + 1)
    forward.fit_log(log, fit_steps, seed)
    inverse.fit_log(log, fit_steps, seed + 1)
    return forward, inverse, log
