"""Independent DDPG: every critic sees only its own agent (MADDPG-K with ``k=0``)."""

from __future__ import annotations

from typing import Any

from sb3_maddpgk.maddpgk.maddpgk import MADDPGK


class IDDPG(MADDPGK):
    """Independent DDPG, one learner per agent (the baseline of the MADDPG paper).

    :class:`MADDPGK` with ``k=0``: each agent's critic sees only the agent's own observation and
    action; no positions are needed. Takes every parameter of :class:`MADDPGK` except ``k``,
    ``neighbor_search`` and ``metric``.
    """

    def __init__(self, policy: Any, env: Any, *args: Any, **kwargs: Any):
        for fixed in ("k", "neighbor_search", "metric"):
            if fixed in kwargs:
                raise TypeError(f"IDDPG fixes {fixed} (k=0: the agent alone); use MADDPGK to choose it")
        super().__init__(policy, env, *args, k=0, **kwargs)
