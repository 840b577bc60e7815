"""``AgentPositions``: a PettingZoo parallel wrapper that reports each agent's position in its info."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
from pettingzoo.utils.wrappers import BaseParallelWrapper

from sb3_maddpgk.common.vec_env import POSITION_KEY, has_mpe_world

PositionFn = Callable[[Any], Mapping[str, Any]]


def mpe_positions(env) -> dict[str, np.ndarray]:
    """Positions of an MPE (mpe2) env's agents from the simulator state, ``world.agents[i].state.p_pos``.

    The simulator moves ``p_pos`` in place, so each position is copied.
    """
    world = env.unwrapped.world
    return {agent.name: np.array(agent.state.p_pos, dtype=np.float64) for agent in world.agents}


def mpe_positions_and_velocities(env) -> dict[str, np.ndarray]:
    """Positions and velocities of an MPE (mpe2) env's agents, ``[p_x, p_y, v_x, v_y]`` from
    ``world.agents[i].state.p_pos`` and ``state.p_vel``.

    A ``position_fn`` for metrics that look at where agents are heading, such as
    :class:`~sb3_maddpgk.common.neighbors.Lookahead`: with it the vec env's ``positions()`` are
    ``[n_envs, n_agents, 4]``. Copies, as :func:`mpe_positions`.
    """
    world = env.unwrapped.world
    return {
        agent.name: np.concatenate([agent.state.p_pos, agent.state.p_vel]).astype(np.float64) for agent in world.agents
    }


class AgentPositions(BaseParallelWrapper):
    """Put each agent's position in its info under ``"position"``, at reset and at every step.

    Positions come from the simulator, never from observation slices (simple_adversary's
    observations hold no absolute position).

    :param env: a PettingZoo ``ParallelEnv``
    :param position_fn: ``position_fn(env) -> {agent: position}``; defaults to the mpe2 world state
        (:func:`mpe_positions`)
    :raises TypeError: if no ``position_fn`` is given and the env is not an mpe2 env
    """

    def __init__(self, env, position_fn: PositionFn | None = None):
        super().__init__(env)
        self._world_agents = None
        if position_fn is None:
            if not has_mpe_world(env):
                raise TypeError(
                    f"{type(env.unwrapped).__name__} has no mpe2 world to read positions from: "
                    "pass position_fn(env) -> {agent: position}"
                )
            world = env.unwrapped.world
            if [a.name for a in world.agents] == list(env.possible_agents):
                # mpe2 keeps one world for the env's lifetime; holding its agents skips the wrapper chain
                self._world_agents = list(world.agents)
            position_fn = mpe_positions
        elif not callable(position_fn):
            raise TypeError(f"position_fn must be callable, got {position_fn!r}")
        self.position_fn = position_fn
        self._positions: np.ndarray | None = None

    def agent_positions(self) -> np.ndarray | None:
        """Positions of all ``possible_agents`` at the last reset or step, ``[n_agents, d]``."""
        return self._positions

    def _with_positions(self, infos: Mapping[str, dict]) -> dict[str, dict]:
        if self._world_agents is not None:
            stacked = np.array([agent.state.p_pos for agent in self._world_agents], dtype=np.float64)
            positions = dict(zip(self.possible_agents, stacked))
        else:
            positions = self.position_fn(self.env)
            missing = [a for a in self.possible_agents if a not in positions]
            if missing:
                raise ValueError(f"position_fn returned no position for agents {missing}")
            stacked = np.array([positions[a] for a in self.possible_agents], dtype=np.float64)
        self._positions = stacked
        return {agent: {**info, POSITION_KEY: positions[agent]} for agent, info in infos.items()}

    def reset(self, seed: int | None = None, options: dict | None = None):
        obs, infos = self.env.reset(seed=seed, options=options)
        return obs, self._with_positions(infos)

    def step(self, actions):
        obs, rewards, terminations, truncations, infos = self.env.step(actions)
        return obs, rewards, terminations, truncations, self._with_positions(infos)
