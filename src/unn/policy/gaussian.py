"""The diagonal Gaussian every agent samples from, as a plain object.

The arithmetic is exactly that of ``torch.distributions.Normal`` (same operations in the same
order, so training runs are bit-identical with it); what goes is the distribution machinery
around it (shape broadcasting, constraint bookkeeping), which cost about 7 % of a notice's
rollout step on the 64-env catcher.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

_LOG_SQRT_2PI = math.log(math.sqrt(2 * math.pi))


class DiagonalGaussian:
    """Independent normals per action dimension: ``mean`` (batch, n) and a state-independent std."""

    __slots__ = ("mean", "std")

    def __init__(self, mean: torch.Tensor, log_std: torch.Tensor) -> None:
        self.mean = mean
        self.std = log_std.exp().expand_as(mean)

    def sample(
        self, generator: torch.Generator | None = None, noise: Callable[[torch.Tensor], torch.Tensor] | None = None
    ) -> torch.Tensor:
        """A draw; ``noise`` (such as `unn.algorithm.ppo.CorrelatedNoise`) turns the standard normal
        draw into the noise used, which must stay standard normal per entry."""
        with torch.no_grad():
            # torch.normal(mean, std)'s own steps (a standard normal draw, scaled, then shifted:
            # the same numbers, tested), without its dispatch, which cost twice the arithmetic.
            draw = torch.empty_like(self.mean).normal_(generator=generator)
            if noise is not None:
                draw = noise(draw)
            return draw.mul_(self.std).add_(self.mean)

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        """Per-dimension log densities (sum over the last axis for the action's)."""
        return -((value - self.mean) ** 2) / (2 * self.std**2) - self.std.log() - _LOG_SQRT_2PI

    def entropy(self) -> torch.Tensor:
        """Per-dimension entropies."""
        return 0.5 + 0.5 * math.log(2 * math.pi) + torch.log(self.std)
