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
  joint whose estimate reached 0 would be asked for nothing, show nothing, and stay unused for good;
* an actuation delay is learned the same way: per world, a forgetting least-squares fit of the
  joint speeds on each of the last ``max_latency + 1`` commands says which one they answer (the
  lag whose commands explain most of them; a lag replaces the one in use only when it explains
  ``switch_ratio`` times as much). The responses are then fitted to the command that arrived, and
  with a lag ``k > 0`` the base is a Smith predictor, as the S base is (`unn.bases.prediction`): the
  joint state is run through the ``k`` commands still in flight (each moving its joint by its
  response x top speed x dt), the policy gives the robot's input base that predicted state
  (`predicted_observation`), so the notice instructs for where the bar will be (on a pair, only where
  every arm looks ahead by the same lag: ``predict = "auto"``), and the inverse kinematics is solved
  there (``predict``: `PREDICT`). While the lag in use is 0 it computes exactly
  what it did without this.

This is adaptive control's oldest idea (a model's parameters estimated online by recursive least
squares from the plant's own input and output; Astrom & Wittenmark, *Adaptive Control*), kept to
one number per joint and one lag per world. RMA (Kumar et al. 2021) learns its adaptation module by
RL in simulation; this one needs no training. What it does not see: link lengths that drifted or an
encoder that reads off (the joint speeds look right; the bar is elsewhere).

The estimates are the base's `EpisodeMemory` (`unn.bases.interface`): they outlive episodes, since
the robot stays what it became (``reset`` only forgets the command awaiting its answer), and a
training checkpoint keeps them.
"""

from __future__ import annotations

import numpy as np
import torch

from unn.bases.analytical import AnalyticalOutputBase
from unn.bases.interface import split_robot_obs
from unn.bases.prediction import predicted_joint_state
from unn.envs.physics import PhysicsConfig, soft_stop

EXCITED = 0.05
"""The smallest command (share of the top speed) whose answer replaces older evidence."""
MAX_LATENCY = 5
"""The longest actuation delay (control steps) the online base looks for."""
PREDICT = {
    "auto": "as all, but in a world where a pair's arms are found delayed by different lags the notice sees "
    "the present (`unn.bases.interface.observations_for_inputs`); for one arm, all",
    "all": "the notice (through the input base) and the inverse kinematics: a Smith predictor",
    "ik": "the inverse kinematics only; the notice sees the present (README: better where one arm of a "
    "pair is delayed, whose bar the notice would otherwise see ahead of the beam it holds)",
    "none": "nobody; the lag only says which command the joint speeds answer",
}
"""Who is given the state predicted across a learned lag (`OnlineOutputBase` ``predict``)."""


class JointResponse:
    """Per world, the running least-squares estimate of each joint's response to its commands, and
    which of its last commands the joints answer (the actuation delay).

    The response: sums with forgetting ``lam``, ``S_uv = lam S_uv + u v`` and ``S_uu = lam S_uu + u^2``,
    over the steps that count (a command of ``|u| <= EXCITED`` adds its little without forgetting
    anything), with ``u`` the command that arrived (in [-1, 1]: the one sent ``latency`` steps before
    the last) and ``v`` the joint speed measured one control step after it (in units of the top
    speed); the response is ``(S_uv + prior) / (S_uu + prior)``, clipped to [0, 1].

    The delay: for every lag ``k`` in 0 .. ``max_latency`` the same sums over the command sent ``k``
    steps before the last, all forgotten at ``lag_forgetting`` per step. A lag's fit explains
    ``sum_j S_uv^2 / S_uu`` of the joints' motion; ``latency`` moves to the best lag where that
    explains more than ``switch_ratio`` times what the lag in use does, and stays otherwise.

    As `unn.bases.prediction.CommandsInFlight`, it follows the batch it acts on: an act on another
    number of worlds starts a new batch from the prior and lag 0. ``reset(worlds)`` forgets only the
    commands those worlds sent (a new episode's motors start with none in flight); the estimates stay.
    """

    def __init__(
        self,
        n_joints: int,
        forgetting: float = 0.95,
        prior: float = 1.0,
        max_latency: int = MAX_LATENCY,
        lag_forgetting: float = 0.98,
        switch_ratio: float = 1.5,
    ) -> None:
        for name, value in (("forgetting", forgetting), ("lag_forgetting", lag_forgetting)):
            if not 0.0 < value < 1.0:
                raise ValueError(f"{name} must be in (0, 1), got {value}")
        if prior <= 0.0:
            raise ValueError(f"prior must be > 0 (steps of a full-speed command), got {prior}")
        if isinstance(max_latency, bool) or not isinstance(max_latency, (int, np.integer)) or max_latency < 0:
            raise ValueError(f"max_latency must be a whole number of control steps >= 0, got {max_latency!r}")
        if not switch_ratio >= 1.0:
            raise ValueError(f"switch_ratio must be >= 1, got {switch_ratio}")
        self.n_joints, self.forgetting, self.prior = int(n_joints), float(forgetting), float(prior)
        self.max_latency, self.lag_forgetting, self.switch_ratio = int(max_latency), float(lag_forgetting), switch_ratio
        self.sums: np.ndarray | None = None
        """``(W, 2, n)``: S_uv and S_uu of each world and joint."""
        self.commands: np.ndarray | None = None
        """``(W, max_latency + 1, n)``: the last commands of each world, oldest first, NaN where none was sent."""
        self.lag_sums: np.ndarray | None = None
        """``(W, max_latency + 1, 2, n)``: S_uv and S_uu of each world, lag (0 first) and joint."""
        self.latency: np.ndarray | None = None
        """``(W,)``: the lag in use, control steps."""

    active = True
    """It always remembers (`unn.bases.interface.EpisodeMemory`)."""

    def _batch(self, n_worlds: int) -> tuple[np.ndarray, np.ndarray]:
        if self.sums is None or self.commands is None or len(self.sums) != n_worlds:
            depth = self.max_latency + 1
            self.sums = np.zeros((n_worlds, 2, self.n_joints))
            self.commands = np.full((n_worlds, depth, self.n_joints), np.nan)
            self.lag_sums = np.zeros((n_worlds, depth, 2, self.n_joints))
            self.latency = np.zeros(n_worlds, dtype=np.int64)
        return self.sums, self.commands

    @property
    def sent(self) -> np.ndarray | None:
        """``(W, n)``: the command the next joint speeds answer (sent ``latency`` steps before the last),
        NaN where none does; None before the first batch."""
        if self.commands is None or self.latency is None:
            return None
        return self.commands[np.arange(len(self.commands)), self.max_latency - self.latency]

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
        sums, commands = self._batch(len(speed))
        self._observe_lags(speed, counts, commands)
        sent = self.sent
        assert sent is not None  # a batch exists
        use = counts & ~np.isnan(sent)
        u = np.where(use, sent, 0.0)
        # Forget only on a step that brings evidence: a joint the base has stopped asking to move keeps
        # what it showed, where forgetting every step would let the prior pull it back (estimator drift).
        excited = np.abs(u) > EXCITED
        sums *= np.where(excited, self.forgetting, 1.0)[:, None, :]
        sums[:, 0] += u * speed
        sums[:, 1] += u * u
        return excited

    def _observe_lags(self, speed: np.ndarray, counts: np.ndarray, commands: np.ndarray) -> None:
        """Every lag's fit takes the new speeds in; the lag in use moves where another explains far more."""
        assert self.lag_sums is not None and self.latency is not None
        lagged = commands[:, ::-1]  # (W, lags, n), lag 0 first
        u = np.where(counts[:, None, :] & ~np.isnan(lagged), lagged, 0.0)
        self.lag_sums *= self.lag_forgetting
        self.lag_sums[:, :, 0] += u * speed[:, None, :]
        self.lag_sums[:, :, 1] += u * u
        s_uv, s_uu = self.lag_sums[:, :, 0], self.lag_sums[:, :, 1]
        explained = np.divide(s_uv**2, s_uu, out=np.zeros_like(s_uv), where=s_uu > 0).sum(-1)  # (W, lags)
        best = explained.argmax(axis=1)
        worlds = np.arange(len(best))
        better = explained[worlds, best] > self.switch_ratio * explained[worlds, self.latency]
        self.latency = np.where(better, best, self.latency)

    def in_flight(self, n_worlds: int) -> np.ndarray:
        """``(W, max_latency + 1, n)``, oldest first: each world's commands that have not reached its
        motors yet (its last ``latency``), zeros elsewhere (nothing in flight at an episode's start)."""
        _, commands = self._batch(n_worlds)
        assert self.latency is not None
        flying = np.arange(self.max_latency + 1)[None, :] > (self.max_latency - self.latency)[:, None]
        return np.where(flying[..., None], np.nan_to_num(commands), 0.0)

    def send(self, commands: np.ndarray) -> None:
        """``commands`` ``(W, n)``, in [-1, 1], leave for the motors: the answer comes ``latency`` steps later."""
        _, history = self._batch(len(commands))
        history[:, :-1] = history[:, 1:]
        history[:, -1] = commands

    def reset(self, worlds: np.ndarray) -> None:
        """The episodes of ``worlds`` start: no command of theirs awaits an answer (the estimates stay)."""
        if self.commands is None:
            return
        worlds = np.asarray(worlds, dtype=np.int64).reshape(-1)
        if worlds.size and worlds.max() >= len(self.commands):
            self.sums = self.commands = self.lag_sums = self.latency = None  # a larger batch: from the prior
            return
        self.commands[worlds] = np.nan

    def state_dict(self) -> dict[str, torch.Tensor]:
        depth, n = self.max_latency + 1, self.n_joints
        empty = self.sums is None or self.commands is None or self.lag_sums is None or self.latency is None
        arrays = {
            "sums": np.zeros((0, 2, n)) if empty else self.sums,
            "commands": np.zeros((0, depth, n)) if empty else self.commands,
            "lag_sums": np.zeros((0, depth, 2, n)) if empty else self.lag_sums,
            "latency": np.zeros(0, dtype=np.int64) if empty else self.latency,
        }
        return {k: torch.from_numpy(np.array(v, copy=True)) for k, v in arrays.items()}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        if set(state) != {"sums", "commands", "lag_sums", "latency"}:
            raise ValueError(f"joint responses need sums, commands, lag_sums and latency; got {sorted(state)}")
        arrays = {k: torch.as_tensor(v).numpy().copy() for k, v in state.items()}
        sums, commands, lag_sums = (arrays[k].astype(np.float64) for k in ("sums", "commands", "lag_sums"))
        latency = arrays["latency"].astype(np.int64)
        w, depth, n = len(sums), self.max_latency + 1, self.n_joints
        shapes = (sums.shape, commands.shape, lag_sums.shape, latency.shape)
        lags_fit = ((latency >= 0) & (latency < depth)).all()
        if shapes != ((w, 2, n), (w, depth, n), (w, depth, 2, n), (w,)) or not lags_fit:
            raise ValueError(f"joint responses of shapes {shapes} do not fit {n} joints and lags to {self.max_latency}")
        self.sums = self.commands = self.lag_sums = self.latency = None  # an empty batch: the prior
        if w:
            self.sums, self.commands, self.lag_sums, self.latency = sums, commands, lag_sums, latency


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
        max_latency: int = MAX_LATENCY,
        predict: str = "auto",
    ) -> None:
        if predict not in PREDICT:
            raise ValueError(f"predict must be one of {', '.join(PREDICT)}; got {predict!r}")
        if not 0.0 <= trust_above < 1.0:
            raise ValueError(f"trust_above must be in [0, 1), got {trust_above}")
        self.trust_above = float(trust_above)
        """A joint whose response is above this is taken at its datasheet's (1): the base adapts to a joint
        that has (nearly) stopped answering, not to one that lags under load, where driving it harder
        did harm (README: with no threshold arm3 with a payload kept 124 of 200 presets against A's 181;
        a seized joint's response falls below 0.1)."""
        self.predict = predict
        """Who is given the state predicted across a lag (`PREDICT`)."""
        self.inner = inner
        self.arm = inner.arm
        self.model_jacobian = inner.jacobian
        self.dt = PhysicsConfig().dt if dt is None else float(dt)
        """The control step of the env it serves (s): where the physics' soft stop starts to cut."""
        self.memory = JointResponse(self.arm.n_joints, forgetting, prior, max_latency)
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
        self.memory.forget((gains <= self.trust_above) & ~forgotten)  # re-tried, not written off; once a step
        self._gains = self._trusted(gains)
        try:
            action = self.inner.joint_actions(instruction, self._predicted(robot_obs, self._gains))
        finally:
            self._gains = None
        self.memory.send(np.clip(action, -1.0, 1.0))
        return action

    def predicted_observation(self, robot_obs: np.ndarray) -> np.ndarray:
        """The robot observation ``[q, qdot]`` expected when the command chosen now reaches the motors,
        the responses run through the commands in flight (`unn.bases.prediction.predicted_joint_state`);
        ``robot_obs`` itself while every world's lag is 0, or unless ``predict`` is ``"all"`` or ``"auto"``."""
        if self.predict not in ("all", "auto"):
            return robot_obs
        return self._predicted(robot_obs, self._trusted(self.memory.gains(len(robot_obs))))

    def view_lags(self, n_worlds: int) -> np.ndarray | None:
        """How many control steps ahead `predicted_observation` looks in each world, for a policy that keeps
        a pair's views in step (``predict = "auto"``); None in the other modes."""
        if self.predict != "auto":
            return None
        latency = self.memory.latency
        return (
            latency.copy() if latency is not None and len(latency) == n_worlds else np.zeros(n_worlds, dtype=np.int64)
        )

    def _trusted(self, gains: np.ndarray) -> np.ndarray:
        """The responses the base acts on: 1 (the datasheet's) for a joint above ``trust_above``."""
        return np.where(gains <= self.trust_above, gains, 1.0)

    def _predicted(self, robot_obs: np.ndarray, gains: np.ndarray) -> np.ndarray:
        latency = self.memory.latency
        if self.predict == "none" or latency is None or len(latency) != len(robot_obs) or not latency.any():
            return robot_obs
        q, qdot = split_robot_obs(robot_obs, self.arm.n_joints)
        top = self.arm.max_joint_speed
        ahead_q, ahead_qdot = predicted_joint_state(
            np.stack([gains * top * self.dt, gains * top]), q, qdot, self.memory.in_flight(len(q))
        )
        ahead_qdot = np.where(latency[:, None] > 0, ahead_qdot, qdot)  # a world with no lag: as observed
        return np.concatenate([ahead_q, ahead_qdot], axis=-1)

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
