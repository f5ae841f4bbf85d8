"""What a base exchanges with the notice: the robot-agnostic features and the instruction.

Every base, whatever its type, speaks this interface, which is what lets one notice drive arms
of any number of joints. Shapes carry a leading batch dimension.

* input base: robot observation ``[q (n), qdot (n)]`` -> features ``s'_i`` (`FEATURES`);
* output base: instruction (`INSTRUCTION`, in [-1, 1] units scaled by `INSTRUCTION_SCALE`) and
  robot observation -> joint velocity action in [-1, 1]^n (scaled by the arm's top speed).

An output base also says whether PPO trains it (``trainable``): a fixed one (types A, B) is a
deterministic part of the pipeline; a trainable one (types C, D) carries a Gaussian over its joint
actions (`TrainableOutputBase`), and the notice above it is then frozen, or trained with it (a
notice fine-tuned together with its bases: `unn.policy.agents.ModularPolicy`). Input bases are never
trained: the forward model is known (DESIGN.md section 2).

Bases are stateless calls, except where a robot's actuation delay makes an output base remember
what it sent (the S output base: `unn.bases.prediction`). Such a base has a ``memory`` (an
`EpisodeMemory`) that whoever runs the episodes resets when they start (`episode_memory`; the policy
relays it: `unn.policy.agents.ModularPolicy.reset`), and a ``predicted_observation`` that the
policy gives the robot's input base in place of the observation; with ``view_lags`` a base lets the
policy keep a pair's views in step (both: `observations_for_inputs`). A base
without them is stateless: for it the hooks are no-ops.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Protocol, TypeGuard

import numpy as np

if TYPE_CHECKING:
    import torch

    from unn.nets import RunningNorm
    from unn.robots.spec import ArmSpec

FEATURES = ("bar_x", "bar_y", "bar_cos", "bar_sin", "bar_vx", "bar_vy", "bar_omega")
"""s'_i: the bar pose (position, orientation as cos/sin) and the bar twist, task frame, SI units."""
INSTRUCTION = ("bar_vx", "bar_vy", "bar_omega")
"""o_UNN: the bar twist the notice asks for."""
INSTRUCTION_SCALE = (8.0, 8.0, 10.0)
"""An instruction of 1 asks for 8 m/s, 8 m/s, 10 rad/s: more than the preset arms' bars can move
(about 7 m/s at full joint speed), so the range never cuts a motion the arm could make (the
oracle's own commands reach 6.8 m/s and 9.2 rad/s). Interface 1 had 2, 2, 4 and cut them."""


class InputBase(Protocol):
    kind: str

    def features(self, robot_obs: np.ndarray) -> np.ndarray: ...


class OutputBase(Protocol):
    arm: ArmSpec
    """The robot it drives (as modelled)."""
    kind: str
    trainable: bool
    """True when PPO trains this base (a `TrainableOutputBase`); False when it is a fixed part of the pipeline."""

    def joint_actions(self, instruction: np.ndarray, robot_obs: np.ndarray) -> np.ndarray:
        """The deterministic joint actions (for a trainable base: its Gaussian's mean, clipped to [-1, 1])."""
        ...


class TrainableOutputBase(OutputBase, Protocol):
    """An output base PPO trains: a Gaussian over joint actions on its own normalized inputs."""

    norm: RunningNorm
    """Running statistics of `inputs`, which belong to the base."""
    log_std: torch.Tensor
    """The Gaussian's state-independent log-std, one per joint."""

    def inputs(self, instruction: np.ndarray | torch.Tensor, robot_obs: np.ndarray | torch.Tensor) -> torch.Tensor:
        """The raw (unnormalized) network input of a batch; differentiable in a tensor ``instruction``."""
        ...

    def mean(self, x_normalized: torch.Tensor) -> torch.Tensor:
        """The Gaussian's mean (unclipped joint actions) for normalized inputs."""
        ...


def is_trainable(base: OutputBase) -> TypeGuard[TrainableOutputBase]:
    """Whether PPO trains ``base`` (its ``trainable``), telling the type checker what that implies."""
    return base.trainable


class EpisodeMemory(Protocol):
    """Per-world state a base keeps from one step of an episode to the next (``base.memory``)."""

    @property
    def active(self) -> bool:
        """False when there is nothing to remember: the base is then stateless."""
        ...

    def reset(self, worlds: np.ndarray) -> None:
        """The episodes of ``worlds`` (indices into the batch the base acts on) start: it forgets their state."""
        ...

    def state_dict(self) -> dict[str, torch.Tensor]:
        """The memory as tensors, for a training checkpoint (episodes in flight continue on resume)."""
        ...

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None: ...


def episode_memory(base: object) -> EpisodeMemory | None:
    """The base's `EpisodeMemory` when it remembers something across steps, else None (a stateless base)."""
    memory = getattr(base, "memory", None)
    return memory if memory is not None and memory.active else None


def observations_for_inputs(output_bases: Sequence[object], robot_obs: Sequence[np.ndarray]) -> list[np.ndarray]:
    """What each robot's input base is given: the state its output base predicts for when the command chosen
    now arrives (``predicted_observation``, across an actuation delay), or the observation itself; except
    in a world where the bases that ask for it (their ``view_lags(n_worlds)``: how many steps ahead each
    world's prediction looks, or None when they do not ask) look ahead by different lags, a robot without
    such a base counting as 0: there those robots give the present, for the notice would see one arm's
    bar ahead of the object the other holds (README: a pair with one arm delayed 2 steps, 117 of 200
    presets with its view predicted against 174 without)."""
    seen = [_predicted_view(base, obs) for base, obs in zip(output_bases, robot_obs, strict=True)]
    lags = [_view_lags(base, len(obs)) for base, obs in zip(output_bases, robot_obs, strict=True)]
    if len(seen) < 2 or all(lag is None for lag in lags):
        return seen
    zeros = np.zeros(len(robot_obs[0]), dtype=np.int64)
    ahead = np.stack([zeros if lag is None else lag for lag in lags])
    mixed = (ahead != ahead[0]).any(axis=0)[:, None]
    if not mixed.any():
        return seen
    robots = zip(lags, robot_obs, seen, strict=True)
    return [view if lag is None else np.where(mixed, obs, view) for lag, obs, view in robots]


def _predicted_view(output_base: object, robot_obs: np.ndarray) -> np.ndarray:
    predict = getattr(output_base, "predicted_observation", None)
    return robot_obs if predict is None else predict(robot_obs)


def _view_lags(output_base: object, n_worlds: int) -> np.ndarray | None:
    view_lags = getattr(output_base, "view_lags", None)
    return None if view_lags is None else view_lags(n_worlds)


def check_robot_obs(robot_obs: np.ndarray | torch.Tensor, n: int) -> None:
    """Refuse (ValueError) a robot observation whose width is not ``[q, qdot]`` of ``n`` joints."""
    if robot_obs.shape[-1] != 2 * n:
        raise ValueError(f"robot observation has {robot_obs.shape[-1]} entries, expected {2 * n} for {n} joints")


def split_robot_obs(robot_obs: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``[q, qdot]`` -> ``(q, qdot)``, checking the width against the arm's joint count."""
    check_robot_obs(robot_obs, n)
    return robot_obs[..., :n].astype(np.float64), robot_obs[..., n:].astype(np.float64)
