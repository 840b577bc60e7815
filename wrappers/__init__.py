"""Environment side of sb3-maddpgk: PettingZoo wrappers and MPE factories."""

from wrappers.mpe import MPE_ENVS, make_mpe_env, make_mpe_parallel_env
from wrappers.positions import AgentPositions, mpe_positions

__all__ = ["MPE_ENVS", "AgentPositions", "make_mpe_env", "make_mpe_parallel_env", "mpe_positions"]
