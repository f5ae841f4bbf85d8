"""Stable-Baselines3 PPO on the catcher through three vector envs: our adapter, DummyVecEnv, SubprocVecEnv.

    pip install -e ".[bench]"        # Stable-Baselines3
    python benchmarks/sb3_vecenv.py [--robot arm3] [--num-envs 64] [--n-steps 64] [--iterations 6]

The same SB3 PPO (``MultiInputPolicy``: 64-64 tanh actor and critic, minibatch 1024, 5 epochs,
observations and rewards normalized by ``VecNormalize``, one torch thread, cpu) trains on
``unn/Catcher-v1`` through:

* ``adapter``: `unn.integrations.sb3.SB3VecEnv`, all ``num_envs`` worlds of the native vector env
  stepped in one call, in a ``VecMonitor``;
* ``DummyVecEnv``: ``make_vec_env`` of ``num_envs`` single ``gym.make`` envs, each in a Monitor,
  stepped one after the other (what an SB3 user writes);
* ``SubprocVecEnv``: ``make_vec_env(..., vec_env_cls=SubprocVecEnv)`` with 2 worker processes (the
  machine's 2 cores). SB3 runs one env per worker, so it has 2 envs, and ``n_steps`` grows so
  that the rollout has as many env steps as the others' (``num_envs x n_steps``); its policy
  then runs on batches of 2 instead of ``num_envs`` during the rollout.

The learners are built and warmed up (one iteration each), then their timed iterations are
interleaved, one of each per round, the order rotated every round, so that all see the same
drifting load of a shared machine. Printed: median env-steps/s of the rollout alone (where the
vector env matters) and of the whole PPO iteration (rollout + update), and the ratios of the
adapter to the other two, measured in this one run (absolute numbers drift).
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import SubprocVecEnv, VecEnv, VecMonitor, VecNormalize

from unn.envs import CATCHER_ID
from unn.integrations.sb3 import make_sb3_vec_env

SUBPROC_WORKERS = 2


class Phases(BaseCallback):
    """Wall-clock stamps of one ``learn`` call: rollout start, rollout end, update end."""

    def __init__(self) -> None:
        super().__init__()
        self.stamps: dict[str, float] = {}

    def _on_rollout_start(self) -> None:
        self.stamps["start"] = time.perf_counter()

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        self.stamps["rollout"] = time.perf_counter()

    def _on_training_end(self) -> None:
        self.stamps["end"] = time.perf_counter()


class Learner:
    """One SB3 PPO on one vector env; `iterate` times one PPO iteration (rollout, update)."""

    def __init__(self, venv: VecEnv, n_steps: int, args: argparse.Namespace) -> None:
        self.venv = VecNormalize(venv, gamma=0.99)
        self.model = PPO(
            "MultiInputPolicy",
            self.venv,
            n_steps=n_steps,
            batch_size=args.batch_size,
            n_epochs=args.epochs,
            seed=0,
            device="cpu",
            verbose=0,
        )
        self.rollout = venv.num_envs * n_steps
        self.phases = Phases()

    def iterate(self) -> tuple[float, float]:
        """Seconds of the rollout and of the whole iteration (setup time outside the clock)."""
        self.model.learn(total_timesteps=self.rollout, callback=self.phases, reset_num_timesteps=False)
        s = self.phases.stamps
        return s["rollout"] - s["start"], s["end"] - s["start"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robot", default="arm3")
    parser.add_argument("--num-envs", type=int, default=64)
    parser.add_argument("--n-steps", type=int, default=64, help="rollout length per env (adapter, DummyVecEnv)")
    parser.add_argument("--batch-size", type=int, default=1024)
    parser.add_argument("--epochs", type=int, default=5)
    parser.add_argument("--iterations", type=int, default=6, help="timed PPO iterations of each learner, interleaved")
    args = parser.parse_args()
    rollout = args.num_envs * args.n_steps
    if rollout % SUBPROC_WORKERS or rollout % args.batch_size:
        parser.error(f"the rollout ({rollout}) must be a multiple of {SUBPROC_WORKERS} and of --batch-size")
    torch.set_num_threads(1)
    kwargs = {"robot": args.robot}
    # "unn:" makes gym.make import unn (which registers the envs) in SubprocVecEnv's workers too.
    module_id = f"unn:{CATCHER_ID}"
    learners = {
        "adapter (SB3VecEnv)": Learner(
            VecMonitor(make_sb3_vec_env(CATCHER_ID, args.num_envs, **kwargs)), args.n_steps, args
        ),
        "DummyVecEnv": Learner(make_vec_env(module_id, args.num_envs, env_kwargs=kwargs), args.n_steps, args),
        f"SubprocVecEnv ({SUBPROC_WORKERS} workers)": Learner(
            make_vec_env(module_id, SUBPROC_WORKERS, env_kwargs=kwargs, vec_env_cls=SubprocVecEnv),
            rollout // SUBPROC_WORKERS,
            args,
        ),
    }
    names = list(learners)
    for learner in learners.values():
        learner.iterate()  # warm-up
    seconds: dict[str, list[tuple[float, float]]] = {name: [] for name in names}
    for i in range(args.iterations):
        for name in names[i % len(names) :] + names[: i % len(names)]:
            seconds[name].append(learners[name].iterate())
        print(f"  round {i}: " + ", ".join(f"{n.split(' (')[0]} {seconds[n][-1][1]:.2f} s" for n in names))
    for learner in learners.values():
        learner.venv.close()

    print(
        f"SB3 PPO on {CATCHER_ID} {args.robot}: rollout {rollout} env steps, minibatch {args.batch_size}, "
        f"{args.epochs} epochs, {args.iterations} timed iterations each (interleaved) after 1 warm-up, "
        f"torch threads {torch.get_num_threads()}"
    )
    rollout_rate = {n: rollout / statistics.median(r for r, _ in seconds[n]) for n in names}
    total_rate = {n: rollout / statistics.median(t for _, t in seconds[n]) for n in names}
    for name in names:
        print(
            f"  {name:28s} rollout {rollout_rate[name]:8.0f} env-steps/s   "
            f"whole iteration {total_rate[name]:7.0f} env-steps/s"
        )
    ours = names[0]
    for other in names[1:]:
        print(
            f"  ratio adapter / {other}: rollout {rollout_rate[ours] / rollout_rate[other]:5.2f}x, "
            f"whole iteration {total_rate[ours] / total_rate[other]:5.2f}x"
        )


if __name__ == "__main__":
    main()
