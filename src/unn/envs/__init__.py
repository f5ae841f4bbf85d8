"""Environments: the catcher and double-catcher tasks as Gymnasium envs and native vector envs.

Every task is described once, in the task registry `unn.envs.tasks`; importing ``unn`` registers
the shipped tasks' env ids with Gymnasium.
"""

from unn.envs.base import MAX_EPISODE_STEPS
from unn.envs.catcher import CatcherEnv, CatcherTask, CatcherVectorEnv
from unn.envs.double_catcher import DoubleCatcherEnv, DoubleCatcherTask, DoubleCatcherVectorEnv
from unn.envs.physics import PhysicsConfig
from unn.envs.tasks import CATCHER, DOUBLE_CATCHER, TaskSpec, get_task, register_task, task_names

CATCHER_ID = CATCHER.env_id
DOUBLE_CATCHER_ID = DOUBLE_CATCHER.env_id
RETIRED_IDS = {"unn/Catcher-v0": CATCHER_ID, "unn/DoubleCatcher-v0": DOUBLE_CATCHER_ID}
"""Earlier ids and their successors. They are left unregistered on purpose: their physics are
gone (v1 changed the solver settings of long arms), so `gym.make` of one fails with Gymnasium's
own ``DeprecatedEnv`` error, which names the newest version (tested)."""


def register_envs() -> None:
    """Register every registered task's env id with Gymnasium (done on ``import unn``; the tasks of
    `unn.envs.tasks` register themselves where they are defined, this restores ids removed since)."""
    for name in task_names():
        register_task(get_task(name))


__all__ = [
    "CATCHER",
    "CATCHER_ID",
    "DOUBLE_CATCHER",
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
    "TaskSpec",
    "get_task",
    "register_task",
    "task_names",
]
