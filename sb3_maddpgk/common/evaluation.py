"""Evaluation of a multi-agent policy: SB3's ``evaluate_policy`` on the team reward (the sum over agents)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from stable_baselines3.common.callbacks import CallbackList, EvalCallback, EventCallback
from stable_baselines3.common.evaluation import evaluate_policy as sb3_evaluate_policy
from stable_baselines3.common.type_aliases import MaybeCallback

from sb3_maddpgk.common.checks import check_int
from sb3_maddpgk.common.vec_env import MultiAgentVecEnv, TeamReward


def evaluate_policy(
    model,
    env: MultiAgentVecEnv | TeamReward,
    n_eval_episodes: int = 10,
    deterministic: bool = True,
    render: bool = False,
    callback: Callable[[dict[str, Any], dict[str, Any]], None] | None = None,
    reward_threshold: float | None = None,
    return_episode_rewards: bool = False,
    warn: bool = True,
) -> tuple[float, float] | tuple[list[float], list[int]]:
    """SB3's ``evaluate_policy`` on ``TeamReward(env)``: ``n_eval_episodes`` complete episodes, spread evenly over
    the env copies, each scored by its team return (the sum over agents). The env is reset first.

    SB3's own ``stable_baselines3.common.evaluation.evaluate_policy(model, TeamReward(env))`` gives the same
    result; this function only does the wrapping (and accepts an env already wrapped).

    :param model: anything with SB3's ``predict(obs, state=..., episode_start=..., deterministic=...)``
    :param env: a multi-agent vec env, or one wrapped in :class:`TeamReward`
    :param n_eval_episodes: number of episodes
    :param deterministic: greedy actions
    :param render: render the env at each step
    :param callback: SB3's ``callback(locals(), globals())`` after every step, once for each env copy ``i``
        whose episodes are still counted; the locals hold ``i``, ``info`` (``infos[i]``: the per-agent infos under
        ``"agent_infos"``, the per-agent rewards under ``"agent_rewards"``), ``done``, ``rewards`` (team rewards,
        ``[n_envs]``), ``episode_counts`` and ``episode_count_targets``
    :param reward_threshold: minimum expected mean return, as in SB3 (an ``AssertionError`` below it)
    :param return_episode_rewards: return the lists of episode returns and lengths instead of their mean and
        standard deviation
    :param warn: SB3's warning about envs without a Monitor (the multi-agent vec env records Monitor's
        episode statistics itself, so it does not fire)
    :return: mean and standard deviation of the team return, or the per-episode lists
    """
    if isinstance(env, MultiAgentVecEnv):
        env = TeamReward(env)
    elif not isinstance(env, TeamReward):
        raise TypeError(f"env must be a MultiAgentVecEnv or a TeamReward, got {type(env).__name__}")
    check_int("n_eval_episodes", n_eval_episodes)
    if callback is not None and not callable(callback):
        raise TypeError(f"callback must be callable(locals, globals) or None, got {callback!r}")
    return sb3_evaluate_policy(
        model,
        env,
        n_eval_episodes=n_eval_episodes,
        deterministic=deterministic,
        render=render,
        callback=callback,
        reward_threshold=reward_threshold,
        return_episode_rewards=return_episode_rewards,
        warn=warn,
    )


def iter_callbacks(callback: MaybeCallback):
    """Every callback in ``callback``: lists, ``CallbackList`` members and ``EventCallback`` children."""
    if callback is None:
        return
    if isinstance(callback, (list, tuple)):
        for member in callback:
            yield from iter_callbacks(member)
        return
    yield callback
    if isinstance(callback, CallbackList):
        yield from iter_callbacks(callback.callbacks)
    if isinstance(callback, EventCallback):
        yield from iter_callbacks(callback.callback)
    if isinstance(callback, EvalCallback):
        yield from iter_callbacks(callback.callback_on_new_best)


def check_eval_envs(callback: MaybeCallback, training_env: MultiAgentVecEnv) -> bool:
    """An ``EvalCallback`` on a multi-agent vec env would fail at its first evaluation on the per-agent rewards:
    say what to do now instead.

    :return: whether every ``EvalCallback`` evaluates on ``TeamReward`` over the training env's own type (then
        SB3's warning that the two envs differ in type is a false alarm)
    """
    same_type = True
    for member in iter_callbacks(callback):
        if isinstance(member, EvalCallback):
            if isinstance(member.eval_env, MultiAgentVecEnv):
                raise ValueError(
                    "EvalCallback's eval_env reports one reward per agent, and SB3's evaluation needs one per env: "
                    "wrap it, EvalCallback(TeamReward(eval_env), ...) (from sb3_maddpgk import TeamReward)"
                )
            eval_env = member.eval_env
            same_type &= isinstance(eval_env, TeamReward) and isinstance(training_env, type(eval_env.venv))
    return same_type
