"""Environments: the catcher and double-catcher tasks as Gymnasium envs and native vector envs."""

from gymnasium.envs.registration import register, registry

from unn.envs.catcher import CatcherEnv, CatcherTask, CatcherVectorEnv
from unn.envs.double_catcher import DoubleCatcherEnv, DoubleCatcherTask, DoubleCatcherVectorEnv
from unn.envs.physics import PhysicsConfig

CATCHER_ID = "unn/Catcher-v1"
DOUBLE_CATCHER_ID = "unn/DoubleCatcher-v1"


def register_envs() -> None:
    """Register the envs with Gymnasium (done on ``import unn``)."""
    if CATCHER_ID not in registry:
        register(
            CATCHER_ID,
            entry_point="unn.envs.catcher:CatcherEnv",
            vector_entry_point="unn.envs.catcher:CatcherVectorEnv",
        )
    if DOUBLE_CATCHER_ID not in registry:
        register(
            DOUBLE_CATCHER_ID,
            entry_point="unn.envs.double_catcher:DoubleCatcherEnv",
            vector_entry_point="unn.envs.double_catcher:DoubleCatcherVectorEnv",
        )


__all__ = [
    "CATCHER_ID",
    "DOUBLE_CATCHER_ID",
    "CatcherEnv",
    "CatcherTask",
    "CatcherVectorEnv",
    "DoubleCatcherEnv",
    "DoubleCatcherTask",
    "DoubleCatcherVectorEnv",
    "PhysicsConfig",
]
