"""sb3-maddpgk: MADDPG-K, multi-agent actor-critic whose critics see only the k nearest agents."""

from sb3_maddpgk.common.schedule import update_schedule
from sb3_maddpgk.common.vec_env import TeamReward
from sb3_maddpgk.iddpg import IDDPG
from sb3_maddpgk.maddpg import MADDPG
from sb3_maddpgk.maddpgk import MADDPGK
from sb3_maddpgk.version import __version__

__all__ = ["IDDPG", "MADDPG", "MADDPGK", "TeamReward", "__version__", "update_schedule"]
