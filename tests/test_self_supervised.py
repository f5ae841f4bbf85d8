"""Self-supervised (type S) bases (issue 13 item 2) and `unn adapt` (item 3) on tiny budgets."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from unn.bases.analytical import AnalyticalInputBase, AnalyticalOutputBase
from unn.bases.files import BasesConfig, load_bases, save_bases
from unn.bases.self_supervised import (
    BabblingConfig,
    SelfSupervisedInputBase,
    babble,
    fit_self_supervised_bases,
    measured_latency,
)
from unn.cli import main
from unn.experiments.adapt import AdaptConfig, adapt
from unn.robots.changes import RobotChange
from unn.robots.spec import preset_arm

ARM3 = preset_arm("arm3")
NOTICE = Path(__file__).parents[1] / "pretrained" / "catcher_arm3_A_s0.pt"
SMALL = BabblingConfig(samples=16384, num_envs=32)
"""Half the default budget: seconds to fit, alone on the machine."""


@pytest.fixture(scope="module")
def arm3_bases():
    torch.manual_seed(0)
    return fit_self_supervised_bases(ARM3, None, SMALL, fit_steps=2000)


def test_babbling_logs_the_robot_s_own_motion():
    log = babble(ARM3, None, BabblingConfig(samples=640, num_envs=32))
    assert log.samples == 640 and log.robot_seconds == pytest.approx(12.8)
    assert np.abs(log.command).max() <= 1.0 and log.command.std() > 0.1
    n = ARM3.n_joints
    q = log.robot_obs[..., :n]
    assert (q >= np.asarray(ARM3.joint_lower) - 0.05).all() and (q <= np.asarray(ARM3.joint_upper) + 0.05).all()
    # The tracker sees what the arm's true kinematics say (unchanged arm: the model is right).
    pose = AnalyticalInputBase(ARM3).features(log.robot_obs.reshape(-1, 2 * n))
    tracked = log.bar.reshape(-1, 6)
    # Up to the pivots' give under load (at the joint limits, under the ball): measured median 0.1 mm,
    # max 6.6 mm; twists median 0.005, max 0.13 m/s.
    position, twist = np.abs(pose[:, :2] - tracked[:, :2]).max(1), np.abs(pose[:, 4:] - tracked[:, 3:]).max(1)
    assert np.median(position) < 1e-3 and position.max() < 0.01
    assert np.median(twist) < 0.01 and twist.max() < 0.2


@pytest.mark.parametrize("delay", [0, 3])
def test_the_latency_is_measured_from_the_log(delay):
    log = babble(ARM3, RobotChange(delay=delay) if delay else None, SMALL)
    assert measured_latency(log) == delay


def test_the_s_forward_model_matches_the_analytical_one_on_an_unchanged_arm(arm3_bases):
    forward, _, log = arm3_bases
    n = ARM3.n_joints
    obs = babble(ARM3, None, BabblingConfig(samples=2048, num_envs=32, seed=9)).robot_obs.reshape(-1, 2 * n)
    error = np.sqrt(((forward.features(obs) - AnalyticalInputBase(ARM3).features(obs)) ** 2).mean(0))
    # Measured on fresh babbling: 0.05, 0.016 m; 0.037, 0.063; 0.28, 0.11 m/s, 0.27 rad/s (bar speeds
    # reach several m/s). With the default budget (twice the samples) the held-out x error is 2.7 cm.
    assert error[:2].max() < 0.08 and error[2:4].max() < 0.1
    assert error[4:6].max() < 0.45 and error[6] < 0.45
    assert forward.fit_error["bar_x"] < 0.04  # held-out worlds of the fit's own log: measured 0.024


def test_the_s_output_base_moves_the_bar_the_way_it_is_asked(arm3_bases):
    """Its commands point roughly where the A base's (the exact inverse on this arm) do, and it
    recovers the babbling's own commands from the twists they produced on held-out worlds.

    Measured at this budget: median cosine 0.49 for instructions of 10 % of the range, held-out RMSE
    0.16, 0.24, 0.13 per joint (0.13, 0.13, 0.08 at the default budget). A crude inverse: through
    it the arm3 notice keeps 162 of its 190 successes on 200 presets (README of the report)."""
    _, inverse, log = arm3_bases
    rng = np.random.default_rng(1)
    obs = log.robot_obs.reshape(-1, 6)[rng.choice(log.samples, 2000)]
    instruction = rng.uniform(-1, 1, (2000, 3)) * 0.1  # 0.8 m/s, 0.8 m/s, 1 rad/s
    s, a = inverse.joint_actions(instruction, obs), AnalyticalOutputBase(ARM3).joint_actions(instruction, obs)
    cosine = (s * a).sum(-1) / (np.linalg.norm(s, axis=-1) * np.linalg.norm(a, axis=-1) + 1e-9)
    assert np.median(cosine) > 0.3
    assert max(inverse.fit_error[f"qdot_{j}"] for j in range(3)) < 0.3
    assert inverse.fit_error["latency_steps"] == 0.0


def test_s_bases_inside_a_drifted_arm_learn_its_true_geometry():
    change = RobotChange(link_drift={0: 0.05, 1: -0.04})
    log = babble(ARM3, change, SMALL)
    forward = SelfSupervisedInputBase(ARM3)
    forward.fit_log(log, steps=2000)
    obs, tracked = log.robot_obs.reshape(-1, 6), log.bar.reshape(-1, 6)
    learned = np.abs(forward.features(obs)[:, :2] - tracked[:, :2]).mean()
    model = np.abs(AnalyticalInputBase(ARM3).features(obs)[:, :2] - tracked[:, :2]).mean()
    assert learned < 0.5 * model  # the nominal model is off by centimetres; the S base is not


def test_s_bases_save_and_load(arm3_bases, tmp_path):
    forward, inverse, _ = arm3_bases
    save_bases(tmp_path / "s.pt", ARM3, forward, inverse)
    _, f2, i2 = load_bases(tmp_path / "s.pt", ARM3)
    assert (f2.kind, i2.kind) == ("S", "S") and isinstance(f2, SelfSupervisedInputBase)
    obs = np.random.default_rng(2).uniform(-1, 1, (16, 6))
    u = np.random.default_rng(3).uniform(-1, 1, (16, 3))
    np.testing.assert_array_equal(f2.features(obs), forward.features(obs))
    np.testing.assert_array_equal(i2.joint_actions(u, obs), inverse.joint_actions(u, obs))
    assert i2.fit_error == inverse.fit_error and int(i2.latency) == int(inverse.latency)


# ---------------------------------------------------------------------- unn adapt
def test_adapt_end_to_end_on_a_tiny_budget(tmp_path):
    change = tmp_path / "weak.toml"
    change.write_text("[change]\ntorque_loss = { 1 = 0.6 }\n")
    config = AdaptConfig(
        run=str(NOTICE),
        change=(str(change),),
        out=str(tmp_path / "out"),
        robots=("arm3",),
        presets=8,
        c_steps=8 * 8,
        num_envs=8,
        bases=BasesConfig(babble_samples=512, babble_fit_steps=50, init_samples=1000, init_steps=20),
    )
    config.ppo.num_steps = 8
    result = adapt(config, log=lambda m: None)
    rows = json.loads(result.path.read_text())["rows"]
    assert [r["method"].split(" (")[0] for r in rows] == ["before", "after", "S bases", "C bases"]
    assert all(r["episodes"] == 8 for r in rows)
    assert [r["env_steps"] for r in rows] == [0, 0, 512, 64]
    assert rows[2]["robot_seconds"] == pytest.approx(512 * 0.02)
    assert (tmp_path / "out" / "s_bases_0.pt").exists() and (tmp_path / "out" / "c_bases" / "bases_0.pt").exists()


def test_adapt_refuses_bad_input_before_writing(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[change]\ntorque_loss = { 7 = 0.6 }\n")
    out = tmp_path / "out"
    code = main(["adapt", str(NOTICE), "--robot", "arm3", "--change", str(bad), "--out", str(out)])
    assert code == 2 and "joint 7 does not exist" in capsys.readouterr().err
    assert not out.exists()
    code = main(["adapt", str(NOTICE), "--change", str(bad), "--out", str(out)])
    assert code == 2 and "give the robot(s)" in capsys.readouterr().err
