"""The scripted catcher oracle: sane actions, clearly better than doing nothing, feasibility figures."""

import numpy as np
import pytest

import unn  # noqa: F401  (registers the envs)
from unn.control import CatcherOracle, oracle_table
from unn.envs import CATCHER_ID
from unn.envs.tasks import DOUBLE_CATCHER
from unn.evaluation import RandomPolicy, Step, ZeroPolicy, evaluate


def test_actions_in_range_and_finite() -> None:
    oracle = CatcherOracle("arm4")
    rng = np.random.default_rng(0)
    batch = 32
    oracle.reset(np.arange(batch))
    obs = {
        "robot": rng.uniform(-2.0, 2.0, (batch, 8)).astype(np.float32),
        "task": np.concatenate(
            [rng.uniform([-0.5, 0.3, -2, -6], [0.5, 2.2, 2, 1], (batch, 4)), rng.integers(0, 2, (batch, 1))], axis=1
        ).astype(np.float32),
    }
    for _ in range(5):
        action = oracle.act(obs)
        assert action.shape == (batch, 4)
        assert np.isfinite(action).all()
        assert (np.abs(action) <= 1.0).all()


def test_oracle_clearly_beats_zero_policy() -> None:
    presets = np.arange(128)
    oracle = evaluate(CATCHER_ID, CatcherOracle("arm3"), presets, robot="arm3")
    zero = evaluate(CATCHER_ID, ZeroPolicy(), presets, robot="arm3")
    # Measured (presets version 2): 116 / 128 successes, mean return 398.
    assert oracle.success_rate >= 0.8
    assert zero.success_rate < 0.05
    assert oracle.returns.mean() > 5 * max(zero.returns.mean(), 1.0)


def test_oracle_catches_with_a_long_arm() -> None:
    """The long chain (weakest tracking) on a few presets: measured 30 / 32 successes."""
    oracle = evaluate(CATCHER_ID, CatcherOracle("arm6"), 32, num_envs=32, robot="arm6")
    assert oracle.success_rate >= 0.8, oracle.summary()


@pytest.mark.parametrize("robot", ["arm4", "arm6"])
def test_null_space_motion_keeps_the_bar_still(robot: str) -> None:
    """The holding posture pull moves the joints without moving the bar (to first order)."""
    from unn.robots.kinematics import bar_jacobian, null_space_project

    oracle = CatcherOracle(robot)
    rng = np.random.default_rng(1)
    q = rng.uniform(-1.0, 1.0, (16, oracle.n)) + np.r_[np.pi / 2, np.zeros(oracle.n - 1)]
    v = null_space_project(bar_jacobian(oracle.arm, q), rng.normal(size=(16, oracle.n)))
    assert np.abs(np.einsum("bij,bj->bi", bar_jacobian(oracle.arm, q), v)).max() < 1e-3
    assert np.linalg.norm(v, axis=-1).min() > 1e-3  # a redundant arm has a null space


def test_commands_are_ramped() -> None:
    """From rest, no joint command jumps by more than the command ramp allows in one step."""
    oracle = CatcherOracle("arm6")
    obs = {
        "robot": np.r_[np.pi / 2 + 0.8, -0.9, 0.5, -0.5, 0.5, 0.3, np.zeros(6)][None].astype(np.float32),
        "task": np.array([[0.3, 2.4, 0.2, -0.3, 0.0]], np.float32),
    }
    step = oracle.act(obs) * oracle.arm.max_joint_speed
    assert np.abs(step).max() <= oracle.joint_accel * 0.02 + 1e-6


def test_oracle_table_rows() -> None:
    rows = oracle_table(robots=("arm3",), presets=16, num_envs=16)
    assert len(rows) == 1
    row = rows[0]
    assert row["robot"] == "arm3" and row["episodes"] == 16
    assert set(row) == {"robot", "episodes", "oracle", "zero", "random", "oracle_mean_return"}


def test_oracle_table_of_the_double_catcher_groups_its_robots_in_pairs() -> None:
    rows = oracle_table(robots=("arm3", "arm3", "arm3", "arm4"), presets=4, num_envs=4, task=DOUBLE_CATCHER)
    assert [row["robot"] for row in rows] == ["arm3+arm3", "arm3+arm4"] and rows[0]["episodes"] == 4
    # The same numbers as the task's oracle evaluated directly.
    direct = evaluate(DOUBLE_CATCHER.env_id, DOUBLE_CATCHER.make_oracle(), 4, num_envs=4, **DOUBLE_CATCHER.env_kwargs())
    assert rows[0]["oracle"] == int(direct.success.sum()) and rows[0]["zero"] == rows[0]["random"] == 0
    with pytest.raises(ValueError, match=r"give the double-catcher's robots in groups of 2, got \['arm3'\]"):
        oracle_table(robots=("arm3",), presets=4, task=DOUBLE_CATCHER)


@pytest.mark.slow
@pytest.mark.parametrize("robot", ["arm3", "arm4", "arm5", "arm6"])
def test_feasibility_figures(robot: str) -> None:
    """On all 2000 presets the oracle mostly succeeds; doing nothing or acting at random almost never.

    Measured (presets version 2), oracle successes of 2000: arm3 1841, arm4 1812, arm5 1673,
    arm6 1643; ZeroPolicy and RandomPolicy 0 on every arm.
    """
    oracle = evaluate(CATCHER_ID, CatcherOracle(robot), robot=robot)
    zero = evaluate(CATCHER_ID, ZeroPolicy(), robot=robot)
    random = evaluate(CATCHER_ID, RandomPolicy(seed=0), robot=robot)
    assert oracle.success_rate >= 0.80, oracle.summary()
    assert zero.success_rate < 0.05, zero.summary()
    assert random.success_rate < 0.05, random.summary()


def test_evaluate_shows_its_watch_every_step_of_every_preset_and_no_padding() -> None:
    # 6 presets in batches of 4: the second batch is padded with 2 copies, which the watch must not see.
    steps: dict[int, list[int]] = {}
    last_success: dict[int, bool] = {}

    def watch(step: Step) -> None:
        assert step.actions.shape == (4, 3) and step.obs["robot"].shape[0] == 4
        for preset, success in zip(step.presets[step.live], step.info["success"][step.live], strict=True):
            steps.setdefault(int(preset), []).append(step.t)
            last_success[int(preset)] = bool(success)

    result = evaluate(CATCHER_ID, CatcherOracle("arm3"), 6, num_envs=4, watch=watch, robot="arm3")
    assert sorted(steps) == list(range(6))
    assert all(steps[p] == list(range(n)) for p, n in zip(range(6), result.steps, strict=True))
    assert [last_success[p] for p in range(6)] == result.success.tolist()
