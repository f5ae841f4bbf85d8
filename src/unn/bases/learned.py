"""Bases made of neural networks.

* Type B: networks fitted by supervised learning to the analytical (type A) models, on samples
  drawn uniformly over the joint ranges and speeds: `LearnedInputBase` (two layers of 30 tanh
  units, as in the paper) and `JacobianOutputBase`, a network of the arm's Jacobian inverted as
  the A base inverts the analytical one (`B_OUTPUT_VERSION`; files of the first B output base,
  `LearnedOutputBase`, a network of the whole inverse, still load). Their fit error is measured on
  held-out samples and saved with them.
* Types C and D: `RLOutputBase`, the paper's inverse model (one layer of 64 tanh units feeding a
  Gaussian with a state-independent diagonal std of size n), trained by PPO on the task reward
  while the notice stays frozen (or, fine-tuning a robot's skill, with the notice: `ModularPolicy`).
  Our reading of the paper: the forward model is known, the inverse model is recovered. **C**
  starts from an initialization built from the forward model alone (its mean is fitted to a
  Jacobian-transpose controller, qdot = k J(q)^T v, with J the forward model's Jacobian), or, to
  adapt a deployed robot (`unn.experiments.adapt`), from a fit to its deployed A output base; **D**
  starts from random weights.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from unn.bases.analytical import AnalyticalInputBase, AnalyticalOutputBase, saturate, smooth
from unn.bases.interface import (
    FEATURES,
    INSTRUCTION,
    INSTRUCTION_SCALE,
    OutputBase,
    check_robot_obs,
    split_robot_obs,
)
from unn.nets import GaussianNet, mlp
from unn.robots.kinematics import bar_jacobian, wrap_angle
from unn.robots.spec import ArmSpec

JACOBIAN_TRANSPOSE_GAIN = 0.25
"""k of the C bases' initial controller qdot = k J^T v (s/m^2)."""

RL_BASE_VERSION = 2
"""How a C/D output base brings the notice's instruction into [-1, 1]: 2 scales it as a whole, as the A and B
bases do (`saturate_tensor`); 1 (files saved before commit 15b91e5) clipped each entry, which turned an
instruction beyond the range into another direction (Table III's C rows in the README)."""


B_OUTPUT_VERSION = 3
"""What a type B output base is: 2 and 3, a network of the Jacobian fitted to the model and inverted by the A
base's inverse kinematics (`JacobianOutputBase`), of 64-64 units (2, session 21) or 128-128 (3, session 22:
`JACOBIAN_HIDDEN`, fitted for `BasesConfig.jacobian_fit_steps`); 1 (files saved before session 21), a network
of the whole inverse, (instruction, q) -> joint speeds (`LearnedOutputBase`). Routing the oracle's commands
through them (README, "The output base, redesigned"): on the double-catcher's arm3 + arm3 3 keeps 100 % of
its successes, 2 86.2 %; on the catcher's arm3 2 keeps 98.1 %, 1 54.6 %."""

JACOBIAN_HIDDEN = {2: (64, 64), 3: (128, 128)}
"""The Jacobian network's hidden layers, per `B_OUTPUT_VERSION`: version 2's held-out error (0.6 % median)
still missed the double-catcher's catches, version 3's (0.16 %) does not."""


def saturate_tensor(instruction: torch.Tensor) -> torch.Tensor:
    """`unn.bases.analytical.saturate` in torch: scaled down as a whole (direction kept) into [-1, 1]."""
    return instruction / instruction.abs().amax(-1, keepdim=True).clamp_min(1.0)


def sample_robot_obs(arm: ArmSpec, rng: np.random.Generator, count: int) -> np.ndarray:
    """Robot observations ``[q, qdot]`` uniform over the joint ranges and speeds: ``(count, 2n)``."""
    q = rng.uniform(arm.joint_lower, arm.joint_upper, (count, arm.n_joints))
    qdot = rng.uniform(-arm.max_joint_speed, arm.max_joint_speed, (count, arm.n_joints))
    return np.concatenate([q, qdot], axis=-1)


class _ArmNet(nn.Module):
    """A network on a robot observation scaled to about [-1, 1] by the arm's ranges."""

    obs_centre: torch.Tensor
    obs_half: torch.Tensor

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
    """Type B input base: a learned forward model, two layers of 30 tanh units (as in the paper).

    The network maps the joint angles to the bar pose ``(x, y, cos theta, sin theta)``; the bar
    twist is that network's own time derivative, ``J_net(q) qdot``, taken exactly by forward-mode
    differentiation. So the features have the layout of `AnalyticalInputBase` while the robot's
    kinematics are known only through the fitted network.
    """

    kind = "B"
    out_scale: torch.Tensor

    def __init__(
        self, arm: ArmSpec, hidden: tuple[int, ...] = (30, 30), generator: torch.Generator | None = None
    ) -> None:
        super().__init__(arm)
        self.net = mlp(arm.n_joints, hidden, 4, generator=generator)
        scale = [arm.reach, arm.reach, 1.0, 1.0]
        self.register_buffer("out_scale", torch.as_tensor(scale, dtype=torch.float32))

    def pose(self, q: torch.Tensor) -> torch.Tensor:
        n = self.arm.n_joints
        return self.net((q - self.obs_centre[:n]) / self.obs_half[:n]) * self.out_scale

    def pose_and_rate(self, q: torch.Tensor, qdot: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """`pose` and its derivative along ``qdot``, the tangent carried through each layer (linear: ``W t``,
        tanh: ``(1 - y^2) t``): bit for bit ``torch.func.jvp(self.pose, (q,), (qdot,))``, ~25x faster on a
        batch of 64, and traceable by the ONNX exporter."""
        n = self.arm.n_joints
        x, t = (q - self.obs_centre[:n]) / self.obs_half[:n], qdot / self.obs_half[:n]
        for module in self.net:
            if isinstance(module, nn.Linear):
                x, t = module(x), F.linear(t, module.weight)
            elif isinstance(module, nn.Tanh):
                x = torch.tanh(x)
                t = torch.ops.aten.tanh_backward(t, x)  # jvp's own tanh rule: its rounding, not t * (1 - x * x)'s
            else:
                raise TypeError(f"a B input base has linear and tanh layers, not {type(module).__name__}")
        return x * self.out_scale, t * self.out_scale

    def forward(self, robot_obs: torch.Tensor) -> torch.Tensor:
        n = self.arm.n_joints
        pose, rate = self.pose_and_rate(robot_obs[..., :n], robot_obs[..., n:])
        cos, sin = pose[..., 2], pose[..., 3]
        omega = (cos * rate[..., 3] - sin * rate[..., 2]) / (cos**2 + sin**2).clamp_min(1e-6)
        return torch.cat([pose, rate[..., :2], omega[..., None]], dim=-1)

    @torch.no_grad()
    def features(self, robot_obs: np.ndarray) -> np.ndarray:
        split_robot_obs(robot_obs, self.arm.n_joints)
        return self.forward(torch.as_tensor(robot_obs, dtype=torch.float32)).numpy().astype(np.float64)

    def fit(self, samples: int = 200_000, steps: int = 4000, seed: int = 0) -> dict[str, float]:
        """Fit the pose to forward kinematics; returns (and keeps) the held-out RMSE of each feature."""
        teacher = AnalyticalInputBase(self.arm)
        n = self.arm.n_joints
        _fit(self.pose, lambda x: teacher.features(x)[:, :4], lambda x: (x[:, :n],), samples, steps, seed, self)
        self.fit_error = _held_out_error(self.forward, teacher.features, lambda x: (x,), seed, FEATURES, self.arm)
        return self.fit_error


class JacobianOutputBase(_ArmNet):
    """Type B output base (`B_OUTPUT_VERSION` 2 and 3): a learned Jacobian, inverted as the A base inverts the model's.

    A network ``M(q)`` (joint angles -> 3 x n) gives the bar twist per unit joint command; the A output base's
    inverse kinematics (`AnalyticalOutputBase` with ``jacobian=``: saturation in the null space, the smoothing)
    inverts ``M(q) / top speed``. `fit` fits ``M`` to the model's Jacobian; the S output base
    (`unn.bases.self_supervised`) fits it to the robot's measured response instead. Learning the Jacobian
    rather than the whole inverse leaves the saturation, which a network imitates badly, to the solver.
    ``version`` picks the network's size (`JACOBIAN_HIDDEN`) unless ``hidden`` is given; a base that is not a
    B one (S) has None.
    """

    kind = "B"
    trainable = False
    twist_scale: torch.Tensor

    def __init__(
        self,
        arm: ArmSpec,
        hidden: tuple[int, ...] | None = None,
        generator: torch.Generator | None = None,
        version: int | None = B_OUTPUT_VERSION,
    ) -> None:
        super().__init__(arm)
        if version is not None and version not in JACOBIAN_HIDDEN:
            versions = " or ".join(map(str, JACOBIAN_HIDDEN))
            raise ValueError(
                f"a Jacobian B output base is of version {versions} (version 1 is LearnedOutputBase); got {version!r}"
            )
        self.version = version
        """The `B_OUTPUT_VERSION` written into its file (None: none is)."""
        n = arm.n_joints
        hidden = hidden or JACOBIAN_HIDDEN[version or B_OUTPUT_VERSION]
        self.net = mlp(n, hidden, 3 * n, generator=generator)
        self.register_buffer("twist_scale", torch.ones(3))
        """The size of each row of ``M`` (m/s, m/s, rad/s per unit command): the network's output units."""
        self.inverse = AnalyticalOutputBase(arm, jacobian=self.joint_jacobian)

    def unit_jacobian(self, q: torch.Tensor) -> torch.Tensor:
        """``M(q)``: bar twist per unit joint command, ``(..., 3, n)``."""
        n = self.arm.n_joints
        out = self.net((q - self.obs_centre[:n]) / self.obs_half[:n]).unflatten(-1, (3, n))
        return out * self.twist_scale[:, None]

    @torch.no_grad()
    def joint_jacobian(self, q: np.ndarray) -> np.ndarray:
        """``M(q) / top speed``: bar twist per rad/s of commanded joint speed, the IK's Jacobian."""
        jac = self.unit_jacobian(torch.as_tensor(q, dtype=torch.float32)).numpy().astype(np.float64)
        return jac / self.arm.max_joint_speed

    def joint_actions(self, instruction: np.ndarray, robot_obs: np.ndarray) -> np.ndarray:
        return self.inverse.joint_actions(instruction, robot_obs)

    def fit(self, samples: int = 200_000, steps: int = 12_000, seed: int = 0) -> dict[str, float]:
        """Fit ``M`` to the model's Jacobian times the top speed; returns (and keeps) the held-out RMSE of each row
        and the median of ``|M - J| / |J|`` (Frobenius norms) over the held-out configurations."""
        n = self.arm.n_joints
        rng = np.random.default_rng(seed)
        q = sample_robot_obs(self.arm, rng, samples)[:, :n]
        jac = bar_jacobian(self.arm, q) * self.arm.max_joint_speed
        row_size = np.sqrt((jac**2).mean(axis=(0, 2)))  # a revolute chain's rotation row is constant: not its std
        self.twist_scale.copy_(torch.as_tensor(row_size + 1e-6, dtype=torch.float32))
        flat, y = (lambda q: self.unit_jacobian(q).flatten(-2)), jac.reshape(samples, 3 * n)
        regress(flat, lambda z: (z,), q, y, steps, seed, self, scale=self.twist_scale.repeat_interleave(n))
        held = sample_robot_obs(self.arm, np.random.default_rng(seed + 10_000), 10_000)[:, :n]
        truth = bar_jacobian(self.arm, held) * self.arm.max_joint_speed
        with torch.no_grad():
            error = self.unit_jacobian(torch.as_tensor(held, dtype=torch.float32)).numpy() - truth
        self.fit_error = {f"J_{name}": float(np.sqrt((error[:, i] ** 2).mean())) for i, name in enumerate(INSTRUCTION)}
        relative = np.linalg.norm(error, axis=(1, 2)) / np.linalg.norm(truth, axis=(1, 2))
        self.fit_error["J_relative_median"] = float(np.median(relative))
        return self.fit_error


def b_output_base(arm: ArmSpec, version: int = B_OUTPUT_VERSION) -> JacobianOutputBase | LearnedOutputBase:
    """An untrained type-B output base of a file's version: 1 the learned inverse, later ones the learned Jacobian."""
    return LearnedOutputBase(arm) if version == 1 else JacobianOutputBase(arm, version=version)


class LearnedOutputBase(_ArmNet):
    """Type B output base of `B_OUTPUT_VERSION` 1 (files saved before session 21; `make_bases` builds
    `JacobianOutputBase`): a learned inverse model, (instruction, q) -> joint velocities.

    The network (two layers of 64 tanh units) is fitted to `AnalyticalOutputBase`'s joint actions
    before their smoothing, joint-speed saturation included, on instructions of every size from
    1 % of the range to all of it (log-uniform: a notice's instructions are mostly small); its
    output is scaled down as a whole where it leaves [-1, 1], then smoothed as A's is.
    """

    kind = "B"
    trainable = False
    version = 1

    def __init__(
        self, arm: ArmSpec, hidden: tuple[int, ...] = (64, 64), generator: torch.Generator | None = None
    ) -> None:
        super().__init__(arm)
        self.net = mlp(len(INSTRUCTION) + arm.n_joints, hidden, arm.n_joints, generator=generator)

    def raw(self, instruction: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        n = self.arm.n_joints
        return self.net(torch.cat([instruction, (q - self.obs_centre[:n]) / self.obs_half[:n]], dim=-1))

    def forward(self, instruction: torch.Tensor, robot_obs: torch.Tensor) -> torch.Tensor:
        out = self.raw(instruction, robot_obs[..., : self.arm.n_joints])
        return saturate_tensor(out)

    @torch.no_grad()
    def joint_actions(self, instruction: np.ndarray, robot_obs: np.ndarray) -> np.ndarray:
        _, qdot_now = split_robot_obs(robot_obs, self.arm.n_joints)
        out = self.forward(
            torch.as_tensor(saturate(np.asarray(instruction, dtype=np.float64)), dtype=torch.float32),
            torch.as_tensor(robot_obs, dtype=torch.float32),
        )
        return smooth(self.arm, out.numpy().astype(np.float64), qdot_now)

    def fit(self, samples: int = 200_000, steps: int = 4000, seed: int = 0) -> dict[str, float]:
        """Fit to the A output base (unsmoothed); returns (and keeps) the held-out RMSE per joint action."""
        teacher = AnalyticalOutputBase(self.arm, smoothing=0.0)
        n = self.arm.n_joints
        _fit(self.raw, teacher.joint_actions, lambda z: (z[:, :3], z[:, 3 : 3 + n]), samples, steps, seed, self, True)
        names = tuple(f"qdot_{j}" for j in range(n))
        self.fit_error = _held_out_error(
            self.forward, teacher.joint_actions, _split_instruction, seed, names, self.arm, True
        )  # before the smoothing, which only mixes in the measured joint speeds
        return self.fit_error


def _split_instruction(z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return z[:, : len(INSTRUCTION)], z[:, len(INSTRUCTION) :]


def _samples(arm: ArmSpec, rng: np.random.Generator, count: int, teacher: Callable, with_instruction: bool):
    x = sample_robot_obs(arm, rng, count)
    if with_instruction:
        size = 10.0 ** rng.uniform(-2.0, 0.0, (count, 1))  # 1 % to 100 % of the range, log-uniform
        u = rng.uniform(-1.0, 1.0, (count, len(INSTRUCTION))) * size
        return np.concatenate([u, x], axis=-1), teacher(u, x)
    return x, teacher(x)


def _fit(
    model: Callable,
    teacher: Callable,
    split: Callable,
    samples: int,
    steps: int,
    seed: int,
    owner: _ArmNet,
    with_instruction: bool = False,
    batch: int = 1024,
) -> None:
    """Supervised regression of ``model`` (whose parameters ``owner`` holds) on ``teacher``."""
    rng = np.random.default_rng(seed)
    x, y = _samples(owner.arm, rng, samples, teacher, with_instruction)
    regress(model, split, x, y, steps, seed, owner, batch)


def regress(
    model: Callable,
    split: Callable,
    x: np.ndarray,
    y: np.ndarray,
    steps: int,
    seed: int,
    owner: nn.Module,
    batch: int = 1024,
    scale: torch.Tensor | None = None,
) -> None:
    """Fit ``model(*split(x))`` to ``y`` (Adam, cosine-annealed, each output divided by ``scale``, by default
    its spread): the fitting loop of every learned base, whether its targets come from a model or from data."""
    samples = len(x)
    x_t, y_t = torch.as_tensor(x, dtype=torch.float32), torch.as_tensor(y, dtype=torch.float32)
    if scale is None:
        scale = y_t.std(0) + 1e-6  # weigh every output equally, whatever its units
    optimizer = torch.optim.Adam(owner.parameters(), lr=3e-3)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, steps)
    generator = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        idx = torch.randint(0, samples, (batch,), generator=generator)
        loss = (((model(*split(x_t[idx])) - y_t[idx]) / scale) ** 2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        schedule.step()


def _held_out_error(
    model: Callable,
    teacher: Callable,
    split: Callable,
    seed: int,
    names: tuple[str, ...],
    arm: ArmSpec,
    with_instruction=False,
) -> dict[str, float]:
    """RMSE of ``model`` against ``teacher`` on 10,000 fresh samples, per output."""
    x, y = _samples(arm, np.random.default_rng(seed + 10_000), 10_000, teacher, with_instruction)
    return rmse(model, split, x, y, names)


def rmse(model: Callable, split: Callable, x: np.ndarray, y: np.ndarray, names: tuple[str, ...]) -> dict[str, float]:
    """RMSE of ``model(*split(x))`` against ``y``, per output, by name."""
    with torch.no_grad():
        out = model(*split(torch.as_tensor(x, dtype=torch.float32)))
    error = ((out - torch.as_tensor(y, dtype=torch.float32)) ** 2).mean(0).sqrt()
    return {name: float(e) for name, e in zip(names, error, strict=True)}


class RLOutputBase(GaussianNet):
    """Types C and D: the inverse model retrieved by RL, a Gaussian over joint actions (`unn.nets.GaussianNet`).

    Input: the instruction brought into [-1, 1] as the A base does (`saturate_tensor`; ``version`` 1:
    clipped per entry, `RL_BASE_VERSION`) and the robot observation, normalized by running statistics
    that belong to this base. One hidden layer of 64 tanh units; log-std a free vector of size n.
    """

    trainable = True

    def __init__(
        self,
        arm: ArmSpec,
        kind: str = "D",
        log_std: float = -0.5,
        generator: torch.Generator | None = None,
        version: int = RL_BASE_VERSION,
    ) -> None:
        if kind not in ("C", "D"):
            raise ValueError(f"an RL output base is of type C or D, got {kind!r}")
        if version not in (1, RL_BASE_VERSION):
            raise ValueError(f"an RL output base is of version 1 or {RL_BASE_VERSION}, got {version!r}")
        super().__init__(len(INSTRUCTION) + 2 * arm.n_joints, (64,), arm.n_joints, log_std, generator)
        self.arm = arm
        self.kind = kind
        self.version = version

    def inputs(self, instruction: np.ndarray | torch.Tensor, robot_obs: np.ndarray | torch.Tensor) -> torch.Tensor:
        """``[saturated instruction, robot_obs]``; a tensor instruction keeps its gradient (a notice
        trained together with its bases, `unn.policy.agents.ModularPolicy`)."""
        check_robot_obs(robot_obs, self.arm.n_joints)
        u = torch.as_tensor(instruction, dtype=torch.float32)
        u = saturate_tensor(u) if self.version >= 2 else u.clamp(-1.0, 1.0)
        return torch.cat([u, torch.as_tensor(robot_obs, dtype=torch.float32)], -1)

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
        instruction, robot_obs = self._init_samples(samples, seed)
        jac = forward_model_jacobian(input_base, robot_obs, self.arm.n_joints)
        # k = 1/4 s/m^2: the instruction range is 8 m/s, and with k = 1 nearly every target saturated.
        twist = instruction * np.asarray(INSTRUCTION_SCALE) * JACOBIAN_TRANSPOSE_GAIN
        target = np.clip(np.einsum("bij,bi->bj", jac, twist) / self.arm.max_joint_speed, -1.0, 1.0)
        return self._fit_mean(instruction, robot_obs, target, steps, seed)

    def initialize_from_output_base(
        self, base: OutputBase, samples: int = 100_000, steps: int = 2000, seed: int = 0
    ) -> float:
        """Type C warm-started from a deployed output base: fit the mean to ``base``'s joint actions.

        Samples as `initialize_from_forward_model`'s (uniform over the joint ranges, speeds and
        instructions); primes the input statistics on them. Returns the fit RMSE (joint action units).
        """
        instruction, robot_obs = self._init_samples(samples, seed)
        return self._fit_mean(instruction, robot_obs, base.joint_actions(instruction, robot_obs), steps, seed)

    def _init_samples(self, samples: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """Instructions uniform over [-1, 1] and robot observations uniform over the joint ranges and speeds."""
        rng = np.random.default_rng(seed)
        robot_obs = sample_robot_obs(self.arm, rng, samples)
        return rng.uniform(-1.0, 1.0, (samples, len(INSTRUCTION))), robot_obs

    def _fit_mean(
        self, instruction: np.ndarray, robot_obs: np.ndarray, target: np.ndarray, steps: int, seed: int
    ) -> float:
        """Adam on the mean's squared error to ``target`` (minibatches of 1024), after priming the input
        statistics on the samples; the RMSE over all of them."""
        x = self.inputs(instruction, robot_obs)
        self.norm.update(x)
        x = self.norm(x)
        y = torch.as_tensor(target, dtype=torch.float32)
        optimizer = torch.optim.Adam(self.net.parameters(), lr=3e-3)
        generator = torch.Generator().manual_seed(seed)
        for _ in range(steps):
            idx = torch.randint(0, len(x), (1024,), generator=generator)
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
        d_theta = wrap_angle(np.arctan2(fp[:, 3], fp[:, 2]) - np.arctan2(fm[:, 3], fm[:, 2]))
        columns.append(np.concatenate([d_xy, (d_theta / (2 * h))[:, None]], axis=-1))
    return np.stack(columns, axis=-1)
