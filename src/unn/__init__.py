"""unn: Universal Notice Network — transferable robot skills between planar arms.

Importing the package registers ``unn/Catcher-v1`` and ``unn/DoubleCatcher-v1`` with Gymnasium.
"""

from unn.envs import register_envs

__version__ = "0.1.0"

register_envs()
