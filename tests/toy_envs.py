"""Tiny PettingZoo parallel envs whose behaviour the tests can predict exactly."""

from __future__ import annotations

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv


class LineWorld(ParallelEnv):
    """Agents on a line. Discrete(3) moves by -1/0/+1; each agent observes its position.

    Reward of every agent: ``-|x|`` after the move. The episode terminates when ``terminate_at``
    steps have passed and is truncated at ``max_cycles``; with ``leave_at`` the last agent leaves
    the episode early at that step (which PettingZoo allows).
    """

    metadata = {"name": "line_world_v0", "render_modes": []}

    def __init__(self, n_agents=3, max_cycles=5, terminate_at=None, leave_at=None, report_positions=True):
        self.possible_agents = [f"agent_{i}" for i in range(n_agents)]
        self.max_cycles = max_cycles
        self.terminate_at = terminate_at
        self.leave_at = leave_at
        self.report_positions = report_positions
        self.render_mode = None
        self._rng = np.random.default_rng()
        self._observation_space = spaces.Box(-np.inf, np.inf, (1,), np.float32)
        self._action_space = spaces.Discrete(3)

    def observation_space(self, agent):
        return self._observation_space

    def action_space(self, agent):
        return self._action_space

    def _infos(self):
        if not self.report_positions:
            return {a: {} for a in self.agents}
        return {a: {"position": np.array([self.x[self.possible_agents.index(a)]])} for a in self.agents}

    def _obs(self):
        return {a: np.array([self.x[self.possible_agents.index(a)]], np.float32) for a in self.agents}

    def reset(self, seed=None, options=None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self.agents = self.possible_agents[:]
        self.x = self._rng.integers(-3, 4, size=len(self.possible_agents)).astype(np.float64)
        self.t = 0
        return self._obs(), self._infos()

    def step(self, actions):
        for a, act in actions.items():
            self.x[self.possible_agents.index(a)] += int(act) - 1
        self.t += 1
        obs = self._obs()
        rewards = {a: -abs(self.x[self.possible_agents.index(a)]) for a in self.agents}
        terminated = self.terminate_at is not None and self.t >= self.terminate_at
        truncated = self.t >= self.max_cycles
        terms = {a: terminated for a in self.agents}
        truncs = {a: truncated for a in self.agents}
        if self.leave_at is not None and self.t == self.leave_at:
            terms[self.agents[-1]] = True
        infos = self._infos()
        self.agents = [a for a in self.agents if not (terms[a] or truncs[a])]
        return obs, rewards, terms, truncs, infos
