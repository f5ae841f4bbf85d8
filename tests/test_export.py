"""ONNX export: the torch mirrors of the A bases piece by piece against numpy, the exported graph
run by onnxruntime against the Python policy, and `unn export`'s errors (nothing written)."""

from __future__ import annotations

import shutil
from pathlib import Path

import gymnasium as gym
import numpy as np
import onnx
import pytest
import torch

from unn.bases import analytical
from unn.bases.analytical import AnalyticalInputBase, AnalyticalOutputBase
from unn.bases.learned import LearnedInputBase, LearnedOutputBase, RLOutputBase
from unn.cli import main
from unn.evaluation import evaluate
from unn.experiments.artifacts import load_policy
from unn.experiments.train import TrainConfig, signature_for, train
from unn.export import graph
from unn.export import torch_bases as T
from unn.export.graph import OnnxPolicy, deployed_module, export_run, rollout_observations, to_onnx
from unn.policy.agents import ModularPolicy
from unn.policy.notice import Notice
from unn.robots import PRESET_NAMES, kinematics, preset_arm

FIXTURE = Path(__file__).parent / "data" / "notice_arm3"
"""A notice trained 1M steps on arm3 through A bases (see tests/data/README.md)."""


def t64(x: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(np.array(x, dtype=np.float64))


def near_limits(arm, rng: np.random.Generator, count: int) -> np.ndarray:
    """Joint angles over the whole range, a third of them within 0.15 rad of a limit."""
    lower, upper = np.asarray(arm.joint_lower), np.asarray(arm.joint_upper)
    q = rng.uniform(lower, upper, (count, arm.n_joints))
    edge = rng.uniform(0, 0.15, q.shape)
    pick = rng.integers(0, 3, q.shape)
    return np.where(pick == 0, lower + edge, np.where(pick == 1, upper - edge, q))


# ------------------------------------------------------------- the A bases' torch mirrors, piece by piece
# Each test names one piece of the numpy A bases. When the numpy code changes (the A output base is
# being redesigned), the test of the piece that changed fails: update unn.export.torch_bases to match.
@pytest.mark.parametrize("robot", PRESET_NAMES)
def test_mirror_forward_kinematics_and_jacobian(robot, rng):
    arm = preset_arm(robot)
    q, qdot = near_limits(arm, rng, 500), rng.uniform(-3, 3, (500, arm.n_joints))
    pose, twist = kinematics.bar_state(arm, q, qdot)
    lengths = t64(arm.link_lengths)
    t_pose, t_twist = T.bar_state(lengths, t64(arm.base), t64(q), t64(qdot))
    np.testing.assert_allclose(t_pose.numpy(), pose, rtol=0, atol=1e-12)
    np.testing.assert_allclose(t_twist.numpy(), twist, rtol=0, atol=1e-12)
    _, lc, ls = T.link_terms(lengths, t64(q))
    np.testing.assert_allclose(T.bar_jacobian(lc, ls).numpy(), kinematics.bar_jacobian(arm, q), rtol=0, atol=1e-12)


def test_mirror_inverse_3x3_by_hand_and_against_numpy(rng):
    # [[2, 1, 0], [1, 2, 0], [0, 0, 4]]^-1 = [[2/3, -1/3, 0], [-1/3, 2/3, 0], [0, 0, 1/4]]
    m = t64([[[2, 1, 0], [1, 2, 0], [0, 0, 4]]])
    expected = [[[2 / 3, -1 / 3, 0], [-1 / 3, 2 / 3, 0], [0, 0, 0.25]]]
    np.testing.assert_allclose(T.inverse_3x3(m).numpy(), expected, rtol=0, atol=1e-15)
    a = rng.normal(size=(200, 3, 5))
    spd = a @ a.transpose(0, 2, 1) + 0.09 * np.eye(3)
    np.testing.assert_allclose(T.inverse_3x3(t64(spd)).numpy(), np.linalg.inv(spd), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("robot", PRESET_NAMES)
def test_mirror_damped_least_squares(robot, rng):
    arm = preset_arm(robot)
    q, twist = near_limits(arm, rng, 500), rng.uniform(-4, 4, (500, 3))
    # No joint blocked (margin -inf) and no speed limit: the bare damped least-squares step.
    bare = kinematics.inverse_kinematics(arm, q, twist, analytical.IK_DAMPING, limit_margin=-np.inf, limit_speed=False)
    _, lc, ls = T.link_terms(t64(arm.link_lengths), t64(q))
    mirrored = T.damped_least_squares(T.bar_jacobian(lc, ls), t64(twist), analytical.IK_DAMPING)
    np.testing.assert_allclose(mirrored.numpy(), bare, rtol=0, atol=1e-12)


@pytest.mark.parametrize("robot", PRESET_NAMES)
def test_mirror_joint_limit_blocking(robot, rng):
    arm = preset_arm(robot)
    q, twist = near_limits(arm, rng, 500), rng.uniform(-4, 4, (500, 3))
    assert T.LIMIT_MARGIN == 0.1
    blocked = kinematics.inverse_kinematics(arm, q, twist, analytical.IK_DAMPING, limit_speed=False)
    unblocked = kinematics.inverse_kinematics(
        arm, q, twist, analytical.IK_DAMPING, limit_margin=-np.inf, limit_speed=False
    )
    assert (blocked != unblocked).any(axis=1).mean() > 0.2  # the samples do block joints
    lower, upper = kinematics.joint_limits(arm)
    _, lc, ls = T.link_terms(t64(arm.link_lengths), t64(q))
    jac = T.bar_jacobian(lc, ls)
    first = T.damped_least_squares(jac, t64(twist), analytical.IK_DAMPING)
    mirrored = T.block_joints_at_limits(
        jac, t64(twist), t64(q), first, t64(lower), t64(upper), T.LIMIT_MARGIN, analytical.IK_DAMPING
    )
    np.testing.assert_allclose(mirrored.numpy(), blocked, rtol=0, atol=1e-12)


def test_mirror_speed_scaling_and_acceleration_clipping(rng):
    qdot = rng.uniform(-9, 9, (500, 4))
    qdot[:10] *= 0.01  # some vectors already within the limit
    np.testing.assert_array_equal(T.limit_joint_speed(t64(qdot), 3.0).numpy(), kinematics.limit_joint_speed(qdot, 3.0))
    now = rng.uniform(-3, 3, qdot.shape)
    arm = preset_arm("arm4")
    np.testing.assert_array_equal(
        T.limit_acceleration(t64(qdot), t64(now), 60.0).numpy(), analytical.limit_acceleration(arm, qdot, now, 60.0)
    )


def robot_observations(arm, rng: np.random.Generator, count: int) -> np.ndarray:
    qdot = rng.uniform(-arm.max_joint_speed, arm.max_joint_speed, (count, arm.n_joints))
    return np.concatenate([near_limits(arm, rng, count), qdot], axis=-1).astype(np.float32)


@pytest.mark.parametrize("robot", PRESET_NAMES)
def test_mirror_whole_a_bases(robot, rng):
    """The two A bases as the pipeline calls them (float32 in), with their own parameters."""
    arm = preset_arm(robot)
    obs = robot_observations(arm, rng, 1000)
    instruction = rng.uniform(-1.3, 1.3, (1000, 3)).astype(np.float32)  # beyond [-1, 1] too: clipped
    features = T.TorchAnalyticalInputBase(AnalyticalInputBase(arm))(torch.as_tensor(obs))
    np.testing.assert_allclose(features.numpy(), AnalyticalInputBase(arm).features(obs), rtol=0, atol=1e-12)
    for base in (AnalyticalOutputBase(arm), AnalyticalOutputBase(arm, damping=0.05, max_acceleration=30.0)):
        mirrored = T.TorchAnalyticalOutputBase(base)(torch.as_tensor(instruction), torch.as_tensor(obs))
        np.testing.assert_allclose(mirrored.numpy(), base.joint_actions(instruction, obs), rtol=0, atol=1e-12)


def test_learned_input_base_twist_without_jvp_equals_jvp(rng):
    arm = preset_arm("arm4")
    torch.manual_seed(0)
    base = LearnedInputBase(arm)
    base.fit(samples=2000, steps=300, seed=0)
    obs = robot_observations(arm, rng, 1000)
    with torch.no_grad():
        features = graph._LearnedInput(base)(torch.as_tensor(obs)).numpy()
    expected = base.features(obs)
    np.testing.assert_array_equal(features[:, :4], expected[:, :4])  # the pose: the same operations
    # The twist: the same chain rule in another order of float32 operations (measured: 5e-7 relative).
    np.testing.assert_allclose(features[:, 4:], expected[:, 4:], rtol=2e-6, atol=2e-6)


# ------------------------------------------------------------- exported graphs vs the Python policy
@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> Path:
    """The fixture run exported by the command line."""
    path = tmp_path_factory.mktemp("export") / "notice_arm3.onnx"
    assert main(["export", str(FIXTURE), "--robot", "arm3", "--onnx", str(path)]) == 0
    return path


def test_export_writes_one_graph_with_the_env_names(exported, capsys):
    model = onnx.load(exported)
    onnx.checker.check_model(model)
    assert [i.name for i in model.graph.input] == ["robot", "task"]
    assert [o.name for o in model.graph.output] == ["action"]
    dims = [[d.dim_param or d.dim_value for d in i.type.tensor_type.shape.dim] for i in model.graph.input]
    assert dims[0][1:] == [6] and dims[1][1:] == [5] and all(isinstance(d[0], str) for d in dims)  # dynamic batch
    props = {p.key: p.value for p in model.metadata_props}
    assert props["unn.env_id"] == "unn/Catcher-v1" and props["unn.policy"] == "notice (A bases)"
    policy = OnnxPolicy(exported)
    for batch in (1, 7):
        obs = {"robot": np.zeros((batch, 6), np.float32), "task": np.zeros((batch, 5), np.float32)}
        assert policy.act(obs).shape == (batch, 3)


def test_exported_notice_matches_the_python_pipeline_on_1000_observations(exported):
    python, config = load_policy(FIXTURE)
    obs = rollout_observations(python, config, 1000, seed=1)  # other states than the export checked
    assert obs["robot"].shape == (1000, 6)
    difference = np.abs(OnnxPolicy(exported).act(obs).astype(np.float64) - python.act(obs)).max()
    assert difference < 1e-5


def test_exported_notice_wins_the_same_presets_as_the_python_policy(exported):
    python, config = load_policy(FIXTURE)
    reference = evaluate(config.env_id, python, 100, **config.env_kwargs())
    result = evaluate(config.env_id, OnnxPolicy(exported), 100, **config.env_kwargs())
    assert reference.success.sum() == 64  # the fixture's own eval.json: a policy that succeeds
    np.testing.assert_array_equal(result.success, reference.success)


def test_exported_baseline_matches_its_actor(tmp_path):
    run = tmp_path / "baseline"
    train(TrainConfig(robots=("arm4",), agent="baseline", total_steps=4096, eval_presets=0), run)
    result = export_run(run, ["arm4"], tmp_path / "baseline.onnx")
    assert result.kind == "baseline" and result.inputs == {"robot": 8, "task": 5} and result.n_actions == 4
    python, config = load_policy(run)
    obs = rollout_observations(python, config, 1000, seed=1)
    assert np.abs(OnnxPolicy(result.path).act(obs) - python.act(obs)).max() < 1e-5


def test_exported_double_catcher_with_b_and_c_bases_matches():
    """Two robots and every learned base type: A and B input bases, B and C output bases."""
    config = TrainConfig(task="double-catcher", robots=("arm3", "arm4"), agent="notice", bases=("A", "B"))
    left, right = config.env_kwargs()["robots"]
    vec = gym.make_vec(config.env_id, num_envs=1, vectorization_mode="vector_entry_point", **config.env_kwargs())
    torch.manual_seed(0)
    notice = Notice(signature_for(vec, config.env_id))
    with torch.no_grad():
        notice.net[-1].weight.mul_(60.0)  # instructions up to about 1.3: some clipped
    notice.norm.update(torch.randn(500, notice.signature.n_inputs, dtype=torch.float64) * 0.5)
    b_in, b_out, c_out = LearnedInputBase(right), LearnedOutputBase(left), RLOutputBase(right, "C")
    b_in.fit(samples=2000, steps=300, seed=0)
    b_out.fit(samples=2000, steps=300, seed=1)
    c_out.initialize_from_forward_model(AnalyticalInputBase(right).features, samples=2000, steps=300)
    python = ModularPolicy(notice, [AnalyticalInputBase(left), b_in], [b_out, c_out])
    obs = rollout_observations(python, config, 1000)
    model = to_onnx(deployed_module(python), {k: obs[k][:2] for k in ("robot_0", "robot_1", "task")}, {})
    actions = python.act(obs)
    assert np.abs(actions).max() > 0.5  # the bases are driven, not idle
    assert np.abs(OnnxPolicy(model).act(obs) - actions).max() < 1e-5


# ------------------------------------------------------------- unn export's errors: one line, nothing written
def a_toml_arm3_of_other_lengths(folder: Path) -> Path:
    path = folder / "long3.toml"
    path.write_text(
        "link_lengths = [0.5, 0.4, 0.4]\nlink_masses = [0.4, 0.4, 0.4]\n"
        "joint_lower = [0.0, -2.6, -2.6]\njoint_upper = [3.14159, 2.6, 2.6]\n"
    )
    return path


@pytest.mark.parametrize(
    ("make_argv", "message"),
    [
        (lambda d: ["export", d / "nowhere", "--robot", "arm3", "--onnx", d / "p.onnx"], "is not a run folder"),
        (lambda d: ["export", d / "half", "--robot", "arm3", "--onnx", d / "p.onnx"], "notice file"),
        (lambda d: ["export", FIXTURE, "--robot", "arm5", "--onnx", d / "p.onnx"], "robot arm5 has 5 joints"),
        (lambda d: ["export", FIXTURE, "--robot", "arm3", "arm3", "--onnx", d / "p.onnx"], "drives 1 robot(s)"),
        (lambda d: ["export", FIXTURE, "--robot", "arm9", "--onnx", d / "p.onnx"], "unknown robot preset 'arm9'"),
        (
            lambda d: ["export", FIXTURE, "--robot", a_toml_arm3_of_other_lengths(d), "--onnx", d / "p.onnx"],
            "same joint count, another arm",
        ),
        (lambda d: ["export", FIXTURE, "--robot", "arm3", "--onnx", d], "is a folder"),
        (lambda d: ["export", FIXTURE, "--robot", "arm3", "--onnx", d / "long3.toml" / "p.onnx"], "is a file"),
        (lambda d: ["export", FIXTURE, "--robot", "arm3", "--onnx", "/sys/unn/p.onnx"], "cannot write in /sys"),
    ],
)
def test_export_errors_are_one_line_and_write_nothing(make_argv, message, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "300")  # rich wraps at the terminal's width
    (tmp_path / "half").mkdir()
    shutil.copy(FIXTURE / "config.json", tmp_path / "half")  # a run folder without its artifacts
    a_toml_arm3_of_other_lengths(tmp_path)
    before = sorted(tmp_path.rglob("*"))
    assert main([str(a) for a in make_argv(tmp_path)]) == 2
    out = capsys.readouterr()
    assert out.out.startswith("error:") and message in out.out and "Traceback" not in out.out + out.err
    assert len(out.out.strip().splitlines()) == 1
    assert sorted(tmp_path.rglob("*")) == before


def test_export_needs_its_required_options(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["export", str(FIXTURE), "--robot", "arm3"])
    assert exit_info.value.code == 2 and "--onnx" in capsys.readouterr().err


def test_a_graph_that_differs_from_the_python_policy_is_not_written(tmp_path, monkeypatch):
    monkeypatch.setattr(graph, "TOLERANCE", 0.0)  # the real graph differs by ~1e-7 from numpy's float64
    with pytest.raises(ValueError, match="differs from the Python policy"):
        export_run(FIXTURE, ["arm3"], tmp_path / "p.onnx")
    assert list(tmp_path.iterdir()) == []


def test_an_unknown_base_class_has_no_onnx_form():
    class Tilted(AnalyticalOutputBase):
        """A changed A output base: the mirror would not know it."""

    python, _ = load_policy(FIXTURE)
    changed = ModularPolicy(python.notice, python.inputs, [Tilted(preset_arm("arm3"))])
    with pytest.raises(ValueError, match="no ONNX form for an output base of type Tilted"):
        deployed_module(changed)
