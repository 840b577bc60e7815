"""Evaluation of a multi-agent policy: team return per episode, as SB3's ``evaluate_policy`` for one agent."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from sb3_maddpgk.common.vec_env import MultiAgentVecEnv


def evaluate_policy(
    model,
    env: MultiAgentVecEnv,
    n_eval_episodes: int = 10,
    deterministic: bool = True,
    return_episode_rewards: bool = False,
    episode_callback: Callable[[dict[str, Any]], None] | None = None,
    callback: Callable[[dict[str, Any], dict[str, Any]], None] | None = None,
) -> tuple[float, float] | tuple[list[float], list[int]]:
    """Run ``n_eval_episodes`` complete episodes and report the team return (the sum over agents).

    Episodes are spread evenly over the env copies, as SB3's ``evaluate_policy`` does, so that
    faster copies do not bias the mean. The env is reset first.

    :param model: anything with ``predict(stacked_obs, deterministic=...)``
    :param env: a multi-agent vec env
    :param n_eval_episodes: number of episodes
    :param deterministic: greedy actions
    :param return_episode_rewards: return the lists of episode returns and lengths instead of
        their mean and standard deviation
    :param episode_callback: called with each finished episode's ``info`` (its ``episode`` entry and
        the environment's per-agent infos of the last step)
    :param callback: ``callback(locals(), globals())`` after every step, once for each env copy ``i``
        whose episodes are still counted, as in SB3's ``evaluate_policy``; the locals hold ``i``,
        ``info`` (``infos[i]``, with the per-agent infos under ``"agent_infos"``), ``done`` (the step ended
        an episode, which is then counted), ``infos``, ``dones``, ``rewards`` (``[n_envs, n_agents]``),
        ``episode_counts`` and ``episode_count_targets`` (``[n_envs]``; the count does not include this
        step's episode yet), ``episode_rewards`` and ``episode_lengths`` (the returns and lengths so far)
    :return: mean and standard deviation of the team return, or the per-episode lists
    """
    if not isinstance(env, MultiAgentVecEnv):
        raise TypeError(f"env must be a MultiAgentVecEnv, got {type(env).__name__}")
    if isinstance(n_eval_episodes, bool) or not isinstance(n_eval_episodes, int) or n_eval_episodes < 1:
        raise ValueError(f"n_eval_episodes must be a positive integer, got {n_eval_episodes!r}")
    if callback is not None and not callable(callback):
        raise TypeError(f"callback must be callable(locals, globals) or None, got {callback!r}")
    n_envs = env.num_envs
    episode_count_targets = np.array([(n_eval_episodes + i) // n_envs for i in range(n_envs)], dtype=int)
    episode_counts = np.zeros(n_envs, dtype=int)
    episode_rewards: list[float] = []
    episode_lengths: list[int] = []
    obs = env.reset()
    while (episode_counts < episode_count_targets).any():
        actions, _ = model.predict(obs, deterministic=deterministic)
        obs, rewards, dones, infos = env.step(actions)
        if callback is not None:
            for i in range(n_envs):
                if episode_counts[i] < episode_count_targets[i]:
                    info, done = infos[i], bool(dones[i])
                    callback(locals(), globals())
        for i in np.flatnonzero(dones):
            if episode_counts[i] < episode_count_targets[i]:
                episode = infos[i]["episode"]
                episode_rewards.append(float(episode["r"]))
                episode_lengths.append(int(episode["l"]))
                episode_counts[i] += 1
                if episode_callback is not None:
                    episode_callback(infos[i])
    if return_episode_rewards:
        return episode_rewards, episode_lengths
    return float(np.mean(episode_rewards)), float(np.std(episode_rewards))
