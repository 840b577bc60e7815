"""Factories for PettingZoo MPE environments (mpe2) with agent positions and scalable agent counts."""

from __future__ import annotations

import functools
import importlib
import inspect
from collections.abc import Mapping
from typing import Any

from sb3_maddpgk.common.vec_env import MultiAgentVecEnv, PettingZooVecEnv, SubprocPettingZooVecEnv
from wrappers.positions import AgentPositions

MPE_ENVS: dict[str, str] = {
    "simple_v3": "mpe2.simple_v3",
    "simple_adversary_v3": "mpe2.simple_adversary_v3",
    "simple_push_v3": "mpe2.simple_push_v3",
    "simple_reference_v3": "mpe2.simple_reference_v3",
    "simple_speaker_listener_v4": "mpe2.simple_speaker_listener_v4",
    "simple_spread_v3": "mpe2.simple_spread_v3",
    "simple_tag_v3": "mpe2.simple_tag_v3",
    "simple_world_comm_v3": "mpe2.simple_world_comm_v3",
    "simple_line_v1": "mpe2.simple_line_v1",
    "simple_formation_v1": "mpe2.simple_formation_v1",
    "collect_treasure_v1": "mpe2.collect_treasure_v1",
}
"""MPE environments where agent positions make sense (simple_crypto's agents do not move), by id."""

VEC_ENV_CLASSES: dict[str, type[MultiAgentVecEnv]] = {
    "dummy": PettingZooVecEnv,
    "subproc": SubprocPettingZooVecEnv,
}

_COUNT_KWARGS = {
    "N": 1,
    "num_good": 1,
    "num_adversaries": 1,
    "num_obstacles": 0,
    "num_food": 0,
    "num_forests": 0,
    "num_collectors": 1,
    "num_deposits": 1,
    "num_treasures": 1,
    "max_cycles": 1,
    "num_agent_neighbors": 1,
    "num_landmark_neighbors": 1,
}
"""Integer arguments and their least valid value."""
_BOOL_KWARGS = ("continuous_actions", "dynamic_rescaling", "benchmark_data", "curriculum", "terminate_on_success")


def _module(name: str):
    if name not in MPE_ENVS:
        raise ValueError(f"Unknown MPE environment {name!r}; expected one of {sorted(MPE_ENVS)}")
    return importlib.import_module(MPE_ENVS[name])


def mpe_env_kwargs(name: str) -> list[str]:
    """The keyword arguments an MPE environment accepts."""
    return [p for p in inspect.signature(_module(name).raw_env).parameters if p != "self"]


def check_mpe_kwargs(name: str, env_kwargs: Mapping[str, Any]) -> None:
    """Raise a clear error for a keyword the environment does not take or a value of the wrong kind.

    :raises ValueError: naming the environment, the bad key or value and what was expected
    """
    valid = mpe_env_kwargs(name)
    for key, value in env_kwargs.items():
        if key not in valid:
            raise ValueError(f"{name} takes no argument {key!r}; valid arguments are {valid}")
        if key in _COUNT_KWARGS and value is not None:
            least = _COUNT_KWARGS[key]
            if isinstance(value, bool) or not isinstance(value, int) or value < least:
                raise ValueError(f"{name}: {key} must be an integer >= {least}, got {value!r}")
        if key in _BOOL_KWARGS and not isinstance(value, bool):
            raise ValueError(f"{name}: {key} must be True or False, got {value!r}")


def make_mpe_parallel_env(name: str, pad: bool = False, position_fn=None, **env_kwargs):
    """One MPE ``ParallelEnv`` wrapped with :class:`AgentPositions` (and supersuit padding if ``pad``).

    :param name: environment id, e.g. ``"simple_spread_v3"`` (see :data:`MPE_ENVS`)
    :param pad: pad every agent's observation and action space to the largest
        (supersuit ``pad_observations_v0`` / ``pad_action_space_v0``)
    :param position_fn: optional ``position_fn(env) -> {agent: position}``; default: the simulator state
    :param env_kwargs: the environment's own arguments (``N``, ``num_good``, ``max_cycles``, ...)
    """
    check_mpe_kwargs(name, env_kwargs)
    try:
        env = _module(name).parallel_env(**env_kwargs)
    except AssertionError as error:
        raise ValueError(f"{name} rejected {dict(env_kwargs)}: {error}") from error
    if pad:
        import supersuit

        env = supersuit.pad_action_space_v0(supersuit.pad_observations_v0(env))
    return AgentPositions(env, position_fn=position_fn)


def make_mpe_env(
    name: str,
    n_envs: int = 1,
    vec: str = "dummy",
    seed: int | None = None,
    pad: bool = False,
    group_of: Mapping[str, str] | None = None,
    start_method: str | None = None,
    **env_kwargs,
) -> MultiAgentVecEnv:
    """``n_envs`` copies of an MPE environment as a multi-agent vec env.

    Example: ``make_mpe_env("simple_spread_v3", N=5, n_envs=4, num_agent_neighbors=3)``.

    :param name: environment id (see :data:`MPE_ENVS`)
    :param n_envs: number of copies
    :param vec: ``"dummy"`` (in this process) or ``"subproc"`` (one process per copy)
    :param seed: if given, copy ``i`` is seeded with ``seed + i`` at the first reset
    :param pad: supersuit padding of observation and action spaces
    :param group_of: optional agent -> group mapping (default: by name, ``adversary_0`` -> ``adversary``)
    :param start_method: multiprocessing start method for ``vec="subproc"``
    :param env_kwargs: the environment's arguments: ``N`` (simple_spread, simple_adversary),
        ``num_good``, ``num_adversaries``, ``num_obstacles`` (simple_tag), ``continuous_actions``,
        ``max_cycles``, ``num_agent_neighbors``, ``num_landmark_neighbors`` (fixed-size observations)
    """
    if vec not in VEC_ENV_CLASSES:
        raise ValueError(f"Unknown vec {vec!r}; expected one of {sorted(VEC_ENV_CLASSES)}")
    if isinstance(n_envs, bool) or not isinstance(n_envs, int) or n_envs < 1:
        raise ValueError(f"n_envs must be a positive integer, got {n_envs!r}")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
        raise ValueError(f"seed must be an integer or None, got {seed!r}")
    _module(name)
    check_mpe_kwargs(name, env_kwargs)
    env_fn = functools.partial(make_mpe_parallel_env, name, pad=pad, **env_kwargs)
    if vec == "subproc":
        env_fn().close()  # fail here, with the env's own message, rather than inside a worker
        venv: MultiAgentVecEnv = SubprocPettingZooVecEnv(
            [env_fn] * n_envs, group_of=group_of, start_method=start_method
        )
    else:
        venv = PettingZooVecEnv([env_fn] * n_envs, group_of=group_of)
    if seed is not None:
        venv.seed(seed)
    return venv
