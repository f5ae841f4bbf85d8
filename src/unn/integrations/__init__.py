"""Bridges to other RL libraries, each an optional extra imported only when used.

* `unn.integrations.sb3`: the native batched vector envs as a Stable-Baselines3 ``VecEnv``
  (``pip install "unn[sb3]"``).
"""
