"""Online adaptation (issue 13 item 5): a robot that changes mid-episode, and the output base that
learns each joint's response from its own commands while it runs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from unn.bases.analytical import AnalyticalOutputBase
from unn.bases.interface import observations_for_inputs
from unn.bases.online import JointResponse, OnlineOutputBase
from unn.envs.catcher import CatcherTask
from unn.envs.double_catcher import DoubleCatcherTask
from unn.evaluation import evaluate
from unn.experiments.artifacts import transfer_policy
from unn.robots.changes import RobotChange
from unn.robots.kinematics import bar_jacobian
from unn.robots.spec import preset_arm

ARM5 = preset_arm("arm5")


def believe(online, s_uv, s_uu):
    """Give the (one-world) base these sums of evidence, with no command awaiting its answer."""
    online.memory.gains(1)  # a batch of one world, nothing sent yet
    online.memory.sums = np.array([[s_uv, s_uu]], dtype=float)


def started_task(robot="arm3", change=None, worlds=2):
    task = CatcherTask(robot, worlds, None, change=change)
    task.reset_worlds(np.arange(worlds), [0] * worlds, np.random.default_rng(0))
    return task


# ---------------------------------------------------------------------- the robot changes mid-episode
def test_a_joint_locked_mid_episode_stops_where_it_is_and_the_others_keep_moving():
    task = started_task()
    drive = np.full((2, 3), 0.5)
    for _ in range(5):
        task.step(drive)
    moved = task.q[:, 1].copy()
    task.change_robot(RobotChange(locked_joints=[1]))
    assert task.q[:, 1] == pytest.approx(moved, abs=1e-9)  # the bodies keep their states
    before = task.q.copy()
    for _ in range(20):
        task.step(drive)
    assert np.abs(task.q[:, 1] - before[:, 1]).max() < 0.02
    assert np.abs(task.q[:, 0] - before[:, 0]).min() > 0.1
    task.reset_worlds(np.arange(2), [0, 0], np.random.default_rng(0))  # the robot stays changed
    start = task.q[:, 1].copy()
    for _ in range(10):
        task.step(drive)
    assert np.abs(task.q[:, 1] - start).max() < 0.02


def test_changing_to_the_same_robot_mid_episode_keeps_every_body_state():
    task = started_task()
    for _ in range(7):
        task.step(np.full((2, 3), -0.3))
    state = task.worlds.read()
    task.change_robot(None)
    assert np.array_equal(task.worlds.read(), state)


@pytest.mark.parametrize(
    "old, new",
    [(None, RobotChange(delay=2)), (None, RobotChange(link_drift={0: 0.01})), (RobotChange(delay=1), None)],
)
def test_a_delay_or_a_link_drift_cannot_start_or_stop_mid_episode(old, new):
    task = started_task(change=old)
    state = task.worlds.read()
    with pytest.raises(ValueError, match="mid-episode"):
        task.change_robot(new)
    assert np.array_equal(task.worlds.read(), state)  # refused before anything changed


def test_one_arm_of_the_double_catcher_seizes_mid_episode_and_the_other_does_not():
    task = DoubleCatcherTask(("arm3", "arm4"), 2, None)
    task.reset_worlds(np.arange(2), [0, 0], np.random.default_rng(0))
    drive = np.full((2, 7), 0.5)
    for _ in range(5):
        task.step(drive)
    task.change_robots([None, RobotChange(locked_joints=[2])])
    left, right = (q.copy() for q, _ in task.joints)
    for _ in range(20):
        task.step(drive)
    assert np.abs(task.joints[1][0][:, 2] - right[:, 2]).max() < 0.02  # the right arm's joint 2 seized
    assert np.abs(task.joints[1][0][:, 1] - right[:, 1]).min() > 0.1  # its joint 1 did not
    assert np.abs(task.joints[0][0] - left).min() > 0.1  # nor did any joint of the left arm
    with pytest.raises(ValueError, match="one change"):
        task.change_robots([RobotChange(locked_joints=[1])])  # one per arm, or nothing changes
    assert task.changes.changes[0] is None


# ---------------------------------------------------------------------- the estimate, by hand
def test_joint_response_is_least_squares_with_forgetting_and_a_prior():
    """prior 0.5, forgetting 0.5; joint 0 sent 1 and it did not move, twice; joint 1 sent 0.5, moved 0.5."""
    response = JointResponse(2, forgetting=0.5, prior=0.5)
    assert response.gains(1) == pytest.approx(np.array([[1.0, 1.0]]))  # nothing seen: the datasheet's motor
    response.send(np.array([[1.0, 0.5]]))
    response.observe(np.array([[0.0, 0.5]]), np.ones((1, 2), bool))
    # joint 0: (0 + 0.5) / (1 + 0.5); joint 1: (0.25 + 0.5) / (0.25 + 0.5)
    assert response.gains(1) == pytest.approx(np.array([[1 / 3, 1.0]]))
    response.send(np.array([[1.0, 0.5]]))
    response.observe(np.array([[0.0, 0.5]]), np.array([[True, False]]))
    # joint 0: S_uu = 0.5 * 1 + 1 = 1.5 -> 0.5 / 2; joint 1 not evidence: unchanged
    assert response.gains(1) == pytest.approx(np.array([[0.25, 1.0]]))


def test_a_command_too_small_to_be_evidence_forgets_nothing():
    response = JointResponse(1, forgetting=0.5, prior=0.5)
    response.send(np.array([[1.0]]))
    response.observe(np.array([[0.0]]), np.ones((1, 1), bool))  # S_uv 0, S_uu 1
    response.send(np.array([[0.04]]))
    response.observe(np.array([[0.0]]), np.ones((1, 1), bool))  # S_uu 1 + 0.0016, nothing forgotten
    assert response.gains(1)[0, 0] == pytest.approx(0.5 / 1.5016)


def test_joint_response_outlives_episodes_but_not_the_command_awaiting_its_answer():
    response = JointResponse(1, forgetting=0.9, prior=0.1)
    response.send(np.array([[1.0], [1.0]]))
    response.observe(np.array([[0.0], [0.0]]), np.ones((2, 1), bool))
    learnt = response.gains(2).copy()
    response.send(np.array([[1.0], [1.0]]))
    response.reset(np.array([0]))  # world 0 starts an episode: its last command is not answered
    response.observe(np.array([[0.0], [0.0]]), np.ones((2, 1), bool))
    assert response.gains(2)[0] == pytest.approx(learnt[0])
    assert response.gains(2)[1] < learnt[1]
    copy = JointResponse(1, forgetting=0.9, prior=0.1)
    copy.load_state_dict(response.state_dict())
    assert np.array_equal(copy.gains(2), response.gains(2))
    assert JointResponse(1).gains(3) == pytest.approx(np.ones((3, 1)))  # another batch: the prior


@pytest.mark.parametrize(
    "kwargs",
    [
        {"forgetting": 1.0},
        {"forgetting": 0.0},
        {"prior": 0.0},
        {"lag_forgetting": 1.0},
        {"max_latency": -1},
        {"switch_ratio": 0.5},
    ],
)
def test_joint_response_refuses_bad_settings(kwargs):
    with pytest.raises(ValueError):
        JointResponse(3, **kwargs)


# ---------------------------------------------------------------------- the base
def test_online_base_acts_as_a_until_it_has_seen_its_robot_move():
    task = started_task("arm5", worlds=3)
    obs = task.observe()["robot"]
    instruction = np.random.default_rng(2).uniform(-0.3, 0.3, (3, 3))
    online = OnlineOutputBase(AnalyticalOutputBase(ARM5))
    assert np.array_equal(
        online.joint_actions(instruction, obs), AnalyticalOutputBase(ARM5).joint_actions(instruction, obs)
    )


def test_online_base_learns_a_seized_joint_and_makes_the_twist_with_the_others():
    """arm5, joint 1 locked: within 10 steps of asking for a twist the locked joint is distrusted (its
    response at most ``trust_above``; measured 0.23: 0.28 when a distrusted joint asked to move forgot twice a
    step, 0.23 before distrusted joints forgot at every step),
    and the free joints make the asked twist far better than A's commands do (A keeps leaning on the
    locked joint)."""
    task = started_task("arm5", RobotChange(locked_joints=[1]), worlds=1)
    online = OnlineOutputBase(AnalyticalOutputBase(ARM5, smoothing=0.0))
    plain = AnalyticalOutputBase(ARM5, smoothing=0.0)
    twist = np.array([[0.05, -0.05, 0.05]])  # instruction units: 0.4 m/s, 0.4 m/s, 0.5 rad/s
    for _ in range(10):
        task.step(np.clip(online.joint_actions(twist, task.observe()["robot"]), -1.0, 1.0))
    gains = online.memory.gains(1)[0]
    assert gains[1] <= online.trust_above and gains[[0, 2, 3, 4]].min() > 0.95
    obs = task.observe()["robot"]
    q = obs[:, :5].astype(float)
    free = np.array([1.0, 0.0, 1.0, 1.0, 1.0])  # what a locked joint 1 makes of any command
    made = lambda u: bar_jacobian(ARM5, q)[0] @ (free * u[0] * ARM5.max_joint_speed)  # noqa: E731
    asked = twist[0] * np.array([8.0, 8.0, 10.0])
    error_online = np.abs(made(online.joint_actions(twist, obs)) - asked).max()
    error_plain = np.abs(made(plain.joint_actions(twist, obs)) - asked).max()
    assert error_online < 0.2 * error_plain  # measured: 0.05 and 0.87 (m/s or rad/s), the asked twist up to 0.5


def test_a_joint_that_still_answers_most_of_its_commands_is_taken_at_its_datasheet():
    task = started_task("arm3", worlds=1)
    obs = task.observe()["robot"]
    instruction = np.array([[0.2, -0.1, 0.3]])
    online = OnlineOutputBase(AnalyticalOutputBase(task.arm), trust_above=0.3)
    believe(online, [0.5, 0.0, 0.0], [1.0, 0.0, 0.0])  # joint 0 answered half of 2 steps
    assert online.memory.gains(1)[0, 0] == pytest.approx(0.75)  # (0.5 + 1) / (1 + 1)
    assert np.array_equal(
        online.joint_actions(instruction, obs), AnalyticalOutputBase(task.arm).joint_actions(instruction, obs)
    )
    with pytest.raises(ValueError, match="trust_above"):
        OnlineOutputBase(AnalyticalOutputBase(task.arm), trust_above=1.0)


def test_commands_cut_by_the_soft_stop_at_a_joint_limit_are_not_evidence():
    task = started_task("arm3", worlds=1)
    upper = np.asarray(task.arm.joint_upper)
    task.worlds.set_arms(np.arange(1), 0, (upper - 0.01)[None])
    task._update(task.worlds.read())
    online = OnlineOutputBase(AnalyticalOutputBase(task.arm, smoothing=0.0))
    online.memory.send(np.ones((1, 3)))  # into the limits: the physics stops every joint
    task.step(np.ones((1, 3)))
    online.joint_actions(np.zeros((1, 3)), task.observe()["robot"])
    assert online.memory.gains(1) == pytest.approx(np.ones((1, 3)))


def test_a_joint_written_off_forgets_at_every_step_until_the_prior_brings_it_back():
    """Joint 0 at response 0 (S_uv = -1, S_uu = 5) and asked for nothing (zero instruction at rest):
    each step forgets its sums by 0.95, so after k steps the response is (1 - x) / (5x + 1) with
    x = 0.95^k; it passes 0.3 when x < 0.28, at k = 25 (x = 0.2774: 0.3027), and is then trusted
    and forgets no more (nothing asked, nothing learnt)."""
    task = started_task("arm3", worlds=1)
    obs = task.observe()["robot"]
    online = OnlineOutputBase(AnalyticalOutputBase(task.arm))
    believe(online, [-1.0, 0.0, 0.0], [5.0, 0.0, 0.0])
    seen = []
    for _ in range(30):
        online.joint_actions(np.zeros((1, 3)), obs)
        seen.append(online.memory.gains(1)[0, 0])
    x = 0.95 ** np.minimum(np.arange(1, 31), 25)
    assert seen == pytest.approx((1 - x) / (5 * x + 1))
    assert seen[23] < 0.3 < seen[24]


@pytest.mark.parametrize("locked", [False, True])
def test_a_joint_written_off_is_tried_again_used_if_it_answers_and_found_out_if_seized(locked):
    """From the same belief (joint 0 at response 0), 200 steps of a moving instruction on arm3: a free
    joint 0 is trusted again within 10 steps and ends at its datasheet's 1; a locked one stays distrusted
    on every step (measured: trusted at step 7 and 1.00; distrusted throughout, at most 0.05; when a
    distrusted joint asked to move forgot twice a step: step 6, and at most 0.25)."""
    task = started_task("arm3", RobotChange(locked_joints=[0]) if locked else None, worlds=1)
    online = OnlineOutputBase(AnalyticalOutputBase(task.arm))
    believe(online, [-1.0, 0.0, 0.0], [5.0, 0.0, 0.0])
    gains = []
    for t in range(200):
        twist = 0.05 * np.sin(np.array([[t / 10, t / 13, t / 17]]))
        task.step(np.clip(online.joint_actions(twist, task.observe()["robot"]), -1.0, 1.0))
        gains.append(online.memory.gains(1)[0, 0])
    g = np.array(gains)
    if locked:
        assert g.max() <= 0.3
    else:
        assert np.argmax(g > 0.3) < 10 and g[-1] > 0.95


def test_a_distrusted_joint_asked_to_move_forgets_once_a_step_not_twice():
    """Joint 0 at response 0 (S_uv = -1, S_uu = 5), sent a full command that it did not answer (speed 0):
    the step forgets its old sums once, by 0.95, and adds the new sample, (0.95 x (-1, 5) + (0, 1))."""
    task = started_task("arm3", worlds=1)
    online = OnlineOutputBase(AnalyticalOutputBase(task.arm))
    believe(online, [-1.0, 0.0, 0.0], [5.0, 0.0, 0.0])
    online.memory.send(np.array([[1.0, 0.0, 0.0]]))
    online.joint_actions(np.zeros((1, 3)), task.observe()["robot"])  # at rest: joint 0 showed speed 0
    assert online.memory.sums[0, :, 0] == pytest.approx([-0.95, 0.95 * 5 + 1])


# ---------------------------------------------------------------------- an actuation delay, learned online
def test_the_lag_whose_commands_explain_the_speeds_becomes_the_latency():
    """Commands 1, -1, -1, 1 answered two steps late (speeds 0, 0, 1, -1), lag forgetting 0.5. After the
    third answer lag 2 explains 1 (S_uv 1, S_uu 1), lag 0 1 / 1.75 ((1, -1) against S_uu 0.25 + 0.5 + 1) and
    lag 1 1 / 1.5: 1 > 1.5 x 1 / 1.75, so the latency moves from 0 to 2 there, not before."""
    response = JointResponse(1, max_latency=3, lag_forgetting=0.5, switch_ratio=1.5)
    commands, speeds = [1.0, -1.0, -1.0, 1.0], [0.0, 0.0, 1.0, -1.0]
    latencies = []
    for command, speed in zip(commands, speeds, strict=True):
        response.send(np.array([[command]]))
        response.observe(np.array([[speed]]), np.ones((1, 1), bool))
        latencies.append(int(response.latency[0]))
    assert latencies == [0, 0, 2, 2]
    assert response.lag_sums[0, 2, :, 0] == pytest.approx([0.5 * 1 + (-1) * (-1), 0.5 + 1])
    assert response.sent[0, 0] == -1.0  # the next speed answers the command sent two before the last
    assert response.in_flight(1)[0, :, 0] == pytest.approx([0.0, 0.0, -1.0, 1.0])  # the last two


def test_the_prediction_runs_the_joints_through_the_commands_in_flight():
    """arm3, lag 2, every response 1: q + dt x top speed x (u1 + u2) and the speed top x u2 of the last."""
    arm = preset_arm("arm3")
    online = OnlineOutputBase(AnalyticalOutputBase(arm), dt=0.02)
    obs = np.array([[0.1, -0.2, 0.3, 1.0, 2.0, 3.0]])
    assert online.predicted_observation(obs) is obs  # lag 0: the observation itself
    u1, u2 = np.array([0.5, -0.25, 0.0]), np.array([1.0, 0.5, -1.0])
    online.memory.send(u1[None])
    online.memory.send(u2[None])
    online.memory.latency[:] = 2
    top = arm.max_joint_speed
    expected = np.concatenate([obs[0, :3] + 0.02 * top * (u1 + u2), top * u2])
    assert online.predicted_observation(obs)[0] == pytest.approx(expected)
    online.predict = "ik"  # the notice sees the present
    assert online.predicted_observation(obs) is obs
    with pytest.raises(ValueError, match="predict must be one of auto, all, ik, none"):
        OnlineOutputBase(AnalyticalOutputBase(arm), predict="notice")


@pytest.mark.parametrize("predict", ["auto", "all", "ik", "none"])
def test_the_inverse_kinematics_is_solved_at_the_predicted_state_unless_nobody_is_given_it(predict):
    arm = preset_arm("arm3")
    online = OnlineOutputBase(AnalyticalOutputBase(arm), dt=0.02, predict=predict)
    u1, u2 = np.array([0.5, -0.25, 0.0]), np.array([1.0, 0.5, -1.0])
    online.memory.send(u1[None])
    online.memory.send(u2[None])
    online.memory.latency[:] = 2
    online.memory.lag_sums[0, 2] = 10.0  # lag 2 has explained much: one more sample does not move it
    obs = np.array([[0.1, -0.2, 0.3, 1.0, 2.0, 3.0]])
    top = arm.max_joint_speed
    ahead = np.concatenate([obs[0, :3] + 0.02 * top * (u1 + u2), top * u2])[None]
    instruction = np.array([[0.2, -0.1, 0.3]])
    expected = AnalyticalOutputBase(arm).joint_actions(instruction, obs if predict == "none" else ahead)
    assert online.joint_actions(instruction, obs) == pytest.approx(expected)
    assert online.memory.latency[0] == 2


@pytest.mark.parametrize("delay", [0, 2])
def test_the_online_base_finds_the_robots_delay_and_keeps_lag_0_on_an_unchanged_one(delay):
    task = started_task("arm3", RobotChange(delay=delay) if delay else None, worlds=2)
    online = OnlineOutputBase(AnalyticalOutputBase(task.arm))
    for t in range(100):
        twist = 0.05 * np.sin(np.array([[t / 10, t / 13, t / 17], [t / 11, t / 7, t / 19]]))
        task.step(np.clip(online.joint_actions(twist, task.observe()["robot"]), -1.0, 1.0))
        if not delay:
            assert not online.memory.latency.any()  # never off 0: exactly what it did without delays
    assert online.memory.latency.tolist() == [delay, delay]
    assert online.memory.gains(2).min() > 0.9  # fitted to the commands that arrived: the motors are sound
    copy = JointResponse(3)
    copy.load_state_dict(online.memory.state_dict())
    assert np.array_equal(copy.latency, online.memory.latency) and np.array_equal(copy.sent, online.memory.sent)
    with pytest.raises(ValueError, match="lag_sums and latency"):
        copy.load_state_dict({"sums": torch.zeros(0, 2, 3), "sent": torch.zeros(0, 3)})  # before delays were learned


class _Ahead:
    """A base that predicts by adding its lag to every entry, and asks for its views to be kept in step."""

    def __init__(self, lags, asks=True):
        self.lags, self.asks = np.asarray(lags), asks

    def predicted_observation(self, robot_obs):
        return robot_obs + self.lags[:, None]

    def view_lags(self, n_worlds):
        return self.lags if self.asks else None


def test_a_pairs_views_are_predicted_only_in_worlds_whose_lags_agree():
    obs = [np.zeros((3, 2)), np.zeros((3, 2))]
    left, right = _Ahead([2, 2, 0]), _Ahead([2, 0, 0])  # world 1: the arms look ahead by 2 and 0
    views = observations_for_inputs([left, right], obs)
    np.testing.assert_array_equal(views[0][:, 0], [2, 0, 0])  # world 1 sees the present
    np.testing.assert_array_equal(views[1][:, 0], [2, 0, 0])
    # A base that does not ask (predict = all) keeps its prediction and counts as looking 0 ahead.
    views = observations_for_inputs([left, _Ahead([2, 2, 2], asks=False)], obs)
    np.testing.assert_array_equal(views[0][:, 0], [0, 0, 0])  # 2 against 0 in worlds 0, 1; 0 against 0 in 2
    np.testing.assert_array_equal(views[1][:, 0], [2, 2, 2])
    # One robot: its prediction, whatever its lag.
    np.testing.assert_array_equal(observations_for_inputs([right], obs[:1])[0][:, 0], [2, 0, 0])


@pytest.mark.parametrize("predict", ["auto", "all", "ik"])
def test_the_online_base_asks_for_views_in_step_only_in_auto(predict):
    online = OnlineOutputBase(AnalyticalOutputBase(preset_arm("arm3")), dt=0.02, predict=predict)
    lags = online.view_lags(4)
    if predict == "auto":
        np.testing.assert_array_equal(lags, np.zeros(4))  # before any step: nothing in flight
        online.memory.send(np.zeros((4, 3)))
        online.memory.latency[:] = [0, 1, 2, 0]
        np.testing.assert_array_equal(online.view_lags(4), [0, 1, 2, 0])
    else:
        assert lags is None


@pytest.mark.parametrize("delays", [(2, 0), (2, 2)])
def test_a_pair_with_one_arm_delayed_shows_the_notice_the_present_and_with_both_the_prediction(delays):
    changes = [RobotChange(delay=d) if d else None for d in delays]
    task = DoubleCatcherTask(("arm3", "arm3"), 2, None, change=changes)
    task.reset_worlds(np.arange(2), [0, 0], np.random.default_rng(0))
    bases = [OnlineOutputBase(AnalyticalOutputBase(preset_arm("arm3"))) for _ in delays]  # predict: auto
    for t in range(100):
        twist = 0.05 * np.sin(np.array([[t / 10, t / 13, t / 17], [t / 11, t / 7, t / 19]]))
        obs = task.observe()
        actions = [b.joint_actions(twist, obs[f"robot_{k}"]) for k, b in enumerate(bases)]
        task.step(np.clip(np.concatenate(actions, -1), -1.0, 1.0))
    assert [b.memory.latency.tolist() for b in bases] == [[d, d] for d in delays]
    obs = task.observe()
    robot_obs = [obs["robot_0"], obs["robot_1"]]
    views = observations_for_inputs(bases, robot_obs)
    predicted = [b.predicted_observation(o) for b, o in zip(bases, robot_obs, strict=True)]
    for k, d in enumerate(delays):
        expected = robot_obs[k] if delays[0] != delays[1] else predicted[k]
        np.testing.assert_array_equal(views[k], expected)
        assert (d == 0) or not np.array_equal(predicted[k], robot_obs[k])  # a delayed arm is predicted


def test_on_one_arm_auto_acts_as_all_to_the_bit():
    root = Path(__file__).parents[1]
    notice, delay = root / "pretrained" / "catcher_arm3_A_study2_s0.pt", root / "experiments" / "changes" / "delay.toml"
    returns = []
    for predict in ("auto", "all"):
        policy = transfer_policy(notice, "catcher", ["arm3"], ["A"], changes=[delay], online=True, predict=predict)
        returns.append(evaluate("unn/Catcher-v1", policy, 6, num_envs=4, robot="arm3", change=delay).returns)
    assert returns[0].std() > 0
    np.testing.assert_array_equal(returns[0], returns[1])
