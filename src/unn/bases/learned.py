"""Bases made of neural networks.

* Type B: networks fitted by supervised learning to the analytical (type A) models, on samples
  drawn uniformly over the joint ranges and speeds: `LearnedInputBase` (two layers of 30 tanh
  units, as in the paper) and `LearnedOutputBase`. Their fit error is measured on held-out
  samples and saved with them.
* Types C and D: `RLOutputBase`, the paper's inverse model (one layer of 64 tanh units feeding a
  Gaussian with a state-independent diagonal std of size n), trained by PPO on the task reward
  while the notice stays frozen. Our reading of the paper: the forward model is known, the
  inverse model is recovered. **C** starts from an initialization built from the forward model
  alone (its mean is fitted to a Jacobian-transpose controller, qdot = J(q)^T v, with J the
  forward model's Jacobian); **D** starts from random weights.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch
from torch import nn

from unn.bases.analytical import AnalyticalInputBase, AnalyticalOutputBase
from unn.bases.interface import FEATURES, INSTRUCTION, INSTRUCTION_SCALE, split_robot_obs
from unn.policy.networks import layer, mlp
from unn.policy.normalization import RunningNorm
from unn.robots.spec import ArmSpec


def sample_robot_obs(arm: ArmSpec, rng: np.random.Generator, count: int) -> np.ndarray:
    """Robot observations ``[q, qdot]`` uniform over the joint ranges and speeds: ``(count, 2n)``."""
    q = rng.uniform(arm.joint_lower, arm.joint_upper, (count, arm.n_joints))
    qdot = rng.uniform(-arm.max_joint_speed, arm.max_joint_speed, (count, arm.n_joints))
    return np.concatenate([q, qdot], axis=-1)


class _ArmNet(nn.Module):
    """A network on a robot observation scaled to about [-1, 1] by the arm's ranges."""

    def __init__(self, arm: ArmSpec) -> None:
        super().__init__()
        self.arm = arm
        lo, hi = np.asarray(arm.joint_lower), np.asarray(arm.joint_upper)
        centre = np.concatenate([(lo + hi) / 2, np.zeros(arm.n_joints)])
        half = np.concatenate([(hi - lo) / 2, np.full(arm.n_joints, arm.max_joint_speed)])
        self.register_buffer("obs_centre", torch.as_tensor(centre, dtype=torch.float32))
        self.register_buffer("obs_half", torch.as_tensor(half, dtype=torch.float32))
        self.fit_error: dict[str, float] = {}

    def scaled(self, robot_obs: torch.Tensor) -> torch.Tensor:
        return (robot_obs - self.obs_centre) / self.obs_half


class LearnedInputBase(_ArmNet):
    """Type B input base: ``[q, qdot]`` -> the features of `AnalyticalInputBase`, by a 30-30 tanh MLP."""

    kind = "B"

    def __init__(self, arm: ArmSpec, hidden: tuple[int, ...] = (30, 30)) -> None:
        super().__init__(arm)
        self.net = mlp(2 * arm.n_joints, hidden, len(FEATURES))
        scale = [arm.reach, arm.reach, 1.0, 1.0, *INSTRUCTION_SCALE]
        self.register_buffer("out_scale", torch.as_tensor(scale, dtype=torch.float32))

    def forward(self, robot_obs: torch.Tensor) -> torch.Tensor:
        return self.net(self.scaled(robot_obs)) * self.out_scale

    @torch.no_grad()
    def features(self, robot_obs: np.ndarray) -> np.ndarray:
        split_robot_obs(robot_obs, self.arm.n_joints)
        return self.forward(torch.as_tensor(robot_obs, dtype=torch.float32)).numpy().astype(np.float64)

    def fit(self, samples: int = 200_000, steps: int = 4000, seed: int = 0) -> dict[str, float]:
        """Fit to forward kinematics; returns (and keeps) the held-out RMSE of each feature."""
        teacher = AnalyticalInputBase(self.arm)
        self.fit_error = _fit(self, teacher.features, lambda x: (x,), samples, steps, seed, FEATURES, self.arm)
        return self.fit_error


class LearnedOutputBase(_ArmNet):
    """Type B output base: (instruction, ``[q, qdot]``) -> the joint actions of inverse kinematics."""

    kind = "B"

    def __init__(self, arm: ArmSpec, hidden: tuple[int, ...] = (64, 64)) -> None:
        super().__init__(arm)
        self.net = mlp(len(INSTRUCTION) + 2 * arm.n_joints, hidden, arm.n_joints)

    def forward(self, instruction: torch.Tensor, robot_obs: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([instruction, self.scaled(robot_obs)], dim=-1))

    @torch.no_grad()
    def joint_actions(self, instruction: np.ndarray, robot_obs: np.ndarray) -> np.ndarray:
        split_robot_obs(robot_obs, self.arm.n_joints)
        out = self.forward(
            torch.as_tensor(np.clip(instruction, -1, 1), dtype=torch.float32),
            torch.as_tensor(robot_obs, dtype=torch.float32),
        )
        return np.clip(out.numpy().astype(np.float64), -1.0, 1.0)

    def fit(self, samples: int = 200_000, steps: int = 4000, seed: int = 0) -> dict[str, float]:
        """Fit to damped-least-squares IK; returns (and keeps) the held-out RMSE per joint."""
        teacher = AnalyticalOutputBase(self.arm)
        names = tuple(f"qdot_{j}" for j in range(self.arm.n_joints))
        self.fit_error = _fit(
            self,
            teacher.joint_actions,
            _split_instruction,
            samples,
            steps,
            seed,
            names,
            self.arm,
            with_instruction=True,
        )
        return self.fit_error


def _split_instruction(z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return z[:, : len(INSTRUCTION)], z[:, len(INSTRUCTION) :]


def _fit(
    model: nn.Module,
    teacher: Callable,
    split: Callable,
    samples: int,
    steps: int,
    seed: int,
    names: tuple[str, ...],
    arm: ArmSpec,
    with_instruction: bool = False,
    batch: int = 1024,
) -> dict[str, float]:
    """Supervised regression of ``model`` on ``teacher`` over uniform samples; held-out RMSE per output."""
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    x = sample_robot_obs(arm, rng, samples + 10_000)
    if with_instruction:
        u = rng.uniform(-1.0, 1.0, (x.shape[0], len(INSTRUCTION)))
        y = teacher(u, x)
        x = np.concatenate([u, x], axis=-1)
    else:
        y = teacher(x)
    x_t, y_t = torch.as_tensor(x, dtype=torch.float32), torch.as_tensor(y, dtype=torch.float32)
    train_x, train_y, test_x, test_y = x_t[:samples], y_t[:samples], x_t[samples:], y_t[samples:]
    scale = train_y.std(0) + 1e-6  # weigh every output equally, whatever its units
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, steps)
    generator = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        idx = torch.randint(0, samples, (batch,), generator=generator)
        loss = (((model.forward(*split(train_x[idx])) - train_y[idx]) / scale) ** 2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        schedule.step()
    with torch.no_grad():
        rmse = ((model.forward(*split(test_x)) - test_y) ** 2).mean(0).sqrt()
    return {name: float(e) for name, e in zip(names, rmse, strict=True)}


class RLOutputBase(nn.Module):
    """Types C and D: the inverse model retrieved by RL, a Gaussian over joint actions.

    Input: the (clipped) instruction and the robot observation, normalized by running statistics
    that belong to this base. One hidden layer of 64 tanh units; log-std a free vector of size n.
    """

    def __init__(self, arm: ArmSpec, kind: str = "D", log_std: float = -0.5) -> None:
        super().__init__()
        if kind not in ("C", "D"):
            raise ValueError(f"an RL output base is of type C or D, got {kind!r}")
        self.arm = arm
        self.kind = kind
        n_in = len(INSTRUCTION) + 2 * arm.n_joints
        self.norm = RunningNorm(n_in)
        self.net = nn.Sequential(layer(n_in, 64), nn.Tanh(), layer(64, arm.n_joints, 0.01))
        self.log_std = nn.Parameter(torch.full((arm.n_joints,), log_std))

    def inputs(self, instruction: np.ndarray, robot_obs: np.ndarray) -> torch.Tensor:
        split_robot_obs(robot_obs, self.arm.n_joints)
        return torch.as_tensor(np.concatenate([np.clip(instruction, -1, 1), robot_obs], -1), dtype=torch.float32)

    def mean(self, x_normalized: torch.Tensor) -> torch.Tensor:
        return self.net(x_normalized)

    @torch.no_grad()
    def joint_actions(self, instruction: np.ndarray, robot_obs: np.ndarray) -> np.ndarray:
        """Deterministic use (evaluation): the Gaussian's mean, clipped to [-1, 1]."""
        out = self.mean(self.norm(self.inputs(instruction, robot_obs)))
        return np.clip(out.numpy().astype(np.float64), -1.0, 1.0)

    def initialize_from_forward_model(
        self, input_base: Callable[[np.ndarray], np.ndarray], samples: int = 100_000, steps: int = 2000, seed: int = 0
    ) -> float:
        """Type C: fit the mean to a Jacobian-transpose controller of the forward model alone.

        The Jacobian of the bar pose is taken by central differences of ``input_base`` (analytical
        or learned), so nothing but the forward model is used. Also primes the input statistics
        on the samples. Returns the fit RMSE (joint action units).
        """
        rng = np.random.default_rng(seed)
        torch.manual_seed(seed)
        robot_obs = sample_robot_obs(self.arm, rng, samples)
        instruction = rng.uniform(-1.0, 1.0, (samples, len(INSTRUCTION)))
        jac = forward_model_jacobian(input_base, robot_obs, self.arm.n_joints)
        twist = instruction * np.asarray(INSTRUCTION_SCALE)
        target = np.clip(np.einsum("bij,bi->bj", jac, twist) / self.arm.max_joint_speed, -1.0, 1.0)
        x = self.inputs(instruction, robot_obs)
        self.norm.update(x)
        x = self.norm(x)
        y = torch.as_tensor(target, dtype=torch.float32)
        optimizer = torch.optim.Adam(self.net.parameters(), lr=3e-3)
        generator = torch.Generator().manual_seed(seed)
        for _ in range(steps):
            idx = torch.randint(0, samples, (1024,), generator=generator)
            loss = ((self.net(x[idx]) - y[idx]) ** 2).mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        with torch.no_grad():
            return float(((self.net(x) - y) ** 2).mean().sqrt())


def forward_model_jacobian(input_base: Callable[[np.ndarray], np.ndarray], robot_obs: np.ndarray, n: int) -> np.ndarray:
    """d(bar x, y, theta)/dq of a forward model, by central differences: ``(B, 3, n)``."""
    h = 1e-4
    columns = []
    for j in range(n):
        plus, minus = robot_obs.copy(), robot_obs.copy()
        plus[:, j] += h
        minus[:, j] -= h
        fp, fm = input_base(plus), input_base(minus)
        d_xy = (fp[:, :2] - fm[:, :2]) / (2 * h)
        d_theta = (np.arctan2(fp[:, 3], fp[:, 2]) - np.arctan2(fm[:, 3], fm[:, 2]) + math.pi) % (2 * math.pi) - math.pi
        columns.append(np.concatenate([d_xy, (d_theta / (2 * h))[:, None]], axis=-1))
    return np.stack(columns, axis=-1)
