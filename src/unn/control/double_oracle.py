"""A scripted model-based controller for the double-catcher: the ceiling on its presets.

Both arms follow one plan for the beam. Before the catch, each bar runs (in joint space, every
joint at full speed) to the configuration that puts it under the beam's grip point, -GRIP or
+GRIP along the beam, where the ballistic beam will be when its centre comes down to
`CATCH_HEIGHT`; just before the impact the bars give way downward. Once both effectors touch
the beam, a virtual beam pose moves from the caught pose toward the target at a bounded speed,
and each bar tracks the point of that virtual beam where it holds the real one (its grip slides
back toward +-GRIP slowly and symmetrically, which leaves the beam in place), with the virtual
beam's twist as feed-forward and damped-least-squares IK. Everything is batched in numpy.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from unn.envs.double_catcher import BEAM_RADIUS, place_arms, wrap_angle
from unn.envs.physics import LINK_RADIUS
from unn.robots.kinematics import bar_pose, inverse_kinematics
from unn.robots.spec import ArmSpec

GRAVITY = 9.81
CATCH_HEIGHT = 1.0
"""Height (m) of the beam's centre where the bars wait for it."""
GRIP = 0.25
"""Distance (m) from the beam's centre, along it, to each arm's grip point."""
GRIP_DEPTH = BEAM_RADIUS + LINK_RADIUS
"""The bar's centre sits this far (m) under the beam's axis: the beam rests on the link's tip."""
LEAD = np.array([0.1, 0.1, 0.3])
"""Largest lead (m, m, rad) of the virtual beam over the real one while carrying."""


class DoubleCatcherOracle:
    """Catches the beam with both bars and carries it to the target.

    ``act(obs)`` takes a batch of `DoubleCatcherEnv` observations and returns actions in [-1, 1];
    ``reset(worlds)`` starts new episodes in those sub-envs (call it whenever one starts).
    """

    def __init__(
        self,
        robots: Sequence[str | Path | ArmSpec] = ("arm3", "arm4"),
        dt: float = 0.02,
        gain: float = 10.0,
        joint_gain: float = 25.0,
        ik_iterations: int = 8,
        cushion: float = 0.5,
        carry_gain: float = 2.0,
        carry_speed: float = 0.4,
        carry_spin: float = 0.8,
        regrip: float = 0.1,
    ) -> None:
        self.arms = place_arms(robots)
        self.dt = dt
        """The env's control period (s)."""
        self.gain = gain
        """Bar pose feedback while carrying (1/s)."""
        self.joint_gain = joint_gain
        """Joint-space feedback toward the catching configuration (1/s)."""
        self.ik_iterations = ik_iterations
        """IK iterations per step refining the catching configuration (warm-started)."""
        self.cushion = cushion
        """Fraction of the beam's fall speed at which the bars give way just before the impact."""
        self.carry_gain = carry_gain
        """Feedback of the virtual beam toward the target (1/s)."""
        self.carry_speed = carry_speed
        """Largest speed (m/s) and spin (rad/s) of the virtual beam."""
        self.carry_spin = carry_spin
        self.regrip = regrip
        """Fraction of the grip spacing error corrected per step while carrying."""
        self._resize(0)

    def _resize(self, size: int) -> None:
        self.caught = np.zeros(size, dtype=bool)
        self.fresh = np.ones(size, dtype=bool)
        self.virtual = np.zeros((size, 3))
        self.goals = [np.zeros((size, arm.n_joints)) for arm in self.arms]

    def reset(self, worlds: np.ndarray) -> None:
        worlds = np.asarray(worlds, dtype=np.int64)
        if worlds.size and worlds.max() >= self.caught.size:
            self._resize(int(worlds.max()) + 1)
        self.caught[worlds] = False
        self.fresh[worlds] = True

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        task = np.asarray(obs["task"], dtype=np.float64)
        if self.caught.size != task.shape[0]:
            self._resize(task.shape[0])
        beam = np.stack([task[:, 0], task[:, 1], np.arctan2(task[:, 3], task[:, 2])], axis=-1)
        velocity = task[:, 4:7]
        target = np.stack([task[:, 7], task[:, 8], np.arctan2(task[:, 10], task[:, 9])], axis=-1)
        q = [np.asarray(obs[f"robot_{k}"], dtype=np.float64)[:, : arm.n_joints] for k, arm in enumerate(self.arms)]
        bars = [bar_pose(arm, qk) for arm, qk in zip(self.arms, q, strict=True)]

        newly = ~self.caught & (task[:, 11] > 0.5) & (task[:, 12] > 0.5)
        self.virtual[newly] = beam[newly]
        self.caught |= newly
        carry_plan, carry_twist = self._carry_plan(beam, target)
        catch_plan, catch_twist = self._catch_plan(beam, velocity)
        caught = self.caught[:, None]
        plan = np.where(caught, carry_plan, catch_plan)
        plan_twist = np.where(caught, carry_twist, catch_twist)
        u = np.stack([np.cos(plan[:, 2]), np.sin(plan[:, 2])], axis=-1)
        normal = np.stack([-u[:, 1], u[:, 0]], axis=-1)

        # Where each bar holds the real beam, along it; carrying, the spacing of the two grips
        # drifts back toward 2 GRIP, symmetrically so that friction leaves the beam in place.
        beam_u = np.stack([np.cos(beam[:, 2]), np.sin(beam[:, 2])], axis=-1)
        along = [((bar[:, :2] - beam[:, :2]) * beam_u).sum(-1) for bar in bars]
        middle, half = 0.5 * (along[0] + along[1]), 0.5 * (along[1] - along[0])
        half = half + self.regrip * (GRIP - half)

        actions = []
        for slot, arm in enumerate(self.arms):
            side = 2 * slot - 1
            grip = np.where(self.caught, middle + side * half, side * GRIP)
            offset = grip[:, None] * u - GRIP_DEPTH * normal
            # Carrying, a bar stays parallel to the beam so that the beam keeps resting on the
            # link's tip: the two tips' heights, not the bars' angles, turn the beam.
            angle = np.where(self.caught, beam[:, 2], plan[:, 2])
            wanted = np.concatenate([plan[:, :2] + offset, angle[:, None]], axis=-1)
            feed = plan_twist.copy()  # the planned beam motion, seen at the grip point
            feed[:, 0] -= plan_twist[:, 2] * offset[:, 1]
            feed[:, 1] += plan_twist[:, 2] * offset[:, 0]

            # Catching: run to the configuration that puts the bar at its grip, every joint at
            # full speed at once (a Cartesian path is slower from a far start).
            goal = self.goals[slot]
            if self.fresh.any():
                goal[self.fresh] = closest_solution(arm, slot, q[slot][self.fresh], wanted[self.fresh])
            self.goals[slot] = goal = solve_pose(arm, goal, wanted, self.ik_iterations)
            reach = np.clip(self.joint_gain * (goal - q[slot]), -arm.max_joint_speed, arm.max_joint_speed)
            reach += inverse_kinematics(arm, q[slot], feed)

            # Carrying: track the virtual beam's grip point, with its twist as feed-forward.
            error = wanted - bars[slot]
            error[:, 2] = wrap_angle(error[:, 2])
            hold = inverse_kinematics(arm, q[slot], feed + self.gain * error)

            actions.append(np.where(caught, hold, reach) / arm.max_joint_speed)
        self.fresh[:] = False
        return np.clip(np.concatenate(actions, axis=-1), -1.0, 1.0).astype(np.float32)

    def _carry_plan(self, beam: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Move the virtual beam one step so that the real one goes to the target: pose and twist.

        The virtual beam integrates the real beam's error (so contact offsets and sag do not
        leave a steady error) and is kept within `LEAD` of the real beam, so that it does not
        wind up when the arms cannot follow.
        """
        error = target - beam
        error[:, 2] = wrap_angle(error[:, 2])
        twist = self.carry_gain * error
        speed = np.linalg.norm(twist[:, :2], axis=-1, keepdims=True)
        twist[:, :2] *= np.minimum(1.0, self.carry_speed / np.maximum(speed, 1e-9))
        twist[:, 2] = np.clip(twist[:, 2], -self.carry_spin, self.carry_spin)
        twist = np.where(self.caught[:, None], twist, 0.0)
        lead = self.virtual + self.dt * twist - beam
        lead[:, 2] = wrap_angle(lead[:, 2])
        lead = np.clip(lead, -LEAD, LEAD)
        self.virtual = np.where(self.caught[:, None], beam + lead, self.virtual)
        return self.virtual.copy(), twist

    def _catch_plan(self, beam: np.ndarray, velocity: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Where the falling beam crosses `CATCH_HEIGHT`, and the bars' give-way twist near it."""
        drop = np.maximum(beam[:, 1] - CATCH_HEIGHT, 0.0)
        vy = velocity[:, 1]
        t = (vy + np.sqrt(vy**2 + 2 * GRAVITY * drop)) / GRAVITY
        plan = beam + velocity * t[:, None]
        plan[:, 1] = np.minimum(beam[:, 1], CATCH_HEIGHT)
        # Just before the impact the bars move down with part of the beam's speed, to soften it.
        arrival = np.minimum(vy - GRAVITY * t, 0.0)
        twist = np.zeros_like(beam)
        twist[:, 1] = np.where(t < 0.06, self.cushion * arrival, 0.0)
        return plan, twist


def solve_pose(arm: ArmSpec, q: np.ndarray, pose: np.ndarray, iterations: int, step: float = 0.5) -> np.ndarray:
    """Configurations near ``q`` ``(W, n)`` that put the bar at ``pose`` ``(W, 3)``, by damped Newton steps."""
    lower, upper = np.asarray(arm.joint_lower), np.asarray(arm.joint_upper)
    for _ in range(iterations):
        error = pose - bar_pose(arm, q)
        error[:, 2] = wrap_angle(error[:, 2])
        dq = inverse_kinematics(arm, q, error)
        dq *= np.minimum(1.0, step / np.maximum(np.abs(dq).max(axis=-1, keepdims=True), 1e-12))
        q = np.clip(q + dq, lower, upper)
    return q


def closest_solution(arm: ArmSpec, slot: int, q: np.ndarray, pose: np.ndarray, iterations: int = 30) -> np.ndarray:
    """The configuration reaching ``pose`` that the arm gets to soonest from ``q``, among several.

    IK from the current configuration can end in a local minimum at a joint limit or in the far
    elbow solution, so it also starts from the mirrored elbow and from a few upright postures,
    and keeps the solution that reaches the pose with the smallest largest joint move.
    """
    n, k = arm.n_joints, q.shape[0]
    mirrored = q.copy()
    mirrored[:, 1:] *= -1.0
    starts = [q, mirrored]
    for first in (0.6, 1.2, 1.9, 2.5):
        rest = (np.pi / 2 - first) / max(n - 1, 1)
        upright = np.array([first] + [rest] * (n - 1)) if slot == 0 else np.array([np.pi - first] + [-rest] * (n - 1))
        starts.append(np.broadcast_to(upright, (k, n)))
    candidates = solve_pose(arm, np.concatenate(starts), np.tile(pose, (len(starts), 1)), iterations)
    error = np.tile(pose, (len(starts), 1)) - bar_pose(arm, candidates)
    error[:, 2] = wrap_angle(error[:, 2])
    miss = np.linalg.norm(error[:, :2], axis=-1) + 0.2 * np.abs(error[:, 2])
    travel = np.abs(candidates - np.tile(q, (len(starts), 1))).max(axis=-1)
    cost = (travel + 100.0 * np.maximum(miss - 0.01, 0.0)).reshape(len(starts), k)
    best = cost.argmin(axis=0)
    return candidates.reshape(len(starts), k, n)[best, np.arange(k)]
