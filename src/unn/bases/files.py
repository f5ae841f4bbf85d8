"""Saving and loading bases, one file per robot, and building a base of a given type."""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

from unn.bases.analytical import AnalyticalInputBase, AnalyticalOutputBase
from unn.bases.interface import InputBase, OutputBase
from unn.bases.learned import LearnedInputBase, LearnedOutputBase, RLOutputBase
from unn.files import atomic_torch_save, read_torch_file
from unn.robots.spec import ArmSpec, arm_from_dict

BASE_FORMAT = "unn-bases/1"
BASE_TYPES = ("A", "B", "C", "D")


def check_base_type(kind: str) -> str:
    if kind not in BASE_TYPES:
        raise ValueError(f"unknown base type {kind!r}; base types are {list(BASE_TYPES)}")
    return kind


def make_bases(arm: ArmSpec, kind: str, seed: int = 0, fit_steps: int = 4000) -> tuple[InputBase, OutputBase]:
    """New bases of type ``kind`` for ``arm``; B is fitted and C initialized here (takes seconds)."""
    check_base_type(kind)
    if kind == "A":
        return AnalyticalInputBase(arm), AnalyticalOutputBase(arm)
    if kind == "B":
        forward, inverse = LearnedInputBase(arm), LearnedOutputBase(arm)
        forward.fit(steps=fit_steps, seed=seed)
        inverse.fit(steps=fit_steps, seed=seed + 1)
        return forward, inverse
    # C and D: the forward model is known (analytical); the inverse model is retrieved by RL.
    forward = AnalyticalInputBase(arm)
    inverse = RLOutputBase(arm, kind)
    if kind == "C":
        inverse.initialize_from_forward_model(forward.features, seed=seed)
    return forward, inverse


def save_bases(path: str | Path, arm: ArmSpec, input_base: InputBase, output_base: OutputBase) -> Path:
    """One robot's bases in one file (analytical parts are stored as their type only)."""
    payload = {"format": BASE_FORMAT, "arm": asdict(arm), "input": _part(input_base), "output": _part(output_base)}
    return atomic_torch_save(payload, path)


def _part(base: object) -> dict:
    state = base.state_dict() if hasattr(base, "state_dict") else None
    return {"kind": base.kind, "state": state, "fit_error": getattr(base, "fit_error", None)}


def load_bases(path: str | Path, arm: ArmSpec | None = None) -> tuple[ArmSpec, InputBase, OutputBase]:
    """Read one robot's bases; with ``arm``, refuse bases made for another arm."""
    payload = read_torch_file(path, "bases", BASE_FORMAT)
    if payload.get("format") != BASE_FORMAT:
        raise ValueError(f"{path} is not a bases file (format {payload.get('format')!r})")
    try:
        saved = arm_from_dict({k: v for k, v in payload["arm"].items() if k != "name"}, payload["arm"]["name"])
        if arm is not None and saved != arm:
            raise ValueError(f"bases {path} were made for arm {saved.name!r}, not {arm.name!r}: {saved} != {arm}")
        kind_in, kind_out = payload["input"]["kind"], payload["output"]["kind"]
        input_base: InputBase = AnalyticalInputBase(saved) if kind_in == "A" else LearnedInputBase(saved)
        if kind_out == "A":
            output_base: OutputBase = AnalyticalOutputBase(saved)
        elif kind_out == "B":
            output_base = LearnedOutputBase(saved)
        else:
            output_base = RLOutputBase(saved, kind_out)
        for base, part in ((input_base, payload["input"]), (output_base, payload["output"])):
            if part["state"] is not None:
                base.load_state_dict(part["state"])
                base.fit_error = part["fit_error"] or {}
    except (KeyError, TypeError, RuntimeError) as e:
        raise ValueError(f"{path} is a damaged bases file: {e}") from None
    return saved, input_base, output_base
