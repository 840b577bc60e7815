"""sb3-maddpgk: MADDPG-K, multi-agent actor-critic whose critics see only the k nearest agents."""

import os

with open(os.path.join(os.path.dirname(__file__), "version.txt")) as file_handler:
    __version__ = file_handler.read().strip()

from sb3_maddpgk.common.schedule import update_schedule  # noqa: E402
from sb3_maddpgk.common.vec_env import TeamReward  # noqa: E402
from sb3_maddpgk.iddpg import IDDPG  # noqa: E402
from sb3_maddpgk.maddpg import MADDPG  # noqa: E402
from sb3_maddpgk.maddpgk import MADDPGK  # noqa: E402

__all__ = ["IDDPG", "MADDPG", "MADDPGK", "TeamReward", "__version__", "update_schedule"]
