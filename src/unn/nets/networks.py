"""Small building blocks: MLPs with the orthogonal initialization PPO relies on, their sizes, and the
network that carries a Gaussian policy."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from unn.nets.normalization import RunningNorm


@dataclass
class NetworkConfig:
    """Network sizes and the trained Gaussian's initial spread (the ``[network]`` table of a train config)."""

    hidden: tuple[int, ...] = (64, 64)
    """Hidden layer widths of the trained policy network: the notice, or the baseline's actor. C/D bases keep the
    paper's one layer of 64 units."""
    critic_hidden: tuple[int, ...] = (64, 64)
    """Hidden layer widths of the critic (used in training only)."""
    log_std: float | None = None
    """Initial log standard deviation of the trained Gaussian: on the notice's instructions, or on the baseline's
    or the C/D bases' joint actions. Default: each one's own, -2.0 for the notice (of the instruction range),
    -0.5 for joint actions (of the joint speed)."""
    task_frame: bool | None = None
    """Give a notice task-frame features (the task's object in each bar's frame, its target relative to it:
    `unn.policy.frames`). Default: the task's choice (`TaskSpec.task_frame`; off for this repository's tasks)."""

    def __post_init__(self) -> None:
        self.hidden, self.critic_hidden = tuple(self.hidden), tuple(self.critic_hidden)
        for name in ("hidden", "critic_hidden"):
            widths = getattr(self, name)
            if not all(isinstance(w, int) and 1 <= w <= 4096 for w in widths):
                raise ValueError(f"NetworkConfig.{name} must be layer widths in 1 .. 4096, got {list(widths)}")
        if self.log_std is not None and not -5.0 <= self.log_std <= 2.0:
            raise ValueError(f"NetworkConfig.log_std must be in [-5, 2], got {self.log_std}")

    def log_std_kwargs(self) -> dict[str, float]:
        """``{"log_std": ...}`` when set, else nothing, so that each module keeps its own default."""
        return {} if self.log_std is None else {"log_std": self.log_std}


def layer(n_in: int, n_out: int, gain: float = math.sqrt(2), generator: torch.Generator | None = None) -> nn.Linear:
    """A linear layer, orthogonally initialized with ``gain`` from ``generator``, zero bias.

    Without ``generator`` the weights come from a fresh, default-seeded one (loaders, which then
    overwrite them), never from torch's global generator: building a network leaves the caller's
    random state alone. Training always passes one, so that its weights depend on its seed alone."""
    linear = nn.utils.skip_init(nn.Linear, n_in, n_out)  # no default init: it would draw from the global generator
    nn.init.orthogonal_(linear.weight, gain, generator=generator if generator is not None else torch.Generator())
    nn.init.zeros_(linear.bias)
    return linear


def mlp(
    n_in: int, hidden: tuple[int, ...], n_out: int, out_gain: float = 1.0, generator: torch.Generator | None = None
) -> nn.Sequential:
    """``n_in -> hidden... -> n_out`` with tanh between layers (gain sqrt(2) hidden, ``out_gain`` last),
    initialized layer by layer from ``generator`` (see `layer`)."""
    parts: list[nn.Module] = []
    size = n_in
    for width in hidden:
        parts += [layer(size, width, generator=generator), nn.Tanh()]
        size = width
    parts.append(layer(size, n_out, out_gain, generator))
    return nn.Sequential(*parts)


class GaussianNet(nn.Module):
    """What carries a Gaussian policy: running statistics of its input (``norm``), an MLP from the
    normalized input to the Gaussian's mean (``net``, last layer at gain 0.01 so the first actions are
    near 0) and a state-independent log-std (``log_std``). The notice, the baseline's network and the
    C/D output bases are each one."""

    def __init__(
        self,
        n_inputs: int,
        hidden: tuple[int, ...],
        n_outputs: int,
        log_std: float = -0.5,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        self.norm = RunningNorm(n_inputs)
        self.net = mlp(n_inputs, tuple(hidden), n_outputs, out_gain=0.01, generator=generator)
        self.log_std = nn.Parameter(torch.full((n_outputs,), log_std))

    def mean(self, x_normalized: torch.Tensor) -> torch.Tensor:
        """The Gaussian's mean at a normalized input."""
        return self.net(x_normalized)
