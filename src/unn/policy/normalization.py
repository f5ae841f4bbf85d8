"""Running mean / variance normalization that lives inside the module it feeds.

The statistics are buffers of the module, so they are saved and loaded with its weights and a
frozen module keeps them frozen (`update` is then never called).
"""

from __future__ import annotations

import math
from typing import TypeVar

import numpy as np
import torch
from torch import nn


class RunningNorm(nn.Module):
    """Normalizes inputs by running statistics (Welford / Chan's parallel update), clipped."""

    def __init__(self, size: int, clip: float = 10.0, eps: float = 1e-8) -> None:
        super().__init__()
        self.clip = clip
        self.eps = eps
        self.register_buffer("mean", torch.zeros(size, dtype=torch.float64))
        self.register_buffer("var", torch.ones(size, dtype=torch.float64))
        self.register_buffer("count", torch.tensor(1e-4, dtype=torch.float64))

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        x = x.reshape(-1, self.mean.shape[0]).double()
        batch_var, batch_mean = torch.var_mean(x, dim=0, correction=0)
        n = x.shape[0]
        delta = batch_mean - self.mean
        total = self.count + n
        weight = n / total
        self.mean.add_(delta * weight)
        self.var.mul_(1 - weight).add_(batch_var * weight + delta.square() * (weight * (1 - weight)))
        self.count.copy_(total)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        mean, scale = self._shift_and_scale(x.dtype)
        return ((x - mean) / scale).clamp(-self.clip, self.clip)

    def _shift_and_scale(self, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
        """``mean`` and ``sqrt(var + eps)`` in ``dtype``, recomputed only when the statistics change.

        Between updates (a whole rollout, all of an evaluation) they are constants. The cache
        holds the statistics tensors themselves with their ``_version`` (which counts in-place
        changes: `update`, `load_state_dict`), so a replaced or modified buffer is always seen.
        Not for modules built under ``torch.inference_mode`` (their tensors have no version).
        """
        cache = getattr(self, "_cached", None)
        if (
            cache is None
            or cache[0] != dtype
            or cache[1] is not self.mean
            or cache[2] != self.mean._version
            or cache[3] is not self.var
            or cache[4] != self.var._version
        ):
            with torch.no_grad():
                shift, scale = self.mean.to(dtype), torch.sqrt(self.var.to(dtype) + self.eps)
            cache = (dtype, self.mean, self.mean._version, self.var, self.var._version, shift, scale)
            self._cached = cache
        return cache[5], cache[6]

    def __getstate__(self) -> dict:
        state = dict(super().__getstate__())
        state.pop("_cached", None)  # derived; rebuilt on the next forward
        return state


Array = TypeVar("Array", np.ndarray, torch.Tensor)


class RunningReturnScale:
    """Scales rewards by the running std of the discounted return (as SB3's VecNormalize does).

    Its statistics are a handful of floats updated every step, so they live in numpy: a torch
    module's per-call overhead was about 9 % of a rollout.
    """

    def __init__(self, num_envs: int, gamma: float, eps: float = 1e-8) -> None:
        self.gamma = gamma
        self.eps = eps
        self.returns = np.zeros(num_envs)
        self.mean, self.var, self.count = 0.0, 1.0, 1e-4

    def __call__(self, reward: Array, done: np.ndarray | torch.Tensor) -> Array:
        """The float32 ``reward`` of every env (an array or a tensor) scaled; ``done`` ends returns."""
        self.returns = self.returns * self.gamma + np.asarray(reward).astype(np.float64)
        batch_mean, batch_var, n = _mean_var(self.returns)
        delta, weight = batch_mean - self.mean, n / (self.count + n)
        self.mean += delta * weight
        self.var = self.var * (1 - weight) + batch_var * weight + delta**2 * weight * (1 - weight)
        self.count += n
        self.returns[np.asarray(done)] = 0.0
        return reward / math.sqrt(self.var + self.eps)

    def state_dict(self) -> dict:
        return {"returns": torch.as_tensor(self.returns), "mean": self.mean, "var": self.var, "count": self.count}

    def load_state_dict(self, state: dict) -> None:
        self.returns = state["returns"].numpy().copy()
        self.mean, self.var, self.count = float(state["mean"]), float(state["var"]), float(state["count"])


def _mean_var(x: np.ndarray) -> tuple[float, float, int]:
    """``(x.mean(), x.var(), x.size)`` of a 1-d float64 array with numpy's own arithmetic (one
    pairwise sum, then the sum of squared deviations, each divided by the size) in a third of
    the time of the two methods, which each re-derive the sum; this runs every env step."""
    n = x.size
    total = np.add.reduce(x)
    deviation = x - total / n
    return float(total / n), float(np.add.reduce(deviation * deviation) / n), n
