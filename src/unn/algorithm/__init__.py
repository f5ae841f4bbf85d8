"""Learning algorithms: PPO."""

from unn.algorithm.ppo import PPO, PPOConfig, gae, ppo_update

__all__ = ["PPO", "PPOConfig", "gae", "ppo_update"]
