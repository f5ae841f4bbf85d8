"""Small building blocks: MLPs with the orthogonal initialization PPO relies on."""

from __future__ import annotations

import math

from torch import nn


def layer(n_in: int, n_out: int, gain: float = math.sqrt(2)) -> nn.Linear:
    """A linear layer, orthogonally initialized with ``gain``, zero bias."""
    linear = nn.Linear(n_in, n_out)
    nn.init.orthogonal_(linear.weight, gain)
    nn.init.zeros_(linear.bias)
    return linear


def mlp(n_in: int, hidden: tuple[int, ...], n_out: int, out_gain: float = 1.0) -> nn.Sequential:
    """``n_in -> hidden... -> n_out`` with tanh between layers (gain sqrt(2) hidden, ``out_gain`` last)."""
    parts: list[nn.Module] = []
    size = n_in
    for width in hidden:
        parts += [layer(size, width), nn.Tanh()]
        size = width
    parts.append(layer(size, n_out, out_gain))
    return nn.Sequential(*parts)
