"""No hidden global state: every random draw comes from an explicit generator, and the library
leaves torch's global generator and thread count as it found them."""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

import torch

from unn.algorithm.ppo import PPOConfig
from unn.bases.files import BasesConfig
from unn.experiments.artifacts import load_policy
from unn.experiments.processes import single_threaded
from unn.experiments.reproduce.jobs import train_spec
from unn.experiments.reproduce.runner import run_job
from unn.experiments.train import EnvConfig, TrainConfig, build_agent, make_train_env, train
from unn.nets import mlp

# 4 envs x 16 steps: 64 env steps per iteration.
TINY = {"total_steps": 128, "eval_presets": 0, "env": EnvConfig(num_envs=4), "ppo": PPOConfig(num_steps=16)}


def test_a_network_is_its_generator_s_alone():
    a = mlp(5, (8, 8), 2, generator=torch.Generator().manual_seed(7))
    torch.rand(100)  # draws from the global generator in between change nothing
    b = mlp(5, (8, 8), 2, generator=torch.Generator().manual_seed(7))
    c = mlp(5, (8, 8), 2, generator=torch.Generator().manual_seed(8))
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values(), strict=True))
    assert not torch.equal(a[0].weight, c[0].weight)
    # Orthogonal init with a zero bias, gain sqrt(2) hidden: W W^T = 2 I for a wide-enough layer.
    torch.testing.assert_close(a[2].weight @ a[2].weight.T, 2.0 * torch.eye(8))
    assert not a[0].bias.any()


def _state(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in module.state_dict().items()}


def test_fitting_b_bases_does_not_change_the_notice_s_initial_weights(tmp_path):
    # Before, B bases re-seeded torch's global generator while they were fitted, so a notice's
    # initial weights depended on the base type.
    agents = {}
    for kind in ("A", "B"):
        bases = BasesConfig(types=(kind,), fit_steps=3, fit_samples=1000, jacobian_fit_steps=3)
        config = TrainConfig(agent="notice", bases=bases, seed=5, **TINY)
        env = make_train_env(config)
        (tmp_path / kind).mkdir()
        agents[kind] = build_agent(config, env, tmp_path / kind, None)
        env.close()
    for part in ("notice", "critic"):
        a, b = _state(getattr(agents["A"], part)), _state(getattr(agents["B"], part))
        assert all(torch.equal(a[k], b[k]) for k in a), part
    assert type(agents["B"].inputs[0]).__name__ == "LearnedInputBase"


def test_training_leaves_torch_s_global_generator_and_threads_alone(tmp_path):
    # B bases (network init, fitting), the notice and critic, rollouts (sampling) and updates
    # (shuffling): none of it may draw from or re-seed the global generator, or set threads.
    torch.set_num_threads(2)  # (the conftest fixture puts 1 back afterwards)
    torch.manual_seed(123)
    before = torch.get_rng_state()
    bases = BasesConfig(types=("B",), fit_steps=3, fit_samples=1000, jacobian_fit_steps=3)
    result = train(TrainConfig(agent="notice", bases=bases, **TINY), tmp_path / "run")
    assert result.global_step == 128
    assert torch.get_num_threads() == 2
    assert torch.equal(torch.get_rng_state(), before)
    # Loading what it saved builds networks too (then overwrites their weights): no global draw either.
    load_policy(result.run_dir)
    assert torch.equal(torch.get_rng_state(), before)


def test_a_job_leaves_its_caller_s_threads_alone_and_a_pool_worker_runs_on_one(tmp_path):
    # Thread counts belong to process entry points (the CLI, pool initializers, Ray tasks), not to library calls.
    torch.set_num_threads(2)  # (the conftest fixture puts 1 back afterwards)
    spec = {"config": train_spec(TrainConfig(agent="baseline", **TINY))}
    run_job("train", spec, "00000000000000aa", str(tmp_path))
    assert torch.get_num_threads() == 2
    with ProcessPoolExecutor(1, mp_context=get_context("spawn"), initializer=single_threaded) as pool:
        assert pool.submit(torch.get_num_threads).result() == 1
