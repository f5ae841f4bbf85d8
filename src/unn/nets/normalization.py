"""Running statistics: observation normalization that lives inside the module it feeds, and
reward scaling by the running std of the discounted return.

`RunningNorm`'s statistics are buffers of its module, so they are saved and loaded with its
weights and a frozen module keeps them frozen (`update` is then never called).
"""

from __future__ import annotations

import math
from typing import TypeVar

import numpy as np
import torch
from torch import nn

Stat = TypeVar("Stat", float, torch.Tensor)


def combine(mean: Stat, var: Stat, count: Stat, batch_mean: Stat, batch_var: Stat, n: int) -> tuple[Stat, Stat, Stat]:
    """Running ``(mean, var, count)`` after a batch of ``n`` values with (population) ``batch_mean`` and
    ``batch_var``: Chan et al.'s parallel update, exact for the concatenation of everything seen."""
    delta = batch_mean - mean
    total = count + n
    weight = n / total
    return mean + delta * weight, var * (1 - weight) + batch_var * weight + delta**2 * (weight * (1 - weight)), total


class RunningNorm(nn.Module):
    """Normalizes inputs by running statistics, clipped to ``[-clip, clip]``."""

    mean: torch.Tensor
    var: torch.Tensor
    count: torch.Tensor

    def __init__(self, size: int, clip: float = 10.0, eps: float = 1e-8) -> None:
        super().__init__()
        self.clip = clip
        self.eps = eps
        self.register_buffer("mean", torch.zeros(size, dtype=torch.float64))
        self.register_buffer("var", torch.ones(size, dtype=torch.float64))
        self.register_buffer("count", torch.tensor(1e-4, dtype=torch.float64))

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        """Absorb a batch ``(..., size)`` into the statistics (in float64)."""
        x = x.reshape(-1, self.mean.shape[0]).double()
        batch_var, batch_mean = torch.var_mean(x, dim=0, correction=0)
        for buffer, value in zip(
            (self.mean, self.var, self.count),
            combine(self.mean, self.var, self.count, batch_mean, batch_var, x.shape[0]),
            strict=True,
        ):
            buffer.copy_(value)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        mean, var = self.mean.to(x.dtype), self.var.to(x.dtype)
        return ((x - mean) / torch.sqrt(var + self.eps)).clamp(-self.clip, self.clip)


Array = TypeVar("Array", np.ndarray, torch.Tensor)


class RunningReturnScale:
    """Scales rewards by the running std of the discounted return (as SB3's VecNormalize does).

    Its statistics are a handful of floats updated every env step, so they are numpy floats, not
    a torch module (whose per-call overhead would show in the rollout).
    """

    def __init__(self, num_envs: int, gamma: float, eps: float = 1e-8) -> None:
        self.gamma = gamma
        self.eps = eps
        self.returns = np.zeros(num_envs)
        self.mean, self.var, self.count = 0.0, 1.0, 1e-4

    def __call__(self, reward: Array, done: np.ndarray | torch.Tensor) -> Array:
        """The float32 ``reward`` of every env (an array or a tensor) scaled; ``done`` ends returns."""
        self.returns = self.returns * self.gamma + np.asarray(reward).astype(np.float64)
        batch_mean, batch_var = float(self.returns.mean()), float(self.returns.var())
        self.mean, self.var, self.count = combine(
            self.mean, self.var, self.count, batch_mean, batch_var, self.returns.size
        )
        self.returns[np.asarray(done)] = 0.0
        return reward / math.sqrt(self.var + self.eps)

    def state_dict(self) -> dict:
        return {"returns": torch.as_tensor(self.returns), "mean": self.mean, "var": self.var, "count": self.count}

    def load_state_dict(self, state: dict) -> None:
        self.returns = state["returns"].numpy().copy()
        self.mean, self.var, self.count = float(state["mean"]), float(state["var"]), float(state["count"])
