"""The output-base contract (issue 10): good motions pass through the A output base.

The scripted oracle's commands, routed through the A output base as bar-twist instructions, keep
at least 95 % of its successes. On arm3 everything is routed (the exact inverse reproduces every
command); on arm6 the holding phase is (its joint-space approach to the ball has a null-space
part that no twist carries: see benchmarks/base_ceiling.py and the README).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from unn.bases.analytical import AnalyticalOutputBase
from unn.bases.learned import JacobianOutputBase
from unn.bases.self_supervised import SelfSupervisedOutputBase
from unn.control import CatcherOracle
from unn.control.routing import ThroughOutputBases
from unn.envs import CATCHER_ID
from unn.envs.tasks import get_task
from unn.evaluation import evaluate
from unn.robots import preset_arm


@pytest.mark.parametrize(("name", "phases"), [("arm3", "all"), ("arm6", "hold")])
def test_oracle_commands_survive_the_a_output_base(name, phases):
    arm = preset_arm(name)
    oracle = evaluate(CATCHER_ID, CatcherOracle(arm), 100, num_envs=50, robot=arm)
    routed_policy = ThroughOutputBases(CatcherOracle(arm), [arm], [AnalyticalOutputBase(arm)], phases)
    routed = evaluate(CATCHER_ID, routed_policy, 100, num_envs=50, robot=arm)
    assert oracle.success.sum() >= 90  # the oracle itself: 96 of 100 on both (measured; routed: 96 and 96)
    assert routed.success.sum() >= 0.95 * oracle.success.sum()


@pytest.fixture(scope="module")
def arm3_b_output_base() -> JacobianOutputBase:
    """A B output base of arm3 fitted with the default budget (`B_OUTPUT_VERSION` 3: 128-128, 12000 steps)."""
    base = JacobianOutputBase(preset_arm("arm3"), generator=torch.Generator().manual_seed(0))
    base.fit(seed=0)
    return base


def test_oracle_commands_survive_the_b_output_base_on_arm3(arm3_b_output_base):
    """The B contract (>= 90 %): a Jacobian fitted with the default budget, inverted by A's solver."""
    arm = arm3_b_output_base.arm
    oracle = evaluate(CATCHER_ID, CatcherOracle(arm), 100, num_envs=50, robot=arm)
    routed_policy = ThroughOutputBases(CatcherOracle(arm), [arm], [arm3_b_output_base])
    routed = evaluate(CATCHER_ID, routed_policy, 100, num_envs=50, robot=arm)
    # measured: 96 of 96 (version 2: 94; version 1: 54.6 % on 400)
    assert routed.success.sum() >= 0.9 * oracle.success.sum()


def test_oracle_commands_survive_b_output_bases_on_the_double_catcher(arm3_b_output_base):
    """The B contract on the double-catcher (>= 90 %), arm3 + arm3: both arms' twists come from fitted Jacobians,
    so the two bars must still meet the beam together (version 2, a 0.6 % error, lost 35 of 254 catches on 300)."""
    spec = get_task("double-catcher")
    arms = spec.arms(["arm3", "arm3"])
    kwargs = spec.env_kwargs(arms)
    oracle = evaluate(spec.env_id, spec.make_oracle(arms), 100, num_envs=50, **kwargs)
    routed_policy = ThroughOutputBases(spec.make_oracle(arms), list(arms), [arm3_b_output_base] * 2)
    routed = evaluate(spec.env_id, routed_policy, 100, num_envs=50, **kwargs)
    assert routed.success.sum() >= 0.9 * oracle.success.sum()  # measured: 84 of 86 (300 presets: 254 of 254)


def test_routing_checks_its_arguments():
    arm = preset_arm("arm3")
    with pytest.raises(ValueError, match="phases must be"):
        ThroughOutputBases(CatcherOracle(arm), [arm], [AnalyticalOutputBase(arm)], "catch")
    with pytest.raises(ValueError, match="needs an oracle that tells its holding phase"):
        ThroughOutputBases(object(), [arm], [AnalyticalOutputBase(arm)], "hold")
    with pytest.raises(ValueError, match="one output base per arm"):
        ThroughOutputBases(CatcherOracle(arm), [arm, arm], [AnalyticalOutputBase(arm)])


def test_routing_restarts_the_commands_in_flight_of_a_delayed_s_base():
    arm = preset_arm("arm3")
    base = SelfSupervisedOutputBase(arm)
    base.latency.fill_(2)  # as a fit on a log with a 2-step delay sets it
    routed = ThroughOutputBases(CatcherOracle(arm), [arm], [base])
    env = gym.make_vec(CATCHER_ID, num_envs=3, vectorization_mode="vector_entry_point", robot=arm)
    obs, _ = env.reset(seed=0)
    routed.reset(np.arange(3))
    for _ in range(3):
        obs, *_ = env.step(routed.act(obs))
    assert np.abs(base.memory.commands).sum(axis=(1, 2)).min() > 0  # every world has commands in flight
    kept = base.memory.commands[[0, 2]].copy()
    routed.reset(np.array([1]))  # world 1's episode starts again: nothing of its old one is in flight
    np.testing.assert_array_equal(base.memory.commands[1], np.zeros((2, 3)))
    np.testing.assert_array_equal(base.memory.commands[[0, 2]], kept)
    assert torch.equal(base.latency, torch.tensor(2))
