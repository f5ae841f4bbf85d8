"""An output base that keeps adapting while it runs: each joint's measured response, learned online.

A robot's motors weaken, its joints seize or stiffen, and it is not told. The fixed output bases
(A, B, S) invert a model of the robot as it was when they were made; an S base fitted again from
babbling catches up, but only after the robot has stopped to babble (`unn.bases.self_supervised`).
`OnlineOutputBase` instead watches what its own commands did, at every control step of its normal
operation, with no babbling, no task reward and nothing fitted beforehand:

* each joint's *response* ``g`` is the share of its commanded speed that it delivered one control
  step later, estimated per world by least squares with exponential forgetting (``forgetting``, a
  memory of about ``1 / (1 - forgetting)`` steps in which the joint was asked to move: one that is
  not asked keeps what it showed) and a prior of 1 (the datasheet's motor) worth
  ``prior`` steps of a full-speed command: a seized joint's response falls to 0, a weak or
  stiff one's below 1. Steps where the physics' soft stop in front of a joint limit would cut the
  command (`unn.envs.physics.BatchedWorlds.step`) are not evidence and are left out;
* a joint whose response stays above ``trust_above`` is taken at 1: what is learnt is a joint that
  has (nearly) stopped answering, not one that lags under load;
* the wrapped base's inverse kinematics then inverts the Jacobian the robot shows, ``J(q) diag(g)``:
  the joints that still move take over what a seized or weak one no longer does (on a redundant arm
  through its minimum-norm solution);
* a distrusted joint forgets its evidence at every step (once), asked to move or not, so the prior brings it
  back to trust within some 25 steps and its next commands test it again: a joint freed again (or one
  that only stalled under a load) is used again, a seized one is found out again. Without this, a
  joint whose estimate reached 0 would be asked for nothing, show nothing, and stay unused for good.

This is adaptive control's oldest idea (a model's parameters estimated online by recursive least
squares from the plant's own input and output; Astrom & Wittenmark, *Adaptive Control*), kept to
one number per joint. RMA (Kumar et al. 2021) learns
its adaptation module by RL in simulation; this one needs no training. What it does not see: link
lengths that drifted or an encoder that reads off (the joint speeds look right; the bar is
elsewhere) and an actuation delay (a lag, not a gain; the S base measures it from babbling).

The estimates are the base's `EpisodeMemory` (`unn.bases.interface`): they outlive episodes, since
the robot stays what it became (``reset`` only forgets the command awaiting its answer), and a
training checkpoint keeps them.
"""

from __future__ import annotations

import numpy as np
import torch

from unn.bases.analytical import AnalyticalOutputBase
from unn.bases.interface import split_robot_obs
from unn.envs.physics import PhysicsConfig, soft_stop

EXCITED = 0.05
"""The smallest command (share of the top speed) whose answer replaces older evidence."""


class JointResponse:
    """Per world, the running least-squares estimate of each joint's response to its commands.

    Sums with forgetting ``lam``, ``S_uv = lam S_uv + u v`` and ``S_uu = lam S_uu + u^2``, over the
    steps that count (a command of ``|u| <= EXCITED`` adds its little without forgetting anything),
    with ``u`` the command sent (in [-1, 1]) and ``v`` the joint speed measured one control step
    later (in units of the top speed); the response is ``(S_uv + prior) / (S_uu + prior)``, clipped
    to [0, 1]. As
    `unn.bases.prediction.CommandsInFlight`, it follows the batch it acts on: an act on another
    number of worlds starts a new batch from the prior. ``reset(worlds)`` forgets only the command
    those worlds were waiting on.
    """

    def __init__(self, n_joints: int, forgetting: float = 0.95, prior: float = 1.0) -> None:
        if not 0.0 < forgetting < 1.0:
            raise ValueError(f"forgetting must be in (0, 1), got {forgetting}")
        if prior <= 0.0:
            raise ValueError(f"prior must be > 0 (steps of a full-speed command), got {prior}")
        self.n_joints, self.forgetting, self.prior = int(n_joints), float(forgetting), float(prior)
        self.sums: np.ndarray | None = None
        """``(W, 2, n)``: S_uv and S_uu of each world and joint."""
        self.sent: np.ndarray | None = None
        """``(W, n)``: the last command of each world, NaN where none awaits its answer."""

    active = True
    """It always remembers (`unn.bases.interface.EpisodeMemory`)."""

    def _batch(self, n_worlds: int) -> tuple[np.ndarray, np.ndarray]:
        if self.sums is None or self.sent is None or len(self.sums) != n_worlds:
            self.sums = np.zeros((n_worlds, 2, self.n_joints))
            self.sent = np.full((n_worlds, self.n_joints), np.nan)
        return self.sums, self.sent

    def gains(self, n_worlds: int) -> np.ndarray:
        """Each world's joint responses, ``(W, n)`` in [0, 1] (1 for a batch not seen yet)."""
        sums, _ = self._batch(n_worlds)
        return np.clip((sums[:, 0] + self.prior) / (sums[:, 1] + self.prior), 0.0, 1.0)

    def forget(self, joints: np.ndarray) -> None:
        """One step of forgetting for the ``joints`` ``(W, n)`` (a mask), whatever they were asked."""
        sums, _ = self._batch(len(joints))
        sums *= np.where(joints, self.forgetting, 1.0)[:, None, :]

    def observe(self, speed: np.ndarray, counts: np.ndarray) -> np.ndarray:
        """The joint speeds ``(W, n)`` (units of the top speed) measured after the last commands;
        ``counts`` ``(W, n)`` says which samples are evidence. Returns where older evidence was
        forgotten (``(W, n)``: the commands that were large enough)."""
        sums, sent = self._batch(len(speed))
        use = counts & ~np.isnan(sent)
        u = np.where(use, sent, 0.0)
        # Forget only on a step that brings evidence: a joint the base has stopped asking to move keeps
        # what it showed, where forgetting every step would let the prior pull it back (estimator drift).
        excited = np.abs(u) > EXCITED
        sums *= np.where(excited, self.forgetting, 1.0)[:, None, :]
        sums[:, 0] += u * speed
        sums[:, 1] += u * u
        return excited

    def send(self, commands: np.ndarray) -> None:
        """``commands`` ``(W, n)``, in [-1, 1], leave for the motors: the next `observe` answers them."""
        _, sent = self._batch(len(commands))
        sent[:] = commands

    def reset(self, worlds: np.ndarray) -> None:
        """The episodes of ``worlds`` start: no command of theirs awaits an answer (the estimates stay)."""
        if self.sent is None:
            return
        worlds = np.asarray(worlds, dtype=np.int64).reshape(-1)
        if worlds.size and worlds.max() >= len(self.sent):
            self.sums = self.sent = None  # a larger batch: it starts from the prior
            return
        self.sent[worlds] = np.nan

    def state_dict(self) -> dict[str, torch.Tensor]:
        sums = np.zeros((0, 2, self.n_joints)) if self.sums is None else self.sums
        sent = np.zeros((0, self.n_joints)) if self.sent is None else self.sent
        return {"sums": torch.from_numpy(sums.copy()), "sent": torch.from_numpy(sent.copy())}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        sums, sent = np.asarray(state["sums"], np.float64), np.asarray(state["sent"], np.float64)
        if sums.shape[1:] != (2, self.n_joints) or sent.shape != (len(sums), self.n_joints):
            raise ValueError(f"joint responses of shapes {sums.shape}, {sent.shape} do not fit {self.n_joints} joints")
        self.sums, self.sent = (sums.copy(), sent.copy()) if len(sums) else (None, None)


class OnlineOutputBase:
    """The A output base on the Jacobian the robot shows, ``J(q) diag(g)``, ``g`` learned online
    (module docstring). On a robot that has not changed ``g`` stays near 1 and it acts as A does.

    It owns ``inner``: the wrapped base's Jacobian becomes the shown one (during each call, the
    responses of the batch it acts on), so ``inner`` is not to be used on its own afterwards.
    """

    kind = "online"
    trainable = False

    def __init__(
        self,
        inner: AnalyticalOutputBase,
        forgetting: float = 0.95,
        prior: float = 1.0,
        dt: float | None = None,
        trust_above: float = 0.3,
    ) -> None:
        if not 0.0 <= trust_above < 1.0:
            raise ValueError(f"trust_above must be in [0, 1), got {trust_above}")
        self.trust_above = float(trust_above)
        """A joint whose response is above this is taken at its datasheet's (1): the base adapts to a joint
        that has (nearly) stopped answering, not to one that lags under load, where driving it harder
        did harm (README: with no threshold arm3 with a payload kept 124 of 200 presets against A's 181;
        a seized joint's response falls below 0.1)."""
        self.inner = inner
        self.arm = inner.arm
        self.model_jacobian = inner.jacobian
        self.dt = PhysicsConfig().dt if dt is None else float(dt)
        """The control step of the env it serves (s): where the physics' soft stop starts to cut."""
        self.memory = JointResponse(self.arm.n_joints, forgetting, prior)
        self._gains: np.ndarray | None = None
        inner.jacobian = self._shown_jacobian

    def _shown_jacobian(self, q: np.ndarray) -> np.ndarray:
        jac = self.model_jacobian(q)
        return jac if self._gains is None else jac * self._gains[..., None, :]

    def joint_actions(self, instruction: np.ndarray, robot_obs: np.ndarray) -> np.ndarray:
        """Learn from what the last commands did (the speeds in ``robot_obs``), then the wrapped base's
        commands for the Jacobian the robot shows; they join the memory (one control step of these worlds)."""
        arm = self.arm
        q, qdot = split_robot_obs(robot_obs, arm.n_joints)
        speed = qdot / arm.max_joint_speed
        forgotten = self.memory.observe(speed, self._unhindered(q))
        gains = self.memory.gains(len(q))
        distrusted = gains <= self.trust_above
        self.memory.forget(distrusted & ~forgotten)  # re-tried, not written off (module docstring); once a step
        self._gains = np.where(distrusted, gains, 1.0)
        try:
            action = self.inner.joint_actions(instruction, robot_obs)
        finally:
            self._gains = None
        self.memory.send(np.clip(action, -1.0, 1.0))
        return action

    def _unhindered(self, q: np.ndarray) -> np.ndarray:
        """Where the last commands were not cut by the soft stop in front of a joint limit (the physics'
        own rule, `unn.envs.physics.soft_stop`, for twice the speed: judged at the present angles, one
        control step after the commands left)."""
        sent = self.memory.sent
        if sent is None or len(sent) != len(q):
            return np.zeros(q.shape, dtype=bool)
        wanted = 2.0 * np.nan_to_num(sent) * self.arm.max_joint_speed
        lower, upper = np.asarray(self.arm.joint_lower), np.asarray(self.arm.joint_upper)
        return soft_stop(wanted, q, lower, upper, self.dt) == wanted
