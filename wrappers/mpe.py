"""Factories for PettingZoo MPE environments (mpe2) with agent positions and scalable agent counts."""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from typing import Any

from sb3_maddpgk.common.checks import check_int
from sb3_maddpgk.common.vec_env import MultiAgentVecEnv, PettingZooVecEnv, SubprocPettingZooVecEnv, has_mpe_world
from wrappers.positions import AgentPositions
from wrappers.registry import resolve_env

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
_COUNT_MAX = 2**63 - 1
"""Their largest: mpe2 indexes with them."""
_BOOL_KWARGS = ("continuous_actions", "dynamic_rescaling", "benchmark_data", "curriculum", "terminate_on_success")
_CHOICE_KWARGS = {"knn_mode": ("compact", "masked")}


def check_env_kwargs(name: str, env_kwargs: Mapping[str, Any]) -> None:
    """Raise a clear error for a keyword the environment does not take or a value of the wrong kind.

    :param name: an environment id (see :mod:`wrappers.registry`)
    :raises UnknownEnvError: for an unknown or retired id
    :raises ValueError: naming the environment, the bad key or value and what was expected
    """
    resolved = resolve_env(name)
    env_id = resolved.id
    if not isinstance(env_kwargs, Mapping):
        raise ValueError(f"{env_id}: env_kwargs must be a mapping such as {{'N': 5}}, got {env_kwargs!r}")
    valid = resolved.arguments()
    for key, value in env_kwargs.items():
        if valid is not None and key not in valid:
            raise ValueError(f"{env_id} takes no argument {key!r}; valid arguments are {valid}")
        if (
            key in _COUNT_KWARGS
            and value is not None
            and check_int(f"{env_id}: {key}", value, _COUNT_KWARGS[key]) > _COUNT_MAX
        ):
            raise ValueError(f"{env_id}: {key} must be at most 2**63 - 1, got {value!r}")
        if key in _BOOL_KWARGS and not isinstance(value, bool):
            raise ValueError(f"{env_id}: {key} must be True or False, got {value!r}")
        if key in _CHOICE_KWARGS and value not in _CHOICE_KWARGS[key]:
            raise ValueError(f"{env_id}: {key} must be one of {list(_CHOICE_KWARGS[key])}, got {value!r}")
        if key == "radius" and value is not None and not _positive_number(value):
            raise ValueError(f"{env_id}: radius must be a positive finite number or None, got {value!r}")


def _positive_number(value: Any) -> bool:
    return not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value) and value > 0


def make_mpe_parallel_env(name: str, pad: bool = False, position_fn=None, **env_kwargs):
    """One PettingZoo ``ParallelEnv`` wrapped with :class:`AgentPositions` (and supersuit padding if ``pad``).

    :param name: an environment id: an mpe2 module name (``"simple_spread_v4"``), a registry id
        (``"mpe/simple_spread-v4"``), or the registry id of any PettingZoo parallel environment that reports
        positions: an mpe2-style ``world``, a ``position_fn``, or a ``"position"`` entry in each agent's info;
        see :mod:`wrappers.registry`
    :param pad: pad every agent's observation and action space to the largest
        (supersuit ``pad_observations_v0`` / ``pad_action_space_v0``)
    :param position_fn: optional ``position_fn(env) -> {agent: position}``; default: the simulator state
    :param env_kwargs: the environment's own arguments (``N``, ``num_good``, ``max_cycles``, ``radius``, ...)
    :raises UnknownEnvError: an unknown id, or one the installed mpe2 has only at another version
    :raises ValueError: an argument the environment does not take, or a value it rejects
    """
    env_id = resolve_env(name)
    check_env_kwargs(env_id.id, env_kwargs)
    try:
        env = env_id.make(**env_kwargs)
    except (AssertionError, TypeError, ValueError, OverflowError) as error:
        # mpe2 checks some arguments with asserts; others fail where it first uses them
        raise ValueError(f"{env_id.id} rejected {dict(env_kwargs)}: {error}") from error
    if pad:
        import supersuit

        env = supersuit.pad_action_space_v0(supersuit.pad_observations_v0(env))
    if position_fn is None and not has_mpe_world(env):
        return env  # it must report positions in its infos itself (the vec env says so at reset otherwise)
    return AgentPositions(env, position_fn=position_fn)


def make_mpe_env(
    name: str,
    n_envs: int = 1,
    vec: str = "dummy",
    seed: int | None = None,
    pad: bool = False,
    group_of: Mapping[str, str] | None = None,
    start_method: str | None = None,
    position_fn=None,
    **env_kwargs,
) -> MultiAgentVecEnv:
    """``n_envs`` copies of an MPE (or any registered, position-reporting PettingZoo) environment as a
    multi-agent vec env.

    Example: ``make_mpe_env("simple_spread_v4", N=5, n_envs=4, num_agent_neighbors=3)``, or with PettingZoo's
    registry id, ``make_mpe_env("mpe/simple_spread-v4", N=5)``.

    :param name: an environment id (see :func:`make_mpe_parallel_env` and :mod:`wrappers.registry`)
    :param n_envs: number of copies
    :param vec: ``"dummy"`` (in this process) or ``"subproc"`` (one process per copy)
    :param seed: if given, copy ``i`` is seeded with ``seed + i`` at the first reset
    :param pad: supersuit padding of observation and action spaces
    :param group_of: optional agent -> group mapping (default: by name, ``adversary_0`` -> ``adversary``)
    :param start_method: multiprocessing start method for ``vec="subproc"``
    :param position_fn: optional ``position_fn(env) -> {agent: position}`` (picklable for ``"subproc"``);
        default: the mpe2 simulator state
    :param env_kwargs: the environment's arguments: ``N`` (simple_spread, simple_adversary),
        ``num_good``, ``num_adversaries``, ``num_obstacles`` (simple_tag), ``continuous_actions``,
        ``max_cycles``, ``num_agent_neighbors``, ``num_landmark_neighbors``, ``radius``, ``knn_mode``
        (partial observability; the first two make observations fixed-size)
    """
    if vec not in VEC_ENV_CLASSES:
        raise ValueError(f"Unknown vec {vec!r}; expected one of {sorted(VEC_ENV_CLASSES)}")
    check_int("n_envs", n_envs)
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
        raise ValueError(f"seed must be an integer or None, got {seed!r}")
    env_id = resolve_env(name).id
    check_env_kwargs(env_id, env_kwargs)
    env_fn = functools.partial(make_mpe_parallel_env, env_id, pad=pad, position_fn=position_fn, **env_kwargs)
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
