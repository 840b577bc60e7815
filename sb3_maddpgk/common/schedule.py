"""How often to update at any number of env copies: SB3's ``train_freq`` and ``gradient_steps`` for a fixed
number of transitions per gradient step.

In SB3, ``train_freq`` counts steps of the vec env, and one step of ``n_envs`` copies adds ``n_envs``
transitions. The paper's schedule, one gradient step of every agent per 100 transitions (batch 1024), is
``train_freq=100, gradient_steps=1`` at one copy; kept as it is at 1,024 copies it would be one gradient step
per 102,400 transitions. :func:`update_schedule` keeps the ratio instead::

    MADDPGK("MlpPolicy", env, k=2, **update_schedule(env.num_envs))   # 1 gradient step per 100 transitions

A gradient step here is one step of every agent's critic and actor, as in the paper; ``learning_starts`` and
``total_timesteps`` count transitions already, so they need no change.
"""

from __future__ import annotations

import math

from sb3_maddpgk.common.checks import check_int

PAPER_TRANSITIONS_PER_GRADIENT_STEP = 100
"""The paper's schedule: one gradient step of every agent per 100 transitions (batch 1024)."""


def update_schedule(
    n_envs: int, transitions_per_gradient_step: int = PAPER_TRANSITIONS_PER_GRADIENT_STEP, train_freq: int | None = None
) -> dict[str, int]:
    """``train_freq`` (vec-env steps between updates) and ``gradient_steps`` (per update) that give exactly one
    gradient step per ``transitions_per_gradient_step`` transitions at ``n_envs`` copies.

    By default the shortest exact period: ``train_freq = T / gcd(n_envs, T)`` and
    ``gradient_steps = n_envs / gcd(n_envs, T)`` for ``T = transitions_per_gradient_step``, e.g.
    ``update_schedule(1) == {"train_freq": 100, "gradient_steps": 1}`` (the paper's) and
    ``update_schedule(1024) == {"train_freq": 25, "gradient_steps": 256}``.

    :param n_envs: number of env copies (``env.num_envs``)
    :param transitions_per_gradient_step: transitions collected per gradient step of every agent
    :param train_freq: a period of your own (vec-env steps); it must hold a whole number of gradient steps
    :return: ``{"train_freq": ..., "gradient_steps": ...}``, keyword arguments of ``MADDPGK`` (and of SB3's
        off-policy algorithms)
    :raises ValueError: for a count that is not a positive integer, or a ``train_freq`` whose
        ``train_freq * n_envs`` transitions are not a multiple of ``transitions_per_gradient_step``
    """
    check_int("n_envs", n_envs)
    check_int("transitions_per_gradient_step", transitions_per_gradient_step)
    check_int("train_freq", train_freq, allow_none=True)
    divisor = math.gcd(n_envs, transitions_per_gradient_step)
    shortest = transitions_per_gradient_step // divisor
    if train_freq is None:
        train_freq = shortest
    elif train_freq % shortest:
        raise ValueError(
            f"train_freq={train_freq} at n_envs={n_envs} collects {train_freq * n_envs} transitions per update, not a "
            f"multiple of transitions_per_gradient_step={transitions_per_gradient_step}; use a multiple of {shortest}"
        )
    return {"train_freq": train_freq, "gradient_steps": train_freq * n_envs // transitions_per_gradient_step}
