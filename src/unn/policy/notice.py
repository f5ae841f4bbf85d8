"""The notice (the paper's UNN): task knowledge, robot-independent, in one portable file.

The notice maps ``s' = concat[s'_1, ..., s'_k, s_t]`` (every robot's features from its input base,
then the task observation) to one instruction per robot. Its input statistics are part of it.
Its interface signature says what those vectors mean; loading a notice where the interface
differs fails with a message naming the difference. A notice is a `PolicyNetwork`, the kind of
network that carries a policy's Gaussian (the baseline's network is another).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import torch

from unn.bases.interface import FEATURES, INSTRUCTION, INSTRUCTION_SCALE
from unn.files import atomic_torch_save, read_torch_file
from unn.nets import GaussianNet
from unn.policy.frames import frame_features, frame_names

NOTICE_FORMAT = "unn-notice/3"
"""3: a notice may have a task frame (`unn.policy.frames`). 2: instructions of up to 8 m/s, 8 m/s,
10 rad/s through saturating A bases (read as a notice without a frame). 1 (before 2026-12-15): up to
2 m/s, 2 m/s, 4 rad/s through damped A bases; such notices cannot be loaded."""
READABLE_FORMATS = (NOTICE_FORMAT, "unn-notice/2")
OLD_FORMATS = {"unn-notice/1": "instructions of +-2 m/s through damped A bases"}


@dataclass(frozen=True)
class NoticeSignature:
    """The interface a notice was trained on."""

    task_id: str
    task_version: int
    n_robots: int
    task_obs: tuple[str, ...]
    features: tuple[str, ...] = FEATURES
    instruction: tuple[str, ...] = INSTRUCTION
    instruction_scale: tuple[float, ...] = INSTRUCTION_SCALE

    @property
    def n_inputs(self) -> int:
        return self.n_robots * len(self.features) + len(self.task_obs)

    @property
    def n_outputs(self) -> int:
        return self.n_robots * len(self.instruction)

    def differences(self, other: NoticeSignature) -> list[str]:
        """Human-readable differences from ``other`` (empty when they match)."""
        return [
            f"{f.name}: notice has {getattr(self, f.name)!r}, here it is {getattr(other, f.name)!r}"
            for f in fields(self)
            if getattr(self, f.name) != getattr(other, f.name)
        ]

    @classmethod
    def from_dict(cls, data: dict) -> NoticeSignature:
        values: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
        return cls(**values)


class PolicyNetwork(GaussianNet):
    """The network that carries a policy's Gaussian (`unn.nets.GaussianNet`) on the policy's whole input.
    The notice is one; the baseline's network on the raw observations is another (`unn.policy.agents.baseline`).

    ``output_widths`` says how the output divides among the robots, in order: one instruction each
    for a notice, each robot's joint actions for the baseline.
    """

    def __init__(
        self,
        n_inputs: int,
        hidden: tuple[int, ...],
        output_widths: tuple[int, ...],
        log_std: float = -0.5,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__(n_inputs, tuple(hidden), sum(output_widths), log_std, generator)
        self.hidden = tuple(hidden)
        self.output_widths = tuple(output_widths)

    def inputs(self, x: torch.Tensor) -> torch.Tensor:
        """What the network reads of an input ``x``: ``x`` itself (a notice may add task-frame features)."""
        return x

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The deterministic output (the Gaussian's mean) for a raw (unnormalized) input."""
        return self.net(self.norm(self.inputs(x)))


class Notice(PolicyNetwork):
    """``s'`` -> mean instruction (one per robot), with a state-independent log-std for training.

    The initial std, e^-2 = 0.135 of the instruction range (about 1.1 m/s), is about the physical
    size of the baseline's (0.61 of 3 rad/s per joint); e^-0.5 of the wide range flung the arm.
    ``frame`` (``(object,)`` or ``(object, target)``, task-observation prefixes; empty for none) adds
    task-frame features to what the network reads (`unn.policy.frames`); it is saved with the notice.
    """

    def __init__(
        self,
        signature: NoticeSignature,
        hidden: tuple[int, ...] = (64, 64),
        log_std: float = -2.0,
        generator: torch.Generator | None = None,
        frame: tuple[str, ...] = (),
    ) -> None:
        widths = (len(signature.instruction),) * signature.n_robots
        self.frame = tuple(frame)
        n_frame = len(frame_names(self.frame, signature.n_robots, signature.task_obs))
        super().__init__(signature.n_inputs + n_frame, hidden, widths, log_std, generator)
        self.signature = signature

    def inputs(self, x: torch.Tensor) -> torch.Tensor:
        """``s'``, then its task-frame features if the notice has a frame."""
        if not self.frame:
            return x
        extra = frame_features(x, self.frame, self.signature.n_robots, self.signature.task_obs)
        return torch.cat([x, extra], dim=-1)

    # ------------------------------------------------------------------ files
    def save(self, path: str | Path) -> Path:
        """Write the notice (weights, statistics, signature) atomically."""
        payload = {
            "format": NOTICE_FORMAT,
            "signature": asdict(self.signature),
            "hidden": list(self.hidden),
            "frame": list(self.frame),
            "state": self.state_dict(),
        }
        return atomic_torch_save(payload, path)

    @classmethod
    def load(cls, path: str | Path, expected: NoticeSignature | None = None) -> Notice:
        """Read a notice; with ``expected``, refuse one whose interface differs."""
        payload = read_torch_file(path, "notice")  # the format is checked below, old ones by name
        if payload.get("format") in OLD_FORMATS:
            raise ValueError(
                f"{path} is a notice of the old interface {payload['format']} "
                f"({OLD_FORMATS[payload['format']]}); this version reads {NOTICE_FORMAT}: retrain the notice"
            )
        if payload.get("format") not in READABLE_FORMATS:
            raise ValueError(
                f"{path} is not a notice file (format {payload.get('format')!r}, expected {NOTICE_FORMAT})"
            )
        try:
            signature = NoticeSignature.from_dict(payload["signature"])
            notice = cls(signature, tuple(payload["hidden"]), frame=tuple(payload.get("frame", ())))
            notice.load_state_dict(payload["state"])
        except (KeyError, TypeError, RuntimeError) as e:
            raise ValueError(f"{path} is a damaged notice file: {e}") from None
        if expected is not None:
            notice.check_fits(expected, str(path))
        return notice

    def check_fits(self, expected: NoticeSignature, name: str = "") -> None:
        """Refuse a notice whose interface differs from ``expected`` (``name``: its file, for the message)."""
        if diff := self.signature.differences(expected):
            raise ValueError(f"notice {name or '(in memory)'} does not fit this task/robot: " + "; ".join(diff))
