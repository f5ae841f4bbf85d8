"""Task-frame features (`unn.policy.frames`): by hand, the notice that reads them, and the config that asks."""

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from unn.envs.catcher import CatcherTask
from unn.envs.double_catcher import DoubleCatcherTask
from unn.envs.tasks import get_task
from unn.experiments.train import TrainConfig
from unn.policy.frames import frame_features, frame_names
from unn.policy.notice import Notice, NoticeSignature

TASK_OBS = DoubleCatcherTask.task_obs  # beam x, y, cos, sin, vx, vy, omega; target x, y, cos, sin; contacts


def bar(x, y, angle, vx=0.0, vy=0.0, omega=0.0):
    return [x, y, math.cos(angle), math.sin(angle), vx, vy, omega]


def bar_moving(x, y, vx, vy, angle):
    return bar(x, y, angle, vx, vy)


def test_the_beam_seen_from_two_bars_by_hand():
    # bar 0 at (1, 0) turned +90 deg: the world's +y is its +x. bar 1 at the origin, level, moving +x at 1 m/s.
    beam = [1.0, 1.0, math.cos(math.radians(120)), math.sin(math.radians(120)), 0.0, 2.0, 0.0]
    target = [0.5, 3.0, math.cos(math.radians(90)), math.sin(math.radians(90)), 0.0, 0.0]
    s_prime = torch.tensor([bar(1.0, 0.0, math.pi / 2) + bar(0.0, 0.0, 0.0, vx=1.0) + beam + target])
    names = frame_names(("beam", "target"), 2, TASK_OBS)
    got = dict(zip(names, frame_features(s_prime, ("beam", "target"), 2, TASK_OBS)[0].tolist(), strict=True))
    expected = {
        # from bar 0: the beam 1 m ahead, moving ahead at 2 m/s, at 120 - 90 = 30 deg
        "beam_in_bar0_x": 1.0, "beam_in_bar0_y": 0.0, "beam_in_bar0_vx": 2.0, "beam_in_bar0_vy": 0.0,
        "beam_in_bar0_cos": math.cos(math.radians(30)), "beam_in_bar0_sin": math.sin(math.radians(30)),
        # from bar 1: at (1, 1), velocity (0, 2) - (1, 0), at 120 deg
        "beam_in_bar1_x": 1.0, "beam_in_bar1_y": 1.0, "beam_in_bar1_vx": -1.0, "beam_in_bar1_vy": 2.0,
        "beam_in_bar1_cos": math.cos(math.radians(120)), "beam_in_bar1_sin": math.sin(math.radians(120)),
        # the target from the beam: (-0.5, +2) m, 90 - 120 = -30 deg
        "target_from_beam_x": -0.5, "target_from_beam_y": 2.0,
        "target_from_beam_cos": math.cos(math.radians(-30)), "target_from_beam_sin": math.sin(math.radians(-30)),
    }  # fmt: skip
    assert list(got) == list(expected)
    for name, value in expected.items():
        assert got[name] == pytest.approx(value, abs=1e-6), name


def test_a_ball_without_orientation_or_target_gets_position_and_velocity_only():
    task_obs = CatcherTask.task_obs  # ball x, y, vx, vy; contact
    assert frame_names(("ball",), 1, task_obs) == tuple(f"ball_in_bar0_{q}" for q in ("x", "y", "vx", "vy"))
    s_prime = torch.tensor([bar(0.0, 1.0, math.pi, vx=0.5) + [0.0, 2.0, 0.0, -1.0, 0.0]])  # bar upside down
    got = frame_features(s_prime, ("ball",), 1, task_obs)[0].tolist()
    assert got == pytest.approx([0.0, -1.0, 0.5, 1.0], abs=1e-6)  # above it is its -y; its motion is mirrored


def test_a_frame_names_entries_the_task_observation_has():
    with pytest.raises(ValueError, match="the task observation has no ball_x, ball_y, ball_vx, ball_vy"):
        frame_names(("ball",), 2, TASK_OBS)


def test_a_notice_with_a_frame_reads_them_and_keeps_its_frame_in_its_file(tmp_path):
    signature = NoticeSignature("unn/DoubleCatcher-v1", 1, 2, TASK_OBS)
    notice = Notice(signature, frame=("beam", "target"), generator=torch.Generator().manual_seed(0))
    n_frame = len(frame_names(("beam", "target"), 2, TASK_OBS))
    assert n_frame == 16 and notice.norm.mean.shape[0] == signature.n_inputs + n_frame
    s_prime = torch.randn(5, signature.n_inputs, generator=torch.Generator().manual_seed(1))
    assert torch.equal(notice.inputs(s_prime)[:, : signature.n_inputs], s_prime)
    loaded = Notice.load(notice.save(tmp_path / "notice.pt"))
    assert loaded.frame == ("beam", "target")
    assert torch.equal(loaded(s_prime), notice(s_prime))
    plain = Notice(signature, generator=torch.Generator().manual_seed(0))
    assert plain.frame == () and torch.equal(plain.inputs(s_prime), s_prime)


def test_a_notice_sees_the_frame_when_asked_and_by_default_only_where_its_task_says_so():
    assert TrainConfig(env={"task": "double-catcher"}).notice_frame() == ()
    asked = TrainConfig(env={"task": "double-catcher"}, network={"task_frame": True})
    assert asked.notice_frame() == ("beam", "target")
    assert TrainConfig().notice_frame() == ()
    assert TrainConfig(network={"task_frame": True}).notice_frame() == ("ball",)
    on = replace(get_task("catcher"), name="catcher-seen-from-the-bar", task_frame=True)
    assert on.task_frame and TrainConfig().network.task_frame is None
    with pytest.raises(ValueError, match="task_frame needs a frame"):
        replace(get_task("catcher"), frame=(), task_frame=True)


@pytest.mark.parametrize("agent", ["baseline", "bases"])
def test_only_a_trained_notice_takes_the_option(agent):
    with pytest.raises(ValueError, match=f"task_frame is what a trained notice sees: agent={agent} has none"):
        TrainConfig(agent=agent, notice_path="n.pt", bases={"types": ["C"]}, network={"task_frame": True})


def test_a_frame_follows_the_bars_not_the_world():
    """Rotating and shifting the whole scene leaves every bar-frame feature unchanged (robot independence)."""
    rng = np.random.default_rng(0)
    bars = [bar(*rng.uniform(-1, 1, 3), *rng.uniform(-1, 1, 3)) for _ in range(2)]
    theta, beam_angle = 0.7, 0.3
    beam = [0.2, 1.5, math.cos(beam_angle), math.sin(beam_angle), 0.4, -0.3, 0.0]
    target = [0.1, 0.8, 1.0, 0.0, 0.0, 0.0]

    def moved(x, y, vx, vy):  # a rigid motion of the world: rotate by theta, shift by (2, -1)
        c, s = math.cos(theta), math.sin(theta)
        return c * x - s * y + 2, s * x + c * y - 1, c * vx - s * vy, s * vx + c * vy

    def still(x, y, vx, vy):
        return x, y, vx, vy

    def scene(rotated: bool) -> torch.Tensor:
        row = []
        for b in bars:
            angle = math.atan2(b[3], b[2]) + (theta if rotated else 0.0)
            row += bar_moving(*(moved if rotated else still)(b[0], b[1], b[4], b[5]), angle)
        bx, by, bvx, bvy = (moved if rotated else still)(beam[0], beam[1], beam[4], beam[5])
        a = beam_angle + (theta if rotated else 0.0)
        row += [bx, by, math.cos(a), math.sin(a), bvx, bvy, 0.0, *target[:2], *target[2:4], 0.0, 0.0]
        return torch.tensor([row], dtype=torch.float64)

    n_bar = 6 * 2  # the per-bar features; the target's offset is in the world frame and changes
    before, after = (frame_features(scene(r), ("beam",), 2, TASK_OBS)[0, :n_bar] for r in (False, True))
    assert torch.allclose(before, after, atol=1e-9)
