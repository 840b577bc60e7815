"""Tiny PettingZoo parallel envs whose behaviour the tests can predict exactly."""

from __future__ import annotations

import os
import threading
import time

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


class TeamLineWorld(ParallelEnv):
    """Teams of agents on a line, with widths, rewards and episode ends that differ by team.

    ``teams`` lists ``(name, size, obs_dim, action_dim)`` in agent order; the agents are named
    ``{name}_{i}``, so each team is one agent group. Agent positions are float32 values drawn
    uniformly from [-3, 3] at reset. An agent of team number ``g`` at ``x``:

    - observes ``x * [1, 2, ..., obs_dim]`` (so the position is the first column);
    - with ``continuous=True`` acts in ``Box(-1, 1, (action_dim,))`` and moves by its first
      column; otherwise in ``Discrete(max(3, action_dim))`` and moves by ``action - 1`` for actions
      0, 1, 2 (any higher action stays put);
    - receives ``-(g + 1) * |x| + 10 * g`` after the move.

    At step ``terminate_at`` the agents of the teams in ``terminating`` (default: every team)
    terminate and all others are truncated; at ``max_cycles`` every agent is truncated.
    """

    metadata = {"name": "team_line_world_v0", "render_modes": []}

    def __init__(
        self,
        teams=(("agent", 3, 1, 1),),
        continuous=True,
        max_cycles=5,
        terminate_at=None,
        terminating=None,
    ):
        self.teams = tuple(tuple(team) for team in teams)
        self.possible_agents = [f"{name}_{i}" for name, size, _, _ in self.teams for i in range(size)]
        self.team_number = np.array([g for g, (_, size, _, _) in enumerate(self.teams) for _ in range(size)])
        self.continuous = continuous
        self.max_cycles = max_cycles
        self.terminate_at = terminate_at
        self.terminating = {name for name, *_ in self.teams} if terminating is None else set(terminating)
        self.render_mode = None
        self._rng = np.random.default_rng()
        self._obs_spaces, self._act_spaces = {}, {}
        for agent, g in zip(self.possible_agents, self.team_number):
            _, _, obs_dim, action_dim = self.teams[g]
            self._obs_spaces[agent] = spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
            self._act_spaces[agent] = (
                spaces.Box(-1.0, 1.0, (action_dim,), np.float32) if continuous else spaces.Discrete(max(3, action_dim))
            )

    def observation_space(self, agent):
        return self._obs_spaces[agent]

    def action_space(self, agent):
        return self._act_spaces[agent]

    def _obs(self):
        return {
            a: self.x[i] * np.arange(1, self._obs_spaces[a].shape[0] + 1, dtype=np.float32)
            for i, a in enumerate(self.possible_agents)
        }

    def _infos(self):
        return {a: {"position": np.array([self.x[i]], dtype=np.float64)} for i, a in enumerate(self.possible_agents)}

    def reset(self, seed=None, options=None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self.agents = self.possible_agents[:]
        self.x = self._rng.uniform(-3.0, 3.0, size=len(self.possible_agents)).astype(np.float32)
        self.t = 0
        return self._obs(), self._infos()

    def step(self, actions):
        for i, a in enumerate(self.possible_agents):
            if self.continuous:
                self.x[i] += np.float32(np.asarray(actions[a], dtype=np.float32)[0])
            elif int(actions[a]) < 3:
                self.x[i] += np.float32(int(actions[a]) - 1)
        self.t += 1
        obs = self._obs()
        rewards = {
            a: float(-(g + 1) * abs(float(self.x[i])) + 10 * g)
            for i, (a, g) in enumerate(zip(self.possible_agents, self.team_number))
        }
        ends = self.terminate_at is not None and self.t == self.terminate_at
        terms = {a: bool(ends and self.teams[g][0] in self.terminating) for a, g in zip(self.agents, self.team_number)}
        truncs = {a: bool((ends and not terms[a]) or self.t >= self.max_cycles) for a in self.agents}
        infos = self._infos()
        self.agents = [a for a in self.agents if not (terms[a] or truncs[a])]
        return obs, rewards, terms, truncs, infos


class LockedError(Exception):
    """An exception that does not pickle: it holds a lock."""

    def __init__(self, message):
        super().__init__(message)
        self.lock = threading.Lock()


class TwoPartError(Exception):
    """An exception that pickles but does not unpickle: its constructor takes two arguments."""

    def __init__(self, part, whole):
        super().__init__(f"{part} of {whole}")


BROKEN_ERRORS = {
    "value": lambda: ValueError("the wheel came off"),
    "locked": lambda: LockedError("the wheel came off"),
    "two_part": lambda: TwoPartError("the wheel came off", "the cart"),
}


class BrokenLineWorld(LineWorld):
    """Copy ``copy`` of a two-agent LineWorld (``max_cycles=50``) for a subprocess vec env's worker. Copy
    ``broken`` misbehaves in ``step`` (or in ``reset``) from its second call on: it raises
    ``BROKEN_ERRORS[error]``, sleeps ``sleep`` seconds, or forks a child that keeps the worker's pipe open for
    4 s (its pid written to ``child_pid_file``) and exits with code 3."""

    def __init__(self, copy, broken=1, fail_in="step", error="value", sleep=None, child_pid_file=None):
        super().__init__(n_agents=2, max_cycles=50)
        self.misbehaves = copy == broken
        self.fail_in, self.error, self.sleep, self.child_pid_file = fail_in, error, sleep, child_pid_file
        self.calls = 0

    def _maybe_fail(self, where):
        if where != self.fail_in or not self.misbehaves:
            return
        self.calls += 1
        if self.calls < 2:
            return
        if self.sleep is not None:
            time.sleep(self.sleep)
        elif self.child_pid_file is not None:
            pid = os.fork()
            if pid == 0:
                time.sleep(4)
                os._exit(0)
            with open(self.child_pid_file, "w") as file:
                file.write(str(pid))
            os._exit(3)
        else:
            raise BROKEN_ERRORS[self.error]()

    def reset(self, seed=None, options=None):
        self._maybe_fail("reset")
        return super().reset(seed=seed, options=options)

    def step(self, actions):
        self._maybe_fail("step")
        return super().step(actions)

    def explode(self):
        raise ValueError("asked to explode")
