"""Environments: the catcher and double-catcher tasks as Gymnasium envs and native vector envs."""

from gymnasium.envs.registration import register, registry

from unn.envs.base import MAX_EPISODE_STEPS
from unn.envs.catcher import CatcherEnv, CatcherTask, CatcherVectorEnv
from unn.envs.double_catcher import DoubleCatcherEnv, DoubleCatcherTask, DoubleCatcherVectorEnv
from unn.envs.physics import PhysicsConfig

CATCHER_ID = "unn/Catcher-v1"
DOUBLE_CATCHER_ID = "unn/DoubleCatcher-v1"
RETIRED_IDS = {"unn/Catcher-v0": CATCHER_ID, "unn/DoubleCatcher-v0": DOUBLE_CATCHER_ID}
"""Earlier ids and their successors. They are left unregistered on purpose: their physics are
gone (v1 changed the solver settings of long arms), so `gym.make` of one fails with Gymnasium's
own ``DeprecatedEnv`` error, which names the newest version (tested)."""


def register_envs() -> None:
    """Register the envs with Gymnasium (done on ``import unn``)."""
    if CATCHER_ID not in registry:
        register(
            CATCHER_ID,
            entry_point="unn.envs.catcher:CatcherEnv",
            vector_entry_point="unn.envs.catcher:CatcherVectorEnv",
            max_episode_steps=MAX_EPISODE_STEPS,
        )
    if DOUBLE_CATCHER_ID not in registry:
        register(
            DOUBLE_CATCHER_ID,
            entry_point="unn.envs.double_catcher:DoubleCatcherEnv",
            vector_entry_point="unn.envs.double_catcher:DoubleCatcherVectorEnv",
            max_episode_steps=MAX_EPISODE_STEPS,
        )


__all__ = [
    "CATCHER_ID",
    "DOUBLE_CATCHER_ID",
    "MAX_EPISODE_STEPS",
    "RETIRED_IDS",
    "CatcherEnv",
    "CatcherTask",
    "CatcherVectorEnv",
    "DoubleCatcherEnv",
    "DoubleCatcherTask",
    "DoubleCatcherVectorEnv",
    "PhysicsConfig",
]
