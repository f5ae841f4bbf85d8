"""Bases: analytical against the kinematics, learned fits against measured bounds, files round trip."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from unn.bases.analytical import AnalyticalInputBase, AnalyticalOutputBase, saturate
from unn.bases.files import BASE_TYPES, C_INITS, BasesConfig, load_bases, make_bases, save_bases
from unn.bases.interface import FEATURES, INSTRUCTION_SCALE
from unn.bases.learned import (
    B_OUTPUT_VERSION,
    JACOBIAN_TRANSPOSE_GAIN,
    JacobianOutputBase,
    LearnedInputBase,
    LearnedOutputBase,
    RLOutputBase,
    forward_model_jacobian,
    sample_robot_obs,
    saturate_tensor,
)
from unn.bases.self_supervised import BabblingConfig, SelfSupervisedInputBase, SelfSupervisedOutputBase, babble
from unn.files import atomic_torch_save, read_torch_file
from unn.robots import PRESET_NAMES, ArmSpec, preset_arm
from unn.robots.kinematics import bar_jacobian, bar_pose, bar_twist

SCALE = np.asarray(INSTRUCTION_SCALE)


def rmse(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.sqrt(((a - b) ** 2).mean(axis=0))


def cheap_bases(arm: ArmSpec, kind: str) -> tuple:
    """Bases of type ``kind`` whose weights and statistics are not at their defaults, in well under a second."""
    if kind == "A":
        return AnalyticalInputBase(arm), AnalyticalOutputBase(arm)
    if kind in ("B", "B1"):  # B1: the B output base of version 1, as files saved before version 2 hold it
        forward, inverse = LearnedInputBase(arm), (LearnedOutputBase if kind == "B1" else JacobianOutputBase)(arm)
        forward.fit(samples=1000, steps=5, seed=1)
        inverse.fit(samples=1000, steps=5, seed=2)
        return forward, inverse
    if kind == "S":
        log = babble(arm, None, BabblingConfig(samples=256, num_envs=16))
        forward, inverse = SelfSupervisedInputBase(arm, seed=1), SelfSupervisedOutputBase(arm, seed=2)
        forward.fit_log(log, steps=5, seed=1)
        inverse.fit_log(log, steps=5, seed=2)
        return forward, inverse
    forward, inverse = AnalyticalInputBase(arm), RLOutputBase(arm, kind)
    if kind == "C":
        inverse.initialize_from_forward_model(forward.features, samples=1000, steps=5, seed=3)
    else:
        inverse.norm.update(
            2.0 * torch.randn(64, 3 + 2 * arm.n_joints, generator=torch.Generator().manual_seed(4)) + 1.0
        )
    return forward, inverse


def away_from_limits_and_singularities(arm: ArmSpec, rng: np.random.Generator, count: int) -> np.ndarray:
    """Joint angles 0.3 rad inside the limits where the bar Jacobian's smallest singular value is > 0.15."""
    lo, hi = np.asarray(arm.joint_lower), np.asarray(arm.joint_upper)
    q = rng.uniform(lo + 0.3, hi - 0.3, (20 * count, arm.n_joints))
    sigma_min = np.linalg.svd(bar_jacobian(arm, q), compute_uv=False)[:, -1]
    q = q[sigma_min > 0.15][:count]
    assert len(q) == count
    return q


# ---------------------------------------------------------------------- type A
def test_analytical_input_base_is_the_forward_kinematics(preset, rng):
    obs = sample_robot_obs(preset, rng, 256)
    n = preset.n_joints
    q, qdot = obs[:, :n], obs[:, n:]
    features = AnalyticalInputBase(preset).features(obs)
    assert features.shape == (256, len(FEATURES))
    pose, twist = bar_pose(preset, q), bar_twist(preset, q, qdot)
    np.testing.assert_allclose(features[:, :2], pose[:, :2], atol=1e-12)
    np.testing.assert_allclose(features[:, 2], np.cos(pose[:, 2]), atol=1e-12)
    np.testing.assert_allclose(features[:, 3], np.sin(pose[:, 2]), atol=1e-12)
    np.testing.assert_allclose(features[:, 4:], twist, atol=1e-12)


def test_analytical_output_base_produces_the_instructed_twist(preset, rng):
    q = away_from_limits_and_singularities(preset, rng, 64)
    obs = np.concatenate([q, rng.uniform(-1, 1, q.shape)], axis=-1)  # the joint speeds play no part
    instruction = rng.uniform(-0.02, 0.02, (64, 3))  # at most 0.16 m/s, 0.2 rad/s: within every joint's speed
    action = AnalyticalOutputBase(preset, smoothing=0.0).joint_actions(instruction, obs)
    produced = np.einsum("bij,bj->bi", bar_jacobian(preset, q), action * preset.max_joint_speed)
    # No damping: the twist asked for, exactly, by the minimum-norm joint speeds.
    np.testing.assert_allclose(produced, instruction * SCALE, atol=1e-10)
    pinv = np.einsum("bij,bj->bi", np.linalg.pinv(bar_jacobian(preset, q)), instruction * SCALE)
    np.testing.assert_allclose(action * preset.max_joint_speed, pinv, atol=1e-10)
    # The default base keeps 1 - 3/n of the measured joint speeds (clipped to the top speed):
    # none on arm3, half on arm6.
    keep = {"arm3": 0.0, "arm4": 0.25, "arm5": 0.4, "arm6": 0.5}[preset.name]
    smoothed = AnalyticalOutputBase(preset).joint_actions(instruction, obs)
    now = np.clip(obs[:, preset.n_joints :] / preset.max_joint_speed, -1, 1)
    np.testing.assert_allclose(smoothed, (1 - keep) * action + keep * now, atol=1e-12)
    with pytest.raises(ValueError, match="smoothing must be in"):
        AnalyticalOutputBase(preset, smoothing=1.0)


def test_analytical_output_base_saturates_an_instruction_in_its_direction(preset, rng):
    q = away_from_limits_and_singularities(preset, rng, 64)
    obs = np.concatenate([q, np.zeros_like(q)], axis=-1)
    small = rng.uniform(-0.02, 0.02, (64, 3))
    factor = 2.0 / np.abs(small).max(axis=-1, keepdims=True)  # a peak entry of 2: twice the range
    base = AnalyticalOutputBase(preset, smoothing=0.0)
    # Too large an instruction is scaled back as a whole (to a peak of 1), not clipped per entry.
    np.testing.assert_allclose(
        base.joint_actions(small * factor, obs), base.joint_actions(small * factor / 2, obs), atol=1e-12
    )
    np.testing.assert_allclose(saturate(np.array([[2.0, -1.0, 0.5]])), [[1.0, -0.5, 0.25]])
    np.testing.assert_allclose(saturate(np.array([[0.5, -1.0, 0.2]])), [[0.5, -1.0, 0.2]])


def test_analytical_output_base_stays_within_the_action_range(preset, rng):
    obs = sample_robot_obs(preset, rng, 1000)
    instruction = rng.uniform(-5.0, 5.0, (1000, 3))
    actions = AnalyticalOutputBase(preset, smoothing=0.0).joint_actions(instruction, obs)
    assert actions.shape == (1000, preset.n_joints)
    assert np.isfinite(actions).all()
    assert np.abs(actions).max() <= 1.0 + 1e-12
    # Large instructions saturate: the fastest joint runs at full speed (unless limits block it),
    # and the bar moves towards the instructed twist.
    assert np.median(np.abs(actions).max(axis=-1)) > 0.99
    n = preset.n_joints
    produced = np.einsum("bij,bj->bi", bar_jacobian(preset, obs[:, :n]), actions)
    wanted = saturate(instruction) * SCALE
    cosine = (produced * wanted).sum(-1) / np.linalg.norm(produced, axis=-1) / np.linalg.norm(wanted, axis=-1)
    assert np.median(cosine) > 0.6  # measured 0.75 on arm3


def test_forward_model_jacobian_of_the_analytical_base_is_the_bar_jacobian(preset, rng):
    obs = sample_robot_obs(preset, rng, 128)
    jac = forward_model_jacobian(AnalyticalInputBase(preset).features, obs, preset.n_joints)
    assert jac.shape == (128, 3, preset.n_joints)
    np.testing.assert_allclose(jac, bar_jacobian(preset, obs[:, : preset.n_joints]), atol=1e-6)


@pytest.mark.parametrize("kind", BASE_TYPES)
def test_wrong_robot_observation_width_is_refused(kind):
    arm = preset_arm("arm3")
    forward, inverse = cheap_bases(arm, kind)
    bad = np.zeros((2, 8))  # an arm4 observation given to arm3 bases
    with pytest.raises(ValueError, match="has 8 entries, expected 6 for 3 joints"):
        forward.features(bad)
    with pytest.raises(ValueError, match="has 8 entries, expected 6 for 3 joints"):
        inverse.joint_actions(np.zeros((2, 3)), bad)


# ---------------------------------------------------------------------- type B
# Measured on arm3 with 20000 samples and 1500 steps (seeds 0-2), held-out RMSE: bar_x, bar_y 0.06-0.08 m;
# cos/sin 0.11-0.15; twist 0.24-0.35 (m/s, rad/s). Unfitted: bar_x 0.89 m, bar_y 0.82 m, twist 1.3-3.4.
# With initial weights from generator seeds 0-4 (fit seed 0): bar_x, bar_y 0.03-0.04 m, cos/sin
# 0.04-0.09, vx, vy 0.19-0.26, omega 0.38-0.47 rad/s; the tests use init seed 0 (omega 0.38).
INPUT_BOUNDS = {"bar_x": 0.1, "bar_y": 0.1, "bar_cos": 0.2, "bar_sin": 0.2, "bar_vx": 0.45, "bar_vy": 0.45}
INPUT_BOUNDS["bar_omega"] = 0.45


def test_learned_input_base_fits_the_forward_kinematics():
    arm = preset_arm("arm3")
    held_out = sample_robot_obs(arm, np.random.default_rng(99), 5000)
    truth = AnalyticalInputBase(arm).features(held_out)
    base = LearnedInputBase(arm, generator=torch.Generator().manual_seed(0))
    unfitted = rmse(base.features(held_out), truth)
    fit_error = base.fit(samples=20_000, steps=1500, seed=0)
    assert list(fit_error) == list(FEATURES)
    assert base.fit_error == fit_error
    fitted = rmse(base.features(held_out), truth)
    for k, name in enumerate(FEATURES):
        assert fitted[k] < INPUT_BOUNDS[name], name
        assert fitted[k] < 0.4 * unfitted[k], name
        # The reported error is a held-out error too: it agrees with ours.
        assert fit_error[name] == pytest.approx(fitted[k], rel=0.25), name


@pytest.mark.parametrize("preset", ["arm3", "arm6"])
def test_learned_input_base_twist_is_jvp_bit_for_bit_and_the_pose_derivative(preset):
    arm = preset_arm(preset)
    base = LearnedInputBase(arm, generator=torch.Generator().manual_seed(3))
    base.fit(samples=2000, steps=200, seed=0)
    n = arm.n_joints
    obs = torch.as_tensor(sample_robot_obs(arm, np.random.default_rng(5), 257), dtype=torch.float32)
    q, qdot = obs[:, :n], obs[:, n:]
    with torch.no_grad():
        pose, rate = base.pose_and_rate(q, qdot)
        jvp_pose, jvp_rate = torch.func.jvp(base.pose, (q,), (qdot,))
        assert torch.equal(pose, jvp_pose) and torch.equal(rate, jvp_rate)
        # And a derivative: the pose a small time step ahead along qdot, in float64 (central difference).
        base64, h = base.double(), 1e-6
        q64, qdot64 = q.double(), qdot.double()
        numeric = (base64.pose(q64 + h * qdot64) - base64.pose(q64 - h * qdot64)) / (2 * h)
    np.testing.assert_allclose(rate.double().numpy(), numeric.numpy(), rtol=1e-4, atol=1e-4)


def test_learned_output_base_fits_the_inverse_kinematics():
    arm = preset_arm("arm3")
    rng = np.random.default_rng(98)
    held_out = sample_robot_obs(arm, rng, 5000)
    # As in the fit: instructions of every size, log-uniform from 1 % of the range to all of it.
    instruction = rng.uniform(-1.0, 1.0, (5000, 3)) * 10.0 ** rng.uniform(-2.0, 0.0, (5000, 1))
    truth = AnalyticalOutputBase(arm).joint_actions(instruction, held_out)  # smoothed, as B's output is
    base = LearnedOutputBase(arm, generator=torch.Generator().manual_seed(0))
    unfitted = rmse(base.joint_actions(instruction, held_out), truth)
    fit_error = base.fit(samples=20_000, steps=1500, seed=0)
    assert list(fit_error) == ["qdot_0", "qdot_1", "qdot_2"]
    fitted = rmse(base.joint_actions(instruction, held_out), truth)
    # Measured (seeds 0, 1): 0.25, 0.39-0.40, 0.24-0.25 per joint (action units; the targets' std is
    # 0.47, 0.64, 0.49), unfitted 0.53-0.69.
    assert (fitted < 0.45).all()
    assert (fitted < 0.75 * unfitted).all()
    assert (fitted < 0.7 * truth.std(axis=0)).all()
    actions = base.joint_actions(5 * instruction, held_out)
    assert np.abs(actions).max() <= 1.0


def test_the_b_output_base_learns_the_jacobian_and_then_acts_as_the_a_base():
    """Version 2: a network of J(q), inverted by A's solver, gives A's commands up to the fit's error."""
    arm = preset_arm("arm3")
    base = JacobianOutputBase(arm, generator=torch.Generator().manual_seed(0))
    fit_error = base.fit(samples=20_000, steps=1500, seed=0)
    assert list(fit_error) == ["J_bar_vx", "J_bar_vy", "J_bar_omega", "J_relative_median"]
    rng = np.random.default_rng(98)
    obs = sample_robot_obs(arm, rng, 5000)
    learned, truth = base.joint_jacobian(obs[:, :3]), bar_jacobian(arm, obs[:, :3])
    relative = np.linalg.norm(learned - truth, axis=(1, 2)) / np.linalg.norm(truth, axis=(1, 2))
    # Measured (seeds 0, 1): median 0.021, 0.021; 95th percentile 0.056, 0.051.
    assert np.median(relative) < 0.04 and np.quantile(relative, 0.95) < 0.1
    assert fit_error["J_relative_median"] == pytest.approx(np.median(relative), rel=0.2)  # another held-out set
    instruction = rng.uniform(-1.0, 1.0, (5000, 3)) * 10.0 ** rng.uniform(-2.0, 0.0, (5000, 1))
    a, b = AnalyticalOutputBase(arm).joint_actions(instruction, obs), base.joint_actions(instruction, obs)
    cosine = (a * b).sum(1) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-12)
    # Measured: median cosine 0.9997, RMSE 0.09-0.18 per joint (version 1 at these settings: 0.24-0.40).
    assert np.median(cosine) > 0.999 and (rmse(a, b) < 0.25).all()
    assert np.abs(base.joint_actions(5 * instruction, obs)).max() <= 1.0


def test_b_output_files_of_version_1_still_load_and_other_versions_are_refused(tmp_path):
    arm = preset_arm("arm3")
    path = save_bases(tmp_path / "b1.pt", arm, *cheap_bases(arm, "B1"))
    assert read_torch_file(path, "bases")["output"]["version"] == 1
    assert type(load_bases(path, arm)[2]) is LearnedOutputBase
    payload = read_torch_file(path, "bases")
    del payload["output"]["version"]  # as files saved before versions were written
    atomic_torch_save(payload, tmp_path / "unversioned.pt")
    assert type(load_bases(tmp_path / "unversioned.pt", arm)[2]) is LearnedOutputBase
    current = save_bases(tmp_path / "b3.pt", arm, *cheap_bases(arm, "B"))
    assert read_torch_file(current, "bases")["output"]["version"] == B_OUTPUT_VERSION == 3
    loaded = load_bases(current, arm)[2]
    assert type(loaded) is JacobianOutputBase and loaded.version == 3 and loaded.net[0].out_features == 128
    payload = read_torch_file(current, "bases")
    payload["output"]["version"] = 4
    atomic_torch_save(payload, tmp_path / "future.pt")
    refused = r"future.pt is a damaged bases file: a Jacobian B .* 2 or 3 \(version 1 is LearnedOutputBase\); got 4"
    with pytest.raises(ValueError, match=refused):
        load_bases(tmp_path / "future.pt", arm)


def test_b_output_files_of_version_2_load_with_their_smaller_network(tmp_path):
    arm = preset_arm("arm3")
    saved = JacobianOutputBase(arm, version=2)
    saved.fit(samples=1000, steps=5, seed=2)
    path = save_bases(tmp_path / "b2.pt", arm, AnalyticalInputBase(arm), saved)
    loaded = load_bases(path, arm)[2]
    assert type(loaded) is JacobianOutputBase and loaded.version == 2 and loaded.net[0].out_features == 64
    q = np.random.default_rng(0).uniform(-1.0, 1.0, (5, arm.n_joints))
    assert np.array_equal(loaded.joint_jacobian(q), saved.joint_jacobian(q))
    with pytest.raises(ValueError, match="a Jacobian B output base is of version 2 or 3"):
        JacobianOutputBase(arm, version=1)


def test_make_bases_builds_the_current_b_output_base():
    arm = preset_arm("arm3")
    _, inverse = make_bases(arm, "B", config=BasesConfig(fit_steps=3, fit_samples=1000, jacobian_fit_steps=3))
    assert type(inverse) is JacobianOutputBase and inverse.version == B_OUTPUT_VERSION


# ---------------------------------------------------------------------- types C and D
def test_rl_output_base_kind_is_checked():
    arm = preset_arm("arm3")
    for kind in ("A", "B", "E", ""):
        with pytest.raises(ValueError, match="type C or D"):
            RLOutputBase(arm, kind)
    with pytest.raises(ValueError, match="unknown base type 'E'"):
        make_bases(arm, "E")


class _LinearOutputBase:
    """A known output base to imitate: joint actions = W @ instruction, clipped to [-1, 1]."""

    kind = "A"
    trainable = False
    weights = np.array([[0.5, -0.3, 0.2], [0.1, 0.4, -0.6], [-0.2, 0.2, 0.3]])

    def joint_actions(self, instruction: np.ndarray, robot_obs: np.ndarray) -> np.ndarray:
        return np.clip(instruction @ self.weights.T, -1.0, 1.0)


def test_c_initialization_from_an_output_base_imitates_it():
    arm = preset_arm("arm3")
    known = _LinearOutputBase()
    base = RLOutputBase(arm, "C", generator=torch.Generator().manual_seed(0))
    fit = base.initialize_from_output_base(known, samples=20_000, steps=500, seed=0)
    rng = np.random.default_rng(7)
    obs, instruction = sample_robot_obs(arm, rng, 4000), rng.uniform(-1.0, 1.0, (4000, 3))
    target = known.joint_actions(instruction, obs)
    # A linear map of the instruction is within the net's reach: measured 0.009 on the fit, 0.006-0.011 held out.
    assert fit < 0.03 and rmse(base.joint_actions(instruction, obs), target).max() < 0.03
    # The arm's own A output base is harder (saturated IK): measured 0.41 on the fit against a spread of 0.86.
    a_base = AnalyticalOutputBase(arm)
    again = RLOutputBase(arm, "C", generator=torch.Generator().manual_seed(0))
    fit_a = again.initialize_from_output_base(a_base, samples=20_000, steps=500, seed=0)
    spread = float(a_base.joint_actions(instruction, obs).std())
    assert fit_a < 0.7 * spread, (fit_a, spread)


def test_make_bases_starts_c_from_what_bases_config_c_init_names():
    arm = preset_arm("arm3")
    budget = {"init_samples": 2000, "init_steps": 50}
    obs = sample_robot_obs(arm, np.random.default_rng(1), 500)
    u = np.random.default_rng(2).uniform(-1.0, 1.0, (500, 3))
    actions = {}
    for c_init in C_INITS:
        _, inverse = make_bases(arm, "C", seed=3, config=BasesConfig(c_init=c_init, **budget))
        _, same = make_bases(arm, "C", seed=3, config=BasesConfig(c_init=c_init, **budget))
        actions[c_init] = inverse.joint_actions(u, obs)
        np.testing.assert_array_equal(actions[c_init], same.joint_actions(u, obs))  # seeded
    a_actions = AnalyticalOutputBase(arm).joint_actions(u, obs)
    assert rmse(actions["A"], a_actions).mean() < rmse(actions["forward_model"], a_actions).mean()
    with pytest.raises(ValueError, match=r"BasesConfig.c_init must be one of \['forward_model', 'A'\], got 'B'"):
        BasesConfig(c_init="B")


def test_c_initialization_fits_a_jacobian_transpose_controller():
    arm = preset_arm("arm3")
    forward = AnalyticalInputBase(arm)
    base = RLOutputBase(arm, "C", generator=torch.Generator().manual_seed(0))
    fit = base.initialize_from_forward_model(forward.features, samples=20_000, steps=500, seed=0)
    # Measured 0.12 (action units) with these settings.
    assert fit < 0.16
    rng = np.random.default_rng(7)
    obs = sample_robot_obs(arm, rng, 4000)
    instruction = rng.uniform(-1.0, 1.0, (4000, 3))
    twist = instruction * SCALE * JACOBIAN_TRANSPOSE_GAIN
    target = np.einsum("bij,bi->bj", bar_jacobian(arm, obs[:, :3]), twist) / arm.max_joint_speed
    target = np.clip(target, -1.0, 1.0)
    mean = base.joint_actions(instruction, obs)
    for j in range(arm.n_joints):
        assert np.corrcoef(mean[:, j], target[:, j])[0, 1] > 0.95  # measured 0.99
    assert rmse(mean, target).max() < 0.16
    # The input statistics were primed on the samples: instructions have mean ~0, variance ~1/3.
    np.testing.assert_allclose(base.norm.mean[:3].numpy(), 0.0, atol=0.02)
    np.testing.assert_allclose(base.norm.var[:3].numpy(), 1 / 3, atol=0.02)


def test_rl_output_base_scales_an_instruction_into_range_as_a_whole():
    arm = preset_arm("arm3")
    obs = np.zeros((2, 6))
    u = np.array([[3.0, 0.5, -1.5], [0.5, -0.2, 0.9]])
    # (3, 0.5, -1.5) / 3 keeps its direction; the second is within [-1, 1] and stays.
    x = RLOutputBase(arm, "C").inputs(u, obs)
    np.testing.assert_allclose(x[:, :3].numpy(), [[1.0, 1 / 6, -0.5], [0.5, -0.2, 0.9]], rtol=1e-6)
    np.testing.assert_array_equal(x[:, 3:].numpy(), obs)
    np.testing.assert_array_equal(x[:, :3].numpy(), saturate_tensor(torch.as_tensor(u, dtype=torch.float32)))
    # Version 1 (files saved before) clipped each entry: (1, 0.5, -1), another direction.
    old = RLOutputBase(arm, "C", version=1).inputs(u, obs)
    np.testing.assert_array_equal(old[:, :3].numpy(), np.float32([[1.0, 0.5, -1.0], [0.5, -0.2, 0.9]]))
    with pytest.raises(ValueError, match="version 1 or 2"):
        RLOutputBase(arm, "C", version=3)


def test_an_rl_bases_file_keeps_its_version_and_one_without_it_is_version_1(tmp_path):
    arm = preset_arm("arm3")
    forward, inverse = AnalyticalInputBase(arm), RLOutputBase(arm, "C", generator=torch.Generator().manual_seed(0))
    assert load_bases(save_bases(tmp_path / "new.pt", arm, forward, inverse))[2].version == 2
    inverse.version = 1
    assert load_bases(save_bases(tmp_path / "v1.pt", arm, forward, inverse))[2].version == 1
    payload = read_torch_file(tmp_path / "new.pt", "bases", "unn-bases/1")
    del payload["output"]["version"]  # as the files written before versions existed
    old = load_bases(atomic_torch_save(payload, tmp_path / "old.pt"))[2]
    assert old.version == 1
    u = np.array([[3.0, 0.5, -1.5]])
    np.testing.assert_array_equal(old.inputs(u, np.zeros((1, 6)))[:, :3].numpy(), np.float32([[1.0, 0.5, -1.0]]))


def test_d_starts_near_zero(preset, rng):
    base = RLOutputBase(preset, "D", generator=torch.Generator().manual_seed(0))
    obs = sample_robot_obs(preset, rng, 2000)
    actions = base.joint_actions(rng.uniform(-1, 1, (2000, 3)), obs)
    # Head gain 0.01 on tanh features of inputs normalized by the default statistics: measured < 0.03.
    assert actions.shape == (2000, preset.n_joints)
    assert np.abs(actions).max() < 0.1
    torch.testing.assert_close(base.log_std.detach(), torch.full((preset.n_joints,), -0.5))


# ---------------------------------------------------------------------- files
@pytest.mark.parametrize("arm_name", PRESET_NAMES)
@pytest.mark.parametrize("kind", BASE_TYPES)
def test_bases_file_round_trip(tmp_path, kind, arm_name):
    arm = preset_arm(arm_name)
    forward, inverse = cheap_bases(arm, kind)
    path = save_bases(tmp_path / "bases.pt", arm, forward, inverse)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bases.pt"]  # atomic: no temp file left
    saved_arm, forward2, inverse2 = load_bases(path, arm)
    assert saved_arm == arm
    assert forward2.kind == ("A" if kind in "ACD" else kind)
    assert inverse2.kind == kind
    rng = np.random.default_rng(5)
    obs = sample_robot_obs(arm, rng, 64)
    instruction = rng.uniform(-1, 1, (64, 3))
    np.testing.assert_array_equal(forward2.features(obs), forward.features(obs))
    np.testing.assert_array_equal(inverse2.joint_actions(instruction, obs), inverse.joint_actions(instruction, obs))
    for old, new in ((forward, forward2), (inverse, inverse2)):
        if isinstance(old, torch.nn.Module):
            for (name, x), (_, y) in zip(old.state_dict().items(), new.state_dict().items(), strict=True):
                assert torch.equal(x, y), name
            assert new.fit_error == getattr(old, "fit_error", {})
    if kind == "B":
        assert len(forward2.fit_error) == len(FEATURES)
        assert list(inverse2.fit_error) == ["J_bar_vx", "J_bar_vy", "J_bar_omega", "J_relative_median"]


def test_loading_bases_for_another_arm_is_refused(tmp_path):
    arm3, arm4 = preset_arm("arm3"), preset_arm("arm4")
    path = save_bases(tmp_path / "bases.pt", arm3, *cheap_bases(arm3, "A"))
    with pytest.raises(ValueError, match="made for arm 'arm3', not 'arm4'"):
        load_bases(path, arm4)
    # Same name, other geometry: still refused.
    longer = replace(arm3, link_lengths=(0.5, 0.4, 0.4))
    with pytest.raises(ValueError, match="made for arm 'arm3'"):
        load_bases(path, longer)


def test_damaged_bases_files_give_a_clear_error(tmp_path):
    arm = preset_arm("arm3")
    path = save_bases(tmp_path / "bases.pt", arm, *cheap_bases(arm, "B"))
    data = path.read_bytes()
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="not a readable bases file"):
        load_bases(truncated, arm)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(ValueError, match="not a readable bases file"):
        load_bases(garbage, arm)
    foreign = tmp_path / "foreign.pt"
    torch.save({"format": "unn-notice/1"}, foreign)
    with pytest.raises(ValueError, match="is not a bases file"):
        load_bases(foreign, arm)
    with pytest.raises(ValueError, match="does not exist"):
        load_bases(tmp_path / "missing.pt", arm)
    # The right format with a state of the wrong shape (another arm's network under this arm's name).
    payload = read_torch_file(path, "bases")
    other = cheap_bases(preset_arm("arm4"), "B")
    payload["output"]["state"] = other[1].state_dict()
    atomic_torch_save(payload, tmp_path / "mixed.pt")
    with pytest.raises(ValueError, match="damaged bases file"):
        load_bases(tmp_path / "mixed.pt", arm)
    # An analytical part with a network state: there is no network to load it into.
    payload = read_torch_file(path, "bases")
    payload["input"]["kind"] = "A"
    atomic_torch_save(payload, tmp_path / "stateful_a.pt")
    with pytest.raises(ValueError, match="damaged bases file: a type-A base holds no network state"):
        load_bases(tmp_path / "stateful_a.pt", arm)
    # An input base type this version does not know is refused, not read as a B network.
    payload["input"]["kind"] = "raw"
    atomic_torch_save(payload, tmp_path / "unknown.pt")
    with pytest.raises(ValueError, match="damaged bases file: unknown input base type 'raw'"):
        load_bases(tmp_path / "unknown.pt", arm)
