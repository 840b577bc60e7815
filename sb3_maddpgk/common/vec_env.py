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
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env.base_vec_env import CloudpickleWrapper, VecEnv, VecEnvIndices, VecEnvWrapper

from sb3_maddpgk.common import env_state
from sb3_maddpgk.common.agent_groups import AgentGroups, stacked_spaces

POSITION_KEY = "position"
"""Key of an agent's position in its per-step info (set by ``wrappers.AgentPositions``)."""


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

    def __init__(self, num_envs: int, agent_groups: AgentGroups):
        self.agent_groups = agent_groups
        observation_space, action_space = stacked_spaces(agent_groups)
        super().__init__(num_envs, observation_space, action_space)
        self.has_positions = False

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

        :raises TypeError: if a copy's state cannot be pickled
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

    def _capture_copies(self) -> list[bytes]:
        raise NotImplementedError(f"{type(self).__name__} cannot save the state of its environments")

    def _restore_copies(self, copies: list[bytes]) -> None:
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
        results = [adapter.step(a) for adapter, a in zip(self.adapters, self._actions)]
        return _stack_step(results)

    def _capture_copies(self) -> list[bytes]:
        return [env_state.capture(env_state.wrapper_chain(adapter)) for adapter in self.adapters]

    def _restore_copies(self, copies: list[bytes]) -> None:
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


def _worker(remote, parent_remote, env_fn_wrapper: CloudpickleWrapper, group_of) -> None:
    parent_remote.close()
    adapter = ParallelEnvAdapter(env_fn_wrapper.var(), group_of=group_of)
    while True:
        try:
            cmd, data = remote.recv()
        except (EOFError, KeyboardInterrupt):
            break
        try:
            if cmd == "step":
                remote.send(("ok", (adapter.step(data), adapter.positions)))
            elif cmd == "reset":
                remote.send(("ok", (adapter.reset(seed=data[0], options=data[1]), adapter.positions)))
            elif cmd == "groups":
                remote.send(("ok", adapter.agent_groups))
            elif cmd == "env_method":
                remote.send(("ok", env_attr(adapter.env, data[0])(*data[1], **data[2])))
            elif cmd == "get_attr":
                remote.send(("ok", env_attr(adapter.env, data)))
            elif cmd == "set_attr":
                setattr(adapter.env, data[0], data[1])
                remote.send(("ok", None))
            elif cmd == "is_wrapped":
                remote.send(("ok", MultiAgentVecEnv._is_wrapped(adapter.env, data)))
            elif cmd == "render":
                remote.send(("ok", adapter.env.render()))
            elif cmd == "close":
                adapter.close()
                remote.close()
                break
            else:
                raise NotImplementedError(f"Unknown command {cmd!r}")
        except Exception as error:  # sent back so the parent raises it with the worker's message
            remote.send(("error", error))


class SubprocPettingZooVecEnv(MultiAgentVecEnv):
    """Like :class:`PettingZooVecEnv`, with each copy stepping in its own process (like SB3's ``SubprocVecEnv``).

    :param env_fns: one function per copy, each returning a ``ParallelEnv``
    :param group_of: optional agent -> group mapping
    :param start_method: multiprocessing start method (default: ``forkserver`` where available, else ``spawn``)
    """

    def __init__(
        self,
        env_fns: Sequence[Callable[[], Any]],
        group_of: Mapping[str, str] | None = None,
        start_method: str | None = None,
    ):
        if len(env_fns) == 0:
            raise ValueError("Expected at least one env function, got none")
        if start_method is None:
            start_method = "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"
        ctx = mp.get_context(start_method)
        self.remotes, self.work_remotes = zip(*[ctx.Pipe() for _ in env_fns])
        self.processes = []
        for work_remote, remote, fn in zip(self.work_remotes, self.remotes, env_fns):
            process = ctx.Process(
                target=_worker, args=(work_remote, remote, CloudpickleWrapper(fn), group_of), daemon=True
            )
            process.start()
            self.processes.append(process)
            work_remote.close()
        self.closed = False
        self.waiting = False
        self._positions_cache: list[np.ndarray | None] = [None] * len(env_fns)
        groups = self._call_all("groups", None)
        for i, other in enumerate(groups[1:], start=1):
            if not groups[0].same_layout(other):
                raise ValueError(f"Env copy {i} has other agents or spaces than copy 0")
        super().__init__(len(env_fns), groups[0])

    def _receive_all(self, remotes) -> list[Any]:
        """Read one answer from each remote, then raise the first worker error (so no answer is left unread)."""
        answers = []
        for remote in remotes:
            try:
                answers.append(remote.recv())
            except (EOFError, ConnectionError) as error:
                raise RuntimeError(
                    f"A worker process of {type(self).__name__} died ({error!r}); its traceback is above"
                ) from error
        for status, payload in answers:
            if status == "error":
                raise payload
        return [payload for _, payload in answers]

    def _call_all(self, cmd: str, data, indices: VecEnvIndices = None) -> list[Any]:
        targets = [self.remotes[i] for i in self._get_indices(indices)] if indices is not None else self.remotes
        for remote in targets:
            remote.send((cmd, data))
        return self._receive_all(targets)

    def _get_indices(self, indices: VecEnvIndices) -> list[int]:
        if indices is None:
            return list(range(len(self.remotes)))
        if isinstance(indices, int):
            return [indices]
        return list(indices)

    def reset(self, seed: int | None = None, options: dict | None = None) -> np.ndarray:
        seeds = self._seeds_for(seed)
        for i, (remote, s) in enumerate(zip(self.remotes, seeds)):
            remote.send(("reset", (s, options or self._options[i] or None)))
        results = self._receive_all(self.remotes)
        self._reset_seeds()
        self._reset_options()
        self._positions_cache = [positions for _, positions in results]
        self.reset_infos = [info for (_, info), _ in results]
        self.has_positions = self._positions_cache[0] is not None
        return np.stack([obs for (obs, _), _ in results])

    def step_async(self, actions: np.ndarray) -> None:
        actions = self.check_actions(actions)
        for remote, action in zip(self.remotes, actions):
            remote.send(("step", action))
        self.waiting = True

    def step_wait(self):
        self.waiting = False
        results = self._receive_all(self.remotes)
        self._positions_cache = [positions for _, positions in results]
        return _stack_step([step for step, _ in results])

    def _positions(self) -> np.ndarray | None:
        if any(p is None for p in self._positions_cache):
            return None
        return np.stack(self._positions_cache)

    def close(self) -> None:
        if self.closed:
            return
        if self.waiting:
            for remote in self.remotes:
                remote.recv()
        for remote in self.remotes:
            with contextlib.suppress(BrokenPipeError, EOFError):
                remote.send(("close", None))
        for process in self.processes:
            process.join(timeout=10)
        self.closed = True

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
        for info, agent_rewards in zip(infos, rewards):
            info["agent_rewards"] = agent_rewards
        return obs, rewards.sum(axis=1, dtype=np.float32), dones, infos

    def positions(self) -> np.ndarray:
        return self.venv.positions()

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        # The multi-agent vec env records Monitor's episode info itself ("r": the team return, "l", "t"), so
        # evaluate_policy reads returns from it, as from a Monitor-wrapped env.
        if wrapper_class is Monitor:
            return [True] * len(self.venv._get_indices(indices))
        return self.venv.env_is_wrapped(wrapper_class, indices)
