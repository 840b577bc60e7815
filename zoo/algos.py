"""The zoo's algorithms by name, and how a model is built from checked hyperparameters.

``maddpg`` is MADDPG-K with ``k=None`` (every agent in every critic), ``iddpg`` with ``k=0`` (the agent
alone); see :mod:`sb3_maddpgk`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from stable_baselines3.common.noise import ActionNoise, NormalActionNoise, OrnsteinUhlenbeckActionNoise

from sb3_maddpgk import IDDPG, MADDPG, MADDPGK
from sb3_maddpgk.common.neighbors import Embedding, Lookahead
from wrappers.positions import PositionFn, mpe_positions_and_velocities
from zoo.config import DEFAULT_LOOKAHEAD_HORIZON, split_hyperparams

ALGO_CLASSES: dict[str, type[MADDPGK]] = {"maddpgk": MADDPGK, "maddpg": MADDPG, "iddpg": IDDPG}
"""The class of each algorithm of :data:`zoo.config.ALGOS`."""


def make_action_noise(spec: Mapping[str, Any] | None, n_agents: int, action_max: int) -> ActionNoise | None:
    """The SB3 noise ``spec`` names (``{type: normal, sigma: 0.1}``), of shape ``(n_agents, action_max)``."""
    if spec is None:
        return None
    shape = (n_agents, action_max)
    mean, sigma = np.zeros(shape), np.full(shape, spec["sigma"])
    if spec["type"] == "normal":
        return NormalActionNoise(mean, sigma)
    extra = {key: spec[key] for key in ("theta", "dt") if key in spec}
    return OrnsteinUhlenbeckActionNoise(mean, sigma, **extra)


def env_position_fn(hyperparams: Mapping[str, Any]) -> PositionFn | None:
    """The ``position_fn`` of every env of a run with checked ``hyperparams`` (``make_mpe_env(...,
    position_fn=...)``): positions and velocities for ``metric: lookahead``, else None (positions alone)."""
    return mpe_positions_and_velocities if hyperparams.get("metric") == "lookahead" else None


def make_metric(hyperparams: Mapping[str, Any]) -> str | Embedding:
    """The algorithm's ``metric`` for checked ``hyperparams``: ``"euclidean"``, or for ``metric: lookahead``
    ``Embedding(Lookahead(lookahead_horizon))``."""
    if hyperparams.get("metric") == "lookahead":
        return Embedding(Lookahead(hyperparams.get("lookahead_horizon", DEFAULT_LOOKAHEAD_HORIZON)))
    return hyperparams.get("metric", "euclidean")


def create_model(algo: str, env, hyperparams: Mapping[str, Any], **kwargs: Any) -> MADDPGK:
    """``algo`` on the multi-agent vec env ``env`` with checked ``hyperparams`` (:func:`zoo.config.load_hyperparams`):
    the zoo's keys are taken out (``policy`` names the policy), ``action_noise`` is built for the env's agents,
    ``metric`` and ``lookahead_horizon`` become the algorithm's ``metric`` (:func:`make_metric`; the env must be
    made with :func:`env_position_fn`).

    :param kwargs: further constructor arguments (``seed``, ``device``, ``verbose``, ``tensorboard_log``)
    :raises ValueError: what the algorithm rejects (e.g. a ``k`` naming a group the environment lacks)
    """
    zoo_params, algo_kwargs = split_hyperparams(hyperparams)
    groups = env.agent_groups
    algo_kwargs["action_noise"] = make_action_noise(algo_kwargs.get("action_noise"), groups.n_agents, groups.action_max)
    algo_kwargs.pop("lookahead_horizon", None)
    if "metric" in algo_kwargs:
        algo_kwargs["metric"] = make_metric(hyperparams)
    return ALGO_CLASSES[algo](zoo_params.get("policy", "MlpPolicy"), env, **algo_kwargs, **kwargs)
