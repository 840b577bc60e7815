"""MADDPG: every critic sees all agents, in a fixed order (MADDPG-K with ``k=None``)."""

from __future__ import annotations

from typing import Any

from sb3_maddpgk.maddpgk.maddpgk import MADDPGK


class MADDPG(MADDPGK):
    """Multi-Agent DDPG (Lowe et al., 2017, https://arxiv.org/abs/1706.02275).

    :class:`MADDPGK` with ``k=None``: each agent's centralised critic sees the observations and actions
    of every agent, in the environment's fixed order; no positions are needed. Takes every parameter of
    :class:`MADDPGK` except ``k``, ``neighbor_search`` and ``metric``.
    """

    def __init__(self, policy: Any, env: Any, *args: Any, **kwargs: Any):
        for fixed in ("k", "neighbor_search", "metric"):
            if fixed in kwargs:
                raise TypeError(f"MADDPG fixes {fixed} (k=None: all agents); use MADDPGK to choose it")
        super().__init__(policy, env, *args, k=None, **kwargs)
