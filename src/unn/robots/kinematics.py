"""Batched planar kinematics of an `ArmSpec`, in numpy.

Every function takes joint arrays of shape ``(..., n)`` and works over all leading dimensions at
once, so one call serves a whole batch of environments. Conventions:

* ``phi_i = q_1 + ... + q_i`` is the absolute angle of link ``i``;
* the bar is centred on the tip of link ``n`` and perpendicular to it, so its pose is
  ``(x, y, theta)`` with ``theta = phi_n - pi/2``: a level bar (theta = 0) sits on a link that
  points straight up.
"""

from __future__ import annotations

import functools

import numpy as np

from unn.robots.spec import ArmSpec

BAR_ANGLE_OFFSET = -np.pi / 2
"""theta_bar = phi_n + BAR_ANGLE_OFFSET."""
_EYE3 = np.eye(3)
"""The damping term's identity (J J^T is 3 x 3 for every arm)."""


def joint_positions(arm: ArmSpec, q: np.ndarray) -> np.ndarray:
    """Positions of the base, every joint and the tip: shape ``(..., n + 1, 2)``."""
    q = np.asarray(q, dtype=np.float64)
    phi = np.cumsum(q, axis=-1)
    lengths = np.asarray(arm.link_lengths)
    steps = np.stack([lengths * np.cos(phi), lengths * np.sin(phi)], axis=-1)
    base = np.broadcast_to(np.asarray(arm.base), steps.shape[:-2] + (1, 2))
    return np.concatenate([base, base + np.cumsum(steps, axis=-2)], axis=-2)


def bar_pose(arm: ArmSpec, q: np.ndarray) -> np.ndarray:
    """Bar pose ``(x, y, theta)`` with theta unwrapped (not reduced to [-pi, pi)): ``(..., 3)``."""
    q = np.asarray(q, dtype=np.float64)
    tip = joint_positions(arm, q)[..., -1, :]
    theta = q.sum(axis=-1) + BAR_ANGLE_OFFSET
    return np.concatenate([tip, theta[..., None]], axis=-1)


def bar_jacobian(arm: ArmSpec, q: np.ndarray) -> np.ndarray:
    """The 3 x n Jacobian of the bar pose with respect to the joint angles: ``(..., 3, n)``.

    Column j is the bar twist produced by a unit speed of joint j: it moves every link from j on,
    so dx/dq_j = -sum_{i>=j} l_i sin(phi_i), dy/dq_j = sum_{i>=j} l_i cos(phi_i), dtheta/dq_j = 1.
    A caller that needs it several times at one ``q`` computes it once and passes it on
    (``jac=`` of the inverse kinematics).
    """
    _, lc, ls = _link_terms(arm, np.asarray(q, dtype=np.float64))
    return _jacobian(lc, ls)


def bar_twist(arm: ArmSpec, q: np.ndarray, qdot: np.ndarray) -> np.ndarray:
    """Bar twist ``(vx, vy, omega) = J(q) qdot``: ``(..., 3)``."""
    return np.einsum("...ij,...j->...i", bar_jacobian(arm, q), np.asarray(qdot, dtype=np.float64))


def bar_state(arm: ArmSpec, q: np.ndarray, qdot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(bar_pose(arm, q), bar_twist(arm, q, qdot))`` with the trigonometry done once.

    The same operations in the same order as the two functions, so the values are identical to
    theirs (tested); this is the input base's per-step forward model.
    """
    q = np.asarray(q, dtype=np.float64)
    phi, lc, ls = _link_terms(arm, q)
    base = np.asarray(arm.base)
    x, y = base[0] + np.cumsum(lc, axis=-1)[..., -1], base[1] + np.cumsum(ls, axis=-1)[..., -1]
    pose = np.stack([x, y, q.sum(axis=-1) + BAR_ANGLE_OFFSET], axis=-1)
    return pose, np.einsum("...ij,...j->...i", _jacobian(lc, ls), np.asarray(qdot, dtype=np.float64))


def _link_terms(arm: ArmSpec, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Absolute link angles ``phi`` and the links' ``l cos(phi)``, ``l sin(phi)``."""
    phi = np.cumsum(q, axis=-1)
    lengths = np.asarray(arm.link_lengths)
    return phi, lengths * np.cos(phi), lengths * np.sin(phi)


def _jacobian(lc: np.ndarray, ls: np.ndarray) -> np.ndarray:
    """The bar Jacobian from the links' ``l cos(phi)``, ``l sin(phi)``."""
    # Suffix sums (over i >= j): cumulate the reversed links, then reverse back.
    dx = -np.cumsum(ls[..., ::-1], -1)[..., ::-1]
    dy = np.cumsum(lc[..., ::-1], -1)[..., ::-1]
    return np.stack([dx, dy, np.ones_like(dx)], axis=-2)


def inverse_kinematics(
    arm: ArmSpec,
    q: np.ndarray,
    twist: np.ndarray,
    damping: float = 0.05,
    limit_margin: float = 0.1,
    limit_speed: bool = True,
    jac: np.ndarray | None = None,
) -> np.ndarray:
    """Joint velocities that produce the bar ``twist`` as closely as the arm allows: ``(..., n)``.

    Damped least squares, ``qdot = J^T (J J^T + damping^2 I)^-1 twist``, stays bounded near
    singularities (the oracles' feedback loops use it). Joints closer than ``limit_margin`` rad to
    a limit are not driven further into it, and (with ``limit_speed``) the whole vector is scaled
    down, keeping its direction, so that no joint exceeds ``arm.max_joint_speed``. ``jac`` is
    `bar_jacobian` at ``q`` when the caller has it. The A output base uses
    `saturated_inverse_kinematics`, which follows every feasible twist exactly.
    """
    q = np.asarray(q, dtype=np.float64)
    twist = np.asarray(twist, dtype=np.float64)
    jac = bar_jacobian(arm, q) if jac is None else jac
    lower, upper = joint_limits(arm)
    # A joint pinned at a limit is removed from the Jacobian so the others take over its share.
    qdot = damped_least_squares(jac, twist, damping**2)
    blocked = ((q < lower + limit_margin) & (qdot < 0)) | ((q > upper - limit_margin) & (qdot > 0))
    if blocked.any():
        qdot = np.where(blocked, 0.0, damped_least_squares(jac * ~blocked[..., None, :], twist, damping**2))
    return limit_joint_speed(qdot, arm.max_joint_speed) if limit_speed else qdot


def saturated_inverse_kinematics(
    arm: ArmSpec,
    q: np.ndarray,
    twist: np.ndarray,
    limit_margin: float = 0.1,
    max_component: float | None = None,
    jac: np.ndarray | None = None,
) -> np.ndarray:
    """Joint velocities producing the bar ``twist`` within joint speeds and limits: ``(..., n)``.

    Saturation in the null space (after Flacco, De Luca & Khatib 2012): start from the
    minimum-norm solution (the pseudo-inverse); a joint within ``limit_margin`` rad of a limit and
    heading into it is held at 0, and a joint that would run past ``arm.max_joint_speed`` is held
    at full speed, the fastest first, while the other joints take over its share. A twist the arm
    can produce is then (nearly always) produced exactly, however fast, where scaling the
    minimum-norm solution down would slow the bar; for one it cannot, every joint that can help
    runs at full speed and the rest comes as close to the twist as it can (least squares), so
    the bar keeps moving instead of being slowed to the pace of its worst-placed joint.
    Near singularities the pseudo-inverse is clamped per singular direction
    (`clamped_pseudo_inverse`) at ``max_component`` rad/s, by default ``sqrt(n)`` times the top
    speed (the most joint motion a feasible command has): only what no feasible command could do
    is cut. ``jac`` (``(..., 3, n)``, bar twist per rad/s of each joint) is `bar_jacobian` at ``q`` when
    the caller has it, or one measured on the robot (the S output base's).
    """
    q = np.asarray(q, dtype=np.float64)
    twist = np.asarray(twist, dtype=np.float64)
    n, top = arm.n_joints, arm.max_joint_speed
    cap = top * np.sqrt(n) if max_component is None else max_component
    jac = bar_jacobian(arm, q) if jac is None else np.asarray(jac, dtype=np.float64)
    lower, upper = joint_limits(arm)
    active = np.ones(q.shape, dtype=bool)
    held = np.zeros_like(q)  # the speeds of the joints taken out of the solve

    def solve() -> np.ndarray:
        rest = twist - np.einsum("...ij,...j->...i", jac, held)
        return np.where(active, clamped_pseudo_inverse(jac * active[..., None, :], rest, cap), held)

    qdot = solve()
    blocked = ((q < lower + limit_margin) & (qdot < 0)) | ((q > upper - limit_margin) & (qdot > 0))
    if blocked.any():
        active &= ~blocked
        qdot = solve()
    for _ in range(n):
        over = active & (np.abs(qdot) > top)
        rows = over.any(axis=-1)
        if not rows.any():
            break
        worst = np.argmax(np.where(over, np.abs(qdot), 0.0), axis=-1)
        hit = rows[..., None] & (np.arange(n) == worst[..., None])
        held = np.where(hit, np.sign(qdot) * top, held)
        active &= ~hit
        qdot = solve()
    return limit_joint_speed(qdot, top)  # a no-op unless the last joints were all held


@functools.lru_cache(maxsize=64)
def joint_limits(arm: ArmSpec) -> tuple[np.ndarray, np.ndarray]:
    """The arm's joint limits ``(lower, upper)`` as read-only arrays, made once per arm (IK and
    resets, which run every step, need them as arrays). A cache of constants, not state: the key
    is a frozen `ArmSpec` and the arrays cannot be written, so a hit equals a fresh computation."""
    lower, upper = np.array(arm.joint_lower), np.array(arm.joint_upper)
    lower.flags.writeable = upper.flags.writeable = False
    return lower, upper


def limit_joint_speed(qdot: np.ndarray, max_speed: float) -> np.ndarray:
    """Scale each joint-velocity vector down (keeping its direction) so no joint exceeds ``max_speed``."""
    peak = np.abs(qdot).max(axis=-1, keepdims=True)
    return qdot * np.minimum(1.0, max_speed / np.maximum(peak, 1e-12))


def clamped_pseudo_inverse(jac: np.ndarray, twist: np.ndarray, max_component: float) -> np.ndarray:
    """``sum_i v_i clip(u_i . twist / sigma_i, +-max_component)`` over J's singular directions.

    A twist the arm can produce with joint speeds of norm <= ``max_component`` passes exactly (each
    coefficient is then ``v_i . qdot``); only the part that would need more, along nearly singular
    directions, is cut (the principle of Buss & Kim's selectively damped least squares).
    """
    u, sigma, vt = np.linalg.svd(jac, full_matrices=False)
    # sigma / (sigma^2 + tiny): 1/sigma, but 0 for the exactly null directions of a masked Jacobian.
    coeff = np.einsum("...ji,...j->...i", u, twist) * sigma / (sigma**2 + 1e-18)
    return np.einsum("...ij,...i->...j", vt, np.clip(coeff, -max_component, max_component))


def damped_least_squares(jac: np.ndarray, twist: np.ndarray, damping_sq: float | np.ndarray) -> np.ndarray:
    """``J^T (J J^T + damping_sq I)^-1 twist``: ``(..., n)``, the damped least-squares solution
    (``damping_sq`` is lambda^2, a number or one per configuration, broadcast as ``(..., 1, 1)``)."""
    gram = jac @ np.swapaxes(jac, -1, -2) + damping_sq * _EYE3
    return np.einsum("...ji,...j->...i", jac, np.linalg.solve(gram, twist[..., None])[..., 0])


def null_space_project(jac: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``(I - J^+ J) v``: the part of joint motion ``v`` that leaves the bar's pose unchanged."""
    return v - damped_least_squares(jac, np.einsum("...ij,...j->...i", jac, v), 1e-6)


def wrap_angle(angle: np.ndarray) -> np.ndarray:
    """Angles reduced to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi
