"""What a base exchanges with the notice: the robot-agnostic features and the instruction.

Every base, whatever its type, speaks this interface, which is what lets one notice drive arms
of any number of joints. Shapes carry a leading batch dimension.

* input base: robot observation ``[q (n), qdot (n)]`` -> features ``s'_i`` (`FEATURES`);
* output base: instruction (`INSTRUCTION`, in [-1, 1] units scaled by `INSTRUCTION_SCALE`) and
  robot observation -> joint velocity action in [-1, 1]^n (scaled by the arm's top speed).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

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
    kind: str

    def joint_actions(self, instruction: np.ndarray, robot_obs: np.ndarray) -> np.ndarray: ...


def split_robot_obs(robot_obs: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``[q, qdot]`` -> ``(q, qdot)``, checking the width against the arm's joint count."""
    if robot_obs.shape[-1] != 2 * n:
        raise ValueError(f"robot observation has {robot_obs.shape[-1]} entries, expected {2 * n} for {n} joints")
    return robot_obs[..., :n].astype(np.float64), robot_obs[..., n:].astype(np.float64)
