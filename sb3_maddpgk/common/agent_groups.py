"""Who is who in a multi-agent environment: agent names, groups, spaces and index sets.

Agents that share a role (``adversary_0``, ``adversary_1``, ...) form a *group*: they have the same
observation and action spaces, and the algorithm batches their networks together. The stacked arrays
of the multi-agent vec env put agents on axis 1 in the environment's ``possible_agents`` order; a
group records which positions on that axis are its agents and how wide its observations and
actions truly are (stacked arrays are zero-padded to the widest group).
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from gymnasium import spaces

_TRAILING_INDEX = re.compile(r"^(.*?)[_\-]?\d+$")


def group_name_of(agent: str) -> str:
    """Default group of an agent: its name without a trailing index (``adversary_0`` -> ``adversary``).

    A name without a trailing index is its own group.
    """
    match = _TRAILING_INDEX.match(agent)
    if match is None or match.group(1) == "":
        return agent
    return match.group(1)


def space_width(space: spaces.Space) -> int:
    """Number of features a space takes in a flat vector: ``n`` for ``Discrete(n)`` (one-hot), the size of a ``Box``."""
    if isinstance(space, spaces.Discrete):
        return int(space.n)
    if isinstance(space, spaces.Box):
        return int(np.prod(space.shape))
    raise TypeError(f"Unsupported space {space!r}: expected gymnasium.spaces.Box or gymnasium.spaces.Discrete")


def _same_space(a: spaces.Space, b: spaces.Space) -> bool:
    if type(a) is not type(b):
        return False
    if isinstance(a, spaces.Discrete):
        return a.n == b.n and a.start == b.start
    if isinstance(a, spaces.Box):
        return (
            a.shape == b.shape
            and a.dtype == b.dtype
            and np.array_equal(a.low, b.low)
            and np.array_equal(a.high, b.high)
        )
    return a == b


@dataclass(frozen=True, eq=False)
class AgentGroup:
    """One group of agents with identical spaces.

    Its widths are derived from the spaces once and kept (``cached_property``): collection and training read
    them at every step.

    :param name: the group's name (``"adversary"``)
    :param agents: the group's agents, in environment order
    :param indices: their positions on the agent axis of stacked arrays
    :param observation_space: the observation space every agent of the group has
    :param action_space: the action space every agent of the group has
    """

    name: str
    agents: tuple[str, ...]
    indices: np.ndarray
    observation_space: spaces.Space
    action_space: spaces.Space

    @cached_property
    def size(self) -> int:
        return len(self.agents)

    @cached_property
    def obs_dim(self) -> int:
        """True width of one observation of this group."""
        return space_width(self.observation_space)

    @cached_property
    def action_dim(self) -> int:
        """Width of one action as networks see it (one-hot size for ``Discrete``)."""
        return space_width(self.action_space)

    @cached_property
    def discrete(self) -> bool:
        return isinstance(self.action_space, spaces.Discrete)

    @property
    def slice(self) -> slice | None:
        """The group's positions as a slice when they are contiguous, else ``None``."""
        idx = self.indices
        if len(idx) and np.array_equal(idx, np.arange(idx[0], idx[0] + len(idx))):
            return slice(int(idx[0]), int(idx[-1]) + 1)
        return None


@dataclass(frozen=True, eq=False)
class AgentGroups:
    """All agents of an environment, their groups and the layout of stacked arrays.

    Build it with :meth:`from_spaces` or :meth:`from_parallel_env`.

    :param agents: every agent, in the order of the agent axis
    :param groups: the groups, in order of their first agent
    """

    agents: tuple[str, ...]
    groups: tuple[AgentGroup, ...]
    group_index: np.ndarray = field(repr=False)

    @classmethod
    def from_spaces(
        cls,
        agents: Sequence[str],
        observation_spaces: Mapping[str, spaces.Space],
        action_spaces: Mapping[str, spaces.Space],
        group_of: Mapping[str, str] | None = None,
    ) -> AgentGroups:
        """Group agents by name (or by ``group_of``) and check that each group's spaces agree.

        :param agents: agent names in environment order
        :param observation_spaces: observation space of each agent
        :param action_spaces: action space of each agent
        :param group_of: optional mapping agent -> group name; agents it does not name fall back to
            the name rule of :func:`group_name_of`
        :raises ValueError: if two agents of one group have different spaces, or a name is repeated
        """
        agents = tuple(agents)
        if len(agents) == 0:
            raise ValueError("Expected at least one agent, got an empty agent list")
        if len(set(agents)) != len(agents):
            raise ValueError(f"Agent names must be unique, got {list(agents)}")
        group_of = dict(group_of or {})
        unknown = sorted(set(group_of) - set(agents))
        if unknown:
            raise ValueError(f"group_of names agents {unknown} that are not among the agents {list(agents)}")
        for agent in agents:
            if agent not in observation_spaces or agent not in action_spaces:
                raise ValueError(f"No observation or action space given for agent {agent!r}")
            obs_space = observation_spaces[agent]
            if not isinstance(obs_space, spaces.Box) or len(obs_space.shape) != 1:
                raise TypeError(
                    f"Agent {agent!r} has observation space {obs_space!r}: expected a 1-D gymnasium.spaces.Box"
                )
            act_space = action_spaces[agent]
            if not isinstance(act_space, (spaces.Box, spaces.Discrete)) or (
                isinstance(act_space, spaces.Box) and len(act_space.shape) != 1
            ):
                raise TypeError(f"Agent {agent!r} has action space {act_space!r}: expected Discrete or a 1-D Box")

        names: list[str] = []
        members: dict[str, list[int]] = {}
        for i, agent in enumerate(agents):
            name = group_of.get(agent, group_name_of(agent))
            if name not in members:
                names.append(name)
                members[name] = []
            members[name].append(i)

        groups = []
        group_index = np.empty(len(agents), dtype=np.int64)
        for g, name in enumerate(names):
            idx = members[name]
            first = agents[idx[0]]
            for i in idx[1:]:
                other = agents[i]
                for kind, table in (("observation", observation_spaces), ("action", action_spaces)):
                    if not _same_space(table[first], table[other]):
                        raise ValueError(
                            f"Agents {first!r} and {other!r} are both in group {name!r} but have different "
                            f"{kind} spaces ({table[first]} vs {table[other]}); pass group_of to put them in "
                            "different groups"
                        )
            group_index[idx] = g
            groups.append(
                AgentGroup(
                    name=name,
                    agents=tuple(agents[i] for i in idx),
                    indices=np.asarray(idx, dtype=np.int64),
                    observation_space=observation_spaces[first],
                    action_space=action_spaces[first],
                )
            )
        group_index.setflags(write=False)
        for group in groups:
            group.indices.setflags(write=False)
        return cls(agents=agents, groups=tuple(groups), group_index=group_index)

    @classmethod
    def from_parallel_env(cls, env, group_of: Mapping[str, str] | None = None) -> AgentGroups:
        """Groups of a PettingZoo ``ParallelEnv`` from its ``possible_agents`` and space functions."""
        agents = list(env.possible_agents)
        return cls.from_spaces(
            agents,
            {a: env.observation_space(a) for a in agents},
            {a: env.action_space(a) for a in agents},
            group_of=group_of,
        )

    @cached_property
    def n_agents(self) -> int:
        return len(self.agents)

    @cached_property
    def names(self) -> tuple[str, ...]:
        return tuple(g.name for g in self.groups)

    @cached_property
    def obs_max(self) -> int:
        """Width of the stacked observation array (the widest group's observation)."""
        return max(g.obs_dim for g in self.groups)

    @cached_property
    def action_max(self) -> int:
        """Width of the stacked action array as networks see it (the widest group's action)."""
        return max(g.action_dim for g in self.groups)

    @cached_property
    def all_discrete(self) -> bool:
        return all(g.discrete for g in self.groups)

    @property
    def homogeneous(self) -> bool:
        return len(self.groups) == 1

    def __getitem__(self, name: str) -> AgentGroup:
        for group in self.groups:
            if group.name == name:
                return group
        raise KeyError(f"No group named {name!r}; groups are {list(self.names)}")

    def __iter__(self):
        return iter(self.groups)

    def __len__(self) -> int:
        return len(self.groups)

    def observation_space(self, agent: str) -> spaces.Space:
        return self.groups[self.group_index[self.agents.index(agent)]].observation_space

    def action_space(self, agent: str) -> spaces.Space:
        return self.groups[self.group_index[self.agents.index(agent)]].action_space

    def same_layout(self, other: AgentGroups) -> bool:
        """Whether another environment's agents, groups and spaces match these exactly."""
        if self.agents != other.agents or self.names != other.names:
            return False
        return all(
            np.array_equal(a.indices, b.indices)
            and _same_space(a.observation_space, b.observation_space)
            and _same_space(a.action_space, b.action_space)
            for a, b in zip(self.groups, other.groups)
        )


def stacked_spaces(groups: AgentGroups) -> tuple[spaces.Space, spaces.Space]:
    """The multi-agent vec env's spaces: observations ``Box [n_agents, obs_max]``; actions ``MultiDiscrete`` over
    agents when every agent is ``Discrete``, else ``Box [n_agents, action_max]``."""
    n, obs_max = groups.n_agents, groups.obs_max
    observation_space = spaces.Box(-np.inf, np.inf, shape=(n, obs_max), dtype=np.float32)
    if groups.all_discrete:
        action_space: spaces.Space = spaces.MultiDiscrete([groups.groups[g].action_space.n for g in groups.group_index])
        return observation_space, action_space
    low = np.zeros((n, groups.action_max), dtype=np.float32)
    high = np.zeros((n, groups.action_max), dtype=np.float32)
    for group in groups:
        width = group.action_dim
        if group.discrete:
            low[group.indices, 0], high[group.indices, 0] = 0, group.action_space.n - 1
        else:
            low[group.indices, :width] = group.action_space.low
            high[group.indices, :width] = group.action_space.high
    return observation_space, spaces.Box(low, high, dtype=np.float32)


def sample_actions(space: spaces.Space, n: int) -> np.ndarray:
    """``n`` uniform random samples of ``space`` stacked on a new axis 0, equal to
    ``np.stack([space.sample() for _ in range(n)])`` value for value (the same draws from ``space.np_random``,
    in the same order), in one call for the stacked spaces of :func:`stacked_spaces` (``MultiDiscrete``, and a
    ``Box`` bounded on every side); other spaces are sampled one by one."""
    if isinstance(space, spaces.MultiDiscrete):
        draws = space.np_random.random((n, *space.nvec.shape))
        return (draws * space.nvec).astype(space.dtype) + space.start
    if isinstance(space, spaces.Box) and space.dtype.kind == "f" and space.is_bounded("both"):
        return space.np_random.uniform(space.low, space.high, size=(n, *space.shape)).astype(space.dtype)
    return np.stack([space.sample() for _ in range(n)])
