"""Robot changes (issue 13 item 1): each kind by hand, their validation, and the env contracts."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import unn  # noqa: F401  (registers the envs)
from unn.envs.catcher import CatcherTask
from unn.envs.double_catcher import DoubleCatcherTask
from unn.robots.changes import RobotChange, change_from_dict, load_change, resolve_change
from unn.robots.kinematics import bar_pose
from unn.robots.spec import preset_arm

ARM3 = preset_arm("arm3")


def posed_task(change, q0, presets=(0,)):
    """A one-world catcher at preset 0 with the arm put at rest in ``q0``."""
    task = CatcherTask("arm3", 1, None, change=change)
    task.reset_worlds(np.arange(1), list(presets), np.random.default_rng(0))
    if q0 is not None:
        task.worlds.set_arms(np.arange(1), 0, np.asarray(q0, dtype=float)[None])
        task._update(task.worlds.read())
    return task


def joint_angles(task, actions):
    out = []
    for a in actions:
        task.step(np.asarray(a, dtype=float)[None])
        out.append(task.q[0].copy())
    return np.array(out)


# ---------------------------------------------------------------------- validation
@pytest.mark.parametrize(
    ("table", "field"),
    [
        ({"torque_los": {"1": 0.5}}, "torque_los"),
        ({"torque_loss": {"1": 1.5}}, "torque_loss[1]"),
        ({"torque_loss": {"x": 0.5}}, "torque_loss"),
        ({"torque_loss": {"1": math.nan}}, "torque_loss[1]"),
        ({"torque_loss": 0.5}, "torque_loss"),
        ({"payload": -0.1}, "payload"),
        ({"payload": "heavy"}, "payload"),
        ({"payload": math.inf}, "payload"),
        ({"friction": {"0": -1.0}}, "friction[0]"),
        ({"delay": -1}, "delay"),
        ({"delay": 1.5}, "delay"),
        ({"delay": True}, "delay"),
        ({"locked_joints": [1, 1]}, "locked_joints"),
        ({"locked_joints": 1}, "locked_joints"),
        ({"encoder_offset": {"0": "a"}}, "encoder_offset[0]"),
    ],
)
def test_bad_change_tables_name_the_field(table, field):
    with pytest.raises(ValueError, match=field.replace("[", r"\[").replace("]", r"\]")):
        change_from_dict(table)


@pytest.mark.parametrize(
    ("change", "field"),
    [
        (RobotChange(torque_loss={3: 0.5}), "torque_loss: joint 3 does not exist"),
        (RobotChange(locked_joints=[5]), "locked_joints: joint 5"),
        (RobotChange(link_drift={0: -0.4}), r"link_drift\[0\]"),
        (RobotChange(delay=500), "delay = 500 steps is not shorter than an episode"),
    ],
)
def test_changes_that_do_not_fit_the_arm_are_refused(change, field):
    with pytest.raises(ValueError, match=field):
        gym.make("unn/Catcher-v1", robot="arm3", change=change)


def test_change_files(tmp_path):
    good = tmp_path / "good.toml"
    good.write_text("[change]\ntorque_loss = { 1 = 0.6 }\nlocked_joints = [2]\ndelay = 2\npayload = 0.2\n")
    change = load_change(good)
    assert change == RobotChange(torque_loss=((1, 0.6),), locked_joints=(2,), delay=2, payload=0.2)
    assert resolve_change(str(good)) == change
    assert change_from_dict(change.to_dict()) == change  # round trip through a table
    assert change.label() == "torque_loss 1:0.6, locked_joints 2, payload 0.2, delay 2"
    assert resolve_change({}) is None and resolve_change(RobotChange()) is None
    for text, message in [
        ("[chnage]\ndelay = 1\n", r"unknown table\(s\) or key\(s\) \['chnage'\]"),
        ("delay = 1\n", "unknown table"),
        ("[change\n", "not valid TOML"),
        ("[change]\ndelya = 1\n", r"unknown field\(s\) \['delya'\]"),
    ]:
        bad = tmp_path / "bad.toml"
        bad.write_text(text)
        with pytest.raises(ValueError, match=message):
            load_change(bad)
    with pytest.raises(ValueError, match="does not exist"):
        load_change(tmp_path / "missing.toml")


# ---------------------------------------------------------------------- each kind by hand
def test_a_motor_that_lost_60_percent_saturates_at_40_percent_of_its_torque():
    """Arm stretched out level with a 2 kg payload: about 32 N·m of gravity on joint 0. The intact
    40 N·m motor holds it; the one at 16 N·m saturates there and the arm falls to its limit."""
    level = [0.3, 0.0, 0.0]
    intact, weak = (
        posed_task(RobotChange(payload=2.0), level),
        posed_task(RobotChange(payload=2.0, torque_loss={0: 0.6}), level),
    )
    torques = []
    for task in (intact, weak):
        q = joint_angles(task, [np.zeros(3)] * 20)
        torque = abs(task.worlds.motors[0].impulse) / task.physics.physics_dt
        torques.append((q[-1, 0], torque))
    (q_intact, tau_intact), (q_weak, tau_weak) = torques
    assert q_intact > 0.25 and tau_intact < 40.0  # held, below the limit
    assert q_weak < 0.05  # fell onto joint 0's lower limit
    weak_motor = CatcherTask("arm3", 1, None, change=RobotChange(torque_loss={0: 0.6})).worlds.motors[0]
    assert weak_motor.max_force == pytest.approx(16.0)


def test_a_locked_joint_holds_its_start_angle():
    task = posed_task(RobotChange(locked_joints=[1]), [1.0, 0.5, 0.2])
    q = joint_angles(task, np.random.default_rng(1).uniform(-1, 1, (500, 3)))
    assert np.abs(q[:, 1] - 0.5).max() < 0.02  # a constraint, not a weld: measured 0.012 rad
    assert np.abs(q[:, 0] - 1.0).max() > 0.5  # the others move


def test_joint_friction_holds_a_limp_link_that_gravity_would_swing_down():
    """Joint 2's motor is dead; its link is level, under about 1.2 N·m of gravity."""
    level = [math.pi / 2, 0.0, -math.pi / 2]
    weak = joint_angles(posed_task(RobotChange(torque_loss={2: 1.0}, friction={2: 0.5}), level), [np.zeros(3)] * 25)
    strong = joint_angles(posed_task(RobotChange(torque_loss={2: 1.0}, friction={2: 3.0}), level), [np.zeros(3)] * 25)
    assert weak[-1, 2] < -2.0  # swings down (0.5 N·m is less than gravity's torque)
    assert np.abs(strong[:, 2] + math.pi / 2).max() < 1e-3  # held


def test_a_payload_slows_the_bar_under_the_same_command():
    start, command = [0.5, 0.3, 0.2], [[1.0, -1.0, 1.0]] * 5
    travelled = [joint_angles(posed_task(RobotChange(payload=p), start), command)[-1, 0] - 0.5 for p in (0.0, 1.0, 3.0)]
    assert travelled[0] > travelled[1] > travelled[2] > 0  # measured 0.265, 0.158, 0.108 rad


def test_link_drift_moves_the_bar_to_the_drifted_arm_s_kinematics():
    change = RobotChange(link_drift={0: 0.03, 2: -0.02})
    task = posed_task(change, None, presets=(7,))
    joint_angles(task, [[0.5, -0.3, 0.2]] * 10)
    tracked = task.tracked_bar()[0]
    drifted = bar_pose(change.physical_arm(ARM3), task.q[0])
    nominal = bar_pose(ARM3, task.q[0])
    assert np.abs(tracked[:2] - drifted[:2]).max() < 1e-3  # the pivots' give under load: measured 0.3 mm
    assert np.linalg.norm(tracked[:2] - nominal[:2]) > 0.01  # the model is off by centimetres


def test_an_encoder_offset_shifts_only_that_joint_s_observed_angle():
    plain, offset = (
        gym.make("unn/Catcher-v1", robot="arm3", change=c) for c in (None, {"encoder_offset": {"1": 0.05}})
    )
    obs = [env.reset(options={"preset": 3})[0] for env in (plain, offset)]
    actions = np.random.default_rng(2).uniform(-1, 1, (40, 3))
    for a in actions:
        expected = obs[0]["robot"].copy()
        expected[1] += np.float32(0.05)
        np.testing.assert_allclose(obs[1]["robot"], expected, atol=1e-6)
        np.testing.assert_array_equal(obs[1]["task"], obs[0]["task"])  # the physics is the same
        obs = [env.step(a)[0] for env in (plain, offset)]


@pytest.mark.parametrize("k", [1, 3])
def test_a_delay_of_k_steps_applies_the_command_sent_k_steps_earlier(k):
    """The delayed robot given a_0, a_1, ... moves exactly as the intact one given k zeros, a_0, a_1, ..."""
    actions = np.random.default_rng(3).uniform(-1, 1, (30, 3))
    delayed = posed_task(RobotChange(delay=k), None, presets=(5,))
    intact = posed_task(None, None, presets=(5,))
    q_delayed = joint_angles(delayed, actions)
    q_intact = joint_angles(intact, np.concatenate([np.zeros((k, 3)), actions[:-k]]))
    np.testing.assert_array_equal(q_delayed, q_intact)
    still = joint_angles(posed_task(None, None, presets=(5,)), np.zeros((k, 3)))
    np.testing.assert_array_equal(q_delayed[:k], still)  # the first k commands have no effect


# ---------------------------------------------------------------------- env contracts
ALL_KINDS = RobotChange(
    torque_loss={0: 0.3},
    locked_joints=[2],
    friction={1: 1.0},
    payload=0.2,
    link_drift={1: 0.02},
    encoder_offset={0: 0.03},
    delay=2,
)


def test_presets_stay_the_same_episodes():
    """Preset i starts the same ball and the same arm configuration on a changed robot."""
    for i in (0, 11, 1999):
        plain, _ = gym.make("unn/Catcher-v1", robot="arm3").reset(options={"preset": i})
        changed, _ = gym.make("unn/Catcher-v1", robot="arm3", change=ALL_KINDS).reset(options={"preset": i})
        np.testing.assert_array_equal(changed["task"], plain["task"])
        expected = plain["robot"].copy()
        expected[0] += np.float32(0.03)  # the encoder offset, only
        np.testing.assert_allclose(changed["robot"], expected, atol=1e-6)


def test_changed_env_passes_the_checker():
    check_env(gym.make("unn/Catcher-v1", robot="arm3", change=ALL_KINDS).unwrapped, skip_render_check=True)
    check_env(
        gym.make("unn/DoubleCatcher-v1", robots=("arm3", "arm4"), change=(None, ALL_KINDS)).unwrapped,
        skip_render_check=True,
    )


def test_changed_vector_env_agrees_with_the_single_env_step_for_step():
    vec = gym.make_vec(
        "unn/Catcher-v1",
        num_envs=3,
        vectorization_mode="vector_entry_point",
        autoreset_mode="Disabled",
        robot="arm3",
        change=ALL_KINDS,
    )
    singles = [gym.make("unn/Catcher-v1", robot="arm3", change=ALL_KINDS) for _ in range(3)]
    presets = [4, 9, 13]
    obs, _ = vec.reset(options={"preset": presets})
    single_obs = [env.reset(options={"preset": p})[0] for env, p in zip(singles, presets, strict=True)]
    actions = np.random.default_rng(4).uniform(-1, 1, (60, 3, 3))
    live = np.ones(3, dtype=bool)
    for t in range(60):
        for k in np.flatnonzero(live):
            np.testing.assert_array_equal(obs["robot"][k], single_obs[k]["robot"])
            np.testing.assert_array_equal(obs["task"][k], single_obs[k]["task"])
        obs, _, terminated, truncated, _ = vec.step(actions[t])
        single_obs = [env.step(actions[t, k])[0] for k, env in enumerate(singles)]
        live &= ~(terminated | truncated)  # the single envs are not reset: compare episodes in flight
    assert t == 59 and live.sum() < 3  # some episodes ended, and the others were compared to the end


def test_double_catcher_changes_each_robot_on_its_own():
    plain = DoubleCatcherTask(("arm3", "arm4"), 1)
    changed = DoubleCatcherTask(("arm3", "arm4"), 1, change=(None, {"encoder_offset": {"3": 0.1}}))
    for task in (plain, changed):
        task.reset_worlds(np.arange(1), [2], np.random.default_rng(0))
    a, b = plain.observe(), changed.observe()
    np.testing.assert_array_equal(a["robot_0"], b["robot_0"])
    np.testing.assert_allclose(b["robot_1"][0, 3] - a["robot_1"][0, 3], 0.1, atol=1e-6)
    with pytest.raises(ValueError, match="change must be a pair"):
        DoubleCatcherTask(("arm3", "arm4"), 1, change=RobotChange(delay=1))


def test_a_delayed_robot_s_commands_in_flight_are_part_of_the_env_state():
    task = posed_task(RobotChange(delay=2), None, presets=(1,))
    joint_angles(task, [[1.0, 0.5, -0.5], [0.2, 0.1, 0.0]])
    state = task.get_state()
    np.testing.assert_array_equal(state["command_history"][0, 1:], [[1.0, 0.5, -0.5], [0.2, 0.1, 0.0]])
    other = posed_task(RobotChange(delay=2), None, presets=(1,))
    other.set_state(state)
    np.testing.assert_array_equal(other.command_history, task.command_history)


# ---------------------------------------------------------------------- through the task registry
def test_changes_reach_the_env_through_the_task_registry():
    from pathlib import Path

    from unn.envs.tasks import CATCHER, DOUBLE_CATCHER, TaskSpec

    weak = Path(__file__).parents[1] / "experiments" / "changes" / "weak_motor.toml"
    kwargs = CATCHER.env_kwargs(["arm3"], [weak])
    assert kwargs["change"] == RobotChange(torque_loss={1: 0.6}) and CATCHER.changes_in(kwargs) == (kwargs["change"],)
    assert "change" not in CATCHER.env_kwargs(["arm3"], ["none"])  # unchanged: the env's own kwargs
    both = DOUBLE_CATCHER.env_kwargs(["arm3", "arm4"], ["none", weak])
    assert both["change"] == (None, RobotChange(torque_loss={1: 0.6}))
    with pytest.raises(ValueError, match=r"takes 2 change\(s\)"):
        DOUBLE_CATCHER.env_kwargs(["arm3", "arm4"], [weak])
    with pytest.raises(ValueError, match="joint 3 does not exist"):
        CATCHER.env_kwargs(["arm3"], [RobotChange(locked_joints=(3,))])
    with pytest.raises(ValueError, match="not shorter than an episode"):
        CATCHER.env_kwargs(["arm3"], [RobotChange(delay=CATCHER.max_episode_steps)])
    other = TaskSpec(
        name="other", env_id="me/Other-v0", entry_point="m:E", vector_entry_point="m:V",
        n_robots=1, n_presets=1, default_robots=("arm3",),
    )  # fmt: skip
    assert other.env_kwargs(["arm3"]) == {"robot": ARM3}
    with pytest.raises(ValueError, match="the other does not take robot changes"):
        other.env_kwargs(["arm3"], [weak])
