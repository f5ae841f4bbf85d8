"""Batched planar kinematics against hand-computed answers and finite differences."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from unn.robots import (
    ArmSpec,
    bar_jacobian,
    bar_pose,
    bar_twist,
    inverse_kinematics,
    joint_positions,
    saturated_inverse_kinematics,
)
from unn.robots.kinematics import limit_joint_speed

PI = math.pi


@pytest.fixture
def arm2() -> ArmSpec:
    with pytest.warns(UserWarning):
        return ArmSpec((1.0, 0.5), (1.0, 1.0), (-3.0, -3.0), (3.0, 3.0), name="two")


@pytest.fixture
def arm3() -> ArmSpec:
    """Unequal links on an offset base, limits wide enough to stay out of the way."""
    return ArmSpec((1.0, 0.5, 0.25), (1.0, 1.0, 1.0), (-3.0,) * 3, (3.0,) * 3, base=(0.5, -0.2), name="three")


def random_q(arm: ArmSpec, rng: np.random.Generator, shape=()) -> np.ndarray:
    return rng.uniform(arm.joint_lower, arm.joint_upper, (*shape, arm.n_joints))


# ---------------------------------------------------------------------------- hand-computed poses
@pytest.mark.parametrize(
    ("q", "points", "pose"),
    [
        # stretched along x; the bar is perpendicular to the last link, so vertical
        ((0.0, 0.0), [(0, 0), (1, 0), (1.5, 0)], (1.5, 0.0, -PI / 2)),
        # link 1 straight up, link 2 back to horizontal
        ((PI / 2, -PI / 2), [(0, 0), (0, 1), (0.5, 1)], (0.5, 1.0, -PI / 2)),
        # link 1 horizontal, link 2 straight up: a level bar
        ((0.0, PI / 2), [(0, 0), (1, 0), (1, 0.5)], (1.0, 0.5, 0.0)),
    ],
)
def test_two_link_arm_by_hand(arm2, q, points, pose):
    np.testing.assert_allclose(joint_positions(arm2, q), points, atol=1e-12)
    np.testing.assert_allclose(bar_pose(arm2, q), pose, atol=1e-12)


def test_three_link_arm_by_hand(arm3):
    # phi = (pi/2, pi, 3pi/2): up 1, left 0.5, down 0.25, from the base (0.5, -0.2)
    q = (PI / 2, PI / 2, PI / 2)
    np.testing.assert_allclose(joint_positions(arm3, q), [(0.5, -0.2), (0.5, 0.8), (0.0, 0.8), (0.0, 0.55)], atol=1e-12)
    np.testing.assert_allclose(bar_pose(arm3, q), (0.0, 0.55, PI), atol=1e-12)
    # Column j = unit rotation about joint j of the tip: (-r_y, r_x, 1), r = tip - joint j
    np.testing.assert_allclose(
        bar_jacobian(arm3, q), [[-0.75, 0.25, 0.25], [-0.5, -0.5, 0.0], [1.0, 1.0, 1.0]], atol=1e-12
    )
    # q = (pi/4, -pi/4, 0): link 1 at 45 degrees, links 2 and 3 horizontal
    s = math.sqrt(0.5)
    q = (PI / 4, -PI / 4, 0.0)
    np.testing.assert_allclose(
        joint_positions(arm3, q),
        [(0.5, -0.2), (0.5 + s, -0.2 + s), (1 + s, -0.2 + s), (1.25 + s, -0.2 + s)],
        atol=1e-12,
    )
    np.testing.assert_allclose(bar_pose(arm3, q), (1.25 + s, -0.2 + s, -PI / 2), atol=1e-12)
    np.testing.assert_allclose(bar_jacobian(arm3, q), [[-s, 0, 0], [s + 0.75, 0.75, 0.25], [1, 1, 1]], atol=1e-12)


def test_bar_angle_is_not_wrapped(arm3):
    q = (3.0, 3.0, 3.0)
    assert bar_pose(arm3, q)[2] == pytest.approx(9.0 - PI / 2, abs=1e-12)


# ------------------------------------------------------------------------------------ batching
def test_batched_shapes_and_values_match_single_calls(preset, rng):
    n = preset.n_joints
    q = random_q(preset, rng, (5, 7))
    qdot = rng.uniform(-3, 3, (5, 7, n))
    twist = rng.uniform(-0.5, 0.5, (5, 7, 3))
    out = {
        "points": joint_positions(preset, q),
        "pose": bar_pose(preset, q),
        "jac": bar_jacobian(preset, q),
        "twist": bar_twist(preset, q, qdot),
        "ik": inverse_kinematics(preset, q, twist),
    }
    assert out["points"].shape == (5, 7, n + 1, 2)
    assert out["pose"].shape == (5, 7, 3)
    assert out["jac"].shape == (5, 7, 3, n)
    assert out["twist"].shape == (5, 7, 3)
    assert out["ik"].shape == (5, 7, n)
    for i, j in [(0, 0), (2, 3), (4, 6)]:
        np.testing.assert_array_equal(out["points"][i, j], joint_positions(preset, q[i, j]))
        np.testing.assert_array_equal(out["pose"][i, j], bar_pose(preset, q[i, j]))
        np.testing.assert_array_equal(out["jac"][i, j], bar_jacobian(preset, q[i, j]))
        np.testing.assert_allclose(out["twist"][i, j], bar_twist(preset, q[i, j], qdot[i, j]), atol=1e-14)
        np.testing.assert_allclose(out["ik"][i, j], inverse_kinematics(preset, q[i, j], twist[i, j]), atol=1e-12)


def test_links_keep_their_lengths(preset, rng):
    points = joint_positions(preset, random_q(preset, rng, (50,)))
    np.testing.assert_allclose(
        np.linalg.norm(np.diff(points, axis=-2), axis=-1), np.broadcast_to(preset.link_lengths, (50, preset.n_joints))
    )
    np.testing.assert_array_equal(points[:, 0], np.broadcast_to(preset.base, (50, 2)))


# --------------------------------------------------------------------------- Jacobian and twist
def test_jacobian_matches_central_differences(preset, rng):
    q = random_q(preset, rng, (20,))
    eps = 1e-6
    numeric = np.empty((20, 3, preset.n_joints))
    for j in range(preset.n_joints):
        step = np.zeros(preset.n_joints)
        step[j] = eps
        numeric[..., j] = (bar_pose(preset, q + step) - bar_pose(preset, q - step)) / (2 * eps)
    np.testing.assert_allclose(bar_jacobian(preset, q), numeric, atol=1e-8)


def test_bar_twist_is_jacobian_times_qdot(preset, rng):
    q = random_q(preset, rng, (20,))
    qdot = rng.uniform(-3, 3, (20, preset.n_joints))
    twist = bar_twist(preset, q, qdot)
    jac = bar_jacobian(preset, q)
    np.testing.assert_allclose(twist, np.stack([jac[k] @ qdot[k] for k in range(20)]), atol=1e-12)
    # and the derivative of the pose along qdot
    eps = 1e-6
    numeric = (bar_pose(preset, q + eps * qdot) - bar_pose(preset, q - eps * qdot)) / (2 * eps)
    np.testing.assert_allclose(twist, numeric, atol=1e-7)
    np.testing.assert_allclose(twist[:, 2], qdot.sum(-1), atol=1e-12)


def test_bar_state_is_bar_pose_and_bar_twist_exactly(preset, rng):
    from unn.robots.kinematics import bar_state

    q = rng.uniform(-4, 4, (200, preset.n_joints))
    qdot = rng.uniform(-3, 3, (200, preset.n_joints))
    for q_, qdot_ in ((q, qdot), (q[0], qdot[0]), (q.reshape(10, 20, -1), qdot.reshape(10, 20, -1))):
        pose, twist = bar_state(preset, q_, qdot_)
        assert np.array_equal(pose, bar_pose(preset, q_)) and np.array_equal(twist, bar_twist(preset, q_, qdot_))


def test_bar_jacobian_by_hand(arm3, arm2):
    # Stretched along x every column is (0, suffix sum of lengths, 1); pointing straight up,
    # (-suffix sum, 0, 1).
    flat = np.array([[0.0, 1.75, 1.0], [0.0, 0.75, 1.0], [0.0, 0.25, 1.0]]).T
    up = np.array([[-1.75, 0.0, 1.0], [-0.75, 0.0, 1.0], [-0.25, 0.0, 1.0]]).T
    for q, expected in (((0, 0, 0), flat), ((PI / 2, 0, 0), up), ((0, 0, 0), flat)):
        np.testing.assert_allclose(bar_jacobian(arm3, np.array(q)), expected, atol=1e-12)
    np.testing.assert_allclose(bar_jacobian(arm2, np.zeros(2)), [[0, 0], [1.5, 0.5], [1, 1]], atol=1e-12)
    assert bar_jacobian(arm3, np.zeros((4, 3))).shape == (4, 3, 3)


def test_inverse_kinematics_given_the_jacobian_equal_those_computing_it(preset, rng):
    # Callers that already hold J(q) pass it on; the results must not change by a bit.
    q = rng.uniform(preset.joint_lower, preset.joint_upper, (64, preset.n_joints))
    twist = rng.uniform(-3, 3, (64, 3))
    jac = bar_jacobian(preset, q)
    for solve in (inverse_kinematics, saturated_inverse_kinematics):
        assert np.array_equal(solve(preset, q, twist, jac=jac), solve(preset, q, twist)), solve.__name__


# --------------------------------------------------------------------------- inverse kinematics
def mid_q(arm: ArmSpec, rng: np.random.Generator, count: int) -> np.ndarray:
    """Configurations well inside the limits and away from the stretched singularity."""
    lower, upper = np.asarray(arm.joint_lower), np.asarray(arm.joint_upper)
    q = rng.uniform(lower + 0.3 * (upper - lower), upper - 0.3 * (upper - lower), (count, arm.n_joints))
    q[:, 1:] = np.where(np.abs(q[:, 1:]) < 0.4, 0.4 * np.sign(q[:, 1:] + 1e-9), q[:, 1:])
    return q


def test_ik_reproduces_a_small_reachable_twist(preset, rng):
    q = mid_q(preset, rng, 30)
    twist = rng.uniform(-0.05, 0.05, (30, 3))
    jac = bar_jacobian(preset, q)
    # Without damping it is the exact minimum-norm solution J^+ v.
    exact = inverse_kinematics(preset, q, twist, damping=0.0)
    np.testing.assert_allclose(np.einsum("kij,kj->ki", jac, exact), twist, atol=1e-10)
    np.testing.assert_allclose(exact, np.einsum("kij,kj->ki", np.linalg.pinv(jac), twist), atol=1e-10)
    # With damping the error along each singular direction is v_i * lambda^2 / (s_i^2 + lambda^2).
    damping = 0.05
    qdot = inverse_kinematics(preset, q, twist, damping=damping)
    residual = np.einsum("kij,kj->ki", jac, qdot) - twist
    s_min = np.linalg.svd(jac, compute_uv=False)[:, -1]
    bound = np.linalg.norm(twist, axis=-1) * damping**2 / (s_min**2 + damping**2)
    assert (np.linalg.norm(residual, axis=-1) <= bound + 1e-12).all()
    assert np.abs(qdot).max() < preset.max_joint_speed  # small twist: no scaling happened


def test_ik_never_exceeds_max_joint_speed_and_keeps_direction(preset, rng):
    q = mid_q(preset, rng, 200)
    twist = rng.uniform(-20, 20, (200, 3))
    qdot = inverse_kinematics(preset, q, twist)
    peak = np.abs(qdot).max(-1)
    assert (peak <= preset.max_joint_speed * (1 + 1e-12)).all()
    # Expected: the unlimited solution, scaled down as a whole when its fastest joint is too fast.
    unlimited = inverse_kinematics(replace(preset, max_joint_speed=1e9), q, twist)
    fastest = np.abs(unlimited).max(-1, keepdims=True)
    np.testing.assert_allclose(qdot, unlimited * np.minimum(1.0, preset.max_joint_speed / fastest), atol=1e-12)
    assert (fastest > preset.max_joint_speed).mean() > 0.5  # most of these twists were too fast


@pytest.mark.parametrize("side", ["upper", "lower"])
def test_ik_does_not_drive_into_a_joint_limit(preset, side):
    n = preset.n_joints
    j = n - 1
    q = np.array([PI / 2] + [0.5] * (n - 1))
    sign = 1.0 if side == "upper" else -1.0
    q[j] = preset.joint_upper[j] - 0.05 if side == "upper" else preset.joint_lower[j] + 0.05
    # The twist that joint j alone would produce, moving towards its limit.
    twist = bar_jacobian(preset, q)[:, j] * sign * 0.5
    free = inverse_kinematics(preset, q, twist, limit_margin=0.0)
    assert sign * free[j] > 0.1  # without limit avoidance, joint j would go towards the limit
    qdot = inverse_kinematics(preset, q, twist)
    assert qdot[j] == 0.0
    assert np.isfinite(qdot).all()
    # The other joints take over: the twist is still followed in its direction.
    achieved = bar_twist(preset, q, qdot)
    assert achieved @ twist > 0.5 * twist @ twist
    # Moving away from the limit is allowed.
    away = inverse_kinematics(preset, q, -twist)
    assert -sign * away[j] > 0.1


def test_ik_stays_finite_at_the_stretched_singularity(preset):
    n = preset.n_joints
    q = np.array([PI / 2] + [0.0] * (n - 1))  # straight up: no joint can move the bar along y
    jac = bar_jacobian(preset, q)
    np.testing.assert_allclose(jac[1], 0.0, atol=1e-12)
    # A twist along the arm (pure vy) is unreachable: damped least squares answers exactly zero.
    np.testing.assert_allclose(inverse_kinematics(preset, q, [0.0, 1.0, 0.0]), 0.0, atol=1e-12)
    for twist in ([0.3, 1.0, 0.0], [1.0, 1.0, 1.0], [0.0, 50.0, 0.0]):
        qdot = inverse_kinematics(preset, q, twist)
        assert np.isfinite(qdot).all()
        assert np.abs(qdot).max() <= preset.max_joint_speed * (1 + 1e-12)
    # Without damping the same request explodes (before the speed limit scales it back).
    undamped = inverse_kinematics(replace(preset, max_joint_speed=1e300), q, [0.0, 1.0, 0.0], damping=0.0)
    assert not (np.abs(undamped) < 1e6).all()


# --------------------------------------------------------------- the A output base's saturated IK
def test_saturated_ik_is_the_exact_inverse_on_arm3_at_a_regular_configuration():
    arm = ArmSpec((0.4, 0.4, 0.4), (0.4, 0.4, 0.4), (0.0, -2.6, -2.6), (PI, 2.6, 2.6), name="paper arm3")
    q = np.array([PI / 3, 0.8, -0.6])  # elbows bent: J is square and well conditioned
    qdot = np.array([0.5, -1.0, 2.0])  # within the 3 rad/s limit
    twist = bar_jacobian(arm, q) @ qdot
    # Hand-check one column: joint 3 turns only the last link, dx/dq3 = -l3 sin(phi3).
    phi3 = q.sum()
    assert bar_jacobian(arm, q)[0, 2] == pytest.approx(-0.4 * math.sin(phi3))
    np.testing.assert_allclose(saturated_inverse_kinematics(arm, q, twist), qdot, atol=1e-12)


def test_saturated_ik_follows_a_fast_feasible_twist_where_scaling_would_slow_it(preset, rng):
    """The minimum-norm joint speeds of a feasible twist may exceed the limit while another solution
    fits: scaling them down (the old base) slows the bar; saturating the fastest joint lets the
    redundant joints take over and keeps the twist."""
    if preset.n_joints == 3:
        pytest.skip("no redundancy: the exact inverse is the only solution")
    q = mid_q(preset, rng, 400)
    top = preset.max_joint_speed
    jac = bar_jacobian(preset, q)
    twist = np.einsum("kij,kj->ki", jac, rng.uniform(-top, top, (400, preset.n_joints)))  # feasible
    qdot = saturated_inverse_kinematics(preset, q, twist, limit_margin=0.0)
    assert np.abs(qdot).max() <= top * (1 + 1e-12)
    achieved = np.einsum("kij,kj->ki", jac, qdot)
    exact = np.linalg.norm(achieved - twist, axis=-1) < 1e-9
    pinv = np.einsum("kij,kj->ki", np.linalg.pinv(jac), twist)
    too_fast = np.abs(pinv).max(-1) > top
    assert too_fast.sum() >= 10  # measured 29-33 of 400
    assert exact[~too_fast].all()  # the minimum-norm solution itself
    np.testing.assert_allclose(qdot[~too_fast], pinv[~too_fast], atol=1e-9)
    assert exact[too_fast].mean() > 0.9  # measured: all of them
    scaled = np.einsum("kij,kj->ki", jac, limit_joint_speed(pinv, top))
    assert (np.linalg.norm(scaled[too_fast] - twist[too_fast], axis=-1) > 1e-9).all()  # slower


def test_saturated_ik_moves_the_bar_at_full_speed_towards_an_infeasible_twist(preset, rng):
    q = mid_q(preset, rng, 400)
    top = preset.max_joint_speed
    jac = bar_jacobian(preset, q)
    twist = rng.uniform(-30, 30, (400, 3))  # far beyond what the arm can do
    qdot = saturated_inverse_kinematics(preset, q, twist, limit_margin=0.0)
    np.testing.assert_allclose(np.abs(qdot).max(-1), top)  # the fastest joint runs at full speed
    unit = twist / np.linalg.norm(twist, axis=-1, keepdims=True)
    along = (np.einsum("kij,kj->ki", jac, qdot) * unit).sum(-1)
    scaled = np.einsum("kij,kj->ki", jac, limit_joint_speed((np.linalg.pinv(jac) @ twist[..., None])[..., 0], top))
    along_scaled = (scaled * unit).sum(-1)
    # About as fast in the wanted direction as the scaled minimum-norm solution at worst, and
    # (measured) 5-8 times faster in the median; the direction bends (cosine 0.64-0.74, median).
    assert (along >= 0.95 * along_scaled).all()
    assert np.median(along) > 3 * np.median(along_scaled)
    assert (along > 0).all()


def test_saturated_ik_is_bounded_next_to_the_stretched_singularity(preset):
    q = np.array([PI / 2] + [1e-4] * (preset.n_joints - 1))  # all but straight up
    for twist in ([0.0, 1.0, 0.0], [0.3, 1.0, 0.0], [0.0, 50.0, 0.0], [1.0, 1.0, 1.0]):
        qdot = saturated_inverse_kinematics(preset, q, twist)
        assert np.isfinite(qdot).all()
        assert np.abs(qdot).max() <= preset.max_joint_speed * (1 + 1e-12)
    # Along the arm (pure vy) nothing feasible exists: the clamp caps the answer, unlike the raw
    # pseudo-inverse, which asks for thousands of rad/s.
    raw = np.linalg.pinv(bar_jacobian(preset, q)) @ np.array([0.0, 1.0, 0.0])
    assert np.abs(raw).max() > 1e3
    assert np.linalg.norm(saturated_inverse_kinematics(preset, q, [0.0, 1.0, 0.0])) <= preset.max_joint_speed * (
        preset.n_joints**0.5
    )


@pytest.mark.parametrize("side", ["upper", "lower"])
def test_saturated_ik_does_not_drive_into_a_joint_limit(preset, side):
    n = preset.n_joints
    q = np.array([PI / 2] + [0.5] * (n - 1))
    sign = 1.0 if side == "upper" else -1.0
    q[-1] = preset.joint_upper[-1] - 0.05 if side == "upper" else preset.joint_lower[-1] + 0.05
    twist = bar_jacobian(preset, q)[:, -1] * sign * 0.5  # what the last joint alone would do
    assert sign * saturated_inverse_kinematics(preset, q, twist, limit_margin=0.0)[-1] > 0.1
    qdot = saturated_inverse_kinematics(preset, q, twist)
    assert qdot[-1] == 0.0
    assert bar_twist(preset, q, qdot) @ twist > 0.5 * twist @ twist  # the others take over
    assert -sign * saturated_inverse_kinematics(preset, q, -twist)[-1] > 0.1  # leaving is allowed
