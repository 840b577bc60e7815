"""Environment side of sb3-maddpgk: PettingZoo wrappers, environment ids, MPE and VMAS factories."""

from wrappers.jaxmarl import make_jaxmarl_env
from wrappers.mpe import check_env_kwargs, make_mpe_env, make_mpe_parallel_env
from wrappers.positions import AgentPositions, mpe_positions, mpe_positions_and_velocities
from wrappers.registry import MPE_ENVS, RetiredEnvError, UnknownEnvError, canonical_env_id, resolve_env
from wrappers.vmas import make_vmas_env, vmas_scenarios

__all__ = [
    "MPE_ENVS",
    "AgentPositions",
    "RetiredEnvError",
    "UnknownEnvError",
    "canonical_env_id",
    "check_env_kwargs",
    "make_jaxmarl_env",
    "make_mpe_env",
    "make_mpe_parallel_env",
    "make_vmas_env",
    "mpe_positions",
    "mpe_positions_and_velocities",
    "resolve_env",
    "vmas_scenarios",
]
