"""A replay buffer for all agents at once that also keeps each transition's neighbour index sets.

Stacked arrays keep the agent axis of the multi-agent vec env, after the buffer's own axes
``[row, env]``. The neighbour sets ``I(x)`` and ``I(x')`` are computed once at collection time and
stored beside the transition, so that training only gathers rows by index and never measures a
distance again.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import BaseBuffer, ReplayBuffer

from sb3_maddpgk.common import plain_data
from sb3_maddpgk.common.agent_groups import AgentGroups, stacked_spaces
from sb3_maddpgk.common.checks import check_int
from sb3_maddpgk.common.memory import format_bytes, require_memory
from sb3_maddpgk.common.neighbors import index_dtype


class NeighborReplayBufferSamples(NamedTuple):
    """A batch of transitions, agent axis second.

    ``observations``/``next_observations`` ``[B, n, obs_max]``, ``actions`` ``[B, n, action_max]``,
    ``dones``/``rewards`` ``[B, n]`` (float32); ``neighbors``/``next_neighbors`` ``[B, n, K]``
    int64, or ``None`` when the buffer stores no neighbour sets.
    """

    observations: th.Tensor
    actions: th.Tensor
    next_observations: th.Tensor
    dones: th.Tensor
    rewards: th.Tensor
    neighbors: th.Tensor | None
    next_neighbors: th.Tensor | None


class NeighborReplayBuffer(ReplayBuffer):
    """Circular replay buffer of multi-agent transitions and their neighbour index sets.

    An SB3 ``ReplayBuffer`` in its arguments and its bookkeeping (``buffer_size`` counts transitions,
    ``rows = max(buffer_size // n_envs, 1)``, ``pos``, ``full``, ``size()``, ``reset()``), so that SB3's
    ``OffPolicyAlgorithm`` builds, saves and loads it; its storage and its samples are multi-agent.
    Storage is one preallocated array per field (``self.storage``), ``[rows, n_envs, ...]``:
    ``observations``, ``next_observations`` ``[.., n, obs_max]`` float32, ``actions``
    ``[.., n, action_max]`` float32 (as the critic consumes them: one-hot for ``Discrete``),
    ``rewards``, ``dones`` ``[.., n]`` float32, and, when ``neighbor_width`` is set,
    ``neighbors``, ``next_neighbors`` ``[.., n, K]`` in :func:`~sb3_maddpgk.common.neighbors.index_dtype`.
    Sampling draws rows and envs with ``np.random`` so SB3's ``set_random_seed`` makes it reproducible.
    :meth:`save` and :meth:`load` write and read it as plain data (an ``.npz`` archive of its arrays and a JSON
    member, nothing unpickled); it also pickles, as SB3's buffers do.

    :param buffer_size: maximum number of transitions kept
    :param observation_space: the multi-agent vec env's stacked observation space (``None``: derived from
        ``agent_groups``)
    :param action_space: its stacked action space (``None``: derived from ``agent_groups``)
    :param device: where sampled tensors go (``"auto"``: CUDA if available)
    :param n_envs: number of parallel environments added at once
    :param optimize_memory_usage: not supported (next observations are stored, as multi-agent episodes
        end with a true final observation); must be False
    :param handle_timeout_termination: if True, ``dones`` is ``terminated`` only, so truncated
        episodes bootstrap; if False, ``terminated | truncated``
    :param agent_groups: the agents, their groups and stacked widths (required)
    :param neighbor_width: ``K``, the columns of the stored index sets; ``None`` stores none
        (MADDPG's fixed agent order)
    :raises MemoryError: if the arrays would not fit the available RAM
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space | None = None,
        action_space: spaces.Space | None = None,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        *,
        agent_groups: AgentGroups,
        neighbor_width: int | None = None,
    ):
        if not isinstance(agent_groups, AgentGroups):
            raise TypeError(f"agent_groups must be an AgentGroups, got {type(agent_groups).__name__}")
        check_int("buffer_size", buffer_size)
        check_int("n_envs", n_envs)
        check_int("neighbor_width", neighbor_width, allow_none=True)
        if optimize_memory_usage:
            raise ValueError(
                "NeighborReplayBuffer does not support optimize_memory_usage=True: it stores each transition's "
                "next observation (the true final one where an episode ended); use optimize_memory_usage=False"
            )
        expected = stacked_spaces(agent_groups)
        for name, given, wanted in zip(
            ("observation_space", "action_space"), (observation_space, action_space), expected
        ):
            if given is not None and given != wanted:
                raise ValueError(f"{name} {given} is not the agents' stacked space {wanted}")
        # SB3's bookkeeping (buffer_size in rows, pos, full, device, n_envs); the storage below is our own.
        BaseBuffer.__init__(self, int(buffer_size), *expected, device=device, n_envs=int(n_envs))
        self.buffer_size = max(int(buffer_size) // self.n_envs, 1)
        self.optimize_memory_usage = False
        self.agent_groups = agent_groups
        self.handle_timeout_termination = handle_timeout_termination
        self.neighbor_width = None if neighbor_width is None else int(neighbor_width)
        n = agent_groups.n_agents
        self.index_dtype = index_dtype(n)

        require_memory(
            f"A NeighborReplayBuffer of buffer_size={buffer_size} ({self.buffer_size} rows x {self.n_envs} envs)",
            self.buffer_size * self.n_envs * self.bytes_per_transition(agent_groups, self.neighbor_width),
        )
        shape = (self.buffer_size, self.n_envs, n)
        obs_shape = shape + (agent_groups.obs_max,)
        # np.zeros maps pages lazily: memory is only taken as rows are written.
        self.storage: dict[str, np.ndarray] = {
            "observations": np.zeros(obs_shape, dtype=np.float32),
            "next_observations": np.zeros(obs_shape, dtype=np.float32),
            "actions": np.zeros(shape + (agent_groups.action_max,), dtype=np.float32),
            "rewards": np.zeros(shape, dtype=np.float32),
            "dones": np.zeros(shape, dtype=np.float32),
        }
        if self.neighbor_width is not None:
            self.storage["neighbors"] = np.zeros(shape + (self.neighbor_width,), dtype=self.index_dtype)
            self.storage["next_neighbors"] = np.zeros(shape + (self.neighbor_width,), dtype=self.index_dtype)
        self.pos = 0
        self.full = False

    @staticmethod
    def bytes_per_transition(agent_groups: AgentGroups, neighbor_width: int | None) -> int:
        """Bytes one transition (one env, one step, all ``n`` agents) takes.

        ``4 * (2 * n * obs_max + n * action_max + 2 * n) + 2 * n * K * itemsize(index_dtype(n))``:
        observations and next observations, actions, rewards and dones in float32, and the two
        index sets (``K = 0`` without neighbour storage).

        :param agent_groups: the agents
        :param neighbor_width: ``K``, or ``None`` for no index sets
        """
        n = agent_groups.n_agents
        k = neighbor_width or 0
        floats = 2 * n * agent_groups.obs_max + n * agent_groups.action_max + 2 * n
        return 4 * floats + 2 * n * k * index_dtype(n).itemsize

    @property
    def nbytes(self) -> int:
        """Bytes the storage arrays take once written (reserved at construction)."""
        return sum(array.nbytes for array in self.storage.values())

    def memory_report(self) -> str:
        """One line per field and a total, for logs."""
        per = self.bytes_per_transition(self.agent_groups, self.neighbor_width)
        lines = [
            f"NeighborReplayBuffer: {self.buffer_size} rows x {self.n_envs} envs = "
            f"{self.buffer_size * self.n_envs} transitions, {self.agent_groups.n_agents} agents, "
            f"K={self.neighbor_width} ({self.index_dtype.name}); {per} B per transition, "
            f"{format_bytes(self.nbytes)} in all"
        ]
        for name, array in self.storage.items():
            lines.append(f"  {name}: {array.dtype.name} {list(array.shape)}, {format_bytes(array.nbytes)}")
        return "\n".join(lines)

    SAVE_FORMAT = 1
    """Version of the layout :meth:`save` writes."""

    def save(self, file) -> None:
        """Write the buffer to ``file`` (a path or a binary file) as plain data: each storage array as a member of
        an ``.npz`` archive, the bookkeeping and the agents as JSON (:mod:`~sb3_maddpgk.common.plain_data`).

        A subclass's own attributes beyond the storage and SB3's bookkeeping are not written."""
        arrays = {f"storage_{name}": array for name, array in self.storage.items()}
        tree = {
            "format": self.SAVE_FORMAT,
            "class": plain_data.encode(type(self)),
            "rows": self.buffer_size,
            "n_envs": self.n_envs,
            "pos": self.pos,
            "full": self.full,
            "handle_timeout_termination": self.handle_timeout_termination,
            "neighbor_width": self.neighbor_width,
            "agent_groups": plain_data.encode(self.agent_groups),
        }
        plain_data.save_npz(file, tree, arrays)

    @classmethod
    def load(cls, file, device: th.device | str = "auto") -> NeighborReplayBuffer:
        """A buffer :meth:`save` wrote, read with ``allow_pickle=False``: its class (``NeighborReplayBuffer`` or a
        subclass, named from a trusted module) is made anew with the saved arguments, then given the saved arrays.

        :raises ValueError: if the file is not such a buffer, or its arrays do not fit the agents it names
        """
        try:
            tree, arrays = plain_data.load_npz(file)
            if not isinstance(tree, dict) or tree.get("format") != cls.SAVE_FORMAT:
                found = tree.get("format") if isinstance(tree, dict) else type(tree).__name__
                raise ValueError(f"not a replay buffer of format {cls.SAVE_FORMAT} (found {found!r})")
            buffer_class = plain_data.decode(tree["class"])
            if not (isinstance(buffer_class, type) and issubclass(buffer_class, NeighborReplayBuffer)):
                raise ValueError(f"it holds a {buffer_class!r}, not a NeighborReplayBuffer")
            buffer = buffer_class(
                tree["rows"] * tree["n_envs"],
                device=device,
                n_envs=tree["n_envs"],
                handle_timeout_termination=tree["handle_timeout_termination"],
                agent_groups=plain_data.decode(tree["agent_groups"]),
                neighbor_width=tree["neighbor_width"],
            )
        except (KeyError, TypeError, plain_data.PlainDataError) as error:
            raise ValueError(f"not a saved NeighborReplayBuffer: {error!r}") from error
        for name, array in buffer.storage.items():
            saved = arrays.get(f"storage_{name}")
            if saved is None or saved.shape != array.shape or saved.dtype != array.dtype:
                found = None if saved is None else f"{saved.dtype} {list(saved.shape)}"
                raise ValueError(f"its {name} is {found}, the agents it names need {array.dtype} {list(array.shape)}")
            buffer.storage[name] = saved
        pos = tree.get("pos")
        if isinstance(pos, bool) or not isinstance(pos, int) or not 0 <= pos < buffer.buffer_size:
            raise ValueError(f"its position {pos!r} is not a row of its {buffer.buffer_size}")
        buffer.pos, buffer.full = pos, bool(tree.get("full"))
        return buffer

    def _check(self, name: str, array, shape: tuple[int, ...]) -> np.ndarray:
        array = np.asarray(array)
        if array.shape != shape:
            raise ValueError(f"{name} must have shape {shape}, got {array.shape}")
        return array

    def add(
        self,
        obs: np.ndarray,
        next_obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        terminated: np.ndarray,
        truncated: np.ndarray,
        neighbors: np.ndarray | None = None,
        next_neighbors: np.ndarray | None = None,
    ) -> None:
        """Store one step of every env.

        :param obs: ``[n_envs, n, obs_max]`` observations
        :param next_obs: ``[n_envs, n, obs_max]`` next observations (the true final observation
            where an episode ended, not the reset one)
        :param actions: ``[n_envs, n, action_max]`` as the critic consumes them (one-hot for
            ``Discrete``), or ``[n_envs, n]`` integers when every group is ``Discrete``
        :param rewards: ``[n_envs, n]``
        :param terminated: ``[n_envs, n]`` (or ``[n_envs]``, for every agent)
        :param truncated: ``[n_envs, n]`` (or ``[n_envs]``)
        :param neighbors: ``[n_envs, n, K]`` index sets at ``obs``; required iff ``neighbor_width``
        :param next_neighbors: ``[n_envs, n, K]`` index sets at ``next_obs``
        """
        storage = self.storage
        # Everything is checked before anything is written: a full buffer must not lose the
        # transition at `pos` to half of a rejected one. The shapes are the storage's own rows.
        obs_shape = storage["observations"].shape[1:]
        agent_shape = storage["rewards"].shape[1:]
        obs = self._check("obs", obs, obs_shape)
        next_obs = self._check("next_obs", next_obs, obs_shape)
        actions = self._check("actions", self._critic_actions(actions), storage["actions"].shape[1:])
        rewards = self._check("rewards", rewards, agent_shape)
        # [n_envs, 1] flags broadcast to every agent as they are written
        terminated = self._flags("terminated", terminated)
        truncated = self._flags("truncated", truncated)
        dones = terminated if self.handle_timeout_termination else terminated | truncated
        if self.neighbor_width is None:
            if neighbors is not None or next_neighbors is not None:
                raise ValueError("This buffer stores no neighbour sets (neighbor_width=None), but some were given")
        else:
            neighbors = self._check_indices("neighbors", neighbors)
            next_neighbors = self._check_indices("next_neighbors", next_neighbors)
        pos = self.pos
        storage["observations"][pos] = obs
        storage["next_observations"][pos] = next_obs
        storage["actions"][pos] = actions
        storage["rewards"][pos] = rewards
        storage["dones"][pos] = dones
        if self.neighbor_width is not None:
            storage["neighbors"][pos] = neighbors
            storage["next_neighbors"][pos] = next_neighbors
        self.pos += 1
        if self.pos == self.buffer_size:
            self.full = True
            self.pos = 0

    def _check_indices(self, name: str, value) -> np.ndarray:
        if value is None:
            raise ValueError(f"{name} [n_envs, n, {self.neighbor_width}] is required (neighbor_width is set)")
        value = self._check(name, value, self.storage[name].shape[1:])
        n = value.shape[1]
        kind = value.dtype.kind
        # unsigned indices cannot be negative: one reduction instead of two
        if kind not in "iu" or (value.size and ((kind == "i" and value.min() < 0) or value.max() >= n)):
            raise ValueError(f"{name} must be agent indices in [0, {n}), got dtype {value.dtype}")
        return value

    def _critic_actions(self, actions) -> np.ndarray:
        """Integer ``[n_envs, n]`` actions of an all-``Discrete`` env as one-hots; others as given."""
        actions = np.asarray(actions)
        groups = self.agent_groups
        if actions.shape != (self.n_envs, groups.n_agents) or not groups.all_discrete:
            return actions
        if actions.dtype.kind not in "iu" or (
            actions.size and (actions.min() < 0 or actions.max() >= groups.action_max)
        ):
            raise ValueError(
                f"[n_envs, n] actions must be integers in [0, {groups.action_max}) (Discrete), got {actions.dtype}"
            )
        one_hot = np.zeros((self.n_envs, groups.n_agents, groups.action_max), dtype=np.float32)
        np.put_along_axis(one_hot, actions[..., None].astype(np.int64), 1.0, axis=-1)
        return one_hot

    def _flags(self, name: str, flags) -> np.ndarray:
        """``[n_envs, n]`` bools, or ``[n_envs, 1]`` for per-env flags (they broadcast to every agent)."""
        flags = np.asarray(flags, dtype=bool)
        n_agents = self.agent_groups.n_agents
        if flags.shape == (self.n_envs,):
            return flags[:, None]
        if flags.shape != (self.n_envs, n_agents):
            raise ValueError(
                f"{name} must have shape ({self.n_envs}, {n_agents}) or ({self.n_envs},), got {flags.shape}"
            )
        return flags

    def sample(self, batch_size: int, env=None) -> NeighborReplayBufferSamples:  # type: ignore[override]
        """Draw ``batch_size`` transitions uniformly (row, then env), as SB3's ``ReplayBuffer`` does.

        :param batch_size: number of transitions
        :param env: SB3's ``VecNormalize`` argument; must be None (observations are stored as they are)
        """
        if env is not None:
            raise ValueError("NeighborReplayBuffer.sample takes no VecNormalize env")
        upper_bound = self.buffer_size if self.full else self.pos
        if upper_bound == 0:
            raise ValueError("Cannot sample from an empty NeighborReplayBuffer")
        batch_inds = np.random.randint(0, upper_bound, size=batch_size)
        env_inds = np.random.randint(0, high=self.n_envs, size=(len(batch_inds),))
        return self._get_samples(batch_inds, env_inds)

    def _get_samples(  # type: ignore[override]
        self, batch_inds: np.ndarray, env_inds: np.ndarray, env=None
    ) -> NeighborReplayBufferSamples:
        take = {name: array[batch_inds, env_inds] for name, array in self.storage.items()}
        neighbors = next_neighbors = None
        if self.neighbor_width is not None:
            neighbors = self.to_torch(take["neighbors"].astype(np.int64))
            next_neighbors = self.to_torch(take["next_neighbors"].astype(np.int64))
        return NeighborReplayBufferSamples(
            observations=self.to_torch(take["observations"]),
            actions=self.to_torch(take["actions"]),
            next_observations=self.to_torch(take["next_observations"]),
            dones=self.to_torch(take["dones"]),
            rewards=self.to_torch(take["rewards"]),
            neighbors=neighbors,
            next_neighbors=next_neighbors,
        )

    def to_torch(self, array: np.ndarray, copy: bool = False) -> th.Tensor:
        """A fresh numpy array (fancy indexing copies) as a tensor on the buffer's device."""
        return th.tensor(array, device=self.device) if copy else th.as_tensor(array, device=self.device)
