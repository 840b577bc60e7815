"""Environment side of sb3-maddpgk: PettingZoo wrappers, environment ids and MPE factories."""

from wrappers.mpe import check_env_kwargs, make_mpe_env, make_mpe_parallel_env
from wrappers.positions import AgentPositions, mpe_positions
from wrappers.registry import MPE_ENVS, RetiredEnvError, UnknownEnvError, canonical_env_id, resolve_env

__all__ = [
    "MPE_ENVS",
    "AgentPositions",
    "RetiredEnvError",
    "UnknownEnvError",
    "canonical_env_id",
    "check_env_kwargs",
    "make_mpe_env",
    "make_mpe_parallel_env",
    "mpe_positions",
    "resolve_env",
]
