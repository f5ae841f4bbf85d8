"""Imitation of the oracle as the start of a PPO run (`unn.algorithm.imitation`): the labels by hand,
the fit, DAgger's rounds, the config's refusals, and `unn train --imitation.*` end to end."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from unn.algorithm.imitation import ImitationConfig, KeptCloning, clone, fit_spread, imitate
from unn.bases.analytical import AnalyticalOutputBase, commanded_instruction
from unn.bases.identity import DirectOutput
from unn.bases.interface import INSTRUCTION_SCALE
from unn.cli import main
from unn.control import CatcherOracle
from unn.envs import CATCHER_ID
from unn.experiments.train import TrainConfig, build_agent, make_train_env
from unn.robots import preset_arm
from unn.robots.kinematics import bar_pose

SCALE = np.asarray(INSTRUCTION_SCALE)


def test_the_label_of_a_command_is_the_bar_twist_it_makes():
    """By finite differences: joint speeds qdot for dt move the bar by about twist * dt."""
    arm = preset_arm("arm3")
    q = np.array([[0.4, -0.7, 0.9]])
    commands = np.array([[0.3, -0.5, 0.2]])
    instruction = commanded_instruction(arm, AnalyticalOutputBase(arm), commands, q, SCALE)
    dt = 1e-6
    moved = bar_pose(arm, q + dt * commands * arm.max_joint_speed) - bar_pose(arm, q)
    np.testing.assert_allclose(instruction * SCALE, moved / dt, rtol=1e-4, atol=1e-6)
    # the baseline's pass-through base: the "instruction" is the command itself
    assert commanded_instruction(arm, DirectOutput(arm), commands, q, SCALE) is commands


def _agent(kind: str, tmp_path, **imitation):
    config = TrainConfig.from_dict(
        {"agent": kind, "env": {"num_envs": 8}, "imitation": {"episodes": 8, "epochs": 5, **imitation}}
    )
    env = make_train_env(config)
    try:
        return config, build_agent(config, env, tmp_path, None)
    finally:
        env.close()


@pytest.mark.parametrize("kind", ["notice", "baseline"])
def test_imitation_fits_the_oracle_and_repeats_itself(kind, tmp_path):
    config, agent = _agent(kind, tmp_path / "a", rounds=2)
    arm = preset_arm("arm3")
    done, _ = imitate(CATCHER_ID, agent, CatcherOracle(arm), [arm], config.imitation, 8, seed=5, robot=arm)
    assert len(done.success_rates) == 2 and len(done.losses) == 2 * 5
    assert done.success_rates[0] >= 0.75  # the routed oracle drives the first round (8 of 8 measured)
    assert done.env_steps > 8 * 50  # both rounds' steps: catcher episodes last 50 steps or more
    assert done.losses[4] < 0.75 * done.losses[0]  # the first round's fit: measured 0.59 x (baseline), 0.36 x (notice)
    _, again = _agent(kind, tmp_path / "b", rounds=2)
    assert imitate(CATCHER_ID, again, CatcherOracle(arm), [arm], config.imitation, 8, seed=5, robot=arm)[0] == done
    for a, b in zip(agent.state_dict().values(), again.state_dict().values(), strict=True):
        assert torch.equal(a, b)


def test_the_fit_moves_the_mean_only(tmp_path):
    _, agent = _agent("notice", tmp_path)
    raw = torch.randn(256, agent.notice.norm.mean.shape[0])
    target = torch.full((256, 3), 0.1)
    log_std, critic = agent.notice.log_std.clone(), [p.clone() for p in agent.critic.parameters()]
    losses = clone(agent, raw, target, ImitationConfig(episodes=1, epochs=30), torch.Generator().manual_seed(0))
    assert losses[-1] < 0.1 * losses[0]
    assert torch.equal(agent.notice.log_std, log_std)
    assert all(torch.equal(a, b) for a, b in zip(agent.critic.parameters(), critic, strict=True))
    # fit_spread: the log-std becomes the log of each dimension's root-mean-square residual
    fit_spread(agent, raw, target)
    with torch.no_grad():
        residual = agent.distribution(agent.normalize(raw)).mean - target
    expected = torch.sqrt((residual**2).mean(0))
    torch.testing.assert_close(agent.notice.log_std.exp(), expected)


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ({"imitation": {"episodes": -1}}, "ImitationConfig.episodes must be a whole number >= 0"),
        ({"imitation": {"episodes": 2, "rounds": 0}}, "ImitationConfig.rounds must be a whole number >= 1"),
        ({"imitation": {"episodes": 2.5}}, "imitation.episodes: expected an integer, got 2.5"),
        ({"imitation": {"learning_rate": 0.0}}, "ImitationConfig.learning_rate must be positive"),
        (
            {"agent": "bases", "notice_path": "x.pt", "bases": {"types": ["C"]}, "imitation": {"episodes": 2}},
            "imitation starts a notice through fixed bases or a baseline",
        ),
        ({"bases": {"types": ["S"]}, "imitation": {"episodes": 2}}, "imitation needs stateless output bases"),
        ({"imitation": {"episodes": 2, "keep_weight": 1.0}}, "keep_weight needs keep_steps >= 1"),
        ({"imitation": {"keep_weight": 1.0, "keep_steps": 10}}, "keep_weight needs episodes >= 1"),
        ({"imitation": {"episodes": 2, "keep_weight": -1.0}}, "keep_weight must be >= 0"),
        ({"imitation": {"episodes": 2, "keep_steps": -5}}, "keep_steps must be a whole number >= 0"),
    ],
)
def test_bad_imitation_configs_are_refused(table, message):
    with pytest.raises(ValueError, match=message):
        TrainConfig.from_dict(table)


def test_train_starts_by_imitation_and_resumes_without_it(tmp_path, capsys):
    run = tmp_path / "run"
    args = ["train", "--steps", "1024", "--num-envs", "8", "--rollout", "64", "--eval-presets", "4"]
    args += ["--imitation.episodes", "4", "--imitation.epochs", "2", "--run-dir", str(run)]
    assert main([*args, "--checkpoint-every", "1"]) == 0
    first = json.loads((run / "imitation.json").read_text())
    assert first["episodes"] == 4 and len(first["losses"]) == 2 and first["env_steps"] >= 4 * 50
    # a run killed after its first checkpoint resumes from it: no second imitation
    (run / "train.json").unlink()
    (run / "imitation.json").unlink()
    assert main([*args, "--checkpoint-every", "1", "--resume"]) == 0
    assert not (run / "imitation.json").exists()


def test_a_changed_robot_is_demonstrated_by_the_oracle_told_of_it(tmp_path):
    """Joint 1 of arm3 locked: the oracle not told of it holds no ball (0 of 200 presets), the told one 70
    of 200 (README); the demonstrations of a training run are the told oracle's."""
    from unn.experiments.train import start_by_imitation

    locked = ["experiments/changes/locked_joint.toml"]
    table = {"agent": "baseline", "env": {"num_envs": 16, "change": locked}, "imitation": {"episodes": 16, "epochs": 1}}
    config = TrainConfig.from_dict(table)
    env = make_train_env(config)
    agent = build_agent(config, env, tmp_path, None)
    env.close()
    start_by_imitation(config, agent, tmp_path)
    done = json.loads((tmp_path / "imitation.json").read_text())
    assert done["success_rates"][0] > 0


def test_the_kept_cloning_loss_by_hand(tmp_path):
    _, agent = _agent("notice", tmp_path)
    raw = torch.randn(64, agent.notice.norm.mean.shape[0])
    target = torch.randn(64, 3) * torch.tensor([0.1, 0.2, 0.4])
    kept = KeptCloning(raw, target, weight=2.0, steps=1000)
    assert [kept.weight_at(s) for s in (0, 250, 500, 1000, 4000)] == [2.0, 1.5, 1.0, 0.0, 0.0]
    loss = kept.loss(agent, 16, torch.Generator().manual_seed(3))
    pick = torch.randint(64, (16,), generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        mean = agent.distribution(agent.normalize(raw[pick])).mean
    expected = ((mean - target[pick]) ** 2 / target.var(0)).mean()  # in units of each label's variance
    torch.testing.assert_close(loss.detach(), expected)
    assert loss.requires_grad


def test_ppo_keeps_the_cloning_loss_for_its_steps_and_a_resumed_run_equals_the_whole(tmp_path):
    """8 envs x 64 steps = 512 env steps per iteration; the weight falls from 1 to 0 over 1536 steps."""
    from unn.experiments.train import train

    table = {
        "total_steps": 2048,
        "eval_presets": 0,
        "checkpoint_every": 2,
        "env": {"num_envs": 8},
        "ppo": {"num_steps": 64},
    }
    imitation = {"episodes": 8, "epochs": 2}
    config = TrainConfig.from_dict({**table, "imitation": {**imitation, "keep_weight": 1.0, "keep_steps": 1536}})
    whole = train(config, tmp_path / "whole")
    assert [r["cloning_weight"] for r in whole.curve] == pytest.approx([1.0, 2 / 3, 1 / 3, 0.0])
    losses = [r["cloning_loss"] for r in whole.curve]
    assert all(loss > 0 for loss in losses[:3]) and np.isnan(losses[3])

    # A run stopped at its second checkpoint resumes with the saved demonstrations: the same run, to the bit.
    train(config, tmp_path / "cut", callback=lambda step, agent, row: step == 1024)
    train(config, tmp_path / "cut", resume=True)
    assert (tmp_path / "cut" / "metrics.csv").read_bytes() == (tmp_path / "whole" / "metrics.csv").read_bytes()

    # Kept, the loss holds the policy nearer the demonstrations than the start's fit alone does.
    train(TrainConfig.from_dict({**table, "imitation": imitation}), tmp_path / "fit")
    data = torch.load(tmp_path / "whole" / "demonstrations.pt", weights_only=True)
    gaps = {}
    for name in ("whole", "fit"):
        _, agent = _agent("notice", tmp_path / f"agent-{name}")
        agent.notice.load_state_dict(torch.load(tmp_path / name / "notice.pt", weights_only=True)["state"])
        with torch.no_grad():
            gaps[name] = (agent.distribution(agent.normalize(data["raw"])).mean - data["target"]).pow(2).mean()
    assert gaps["whole"] < gaps["fit"]
