"""ONNX export: the torch mirrors of the A bases piece by piece against numpy, the exported graph
run by onnxruntime against the Python policy, and `unn export`'s errors (nothing written)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import gymnasium as gym
import numpy as np
import onnx
import pytest
import torch

from unn.bases import analytical
from unn.bases.analytical import AnalyticalInputBase, AnalyticalOutputBase
from unn.bases.learned import JacobianOutputBase, LearnedInputBase, LearnedOutputBase, RLOutputBase, saturate_tensor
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
"""A notice trained 1M steps on arm3 through B bases (see tests/data/README.md)."""


def t64(x: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(np.array(x, dtype=np.float64))


def near_limits(arm, rng: np.random.Generator, count: int) -> np.ndarray:
    """Joint angles over the whole range, a third of them within 0.15 rad of a limit."""
    lower, upper = np.asarray(arm.joint_lower), np.asarray(arm.joint_upper)
    q = rng.uniform(lower, upper, (count, arm.n_joints))
    edge = rng.uniform(0, 0.15, q.shape)
    pick = rng.integers(0, 3, q.shape)
    return np.where(pick == 0, lower + edge, np.where(pick == 1, upper - edge, q))


# ------------------------------------------------------------- the torch mirrors, piece by piece
# Each test names one piece of the numpy bases. When the numpy code changes, the test of the piece
# that changed fails: update unn.export.torch_bases to match.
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


def test_mirror_saturation_by_hand_and_against_numpy(rng):
    # (2, -1, 0.5) is scaled by 1/2 as a whole; (0.5, -0.25, 1) is within [-1, 1] and stays.
    by_hand = saturate_tensor(t64([[2.0, -1.0, 0.5], [0.5, -0.25, 1.0]])).numpy()
    np.testing.assert_array_equal(by_hand, [[1.0, -0.5, 0.25], [0.5, -0.25, 1.0]])
    u = rng.uniform(-3, 3, (500, 3)) * 10.0 ** rng.uniform(-2, 0.5, (500, 1))
    np.testing.assert_array_equal(saturate_tensor(t64(u)).numpy(), analytical.saturate(u))


def test_mirror_smoothing_by_hand_and_against_numpy(rng):
    arm = preset_arm("arm4")  # 3 rad/s top speed
    # 0.5 + 0.3 * (1.5 / 3 - 0.5) = 0.5; -1 + 0.3 * (clip(-6 / 3) - -1) = -1; 0 + 0.3 * 0.25 = 0.075
    by_hand = T.smooth(arm, t64([[0.5, -1.0, 0.0, 1.0]]), t64([[1.5, -6.0, 0.75, 0.0]]), 0.3).numpy()
    np.testing.assert_allclose(by_hand, [[0.5, -1.0, 0.075, 0.7]], rtol=0, atol=1e-15)
    action, now = rng.uniform(-1, 1, (500, 4)), rng.uniform(-4, 4, (500, 4))
    for smoothing in (analytical.default_smoothing(arm), 0.0, 0.9):
        np.testing.assert_array_equal(
            T.smooth(arm, t64(action), t64(now), smoothing).numpy(), analytical.smooth(arm, action, now, smoothing)
        )


def robot_observations(arm, rng: np.random.Generator, count: int) -> np.ndarray:
    qdot = rng.uniform(-arm.max_joint_speed, arm.max_joint_speed, (count, arm.n_joints))
    return np.concatenate([near_limits(arm, rng, count), qdot], axis=-1).astype(np.float32)


@pytest.mark.parametrize("robot", PRESET_NAMES)
def test_mirror_whole_a_input_base(robot, rng):
    """The A input base as the pipeline calls it (float32 in)."""
    arm = preset_arm(robot)
    obs = robot_observations(arm, rng, 1000)
    features = T.TorchAnalyticalInputBase(AnalyticalInputBase(arm))(torch.as_tensor(obs))
    np.testing.assert_allclose(features.numpy(), AnalyticalInputBase(arm).features(obs), rtol=0, atol=1e-12)


def test_learned_output_base_in_torch_equals_its_joint_actions(rng):
    """B output base: saturation (float64), network (float32), smoothing (float64), as joint_actions does them."""
    arm = preset_arm("arm4")
    base = LearnedOutputBase(arm)
    base.fit(samples=2000, steps=300, seed=0)
    obs = robot_observations(arm, rng, 1000)
    instruction = (rng.uniform(-1, 1, (1000, 3)) * 10.0 ** rng.uniform(-2, 0.5, (1000, 1))).astype(np.float32)
    assert (np.abs(instruction).max(axis=1) > 1).mean() > 0.1  # some are saturated (14 %)
    with torch.no_grad():
        mirrored = graph._LearnedOutput(base)(torch.as_tensor(instruction), torch.as_tensor(obs)).numpy()
    np.testing.assert_allclose(mirrored, base.joint_actions(instruction, obs), rtol=0, atol=1e-12)


def test_a_type_a_output_base_has_no_onnx_form():
    arm = preset_arm("arm3")
    with pytest.raises(ValueError, match="a type A output base has no ONNX form: its inverse kinematics takes an SVD"):
        graph.torch_output_base(AnalyticalOutputBase(arm))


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
    assert props["unn.env_id"] == "unn/Catcher-v1" and props["unn.policy"] == "notice (B bases)"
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
    num_envs = config.env.num_envs  # the batch size of the training run's own evaluation
    reference = evaluate(config.env_id, python, 100, num_envs=num_envs, **config.env_kwargs())
    result = evaluate(config.env_id, OnnxPolicy(exported), 100, num_envs=num_envs, **config.env_kwargs())
    at_training = json.loads((FIXTURE / "eval.json").read_text())["successes"]
    assert reference.success.sum() == at_training > 50  # the fixture's own evaluation: a policy that succeeds
    np.testing.assert_array_equal(result.success, reference.success)


def test_exported_baseline_matches_its_actor(tmp_path):
    run = tmp_path / "baseline"
    train(TrainConfig(agent="baseline", total_steps=4096, eval_presets=0, env={"robots": ("arm4",)}), run)
    result = export_run(run, ["arm4"], tmp_path / "baseline.onnx")
    assert result.kind == "baseline" and result.inputs == {"robot": 8, "task": 5} and result.n_actions == 4
    python, config = load_policy(run)
    obs = rollout_observations(python, config, 1000, seed=1)
    assert np.abs(OnnxPolicy(result.path).act(obs) - python.act(obs)).max() < 1e-5


def test_exported_double_catcher_with_b_and_c_bases_matches():
    """Two robots and every learned base type: A and B input bases, B and C output bases; a notice that
    computes its task-frame features (`unn.policy.frames`) inside the graph."""
    config = TrainConfig(env={"task": "double-catcher", "robots": ("arm3", "arm4")}, bases={"types": ("A", "B")})
    left, right = config.env_kwargs()["robots"]
    vec = gym.make_vec(config.env_id, num_envs=1, vectorization_mode="vector_entry_point", **config.env_kwargs())
    torch.manual_seed(0)
    notice = Notice(signature_for(vec, config.env_id), frame=config.notice_frame())  # with its task frame
    with torch.no_grad():
        notice.net[-1].weight.mul_(60.0)  # instructions up to about 1.3: some clipped
    notice.norm.update(torch.randn(500, notice.norm.mean.shape[0], dtype=torch.float64) * 0.5)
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
    shutil.copy(FIXTURE / "config.toml", tmp_path / "half")  # a run folder without its artifacts
    a_toml_arm3_of_other_lengths(tmp_path)
    before = sorted(tmp_path.rglob("*"))
    assert main([str(a) for a in make_argv(tmp_path)]) == 2
    out = capsys.readouterr()
    assert out.err.startswith("error:") and message in out.err and "Traceback" not in out.out + out.err
    assert len(out.err.strip().splitlines()) == 1 and out.out == ""
    assert sorted(tmp_path.rglob("*")) == before


def test_a_notice_with_a_output_bases_is_refused_before_the_export_s_work(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "300")
    run = tmp_path / "a_run"
    train(TrainConfig(total_steps=512, eval_presets=0, env={"num_envs": 8}), run)
    before = sorted(tmp_path.rglob("*"))
    monkeypatch.setattr(graph, "rollout_observations", None)  # refused before: the rollouts would fail
    assert main(["export", str(run), "--robot", "arm3", "--onnx", str(tmp_path / "p.onnx")]) == 2
    out = capsys.readouterr()
    assert out.err == (
        "error: the type A output base of arm3 has no ONNX form: its inverse kinematics takes an SVD per solve "
        "and holds joints at full speed one by one in a loop, and ONNX has neither; the baseline and notices "
        "with C or D output bases (or B ones saved before B_OUTPUT_VERSION 2) export (A input bases do)\n"
    )
    assert sorted(tmp_path.rglob("*")) == before


def test_a_learned_jacobian_is_refused_as_its_solver_is(tmp_path):
    """A B output base of version 2 inverts its Jacobian network with A's solver: no ONNX form either."""
    arm = preset_arm("arm3")
    base = JacobianOutputBase(arm)
    with pytest.raises(ValueError, match="a type B output base inverts its learned Jacobian with the A output base's"):
        graph.torch_output_base(base)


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
