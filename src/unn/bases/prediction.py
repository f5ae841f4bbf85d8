"""Prediction across a known actuation delay: what a delay-compensating output base keeps and computes.

On a robot whose commands reach the motors ``k`` control steps late, the command chosen now acts
on the state the robot will be in ``k`` steps from now, and a controller that decides for the
state it observes chases a past that its own commands in flight have already changed (a notice
trained without delay keeps 0 of 100 presets of arm3 at k = 2, README). Robotics' standard answer to a
known dead time is a predictor (O. J. M. Smith, 1957; here in its state form): remember the ``k``
commands sent that have not arrived yet, run a model of the robot through them from the observed
state, and decide for the predicted state. Two parts:

* `CommandsInFlight`: the explicit per-world memory, the last ``k`` commands each world was sent.
  It is cleared when a world's episode starts (``reset(worlds)``, called by the policy's owner:
  `unn.evaluation.evaluate`, PPO's rollout) and saved in training checkpoints (``state_dict``).
* the joint gains (`fit_joint_gains`, `predicted_joint_state`): how far and how fast each joint
  moves per unit of the command arriving at its motors over one control step, ``q' = q + b u`` and
  ``qdot' = d u``, fitted by least squares on the babbling log. Ideal velocity motors have
  ``b = dt x top speed`` and ``d = top speed`` (`datasheet_gains`); weak motors, friction and
  locked joints show as smaller gains, and so does a shoulder that carries the arm. A first-order
  model that also weighs the observed joint speeds (``q' = q + a qdot + b u``) was tried and not
  kept: it carries a noisy shoulder speed into the prediction (both measured in the README's
  measurement notes).
"""

from __future__ import annotations

import numpy as np
import torch


def datasheet_gains(n_joints: int, dt: float, top_speed: float) -> np.ndarray:
    """The gains of ideal velocity motors, ``(2, n)``: every joint at its commanded speed for the whole step.

    What a base assumes before it has seen its robot move (an S base file saved before the gains
    were fitted)."""
    return np.array([[dt * top_speed] * n_joints, [top_speed] * n_joints])


def fit_joint_gains(arriving: np.ndarray, dq: np.ndarray, qdot_next: np.ndarray) -> np.ndarray:
    """Least squares, per joint, of one control step: ``dq ~ b u`` and ``qdot_next ~ d u``.

    All inputs are ``(samples, n)``: the commands arriving at the motors during the step, the
    joint-angle change over it and the joint speeds at its end. Returns ``(2, n)``, rows ``b`` and
    ``d``; a joint that was never commanded gets zeros (it predicts no motion).
    """
    energy = (arriving**2).sum(0)
    safe = np.where(energy > 0, energy, 1.0)
    return np.where(energy > 0, np.stack([(dq * arriving).sum(0), (qdot_next * arriving).sum(0)]) / safe, 0.0)


def predicted_joint_state(
    gains: np.ndarray, q: np.ndarray, qdot: np.ndarray, pending: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The joint state ``(q, qdot)`` ``(W, n)`` once the commands ``pending`` ``(W, k, n)`` (oldest first,
    ``k >= 1``) have arrived: each moves its joints by ``b u``; the speed is then ``d`` times the last."""
    b, d = gains
    return q + b * pending.sum(axis=1), d * pending[:, -1]


class CommandsInFlight:
    """The last ``latency`` commands each world was sent: what has not reached its motors yet.

    ``commands`` is ``(W, latency, n)``, oldest first, or None before the first episode. As the
    oracle's state does (`unn.control.oracle`), the memory follows the batch it acts on: an act on
    another number of worlds than it holds starts a new batch, every world empty (an evaluation's
    batch of presets after another, one recorded episode after an evaluation), and ``reset(worlds)``
    empties the worlds whose episodes start (indices beyond the batch: a larger batch comes). Worlds
    must keep their places from one act to the next: a vector env stepped in halves, which shows
    the policy half of them at a time, would mix them up (PPO refuses it). With ``latency = 0`` there
    is nothing to remember and every method is a no-op.
    """

    def __init__(self, latency: int, n_joints: int) -> None:
        if latency < 0:
            raise ValueError(f"latency must be >= 0 control steps, got {latency}")
        self.latency, self.n_joints = int(latency), int(n_joints)
        self.commands: np.ndarray | None = None

    @property
    def active(self) -> bool:
        """Whether there is anything to remember (a delay of at least one step)."""
        return self.latency > 0

    def reset(self, worlds: np.ndarray) -> None:
        """The episodes of ``worlds`` (indices into the batch) start: nothing of theirs is in flight."""
        if self.commands is None:
            return
        worlds = np.asarray(worlds, dtype=np.int64).reshape(-1)
        if worlds.size and worlds.max() >= len(self.commands):
            self.commands = None  # a larger batch: its first act starts every world empty
            return
        self.commands[worlds] = 0.0

    def pending(self, n_worlds: int) -> np.ndarray:
        """The commands in flight of the ``n_worlds`` worlds acted on, ``(W, latency, n)`` (a new batch: zeros)."""
        if self.commands is None or len(self.commands) != n_worlds:
            self.commands = np.zeros((n_worlds, self.latency, self.n_joints))
        return self.commands

    def send(self, commands: np.ndarray) -> None:
        """``commands`` ``(W, n)`` leave for the motors now: they join the memory, the oldest arrives."""
        if not self.active:
            return
        memory = self.pending(len(commands))
        memory[:, :-1] = memory[:, 1:]
        memory[:, -1] = commands

    def state_dict(self) -> dict[str, torch.Tensor]:
        """The memory as tensors (what a training checkpoint holds); empty before the first episode."""
        commands = np.zeros((0, self.latency, self.n_joints)) if self.commands is None else self.commands
        return {"commands": torch.from_numpy(commands.copy())}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Continue from a `state_dict` (of a memory with the same latency and joints)."""
        commands = np.asarray(state["commands"], dtype=np.float64)
        if commands.ndim != 3 or commands.shape[1:] != (self.latency, self.n_joints):
            raise ValueError(
                f"commands in flight of shape {commands.shape[1:]} do not fit a memory of {self.latency} step(s) "
                f"x {self.n_joints} joints"
            )
        self.commands = commands.copy() if len(commands) else None
