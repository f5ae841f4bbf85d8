"""Saving and loading bases, one file per robot, and building a base of a given type."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from torch import nn

from unn.bases.analytical import AnalyticalInputBase, AnalyticalOutputBase
from unn.bases.interface import InputBase, OutputBase
from unn.bases.learned import JacobianOutputBase, LearnedInputBase, RLOutputBase, b_output_base
from unn.bases.self_supervised import (
    BabblingConfig,
    SelfSupervisedInputBase,
    SelfSupervisedOutputBase,
    fit_self_supervised_bases,
)
from unn.files import atomic_torch_save, read_torch_file
from unn.robots.changes import RobotChange
from unn.robots.spec import ArmSpec, arm_from_dict

BASE_FORMAT = "unn-bases/1"
BASE_TYPES = ("A", "B", "C", "D", "S")
FIXED_TYPES = ("A", "B", "S")
"""Base types that stay fixed while a notice is trained or transferred (C and D are trained by RL)."""
C_INITS = ("forward_model", "A")
"""What a C output base's mean may be initialized to (`BasesConfig.c_init`)."""


def check_base_type(kind: str) -> str:
    if kind not in BASE_TYPES:
        raise ValueError(f"unknown base type {kind!r}; base types are {list(BASE_TYPES)}")
    return kind


@dataclass
class BasesConfig:
    """The robots' bases: their types and what building them costs (the ``[bases]`` table of a train config)."""

    types: tuple[str, ...] = ("A",)
    """Base type per robot (one type for all robots): A, B or S for agent=notice, or C or D on every robot to
    train the notice together with them; C or D (A or B for robots whose bases stay fixed) for agent=bases.
    The baseline has no bases."""
    fit_steps: int = 4000
    """Type B: supervised fitting steps of the input base's network (minibatches of 1024), and of the output
    base's of version 1."""
    fit_samples: int = 200_000
    """Type B: samples drawn uniformly over the joint ranges and speeds to fit on."""
    init_steps: int = 2000
    """Type C: fitting steps of the output base's initialization (`c_init`)."""
    init_samples: int = 100_000
    """Type C: samples of that initialization."""
    c_init: str = "forward_model"
    """Type C: what the output base's mean is first fitted to (`C_INITS`): "forward_model", the paper's
    recipe, a Jacobian-transpose controller of the forward model alone; "A", the arm's A output base, so a
    deployed robot's C bases start from what it runs (`unn.experiments.adapt`'s (b) and (c))."""
    babble_samples: int = 32_768
    """Type S: transitions of motor babbling on the (changed) robot to fit on (x 0.02 s of robot time)."""
    babble_fit_steps: int = 3000
    """Type S: fitting steps of each of the two networks on the babbling log."""
    jacobian_fit_steps: int = 12_000
    """Type B: fitting steps of the output base's Jacobian network (`B_OUTPUT_VERSION` 3; version 2 had 4000)."""

    def __post_init__(self) -> None:
        self.types = tuple(self.types)
        for kind in self.types:
            check_base_type(kind)
        if self.c_init not in C_INITS:
            raise ValueError(f"BasesConfig.c_init must be one of {list(C_INITS)}, got {self.c_init!r}")
        for name in (
            "fit_steps",
            "fit_samples",
            "init_steps",
            "init_samples",
            "babble_samples",
            "babble_fit_steps",
            "jacobian_fit_steps",
        ):
            if not 1 <= getattr(self, name) <= 10_000_000:
                raise ValueError(f"BasesConfig.{name} must be in 1 .. 10,000,000, got {getattr(self, name)}")


def make_bases(
    arm: ArmSpec,
    kind: str,
    seed: int = 0,
    config: BasesConfig | None = None,
    log_std: float = -0.5,
    change: RobotChange | None = None,
) -> tuple[InputBase, OutputBase]:
    """New bases of type ``kind`` for ``arm``; B and S are fitted and C initialized here (B: about a minute of CPU).

    ``config`` sets the fitting budgets; ``log_std`` is a C/D output base's initial log-std. Everything
    random here (initial weights, samples, minibatches) comes from generators seeded with ``seed``. S bases
    are fitted on babbling of the robot as it is, ``arm`` changed by ``change``; the other types
    know only the model ``arm``.
    """
    check_base_type(kind)
    config = config or BasesConfig()
    if kind == "A":
        return AnalyticalInputBase(arm), AnalyticalOutputBase(arm)
    if kind == "S":
        babbling = BabblingConfig(samples=config.babble_samples, seed=seed)
        forward_s, inverse_s, _ = fit_self_supervised_bases(arm, change, babbling, config.babble_fit_steps, seed)
        return forward_s, inverse_s
    generator = torch.Generator().manual_seed(seed)  # the networks' initial weights
    if kind == "B":
        forward_b, inverse_b = LearnedInputBase(arm, generator=generator), JacobianOutputBase(arm, generator=generator)
        forward_b.fit(samples=config.fit_samples, steps=config.fit_steps, seed=seed)
        inverse_b.fit(samples=config.fit_samples, steps=config.jacobian_fit_steps, seed=seed + 1)
        return forward_b, inverse_b
    # C and D: the forward model is known (analytical); the inverse model is retrieved by RL.
    forward = AnalyticalInputBase(arm)
    inverse = RLOutputBase(arm, kind, log_std=log_std, generator=generator)
    budget = {"samples": config.init_samples, "steps": config.init_steps, "seed": seed}
    if kind == "C" and config.c_init == "A":
        inverse.initialize_from_output_base(AnalyticalOutputBase(arm), **budget)
    elif kind == "C":
        inverse.initialize_from_forward_model(forward.features, **budget)
    return forward, inverse


def save_bases(path: str | Path, arm: ArmSpec, input_base: InputBase, output_base: OutputBase) -> Path:
    """One robot's bases in one file (analytical parts are stored as their type only)."""
    payload = {"format": BASE_FORMAT, "arm": asdict(arm), "input": _part(input_base), "output": _part(output_base)}
    return atomic_torch_save(payload, path)


def _part(base: InputBase | OutputBase) -> dict:
    state = base.state_dict() if hasattr(base, "state_dict") else None
    part = {"kind": base.kind, "state": state, "fit_error": getattr(base, "fit_error", None)}
    version = getattr(base, "version", None)  # set by the output bases whose file layout has changed
    if version is not None:
        part["version"] = version
    return part


def load_bases(path: str | Path, arm: ArmSpec | None = None) -> tuple[ArmSpec, InputBase, OutputBase]:
    """Read one robot's bases; with ``arm``, refuse bases made for another arm."""
    payload = read_torch_file(path, "bases", BASE_FORMAT)
    try:
        saved = arm_from_dict({k: v for k, v in payload["arm"].items() if k != "name"}, payload["arm"]["name"])
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{path} is a damaged bases file: {e}") from None
    if arm is not None and saved != arm:
        raise ValueError(f"bases {path} were made for arm {saved.name!r}, not {arm.name!r}: {saved} != {arm}")
    try:
        kind_in, kind_out = payload["input"]["kind"], payload["output"]["kind"]
        inputs = {"A": AnalyticalInputBase, "B": LearnedInputBase, "S": SelfSupervisedInputBase}
        if kind_in not in inputs:
            raise TypeError(f"unknown input base type {kind_in!r}")
        input_base: InputBase = inputs[kind_in](saved)
        if kind_out == "A":
            output_base: OutputBase = AnalyticalOutputBase(saved)
        elif kind_out == "B":
            output_base = b_output_base(saved, payload["output"].get("version", 1))
        elif kind_out == "S":
            output_base = SelfSupervisedOutputBase(saved)
        else:
            output_base = RLOutputBase(saved, kind_out, version=payload["output"].get("version", 1))
        for base, part in ((input_base, payload["input"]), (output_base, payload["output"])):
            if part["state"] is not None:
                if not isinstance(base, nn.Module):
                    raise TypeError(f"a type-{part['kind']} base holds no network state")
                base.load_state_dict(part["state"])
                # torch types Module.__setattr__ for tensors and modules; other values are plain attributes
                base.fit_error = part["fit_error"] or {}  # type: ignore[assignment]
    except (KeyError, TypeError, ValueError, RuntimeError) as e:  # ValueError: a version no base has
        raise ValueError(f"{path} is a damaged bases file: {e}") from None
    return saved, input_base, output_base
