"""The multi-agent vectorized environment: the seam between environments and the algorithm.

Every array puts environments on axis 0 and agents on axis 1, in the environment's
``possible_agents`` order:

- observations ``[n_envs, n_agents, obs_max]`` float32, each agent's observation zero-padded to the
  widest group's width (the true widths are in :attr:`MultiAgentVecEnv.agent_groups`);
- actions ``[n_envs, n_agents]`` integers when every agent has a ``Discrete`` action space, otherwise
  ``[n_envs, n_agents, action_max]`` floats where each agent uses its group's first ``action_dim``
  columns (a ``Discrete`` agent of a mixed environment reads its integer from column 0);
- rewards ``[n_envs, n_agents]`` float32, ``dones[n_envs]`` (the episode of that env ended);
- ``positions() -> [n_envs, n_agents, d]``, the agents' positions at the current state, for the
  neighbour metric.

``step`` returns SB3's ``obs, rewards, dones, infos`` where ``infos[e]`` holds ``terminated`` and
``truncated`` (``[n_agents]`` bools), ``agent_infos`` (the environment's own per-agent infos) and,
when the episode of env ``e`` ended and it was reset, SB3's ``terminal_observation`` (the true last
observation, ``[n_agents, obs_max]``) and ``TimeLimit.truncated`` (a time limit ended the episode, no
agent reached a terminal state), and ``final_positions`` (the agents' positions at that last state) and
``episode`` statistics
(``r``: team return, the sum over agents; ``l``: length; ``t``: seconds since the vec env started;
``agent_returns``: ``[n_agents]``; ``group_returns``: group name -> the sum of its agents' returns).
Truncation (a time limit such as MPE's ``max_cycles``) is reported as truncation, never as termination.

A vec env may return its infos as :class:`QuietInfos` on a step where no episode ended: the algorithm then
skips SB3's per-copy pass over them for episode statistics; on a step where some ended, as :class:`EndedInfos`,
which also holds the ended copies' arrays stacked. One whose step computes between ``step_async`` and
``step_wait`` (:attr:`MultiAgentVecEnv.steps_asynchronously`: worker processes, a jitted step JAX dispatches)
runs the work given to :meth:`MultiAgentVecEnv.while_stepping` meanwhile: the algorithm writes each step to its
replay buffer during the next.
"""

from __future__ import annotations

import contextlib
import math
import multiprocessing as mp
import pickle
import signal
import time
import traceback
from collections.abc import Callable, Mapping, Sequence
from multiprocessing import connection as mp_connection
from typing import Any

import numpy as np
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env.base_vec_env import CloudpickleWrapper, VecEnv, VecEnvIndices, VecEnvWrapper

from sb3_maddpgk.common import env_state
from sb3_maddpgk.common.agent_groups import AgentGroups, stacked_spaces

POSITION_KEY = "position"
"""Key of an agent's position in its per-step info (set by ``wrappers.AgentPositions``)."""


def has_mpe_world(env) -> bool:
    """Whether ``env`` has an mpe2-style simulator world whose agents carry ``state.p_pos``."""
    world = getattr(getattr(env, "unwrapped", env), "world", None)
    return world is not None and hasattr(world, "agents")


class QuietInfos(list):
    """A step's infos, one per copy, none of which holds SB3's ``episode`` or ``is_success`` (no episode ended):
    what SB3's ``_update_info_buffer`` would read from them is nothing, so the algorithm skips that pass over
    every copy's info. A plain list otherwise; a wrapper that builds a new list of infos makes it plain again."""

    __slots__ = ()


class EndedInfos(list):
    """A step's infos, one per copy, where the episodes of the copies ``finished`` ended: their infos hold SB3's
    ``episode`` and ``terminal_observation`` (and ``final_positions``), the others none; none holds ``is_success``.
    The ended copies' arrays come stacked too, in the order of ``finished``, so the algorithm reads them at once
    instead of passing over every copy's dict:

    - ``finished``: ``[F]`` copy indices, ascending;
    - ``terminal_observations``: ``[F, n_agents, obs_max]``; ``final_positions``: ``[F, n_agents, d]`` or None;
    - ``terminated``, ``truncated``: ``[F, n_agents]`` bools.

    A plain list otherwise; a wrapper that builds a new list of infos makes it plain again."""

    __slots__ = ("finished", "terminal_observations", "final_positions", "terminated", "truncated")

    def __init__(self, infos, finished, terminal_observations, final_positions, terminated, truncated):
        super().__init__(infos)
        self.finished = finished
        self.terminal_observations = terminal_observations
        self.final_positions = final_positions
        self.terminated = terminated
        self.truncated = truncated


def _no_positions_error(agent: str) -> ValueError:
    return ValueError(
        f"The environment reports no position for agent {agent!r} (no {POSITION_KEY!r} key in its info). "
        "Wrap the PettingZoo env with wrappers.AgentPositions (or make it with wrappers.make_mpe_env), "
        "or give the infos a 'position' entry yourself."
    )


class ParallelEnvAdapter:
    """One PettingZoo ``ParallelEnv`` seen through stacked arrays, with auto-reset and episode statistics.

    :param env: the parallel env
    :param group_of: optional agent -> group mapping (see :class:`AgentGroups`)
    """

    def __init__(self, env, group_of: Mapping[str, str] | None = None):
        if not hasattr(env, "possible_agents") or not callable(getattr(env, "observation_space", None)):
            raise TypeError(
                f"Expected a PettingZoo ParallelEnv (with possible_agents and observation_space(agent)), "
                f"got {type(env).__name__}"
            )
        self.env = env
        self.agent_groups = AgentGroups.from_parallel_env(env, group_of=group_of)
        groups = self.agent_groups
        self.agents = list(groups.agents)
        self.n_agents = groups.n_agents
        self._obs_widths = [groups.groups[g].obs_dim for g in groups.group_index]
        self._act_widths = [groups.groups[g].action_dim for g in groups.group_index]
        self._discrete = [groups.groups[g].discrete for g in groups.group_index]
        self._uniform_obs = len(set(self._obs_widths)) == 1
        self._all_discrete = all(self._discrete)
        self._uniform_box = not any(self._discrete) and len(set(self._act_widths)) == 1
        # a wrapper that already holds the stacked positions (wrappers.AgentPositions) saves re-stacking infos
        fast = getattr(env, "agent_positions", None)
        self._positions_fn = fast if callable(fast) else None
        # a raw mpe2 env reports no positions, but its simulator world holds them
        world = env.unwrapped.world if has_mpe_world(env) else None
        self._reads_world = world is not None and [agent.name for agent in world.agents] == self.agents
        self.positions: np.ndarray | None = None
        self._episode_returns = np.zeros(self.n_agents, dtype=np.float64)
        self._episode_length = 0
        self._start = time.time()

    # arrays <-> dicts -------------------------------------------------------------------------------

    def _stack_obs(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        try:
            if self._uniform_obs:
                return np.array([obs[a] for a in self.agents], dtype=np.float32)
            out = np.zeros((self.n_agents, self.agent_groups.obs_max), dtype=np.float32)
            for i, (agent, width) in enumerate(zip(self.agents, self._obs_widths)):
                out[i, :width] = obs[agent]
            return out
        except KeyError:
            missing = [a for a in self.agents if a not in obs]
            raise ValueError(
                f"Agents {missing} left the episode before the others (got observations only for "
                f"{sorted(obs)}). Every agent must act until the episode ends: wrap the env with "
                "supersuit.black_death_v3 to keep finished agents with zero observations."
            ) from None

    def _read_positions(self, infos: Mapping[str, Mapping[str, Any]]) -> np.ndarray | None:
        if self._positions_fn is not None:
            return self._positions_fn()
        if self._reads_world and POSITION_KEY not in infos.get(self.agents[0], {}):
            # checked, not caught: a raw mpe2 env would otherwise raise and catch at every step
            return np.array([agent.state.p_pos for agent in self.env.unwrapped.world.agents], dtype=np.float64)
        try:
            return np.stack([infos[a][POSITION_KEY] for a in self.agents]).astype(np.float64, copy=False)
        except KeyError:
            return None

    def action_dict(self, actions: np.ndarray) -> dict[str, Any]:
        """The PettingZoo action dict for one env's slice of stacked actions."""
        if self._all_discrete:
            return dict(zip(self.agents, np.asarray(actions).reshape(self.n_agents).tolist()))
        if self._uniform_box:
            return dict(zip(self.agents, np.asarray(actions, dtype=np.float32)))
        out = {}
        for agent, row, width, discrete in zip(self.agents, actions, self._act_widths, self._discrete):
            out[agent] = int(row[0]) if discrete else np.asarray(row[:width], dtype=np.float32)
        return out

    # the environment loop ---------------------------------------------------------------------------

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        obs, infos = self.env.reset(seed=seed, options=options)
        self.positions = self._read_positions(infos)
        self._episode_returns[:] = 0.0
        self._episode_length = 0
        return self._stack_obs(obs), {"agent_infos": infos}

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool, dict]:
        obs, rewards, terminations, truncations, infos = self.env.step(self.action_dict(actions))
        stacked = self._stack_obs(obs)
        reward = np.array([rewards[a] for a in self.agents], dtype=np.float32)
        terminated = np.array([bool(terminations.get(a, False)) for a in self.agents])
        truncated = np.array([bool(truncations.get(a, False)) for a in self.agents]) & ~terminated
        self.positions = self._read_positions(infos)
        self._episode_returns += reward
        self._episode_length += 1
        info: dict[str, Any] = {"terminated": terminated, "truncated": truncated, "agent_infos": infos}
        ended = terminated | truncated
        done = bool(ended.all())
        if not done and ended.any():
            finished = [a for a, e in zip(self.agents, ended) if e]
            raise ValueError(
                f"Agents {finished} finished the episode before the others. Every agent must act until "
                "the episode ends: wrap the env with supersuit.black_death_v3."
            )
        if done:
            # SB3's keys: the true last observation, and whether a time limit (not a terminal state) ended it
            info["terminal_observation"] = stacked
            info["TimeLimit.truncated"] = bool(truncated.any() and not terminated.any())
            info["final_positions"] = self.positions
            info["episode"] = {
                "r": float(self._episode_returns.sum()),
                "l": self._episode_length,
                "t": round(time.time() - self._start, 6),
                "agent_returns": self._episode_returns.copy(),
                "group_returns": {g.name: float(self._episode_returns[g.indices].sum()) for g in self.agent_groups},
            }
            stacked, reset_info = self.reset()
            info["reset_info"] = reset_info
        return stacked, reward, done, info

    def close(self) -> None:
        self.env.close()


class MultiAgentVecEnv(VecEnv):
    """SB3's ``VecEnv`` for many agents: stacked arrays with the agent axis second (see the module doc).

    ``observation_space`` is a ``Box`` of shape ``[n_agents, obs_max]``; ``action_space`` is a
    ``MultiDiscrete`` over agents when every agent is ``Discrete``, else a ``Box`` ``[n_agents, action_max]``.
    """

    agent_groups: AgentGroups

    steps_asynchronously = False
    """Whether the step started by ``step_async`` computes while the caller goes on, until ``step_wait`` (copies
    in worker processes, a jitted step dispatched to JAX): work given to :meth:`while_stepping` then overlaps it."""

    def __init__(self, num_envs: int, agent_groups: AgentGroups):
        self.agent_groups = agent_groups
        observation_space, action_space = stacked_spaces(agent_groups)
        super().__init__(num_envs, observation_space, action_space)
        self.has_positions = False
        self._while_stepping: Callable[[], None] | None = None

    def while_stepping(self, work: Callable[[], None] | None) -> None:
        """Run ``work()`` once, during the next step: after ``step_async`` has started it, before ``step_wait``
        waits for it (where :attr:`steps_asynchronously`, the two overlap). ``None`` cancels work not yet run.

        If ``work`` raises, the step's ``step_wait`` raises that error; the env stays usable.
        """
        if work is not None and not callable(work):
            raise TypeError(f"while_stepping takes a callable or None, got {type(work).__name__}")
        self._while_stepping = work

    def _run_while_stepping(self) -> None:
        """Run (and forget) the work given to :meth:`while_stepping`, if any: each backend's ``step_wait`` calls
        this before it waits for the step."""
        work = getattr(self, "_while_stepping", None)
        if work is not None:
            self._while_stepping = None
            work()

    @property
    def possible_agents(self) -> list[str]:
        return list(self.agent_groups.agents)

    @property
    def n_agents(self) -> int:
        return self.agent_groups.n_agents

    def positions(self) -> np.ndarray:
        """Agent positions at the current state, ``[n_envs, n_agents, d]``.

        :raises ValueError: if the environment does not report positions
        """
        positions = self._positions()
        if positions is None:
            raise _no_positions_error(self.agent_groups.agents[0])
        return positions

    def _positions(self) -> np.ndarray | None:
        raise NotImplementedError

    def check_actions(self, actions: np.ndarray) -> np.ndarray:
        actions = np.asarray(actions)
        expected = (self.num_envs, *self.action_space.shape)
        if actions.shape != expected:
            raise ValueError(f"Expected actions of shape {expected}, got {actions.shape}")
        return actions

    def _seeds_for(self, seed: int | None) -> list[int | None]:
        if seed is not None:
            return [seed + i for i in range(self.num_envs)]
        return list(self._seeds)

    def step(self, actions: np.ndarray):
        self.step_async(actions)
        return self.step_wait()

    _VEC_STATE = ("_seeds", "_options", "has_positions", "reset_infos")

    def get_env_state(self) -> dict[str, Any]:
        """The state of every copy mid-episode (see :mod:`sb3_maddpgk.common.env_state`), for an exact resume.

        :raises TypeError: if a copy cannot give its state
        """
        return {
            "agents": list(self.agent_groups.agents),
            "vec": {name: getattr(self, name, None) for name in self._VEC_STATE},
            "copies": self._capture_copies(),
        }

    def set_env_state(self, state: dict[str, Any]) -> None:
        """Put back a :meth:`get_env_state` of an env made the same way: each copy goes on from where it was.

        :raises ValueError: if the state is of another number of copies or other environments
        """
        copies = state.get("copies") if isinstance(state, dict) else None
        if not isinstance(copies, list) or len(copies) != self.num_envs:
            found = len(copies) if isinstance(copies, list) else type(state).__name__
            raise ValueError(f"The saved environment state holds {found} copies, this env has {self.num_envs}")
        if state.get("agents") != list(self.agent_groups.agents):
            raise ValueError(
                f"The saved environment state is of the agents {state.get('agents')}, "
                f"this env has {list(self.agent_groups.agents)}"
            )
        self._restore_copies(copies)
        for name, value in state["vec"].items():
            setattr(self, name, value)

    def _capture_copies(self) -> list[list[dict[str, Any]]]:
        raise NotImplementedError(f"{type(self).__name__} cannot save the state of its environments")

    def _restore_copies(self, copies: list[list[dict[str, Any]]]) -> None:
        raise NotImplementedError(f"{type(self).__name__} cannot restore the state of its environments")

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        return [self._is_wrapped(env, wrapper_class) for env in self.get_attr("env", indices)]

    @staticmethod
    def _is_wrapped(env, wrapper_class: type) -> bool:
        while env is not None:
            if isinstance(env, wrapper_class):
                return True
            env = getattr(env, "env", None)
        return False


def env_attr(env, name: str) -> Any:
    """An attribute of a PettingZoo env, looked up on the wrapper chain and then on ``env.unwrapped``
    (PettingZoo's parallel conversion wrappers do not forward attribute access)."""
    try:
        return getattr(env, name)
    except AttributeError:
        unwrapped = getattr(env, "unwrapped", env)
        if unwrapped is env:
            raise
        return getattr(unwrapped, name)


def _stack_step(results: Sequence[tuple]):
    if len(results) == 1:  # the common single-env case, without the cost of np.stack
        obs, rewards, done, info = results[0]
        return obs[None], rewards[None], np.array([done]), [info]
    obs, rewards, dones, infos = zip(*results)
    return np.stack(obs), np.stack(rewards), np.array(dones, dtype=bool), list(infos)


class PettingZooVecEnv(MultiAgentVecEnv):
    """``n_envs`` copies of a PettingZoo ``ParallelEnv``, stepped in this process (like SB3's ``DummyVecEnv``).

    :param env_fns: one function per copy, each returning a ``ParallelEnv`` (all with the same agents)
    :param group_of: optional agent -> group mapping
    """

    def __init__(self, env_fns: Sequence[Callable[[], Any]], group_of: Mapping[str, str] | None = None):
        if len(env_fns) == 0:
            raise ValueError("Expected at least one env function, got none")
        self.adapters = [ParallelEnvAdapter(fn(), group_of=group_of) for fn in env_fns]
        groups = self.adapters[0].agent_groups
        for i, adapter in enumerate(self.adapters[1:], start=1):
            if not groups.same_layout(adapter.agent_groups):
                raise ValueError(f"Env copy {i} has other agents or spaces than copy 0")
        super().__init__(len(env_fns), groups)
        self._actions: np.ndarray | None = None

    @property
    def envs(self) -> list:
        return [adapter.env for adapter in self.adapters]

    def reset(self, seed: int | None = None, options: dict | None = None) -> np.ndarray:
        seeds = self._seeds_for(seed)
        results = [
            adapter.reset(seed=s, options=options or self._options[i] or None)
            for i, (adapter, s) in enumerate(zip(self.adapters, seeds))
        ]
        self._reset_seeds()
        self._reset_options()
        self.reset_infos = [info for _, info in results]
        self.has_positions = self.adapters[0].positions is not None
        return np.stack([obs for obs, _ in results])

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = self.check_actions(actions)

    def step_wait(self):
        self._run_while_stepping()
        results = [adapter.step(a) for adapter, a in zip(self.adapters, self._actions)]
        return _stack_step(results)

    def _capture_copies(self) -> list[list[dict[str, Any]]]:
        return [env_state.capture(env_state.wrapper_chain(adapter)) for adapter in self.adapters]

    def _restore_copies(self, copies: list[list[dict[str, Any]]]) -> None:
        chains = [env_state.wrapper_chain(adapter) for adapter in self.adapters]
        loaded = [env_state.load(chain, copy, f"env copy {i}") for i, (chain, copy) in enumerate(zip(chains, copies))]
        for chain, attributes in zip(chains, loaded):
            env_state.write(chain, attributes)

    def _positions(self) -> np.ndarray | None:
        positions = [adapter.positions for adapter in self.adapters]
        if any(p is None for p in positions):
            return None
        return positions[0][None] if len(positions) == 1 else np.stack(positions)

    def close(self) -> None:
        for adapter in self.adapters:
            adapter.close()

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        return [env_attr(self.adapters[i].env, attr_name) for i in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        for i in self._get_indices(indices):
            setattr(self.adapters[i].env, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs):
        return [
            env_attr(self.adapters[i].env, method_name)(*method_args, **method_kwargs)
            for i in self._get_indices(indices)
        ]

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        return [self._is_wrapped(self.adapters[i].env, wrapper_class) for i in self._get_indices(indices)]

    def render(self, mode: str | None = None):
        return self.adapters[0].env.render()

    def get_images(self):
        return [adapter.env.render() for adapter in self.adapters]


class EnvWorkerError(RuntimeError):
    """An env worker of :class:`SubprocPettingZooVecEnv` failed: its env raised, its process died, or it did not
    answer in time.

    The worker's exception itself is the ``__cause__`` where it survives pickling; its traceback text is always
    kept, in the message and in :attr:`worker_traceback`.

    :param message: what happened, naming the worker, its env and the command
    :param index: the worker's index (the env copy it runs)
    :param env_name: its env's ``metadata["name"]`` (None if the worker failed before it made its env)
    :param command: the command it was answering (``"start"``, ``"reset"``, ``"step"``, ``"get_attr"``, ...)
    :param exception_type: the type name of the exception its env raised (None if it raised none)
    :param worker_traceback: the formatted traceback of that exception in the worker
    """

    def __init__(
        self,
        message: str,
        index: int,
        env_name: str | None = None,
        command: str | None = None,
        exception_type: str | None = None,
        worker_traceback: str | None = None,
    ):
        super().__init__(message)
        self.index = index
        self.env_name = env_name
        self.command = command
        self.exception_type = exception_type
        self.worker_traceback = worker_traceback

    def __reduce__(self):
        fields = (self.index, self.env_name, self.command, self.exception_type, self.worker_traceback)
        return type(self), (self.args[0], *fields)


_ENV_STATE_COMMANDS = frozenset({"start", "reset", "step"})
"""Commands whose failure leaves the env copies out of step with each other, so the vec env is shut down."""

_POLL_S = 0.1
"""Longest wait on pipes and process sentinels between checks that the workers are alive: a process forked by
a worker keeps the worker's pipe (and, with ``spawn``, its sentinel) open after the worker has died."""


def _env_name(env) -> str:
    try:
        metadata = env_attr(env, "metadata")
    except AttributeError:
        metadata = None
    name = metadata.get("name") if isinstance(metadata, Mapping) else None
    return name if isinstance(name, str) and name else type(env).__name__


def _error_payload(error: BaseException) -> tuple[str, str, str, bytes | None]:
    """What the parent needs to report an exception raised in a worker. The traceback goes as text and the
    exception as bytes that may not unpickle (a required constructor argument, a class the parent cannot
    import) or may be None (an attribute that does not pickle)."""
    try:
        pickled = pickle.dumps(error)
    except Exception:
        pickled = None
    return type(error).__qualname__, str(error), traceback.format_exc(), pickled


_PENDING_STATE: list = []
"""In a worker: the env state ``load_state`` read and ``write_state`` writes."""


def _answer(adapter: ParallelEnvAdapter, cmd: str, data) -> tuple[str, Any]:
    if cmd == "step":
        return "ok", (adapter.step(data), adapter.positions)
    if cmd == "reset":
        return "ok", (adapter.reset(seed=data[0], options=data[1]), adapter.positions)
    if cmd in ("get_attr", "env_method"):
        name = data if cmd == "get_attr" else data[0]
        try:
            attr = env_attr(adapter.env, name)
        except AttributeError as error:  # re-raised as AttributeError: VecEnv.has_attr and callers catch it
            return "missing", str(error)
        return "ok", attr if cmd == "get_attr" else attr(*data[1], **data[2])
    if cmd == "set_attr":
        setattr(adapter.env, data[0], data[1])
        return "ok", None
    if cmd == "is_wrapped":
        return "ok", MultiAgentVecEnv._is_wrapped(adapter.env, data)
    if cmd == "render":
        return "ok", adapter.env.render()
    if cmd == "get_state":
        return "ok", env_state.capture(env_state.wrapper_chain(adapter))
    if cmd == "load_state":  # read and checked, kept until write_state: every copy is checked before any changes
        state, what = data
        _PENDING_STATE.clear()
        try:
            _PENDING_STATE.append(env_state.load(env_state.wrapper_chain(adapter), state, what))
        except ValueError as error:
            return "invalid", str(error)
        return "ok", None
    if cmd == "write_state":
        env_state.write(env_state.wrapper_chain(adapter), _PENDING_STATE.pop())
        return "ok", None
    raise NotImplementedError(f"Unknown command {cmd!r}")


def _worker(remote, parent_remote, env_fn_wrapper: CloudpickleWrapper, group_of) -> None:
    parent_remote.close()
    try:
        adapter = ParallelEnvAdapter(env_fn_wrapper.var(), group_of=group_of)
        remote.send(("ok", (_env_name(adapter.env), adapter.agent_groups)))
    except Exception as error:
        remote.send(("error", _error_payload(error)))
        remote.close()
        return
    while True:
        try:
            cmd, data = remote.recv()
        except (EOFError, KeyboardInterrupt):
            break
        if cmd == "close":
            try:
                adapter.close()
            finally:
                remote.close()
            break
        try:
            remote.send(_answer(adapter, cmd, data))
        except Exception as error:  # sent back so the parent raises it naming this worker
            remote.send(("error", _error_payload(error)))


def _check_timeout(timeout: Any) -> float | None:
    if timeout is None:
        return None
    if (
        isinstance(timeout, bool)
        or not isinstance(timeout, (int, float, np.integer, np.floating))
        or not math.isfinite(timeout)
        or timeout <= 0
    ):
        raise ValueError(f"timeout must be a positive number of seconds or None (wait forever), got {timeout!r}")
    return float(timeout)


def _how_it_ended(exitcode: int | None) -> str:
    if exitcode is None:
        return "closed its end of the pipe but is still running"
    if exitcode < 0:
        try:
            return f"was killed by signal {signal.Signals(-exitcode).name}"
        except ValueError:
            return f"was killed by signal {-exitcode}"
    return f"exited with code {exitcode}"


class SubprocPettingZooVecEnv(MultiAgentVecEnv):
    """Like :class:`PettingZooVecEnv`, with each copy stepping in its own process (like SB3's ``SubprocVecEnv``).

    A worker that fails raises :class:`EnvWorkerError` at the next call that waits for it, naming the worker's
    index, its env and what happened: the exception its env raised (with the worker's traceback), how its
    process ended (exit code or signal), or, with ``timeout``, that it did not answer in time. Death is seen
    from the process itself, not only from its pipe, so a worker whose pipe outlives it (a forked child holds
    it open) is caught too. A failure in ``reset`` or ``step`` (or while making an env) shuts every worker down
    before the error is raised, and any later call raises again; an env that raises in ``get_attr``,
    ``env_method``, ``set_attr`` or ``render`` raises :class:`EnvWorkerError` and the vec env goes on. A missing
    attribute raises ``AttributeError``, as SB3's ``VecEnv.has_attr`` expects.

    :param env_fns: one function per copy, each returning a ``ParallelEnv``
    :param group_of: optional agent -> group mapping
    :param start_method: multiprocessing start method (default: ``forkserver`` where available, else ``spawn``)
    :param timeout: seconds to wait for a worker's answer to a command before raising :class:`EnvWorkerError`
        and terminating the workers; None (default) waits as long as the worker lives. Start-up, which imports
        modules and makes the env, always waits as long as the workers live.
    """

    steps_asynchronously = True  # the workers step between step_async and step_wait

    def __init__(
        self,
        env_fns: Sequence[Callable[[], Any]],
        group_of: Mapping[str, str] | None = None,
        start_method: str | None = None,
        timeout: float | None = None,
    ):
        if len(env_fns) == 0:
            raise ValueError("Expected at least one env function, got none")
        self.timeout = _check_timeout(timeout)
        if start_method is None:
            start_method = "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"
        ctx = mp.get_context(start_method)
        self.remotes, self.work_remotes = zip(*[ctx.Pipe() for _ in env_fns])
        self.processes = []
        self.env_names: list[str | None] = [None] * len(env_fns)
        self.closed = False
        self.waiting = False
        self._failure: EnvWorkerError | None = None
        self._positions_cache: list[np.ndarray | None] = [None] * len(env_fns)
        for work_remote, remote, fn in zip(self.work_remotes, self.remotes, env_fns):
            process = ctx.Process(
                target=_worker, args=(work_remote, remote, CloudpickleWrapper(fn), group_of), daemon=True
            )
            process.start()
            self.processes.append(process)
            work_remote.close()
        started = self._receive("start", range(len(env_fns)))
        self.env_names = [name for name, _ in started]
        groups = [groups for _, groups in started]
        for i, other in enumerate(groups[1:], start=1):
            if not groups[0].same_layout(other):
                self.close()
                raise ValueError(f"Env copy {i} has other agents or spaces than copy 0")
        super().__init__(len(env_fns), groups[0])

    # talking to the workers -------------------------------------------------------------------------

    def _describe(self, i: int) -> str:
        return f"Env worker {i} ({self.env_names[i] or 'its env not made yet'})"

    def _check_usable(self) -> None:
        if self._failure is not None:
            failure = self._failure
            raise EnvWorkerError(
                f"{type(self).__name__} was shut down when {self._describe(failure.index)} failed in "
                f"{failure.command!r}; make a new one. The failure: {failure.args[0].splitlines()[0]}",
                failure.index,
                failure.env_name,
                failure.command,
                failure.exception_type,
                failure.worker_traceback,
            )
        if self.closed:
            raise RuntimeError(f"{type(self).__name__} is closed; make a new one")

    def _fail(self, error: EnvWorkerError):
        """Shut every worker down, remember why, and raise ``error``."""
        self._failure = error
        self.waiting = False
        self._shut_down(grace=1.0)
        raise error from error.__cause__

    def _death(self, i: int, cmd: str) -> EnvWorkerError:
        process = self.processes[i]
        process.join(timeout=1.0)
        return EnvWorkerError(
            f"{self._describe(i)} {_how_it_ended(process.exitcode)} (pid {process.pid}) before it answered {cmd!r}; "
            "anything it printed is on stderr",
            i,
            self.env_names[i],
            cmd,
        )

    def _env_error(self, i: int, cmd: str, payload: tuple[str, str, str, bytes | None]) -> EnvWorkerError:
        type_name, message, worker_traceback, pickled = payload
        doing = "while making its env" if cmd == "start" else f"in {cmd!r}"
        error = EnvWorkerError(
            f"{self._describe(i)} raised {type_name} {doing}: {message}\n\nTraceback in the worker:\n"
            f"{worker_traceback.rstrip()}",
            i,
            self.env_names[i],
            cmd,
            type_name,
            worker_traceback,
        )
        # an exception whose class cannot be imported or rebuilt here leaves only the text above
        with contextlib.suppress(Exception):
            error.__cause__ = None if pickled is None else pickle.loads(pickled)
        error.__suppress_context__ = True
        return error

    def _send(self, indices: Sequence[int], cmd: str, data: Sequence[Any]) -> None:
        for i, item in zip(indices, data):
            try:
                self.remotes[i].send((cmd, item))
            except OSError:  # the pipe broke: the worker is gone
                self._fail(self._death(i, cmd))

    def _receive(self, cmd: str, indices: Sequence[int]) -> list[Any]:
        """One answer from each of the workers ``indices``, raising the first failure (after all answers are read,
        so that none is left in a pipe for the next command)."""
        pending = list(indices)
        answers = {}
        deadline = None if self.timeout is None or cmd == "start" else time.monotonic() + self.timeout
        while pending:
            remaining = None if deadline is None else deadline - time.monotonic()
            if remaining is not None and remaining <= 0:
                i = pending[0]
                self._fail(
                    EnvWorkerError(
                        f"{self._describe(i)} did not answer {cmd!r} within timeout={self.timeout:g} s; its "
                        f"process (pid {self.processes[i].pid}) was still running and is terminated",
                        i,
                        self.env_names[i],
                        cmd,
                    )
                )
            waitables = [self.remotes[i] for i in pending] + [self.processes[i].sentinel for i in pending]
            mp_connection.wait(waitables, timeout=_POLL_S if remaining is None else min(remaining, _POLL_S))
            for i in list(pending):
                if self.remotes[i].poll():  # an answer, even from a worker that exited after sending it
                    try:
                        answers[i] = self.remotes[i].recv()
                    except (EOFError, OSError):
                        self._fail(self._death(i, cmd))
                    pending.remove(i)
                elif not self.processes[i].is_alive():
                    self._fail(self._death(i, cmd))
        results = []
        for i in indices:
            status, payload = answers[i]
            if status == "missing":
                raise AttributeError(f"{self._describe(i)}: {payload}")
            if status == "invalid":
                raise ValueError(payload)
            if status == "error":
                error = self._env_error(i, cmd, payload)
                if cmd in _ENV_STATE_COMMANDS:
                    self._fail(error)
                raise error
            results.append(payload)
        return results

    def _call_all(self, cmd: str, data, indices: VecEnvIndices = None) -> list[Any]:
        self._check_usable()
        targets = self._get_indices(indices)
        self._send(targets, cmd, [data] * len(targets))
        return self._receive(cmd, targets)

    def _shut_down(self, grace: float) -> None:
        """Ask every worker to close, read and drop what they still send for up to ``grace`` seconds, then
        terminate (and if need be kill) the ones still running."""
        running = [i for i, process in enumerate(self.processes) if process.is_alive()]
        for i in running:
            with contextlib.suppress(OSError):
                self.remotes[i].send(("close", None))
        readable = set(running)
        deadline = time.monotonic() + grace
        while running and (remaining := deadline - time.monotonic()) > 0:
            waitables = [self.remotes[i] for i in running if i in readable]
            sentinels = [self.processes[i].sentinel for i in running]
            mp_connection.wait(waitables + sentinels, timeout=min(remaining, _POLL_S))
            for i in running:
                try:
                    while i in readable and self.remotes[i].poll():
                        self.remotes[i].recv()
                except (EOFError, OSError):
                    readable.discard(i)
            running = [i for i in running if self.processes[i].is_alive()]
        for process in self.processes:
            if process.is_alive():
                process.terminate()
                process.join(timeout=1.0)
            if process.is_alive():
                process.kill()
                process.join(timeout=1.0)
        for remote in self.remotes:
            remote.close()
        self.closed = True

    def _get_indices(self, indices: VecEnvIndices) -> list[int]:
        if indices is None:
            return list(range(len(self.remotes)))
        if isinstance(indices, int):
            return [indices]
        return list(indices)

    # the VecEnv interface ---------------------------------------------------------------------------

    def reset(self, seed: int | None = None, options: dict | None = None) -> np.ndarray:
        self._check_usable()
        seeds = self._seeds_for(seed)
        indices = range(self.num_envs)
        self._send(indices, "reset", [(s, options or self._options[i] or None) for i, s in enumerate(seeds)])
        results = self._receive("reset", indices)
        self._reset_seeds()
        self._reset_options()
        self._positions_cache = [positions for _, positions in results]
        self.reset_infos = [info for (_, info), _ in results]
        self.has_positions = self._positions_cache[0] is not None
        return np.stack([obs for (obs, _), _ in results])

    def step_async(self, actions: np.ndarray) -> None:
        self._check_usable()
        actions = self.check_actions(actions)
        self._send(range(self.num_envs), "step", actions)
        self.waiting = True

    def step_wait(self):
        self._check_usable()
        try:
            self._run_while_stepping()  # while the workers step
        finally:
            self.waiting = False
            results = self._receive("step", range(self.num_envs))
            self._positions_cache = [positions for _, positions in results]
        return _stack_step([step for step, _ in results])

    def _positions(self) -> np.ndarray | None:
        self._check_usable()
        if any(p is None for p in self._positions_cache):
            return None
        return np.stack(self._positions_cache)

    def close(self) -> None:
        """Close every env and end the workers: those that have not ended within 10 s are terminated. Closing a
        closed (or shut down) vec env does nothing."""
        if self.closed:
            return
        self.waiting = False
        self._shut_down(grace=10.0)

    def _capture_copies(self) -> list[list[dict[str, Any]]]:
        return self._call_all("get_state", None)

    def _restore_copies(self, copies: list[list[dict[str, Any]]]) -> None:
        self._check_usable()
        targets = self._get_indices(None)
        self._send(targets, "load_state", [(copy, f"env copy {i}") for i, copy in zip(targets, copies)])
        self._receive("load_state", targets)
        self._call_all("write_state", None)

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        return self._call_all("get_attr", attr_name, indices)

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        self._call_all("set_attr", (attr_name, value), indices)

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs):
        return self._call_all("env_method", (method_name, method_args, method_kwargs), indices)

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        return self._call_all("is_wrapped", wrapper_class, indices)

    def render(self, mode: str | None = None):
        return self._call_all("render", None, [0])[0]

    def get_images(self):
        return self._call_all("render", None)


class TeamReward(VecEnvWrapper):
    """A multi-agent vec env with one reward per env copy, the sum over its agents (the team reward), so that
    SB3's ``evaluate_policy``, ``EvalCallback`` and the callbacks after it run on it unchanged.

    Observations, actions, episode ends (one per copy) and infos are the wrapped env's; each info also holds
    the per-agent rewards under ``"agent_rewards"``, and ``info["episode"]`` keeps the per-agent and per-group
    returns. Positions and the agent groups are the wrapped env's too.

    Example: ``EvalCallback(TeamReward(make_mpe_env("simple_spread_v4", seed=1000)), eval_freq=5000)``.

    :param venv: a :class:`MultiAgentVecEnv`
    """

    def __init__(self, venv: MultiAgentVecEnv):
        if not isinstance(venv, MultiAgentVecEnv):
            raise TypeError(f"TeamReward wraps a sb3_maddpgk MultiAgentVecEnv, got {type(venv).__name__}")
        super().__init__(venv)
        self.agent_groups = venv.agent_groups

    def reset(self) -> np.ndarray:
        return self.venv.reset()

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        # new dicts: a vec env may hand out read-only infos, shared between its steps
        infos = [{**info, "agent_rewards": agent_rewards} for info, agent_rewards in zip(infos, rewards)]
        return obs, rewards.sum(axis=1, dtype=np.float32), dones, infos

    def positions(self) -> np.ndarray:
        return self.venv.positions()

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        # The multi-agent vec env records Monitor's episode info itself ("r": the team return, "l", "t"), so
        # evaluate_policy reads returns from it, as from a Monitor-wrapped env.
        if wrapper_class is Monitor:
            return [True] * len(self.venv._get_indices(indices))
        return self.venv.env_is_wrapped(wrapper_class, indices)


def as_multi_agent_vec_env(env: Any) -> MultiAgentVecEnv:
    """The multi-agent vec env for ``env``: itself, or a PettingZoo ``ParallelEnv`` wrapped in-process.

    :raises TypeError: for anything else (a Gymnasium env, an env id string, an SB3 ``VecEnv``)
    """
    if isinstance(env, MultiAgentVecEnv):
        return env
    if isinstance(env, TeamReward):
        raise TypeError(
            "TeamReward sums the agents' rewards for SB3's evaluation; train on the multi-agent vec env it wraps "
            "(env.venv), which keeps one reward per agent"
        )
    if isinstance(env, str):
        raise TypeError(f"env={env!r}: pass an environment, not its name; for MPE use wrappers.make_mpe_env({env!r})")
    if hasattr(env, "possible_agents") and callable(getattr(env, "observation_space", None)):
        if not callable(getattr(env, "step", None)) or hasattr(env, "agent_selection"):
            raise TypeError(f"{type(env).__name__} looks like a PettingZoo AEC env: pass its parallel_env() instead")
        return PettingZooVecEnv([lambda: env])
    raise TypeError(f"env must be a sb3_maddpgk MultiAgentVecEnv or a PettingZoo ParallelEnv, got {type(env).__name__}")
