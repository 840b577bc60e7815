"""VMAS (Vectorized Multi-Agent Simulator) as a multi-agent vec env: every copy stepped in one batch of tensors.

    from wrappers import make_vmas_env

    env = make_vmas_env("simple_spread", n_envs=1024, N=3)           # or device="cuda"
    model = MADDPGK("MlpPolicy", env, k=2)

VMAS simulates all ``n_envs`` copies of a scenario as one batch of torch tensors, on the CPU or a GPU. The vec
env here keeps that batch whole: stepping, observation stacking, rewards, episode ends, positions and
episode statistics are tensor operations over all copies (a loop runs over agents only, as VMAS's own API is
per agent), and the arrays handed to the algorithm are numpy views of those tensors (on the CPU, no copy; on
a GPU, one copy per array). See ``docs/vmas.md`` for how VMAS's MPE scenarios differ from mpe2's.
"""

from __future__ import annotations

import contextlib
import difflib
import time
import types
import warnings
from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices

from sb3_maddpgk.common.agent_groups import AgentGroups
from sb3_maddpgk.common.checks import check_int
from sb3_maddpgk.common.vec_env import MultiAgentVecEnv

INSTALL_HINT = 'pip install "sb3-maddpgk[vmas]"'

MPE_ALIASES: dict[str, dict[str, str]] = {
    "simple_spread": {"N": "n_agents"},
    "simple_adversary": {"N": "n_agents"},
    "simple_tag": {"num_good": "num_good_agents", "num_obstacles": "num_landmarks"},
}
"""mpe2's argument names that :func:`make_vmas_env` accepts for VMAS's MPE scenarios, and VMAS's name for each.
simple_adversary's ``N`` counts good agents, as in mpe2 (VMAS's ``n_agents`` counts the adversary too)."""

_COUNT_KWARGS = {
    "N": 1,
    "n_agents": 1,
    "n_adversaries": 1,
    "num_good": 1,
    "num_good_agents": 1,
    "num_adversaries": 1,
    "num_obstacles": 0,
    "num_landmarks": 0,
}
"""Integer scenario arguments and their least valid value."""


def _import_vmas():
    try:
        import vmas
    except ImportError as error:
        raise ImportError(f"make_vmas_env needs VMAS, which is not installed: {INSTALL_HINT}") from error
    return vmas


def vmas_scenarios() -> list[str]:
    """Names of the scenarios the installed VMAS has (its own, its MPE ports and its debug scenarios)."""
    vmas = _import_vmas()
    return sorted({*vmas.scenarios, *vmas.mpe_scenarios, *vmas.debug_scenarios})


def _check_scenario(scenario: Any):
    """The scenario name, or a VMAS ``BaseScenario`` instance as given."""
    if not isinstance(scenario, str):
        from vmas.simulator.scenario import BaseScenario

        if isinstance(scenario, BaseScenario):
            return scenario
        raise TypeError(
            f"scenario must be a VMAS scenario name such as 'simple_spread' or a vmas BaseScenario, got {scenario!r}"
        )
    known = vmas_scenarios()
    if scenario not in known:
        close = difflib.get_close_matches(scenario, known, n=3, cutoff=0.6)
        hint = f"; did you mean {', '.join(repr(c) for c in close)}?" if close else f"; VMAS has {known}"
        raise ValueError(f"Unknown VMAS scenario {scenario!r}{hint}")
    return scenario


def _scenario_kwargs(scenario: str, kwargs: Mapping[str, Any]) -> dict[str, Any]:
    """The scenario's own arguments, with mpe2's names translated to VMAS's (see :data:`MPE_ALIASES`)."""
    for key, value in kwargs.items():
        if key in _COUNT_KWARGS:
            check_int(f"{scenario}: {key}", value, _COUNT_KWARGS[key])
    out = dict(kwargs)
    for mpe_name, vmas_name in MPE_ALIASES.get(scenario, {}).items():
        if mpe_name in out:
            if vmas_name in out:
                raise ValueError(
                    f"{scenario}: pass {mpe_name!r} (mpe2's name) or {vmas_name!r} (VMAS's), not both; got "
                    f"{mpe_name}={out[mpe_name]!r} and {vmas_name}={out[vmas_name]!r}"
                )
            value = out.pop(mpe_name)
            if scenario == "simple_adversary":  # mpe2's N good agents, plus the adversaries
                value = value + out.get("n_adversaries", 1)
            out[vmas_name] = value
    return out


def _check_device(device: Any) -> th.device:
    try:
        device = th.device(device)
    except (RuntimeError, TypeError):
        raise ValueError(f"device must be a torch device such as 'cpu' or 'cuda', got {device!r}") from None
    if device.type == "cuda" and not th.cuda.is_available():
        raise ValueError(f"device={str(device)!r} was asked for, but torch sees no CUDA device")
    return device


def _gymnasium_space(space) -> spaces.Space:
    """VMAS's ``gym`` space as the Gymnasium space the agent groups take."""
    kind = type(space).__name__
    if kind == "Discrete":
        return spaces.Discrete(int(space.n))
    if kind == "Box":
        return spaces.Box(
            np.asarray(space.low, np.float32), np.asarray(space.high, np.float32), shape=space.shape, dtype=np.float32
        )
    raise TypeError(f"VMAS space {space!r} is not supported: expected Discrete or Box")


class VmasVecEnv(MultiAgentVecEnv):
    """All copies of one VMAS scenario as a :class:`MultiAgentVecEnv` (see the module doc and :func:`make_vmas_env`).

    :param env: a ``vmas.simulator.environment.Environment`` made with ``terminated_truncated=True`` and list
        (not dict) spaces
    :param group_of: optional agent -> group mapping; by default adversaries (VMAS's ``agent.adversary``) form one
        group and the other agents another, named as mpe2 names them (``adversary``, ``agent``)
    """

    def __init__(self, env, group_of: Mapping[str, str] | None = None):
        self.env = env
        self.agents_vmas = list(env.agents)
        names = [agent.name for agent in self.agents_vmas]
        default = {a.name: ("adversary" if getattr(a, "adversary", False) else "agent") for a in self.agents_vmas}
        groups = AgentGroups.from_spaces(
            names,
            {n: _gymnasium_space(s) for n, s in zip(names, env.observation_space.spaces)},
            {n: _gymnasium_space(s) for n, s in zip(names, env.action_space.spaces)},
            group_of={**default, **dict(group_of or {})},
        )
        super().__init__(int(env.num_envs), groups)
        self.device = env.device
        self.continuous_actions = bool(env.continuous_actions)
        self.max_steps = env.max_steps
        n, E = groups.n_agents, self.num_envs
        self._obs_widths = [groups.groups[g].obs_dim for g in groups.group_index]
        self._act_widths = [groups.groups[g].action_dim for g in groups.group_index]
        self._uniform_obs = len(set(self._obs_widths)) == 1
        # each VMAS env copy's randomness is its own stream, not the one VMAS shares between all its environments
        self._random_state = list(type(env).vmas_random_state)
        self._returns = th.zeros(E, n, dtype=th.float64, device=self.device)
        self._lengths = th.zeros(E, dtype=th.int64, device=self.device)
        self._start = time.time()
        self._no_agent_infos = types.MappingProxyType({a: types.MappingProxyType({}) for a in names})
        self._actions: th.Tensor | None = None
        self._never = np.zeros(n, dtype=bool)
        self._never.setflags(write=False)
        self.has_positions = True
        self.reset_infos = [{} for _ in range(E)]

    # randomness ------------------------------------------------------------------------------------------

    @contextlib.contextmanager
    def _own_random_state(self) -> Iterator[None]:
        """Run VMAS with this env's random stream in the slot its ``local_seed`` decorator reads and writes."""
        shared = type(self.env).vmas_random_state
        saved = list(shared)
        shared[:] = self._random_state
        try:
            yield
        finally:
            self._random_state = list(shared)
            shared[:] = saved

    # tensors -> arrays ------------------------------------------------------------------------------------

    def _to_numpy(self, tensor: th.Tensor) -> np.ndarray:
        return tensor.numpy() if tensor.device.type == "cpu" else tensor.cpu().numpy()

    def _stack_obs(self, obs: list[th.Tensor]) -> th.Tensor:
        if self._uniform_obs:
            return th.stack(obs, dim=1).to(th.float32)
        out = th.zeros(self.num_envs, self.n_agents, self.agent_groups.obs_max, device=self.device)
        for i, (o, width) in enumerate(zip(obs, self._obs_widths)):
            out[:, i, :width] = o
        return out

    def _positions_tensor(self) -> th.Tensor:
        return th.stack([agent.state.pos for agent in self.agents_vmas], dim=1)

    def _positions(self) -> np.ndarray:
        return self._to_numpy(self._positions_tensor())

    def _observations(self) -> th.Tensor:
        return self._stack_obs(self.env.get_from_scenario(True, False, False, False, dict_agent_names=False)[0])

    # the vec env -------------------------------------------------------------------------------------------

    def reset(self, seed: int | None = None, options: dict | None = None) -> np.ndarray:
        """Reset every copy in one vectorized reset; with a seed (or one given to :meth:`seed`), reseed first.

        :param seed: seeds VMAS's random stream for this env (all copies draw from it)
        """
        if seed is None:
            seed = self._seeds[0] if self._seeds and self._seeds[0] is not None else None
        with self._own_random_state():
            obs = self.env.reset(seed=seed)
        self._reset_seeds()
        self._reset_options()
        self._returns.zero_()
        self._lengths.zero_()
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return self._to_numpy(self._stack_obs(obs))

    def step_async(self, actions: np.ndarray) -> None:
        actions = self.check_actions(actions)
        tensor = th.as_tensor(actions, device=self.device)
        self._actions = tensor.to(th.float32) if self.continuous_actions else tensor.to(th.int64)

    def _agent_actions(self, actions: th.Tensor) -> list[th.Tensor]:
        if not self.continuous_actions:  # VMAS makes every agent discrete or none: [n_envs, n_agents] integers
            return [actions[:, i] for i in range(self.n_agents)]
        return [actions[:, i, :width] for i, width in enumerate(self._act_widths)]

    def step_wait(self):
        self._run_while_stepping()
        with self._own_random_state():
            obs, rewards, terminated, truncated, agent_infos = self.env.step(self._agent_actions(self._actions))
        obs_t = self._stack_obs(obs)
        reward_t = th.stack(rewards, dim=1).to(th.float32)
        terminated = terminated.to(th.bool)
        truncated = truncated.to(th.bool) & ~terminated
        done_t = terminated | truncated
        self._returns += reward_t
        self._lengths += 1
        dones = self._to_numpy(done_t)
        rewards_np = self._to_numpy(reward_t)
        copy_infos = self._agent_infos(agent_infos)
        if not dones.any():  # most steps: every copy's flags are the same all-False (read-only) array
            never = self._never
            infos: list[dict[str, Any]] = [
                {"terminated": never, "truncated": never, "agent_infos": copy_infos[e]} for e in range(self.num_envs)
            ]
            return self._to_numpy(obs_t), rewards_np, dones, infos
        n = self.n_agents
        term = self._to_numpy(terminated[:, None].expand(-1, n).contiguous())
        trunc = self._to_numpy(truncated[:, None].expand(-1, n).contiguous())
        infos = [
            {"terminated": term[e], "truncated": trunc[e], "agent_infos": copy_infos[e]} for e in range(self.num_envs)
        ]
        # the true last state of the finished copies, before they are reset
        final_obs = self._to_numpy(obs_t)
        final_positions = self._positions()
        finished = th.nonzero(done_t).flatten()
        returns, lengths = self._to_numpy(self._returns[finished]), self._to_numpy(self._lengths[finished])
        with self._own_random_state():
            if len(finished) == self.num_envs:
                self.env.reset(return_observations=False)
            else:
                for e in finished.tolist():
                    self.env.reset_at(e, return_observations=False)
        self._returns[finished] = 0.0
        self._lengths[finished] = 0
        new_obs = self._observations()
        now = round(time.time() - self._start, 6)
        groups = [(g.name, g.indices) for g in self.agent_groups]
        for j, e in enumerate(self._to_numpy(finished).tolist()):
            info = infos[e]
            info["terminal_observation"] = final_obs[e]
            info["TimeLimit.truncated"] = bool(trunc[e].any() and not term[e].any())
            info["final_positions"] = final_positions[e]
            info["episode"] = {
                "r": float(returns[j].sum()),
                "l": int(lengths[j]),
                "t": now,
                "agent_returns": returns[j],
                "group_returns": {name: float(returns[j][idx].sum()) for name, idx in groups},
            }
        return self._to_numpy(new_obs), rewards_np, dones, infos

    def _agent_infos(self, agent_infos: list[dict[str, th.Tensor]]) -> list[Mapping[str, Mapping[str, Any]]]:
        """VMAS's per-agent infos for each copy: one shared, read-only empty mapping where the scenario reports
        none (simple_spread and most others), else copy e's rows of the batched arrays
        (``infos[e]["agent_infos"][agent][key]``), read when asked for."""
        if not any(agent_infos):
            return [self._no_agent_infos] * self.num_envs
        arrays = [{key: self._to_numpy(value) for key, value in info.items()} for info in agent_infos]
        return [_CopyAgentInfos(self.agent_groups.agents, arrays, e) for e in range(self.num_envs)]

    # SB3's VecEnv methods ----------------------------------------------------------------------------------

    def close(self) -> None:
        viewer = getattr(self.env, "viewer", None)
        if viewer is not None:
            viewer.close()
            self.env.viewer = None

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """The VMAS environment's attribute, once per index (one VMAS environment holds every copy)."""
        # VMAS renders on request (render(mode=...)) and has no render_mode of its own
        value = getattr(self.env, attr_name, None) if attr_name == "render_mode" else getattr(self.env, attr_name)
        return [value] * len(self._get_indices(indices))

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set an attribute of the VMAS environment (shared by every copy)."""
        setattr(self.env, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs):
        """Call a method of the VMAS environment once; its result is returned once per index."""
        result = getattr(self.env, method_name)(*method_args, **method_kwargs)
        return [result] * len(self._get_indices(indices))

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        return [False] * len(self._get_indices(indices))

    def render(self, mode: str | None = None):
        return self.env.render(mode=mode or "rgb_array")

    def get_images(self):
        return [self.env.render(mode="rgb_array", env_index=e) for e in range(self.num_envs)]


class _CopyAgentInfos(Mapping):
    """Copy ``e``'s per-agent infos, read from the batched arrays only when asked for."""

    def __init__(self, names: tuple[str, ...], arrays: list[dict[str, np.ndarray]], e: int):
        self._names = names
        self._arrays = arrays
        self._e = e

    def __getitem__(self, agent: str) -> dict[str, np.ndarray]:
        return {key: value[self._e] for key, value in self._arrays[self._names.index(agent)].items()}

    def __iter__(self):
        return iter(self._names)

    def __len__(self):
        return len(self._names)


def make_vmas_env(
    scenario: str,
    n_envs: int = 1,
    device: str | th.device = "cpu",
    seed: int | None = None,
    continuous_actions: bool = False,
    max_cycles: int | None = 25,
    group_of: Mapping[str, str] | None = None,
    **kwargs,
) -> VmasVecEnv:
    """``n_envs`` copies of a VMAS scenario, simulated together as one batch of tensors, as a multi-agent vec env.

    Example: ``make_vmas_env("simple_spread", n_envs=1024, N=3)``; the same interface as
    :func:`wrappers.make_mpe_env`'s result, so ``MADDPGK``, ``MADDPG`` and ``IDDPG`` train on it unchanged.

    :param scenario: a VMAS scenario name (``"simple_spread"``, ``"simple_tag"``, ``"navigation"``, ...; see
        :func:`vmas_scenarios`), or an instance of a ``vmas.simulator.scenario.BaseScenario`` subclass
    :param n_envs: number of copies (VMAS's ``num_envs``)
    :param device: where VMAS simulates (``"cpu"``, ``"cuda"``); the arrays handed to the algorithm are numpy
    :param seed: seeds this env's random stream (every copy draws from it), so the same seed gives the same
        episodes
    :param continuous_actions: ``Box`` actions (VMAS's force in ``[-u_range, u_range]`` per axis) instead of
        ``Discrete`` ones (VMAS's 9 actions per 2-D agent)
    :param max_cycles: episode length, as mpe2's ``max_cycles`` (default 25, as mpe2's); it ends an episode as a
        truncation. ``None``: no time limit (episodes end only where the scenario terminates them)
    :param group_of: optional agent -> group mapping (default: adversaries and the other agents)
    :param kwargs: the scenario's own arguments, e.g. ``n_agents`` (simple_spread); for VMAS's MPE scenarios
        mpe2's names work too (see :data:`MPE_ALIASES`): ``N`` (simple_spread, simple_adversary), ``num_good``,
        ``num_adversaries``, ``num_obstacles`` (simple_tag)
    :raises ImportError: if VMAS is not installed
    :raises ValueError: for an unknown scenario (naming the closest ones), a bad count, device, seed or length,
        or an argument the scenario does not take
    """
    _import_vmas()
    scenario = _check_scenario(scenario)
    name = scenario if isinstance(scenario, str) else type(scenario).__name__
    check_int("n_envs", n_envs)
    device = _check_device(device)
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0):
        raise ValueError(f"seed must be a non-negative integer or None, got {seed!r}")
    if not isinstance(continuous_actions, bool):
        raise ValueError(f"continuous_actions must be True or False, got {continuous_actions!r}")
    check_int("max_cycles", max_cycles, allow_none=True)
    scenario_kwargs = _scenario_kwargs(name, kwargs)
    vmas = _import_vmas()
    from vmas.simulator.environment import Environment

    with warnings.catch_warnings():
        warnings.filterwarnings("error", message=r".*passed but not used by the scenario.*")
        shared = Environment.vmas_random_state
        saved = list(shared)
        try:
            env = vmas.make_env(
                scenario,
                num_envs=n_envs,
                device=device,
                continuous_actions=continuous_actions,
                max_steps=max_cycles,
                seed=None if seed is None else int(seed),
                dict_spaces=False,
                clamp_actions=True,
                terminated_truncated=True,
                **scenario_kwargs,
            )
        except UserWarning as warning:
            raise ValueError(f"{name}: {warning}".split(" This will turn")[0]) from None
        except AssertionError as error:
            raise ValueError(f"{name} rejected {scenario_kwargs}: {error}") from error
        finally:
            made_state = list(shared)
            shared[:] = saved
    venv = VmasVecEnv(env, group_of=group_of)
    venv._random_state = made_state  # the stream VMAS seeded at construction, not the one it shares
    if seed is not None:
        venv.seed(int(seed))  # the first reset reseeds: make_vmas_env(seed=s).reset() == env.reset(seed=s)
    return venv


__all__ = ["INSTALL_HINT", "MPE_ALIASES", "VmasVecEnv", "make_vmas_env", "vmas_scenarios"]
