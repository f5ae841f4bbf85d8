"""The oracles told of a robot change (issue 13's feasibility reference, `unn.control.told`)."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from unn.cli import USAGE, main
from unn.control.double_oracle import DoubleCatcherOracle
from unn.control.oracle import CatcherOracle
from unn.control.told import ToldModel
from unn.envs.catcher import CatcherVectorEnv
from unn.envs.tasks import CATCHER, DOUBLE_CATCHER
from unn.evaluation import evaluate
from unn.robots.changes import RobotChange, load_change
from unn.robots.spec import resolve_arm

CHANGES = Path(__file__).parents[1] / "experiments" / "changes"
LOCKED = RobotChange(locked_joints=(1,))


class Recorder:
    """An oracle whose every batch of actions is kept (and hashed)."""

    def __init__(self, oracle) -> None:
        self.oracle, self.actions, self.digest = oracle, [], hashlib.sha256()

    def reset(self, worlds=None) -> None:
        self.oracle.reset(worlds)

    def act(self, obs):
        action = self.oracle.act(obs)
        self.actions.append(action)
        self.digest.update(np.ascontiguousarray(action).tobytes())
        return action


def test_told_of_a_locked_joint_the_oracle_never_moves_it_and_catches_where_the_untold_one_drops():
    # Presets picked by measurement (arm3, joint 1 locked, presets 0-23): the told oracle held the ball
    # 476, 475, 476 and 473 steps on these, the untold one 69, 3, 20 and 21 (success: > 450).
    presets = [2, 4, 8, 10]
    told = Recorder(CatcherOracle("arm3", change=LOCKED))
    result = evaluate("unn/Catcher-v1", told, presets, num_envs=4, robot="arm3", change=LOCKED)
    untold = evaluate("unn/Catcher-v1", CatcherOracle("arm3"), presets, num_envs=4, robot="arm3", change=LOCKED)
    actions = np.stack(told.actions)
    assert np.all(actions[:, :, 1] == 0.0) and np.abs(actions[:, :, [0, 2]]).max() > 0.5
    assert result.success.tolist() == [True] * 4 and untold.success.tolist() == [False] * 4


def test_an_unchanged_oracle_commands_bit_for_bit_what_it_did_before_it_could_be_told():
    # The hashes of the commands on these presets, recorded before the oracles took a change.
    expected = {"arm3": "5fb9aabb3545d6c7", "arm5": "3dfe08b9f77d954f"}
    for robot, digest in expected.items():
        for change in (None, RobotChange()):
            recorder = Recorder(CatcherOracle(robot, change=change))
            evaluate("unn/Catcher-v1", recorder, 12, num_envs=6, robot=robot)
            assert recorder.digest.hexdigest()[:16] == digest
    # The double-catcher oracle's commands differ between kinds of CPU in their last bits (numpy's LAPACK
    # kernels; the hash was 2e68a53f29eacd2f on an earlier session's machine, 5f1938bbd2c36fc9 on an AMD
    # EPYC, where the code from before the change (5fe4e08~1) gives the same). So they are compared bit
    # for bit across the ways of giving no change, and by the held steps per preset that code achieved.
    robots, digests = ("arm3", "arm4"), set()
    for change in (None, (None, None), (RobotChange(), RobotChange())):
        recorder = Recorder(DoubleCatcherOracle(robots, change=change))
        result = evaluate("unn/DoubleCatcher-v1", recorder, 6, num_envs=3, robots=robots)
        digests.add(recorder.digest.hexdigest())
        assert result.held.tolist() == [471, 472, 472, 473, 472, 472]
    assert len(digests) == 1


def test_a_change_that_does_not_fit_the_arm_is_refused_naming_the_field():
    with pytest.raises(ValueError, match=r"RobotChange\.locked_joints: joint 3 does not exist on 'arm3'"):
        CatcherOracle("arm3", change=RobotChange(locked_joints=(3,)))
    with pytest.raises(ValueError, match=r"RobotChange\.encoder_offset: joint 4 does not exist on 'arm4'"):
        DoubleCatcherOracle(("arm3", "arm4"), change=(None, RobotChange(encoder_offset={4: 0.1})))
    with pytest.raises(ValueError, match="one change .* per arm: 2 arms, 1 given"):
        DoubleCatcherOracle(("arm3", "arm4"), change=(LOCKED,))


def test_told_of_an_encoder_offset_the_oracle_acts_on_the_true_angles():
    # The offset encoder's env played by the told oracle, the true one's by the untold oracle: the same
    # commands (to float32 rounding of the offset), while the untold oracle is misled by the offset.
    offset = RobotChange(encoder_offset={1: 0.1})
    presets = {"preset": [0, 1, 2, 3]}
    pairs = [(CatcherVectorEnv(4, robot="arm4", change=offset), CatcherOracle("arm4", change=offset))]
    pairs += [(CatcherVectorEnv(4, robot="arm4"), CatcherOracle("arm4"))]
    pairs += [(CatcherVectorEnv(4, robot="arm4", change=offset), CatcherOracle("arm4"))]
    obs = [env.reset(options=presets)[0] for env, _ in pairs]
    gaps = []
    for _ in range(15):
        actions = [oracle.act(o) for (_, oracle), o in zip(pairs, obs, strict=True)]
        np.testing.assert_allclose(actions[0], actions[1], atol=1e-4)
        gaps.append(np.abs(actions[2] - actions[1]).max())
        obs = [env.step(a)[0] for (env, _), a in zip(pairs, actions, strict=True)]
    assert max(gaps) > 0.05


def test_the_told_model_by_hand():
    arm = resolve_arm("arm3")
    drift = ToldModel(arm, RobotChange(link_drift={0: 0.03, 1: -0.02}))
    assert drift.arm.link_lengths == pytest.approx((arm.link_lengths[0] + 0.03, arm.link_lengths[1] - 0.02, 0.4))
    locked = ToldModel(arm, LOCKED)
    jac = locked.jacobian(np.array([0.5, 0.3, -0.2]))
    assert np.all(jac[:, 1] == 0.0) and np.all(jac[:, [0, 2]] != 0.0) and locked.underactuated
    delay = ToldModel(arm, RobotChange(delay=2))
    sent = np.array([[[1.0, 0.0, -1.0], [2.0, 0.5, 0.0]]])  # the two commands in flight, oldest first (rad/s)
    q, qdot = delay.ahead(np.zeros((1, 3)), np.zeros((1, 3)), sent, 0.02)
    np.testing.assert_allclose(q, [[0.06, 0.01, -0.02]])  # 0.02 s of each
    np.testing.assert_allclose(qdot, [[2.0, 0.5, 0.0]])
    plain = ToldModel(arm)
    q0 = np.ones((2, 3))
    assert plain.angles(q0) is q0 and plain.ahead(q0, q0, np.zeros((2, 0, 3)), 0.02)[0] is q0


def test_the_task_registry_tells_its_oracles_of_the_changes():
    oracle = CATCHER.make_oracle(["arm5"], [CHANGES / "locked_joint.toml"])
    assert oracle.model.change == load_change(CHANGES / "locked_joint.toml") and oracle.model.locked
    assert CATCHER.make_oracle(["arm5"]).model.change is None
    pair = DOUBLE_CATCHER.make_oracle(["arm3", "arm4"], ["none", str(CHANGES / "delay.toml")])
    assert [m.change for m in pair.models] == [None, RobotChange(delay=2)]
    with pytest.raises(ValueError, match=r"RobotChange\.locked_joints: joint 3 does not exist on 'arm3'"):
        CATCHER.make_oracle(["arm3"], [RobotChange(locked_joints=(3,))])


def test_unn_oracle_change_prints_the_told_and_untold_oracle(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "200")  # the table's headers on one line
    change = tmp_path / "lock.toml"
    change.write_text("[change]\nlocked_joints = [1]\n")
    assert (
        main(["oracle", "--robots", "arm3", "--presets", "4", "--num-envs", "4", "--gif", "", "--change", str(change)])
        == 0
    )
    out = capsys.readouterr().out
    direct = evaluate(
        "unn/Catcher-v1", CatcherOracle("arm3", change=LOCKED), 4, num_envs=4, robot="arm3", change=LOCKED
    )
    assert "oracle (told)" in out and "oracle (not told)" in out
    assert f"{int(direct.success.sum())} ({direct.success.mean():.1%})" in out
    missing = ["oracle", "--robots", "arm3", "--gif", "", "--change", str(tmp_path / "missing.toml")]
    assert main(missing) == USAGE and "missing.toml" in capsys.readouterr().err
