"""mpe2's tasks on JaxMARL's MPE (JAX): every copy stepped, reset and observed in one jitted call.

    from wrappers import make_jaxmarl_env

    env = make_jaxmarl_env("simple_spread_v4", n_envs=64, N=48, num_agent_neighbors=4, num_landmark_neighbors=4)
    model = MADDPGK("MlpPolicy", env, k=4)

JaxMARL (FLAIROx, ``jaxmarl``) re-implements PettingZoo's MPE in JAX, following its code line by line. This module
takes mpe2's ids and keyword names, builds JaxMARL's environment with the same physics and rewards, and wraps all
``n_envs`` copies in one :class:`JaxMarlVecEnv`: a step is one jitted call of ``jax.vmap`` over the copies (the
actions in; the next observations, rewards, episode ends, the reset copies' first observations and the agents'
positions out), with no Python loop over copies or agents. Observations are computed here from the simulator
state, in mpe2's layout, so a policy trained on either runs on the other: full (every landmark and every other
agent in world order) or bounded by mpe2's ``num_agent_neighbors`` / ``num_landmark_neighbors`` (the nearest
ones first, zero-padded), which keeps the actor's input, the replay buffer and the critics fixed in size as N
grows. Episodes end after ``max_cycles`` steps as a truncation, as in mpe2. ``tests/test_jaxmarl.py`` holds
them to mpe2's within 1e-3 from the same state and actions.

JAX starts its own thread pool. Where this module is the first to import JAX, it sets ``XLA_FLAGS`` to the thread
count torch uses (one thread: ``--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1``), unless
``XLA_FLAGS`` already says otherwise; import JAX after setting it yourself to choose differently.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import io
import os
import sys
import time
import types
from collections.abc import Mapping
from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices

from sb3_maddpgk.common.agent_groups import AgentGroups
from sb3_maddpgk.common.checks import check_int
from sb3_maddpgk.common.vec_env import EndedInfos, MultiAgentVecEnv, QuietInfos
from wrappers.mpe import check_env_kwargs
from wrappers.registry import resolve_env

INSTALL_HINT = 'pip install "sb3-maddpgk[jaxmarl]"'


@dataclasses.dataclass(frozen=True)
class _Task:
    """How one mpe2 task is spelled on JaxMARL, and the parts of its observation."""

    jaxmarl_id: str
    counts: dict[str, tuple[str, ...]]
    """mpe2's count argument -> the JaxMARL arguments it sets."""
    defaults: dict[str, int]
    """mpe2's defaults of those counts."""
    own: tuple[str, ...] = ()
    """mpe2 arguments passed to JaxMARL under the same name."""
    prefix: str = "vel_pos"
    """What an agent's observation starts with: ``vel_pos`` (its velocity and position) or ``goal`` (good
    agents: the goal's relative position; adversaries: nothing)."""
    other_extra: str | None = None
    """What follows the other agents' positions, one slot per other agent: ``comm`` (its communication
    state), ``good_vel`` (its velocity where it is a good agent), or nothing."""


TASKS: dict[str, _Task] = {
    "simple_spread_v4": _Task(
        "MPE_simple_spread_v3",
        {"N": ("num_agents", "num_landmarks")},
        {"N": 3},
        ("local_ratio",),
        other_extra="comm",
    ),
    "simple_tag_v4": _Task(
        "MPE_simple_tag_v3",
        {"num_good": ("num_good_agents",), "num_adversaries": ("num_adversaries",), "num_obstacles": ("num_obs",)},
        {"num_good": 1, "num_adversaries": 3, "num_obstacles": 2},
        other_extra="good_vel",
    ),
    "simple_adversary_v3": _Task(
        "MPE_simple_adversary_v3", {"N": ("num_good_agents", "num_obs")}, {"N": 2}, prefix="goal"
    ),
}
"""The mpe2 tasks this backend runs, by mpe2 id."""

_IGNORED = ("dynamic_rescaling",)
"""mpe2 arguments that change only rendering."""
_NOT_SUPPORTED = {
    "radius": None,
    "knn_mode": "compact",
    "curriculum": False,
    "terminate_on_success": False,
    "benchmark_data": False,
    "render_mode": None,
}
"""mpe2 arguments this backend takes only at their default value."""


@contextlib.contextmanager
def _quiet_stdout():
    """Standard output to nowhere, at the process's file descriptor too, and ``sys.stdout`` and ``sys.stderr`` as
    they were, after: one of the modules JaxMARL imports sets both back to the process's own streams (and prints
    to them), so ``contextlib.redirect_stdout`` alone does not hold, and a caller's capture of either would be
    lost."""
    stdout, stderr = sys.stdout, sys.stderr
    real = sys.__stdout__
    try:
        fd = real.fileno() if real is not None else None
    except (AttributeError, OSError, ValueError):  # no real file behind it (an embedded interpreter)
        fd = None
    saved = None
    if fd is not None:
        for stream in (stdout, real):
            with contextlib.suppress(Exception):
                stream.flush()
        saved = os.dup(fd)
        null = os.open(os.devnull, os.O_WRONLY)
        os.dup2(null, fd)
        os.close(null)
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            yield
    finally:
        if saved is not None:
            for stream in (sys.stdout, real):
                with contextlib.suppress(Exception):
                    stream.flush()
            os.dup2(saved, fd)
            os.close(saved)
        sys.stdout, sys.stderr = stdout, stderr


def _import_jax(threads: int | None):
    """Import JAX (and JaxMARL), with XLA's CPU thread pool set to ``threads`` where JAX is not imported yet and
    ``XLA_FLAGS`` does not set it already."""
    if "jax" not in sys.modules and threads is not None:
        flags = os.environ.get("XLA_FLAGS", "")
        if "intra_op_parallelism_threads" not in flags and "xla_cpu_multi_thread_eigen" not in flags:
            own = xla_thread_flags(threads)
            if own:
                os.environ["XLA_FLAGS"] = f"{flags} {own}".strip()
    try:
        import jax

        with _quiet_stdout():  # JaxMARL prints which of its optional environments it found
            import jaxmarl
    except ImportError as error:
        raise ImportError(f"make_jaxmarl_env needs JaxMARL and JAX, which are not installed: {INSTALL_HINT}") from error
    return jax, jaxmarl


def xla_thread_flags(threads: int) -> str:
    """The ``XLA_FLAGS`` for XLA's CPU computations on ``threads`` threads (JAX reads them once, at import): one
    thread is ``--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1``; for more, XLA's own default
    (a pool over every core), ``""``."""
    threads = check_int("threads", threads)
    if threads == 1:
        return "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
    return ""


def _torch_threads() -> int:
    import torch as th

    return int(th.get_num_threads())


def task_arguments(env_id: str, env_kwargs: Mapping[str, Any]) -> tuple[_Task, dict[str, Any], dict[str, Any]]:
    """Check mpe2's arguments for ``env_id`` and split them into JaxMARL's constructor arguments and this backend's.

    :returns: the task, JaxMARL's keyword arguments, and ours (``max_cycles``, ``num_agent_neighbors``,
        ``num_landmark_neighbors``, ``continuous_actions``)
    :raises ValueError: for an argument mpe2 does not take, a bad value, or one this backend does not support
    """
    resolved = resolve_env(env_id)
    name = resolved.id
    if name not in TASKS:
        raise ValueError(
            f"{name} has no JaxMARL backend; the tasks it runs are {sorted(TASKS)} (use make_mpe_env for the others)"
        )
    check_env_kwargs(name, env_kwargs)
    task = TASKS[name]
    for key, default in _NOT_SUPPORTED.items():
        value = env_kwargs.get(key, default)
        if value != default:
            raise ValueError(
                f"{name}: {key}={value!r} is not supported on the JaxMARL backend (only {default!r}); "
                "use make_mpe_env for it"
            )
    kwargs: dict[str, Any] = {}
    for mpe_name, default in task.defaults.items():
        value = env_kwargs.get(mpe_name, default)
        for jax_name in task.counts[mpe_name]:
            kwargs[jax_name] = int(value)
    for key in task.own:
        if key in env_kwargs:
            kwargs[key] = env_kwargs[key]
    ours = {
        "max_cycles": int(env_kwargs.get("max_cycles", 25)),
        "num_agent_neighbors": env_kwargs.get("num_agent_neighbors"),
        "num_landmark_neighbors": env_kwargs.get("num_landmark_neighbors"),
        "continuous_actions": bool(env_kwargs.get("continuous_actions", False)),
    }
    kwargs["max_steps"] = ours["max_cycles"]
    kwargs["action_type"] = "Continuous" if ours["continuous_actions"] else "Discrete"
    return task, kwargs, ours


class _Model:
    """One task's JaxMARL environment and the pure functions of one copy built on it: reset, step with
    auto-reset, observations in mpe2's layout. Shared by every vec env of the same task and arguments
    (:func:`_model`), so JAX compiles each once per process and shape."""

    def __init__(self, task: _Task, jaxmarl_kwargs: tuple, ours: tuple, threads: int | None):
        jax, jaxmarl = _import_jax(threads)
        import jax.numpy as jnp

        self.jax, self.jnp = jax, jnp
        self.task = task
        self.env = jaxmarl.make(task.jaxmarl_id, **dict(jaxmarl_kwargs))
        ours = dict(ours)
        self.max_cycles = ours["max_cycles"]
        self.agent_neighbors = ours["num_agent_neighbors"]
        self.landmark_neighbors = ours["num_landmark_neighbors"]
        self.continuous = ours["continuous_actions"]
        env = self.env
        self.agents = tuple(env.agents)
        self.n = env.num_agents
        self.m = env.num_landmarks
        adversaries = set(getattr(env, "adversaries", ()))
        self.is_adversary = np.array([a in adversaries for a in self.agents])
        n = self.n
        # each agent's others, in world order
        self.others = np.array([[j for j in range(n) if j != i] for i in range(n)], dtype=np.int32).reshape(n, n - 1)
        widths = self._widths()
        self.obs_widths = widths
        self.obs_max = max(widths)
        self.reset_batch = jax.jit(jax.vmap(self._reset))
        self.step_batch = jax.jit(self._step)
        self.obs_batch = jax.jit(jax.vmap(self.observations))

    # observations ------------------------------------------------------------------------------------

    def _slots(self, count: int | None, total: int) -> int:
        return total if count is None else int(count)

    def _widths(self) -> list[int]:
        agent_slots = self._slots(self.agent_neighbors, self.n - 1)
        landmark_slots = self._slots(self.landmark_neighbors, self.m)
        widths = []
        for i in range(self.n):
            prefix = 4 if self.task.prefix == "vel_pos" else (0 if self.is_adversary[i] else 2)
            extra = 0
            if self.task.other_extra == "comm":
                extra = agent_slots * self.env.dim_c
            elif self.task.other_extra == "good_vel":
                if self.agent_neighbors is None:  # mpe2's full observation: the good agents' velocities only
                    extra = 2 * int(sum(not self.is_adversary[j] for j in self.others[i]))
                else:
                    extra = 2 * agent_slots
            widths.append(prefix + 2 * landmark_slots + 2 * agent_slots + extra)
        return widths

    def _nearest(self, rel, count: int | None):
        """Row-wise: the ``count`` nearest of ``rel`` ([n, k, 2] relative positions), nearest first, as indices
        into axis 1 and a mask of the slots that hold one (``count`` beyond k: zero-padded slots)."""
        jnp = self.jnp
        n, k = rel.shape[0], rel.shape[1]
        if count is None:
            return jnp.broadcast_to(jnp.arange(k), (n, k)), jnp.ones((n, k), dtype=bool)
        dist = jnp.sqrt(jnp.sum(jnp.square(rel), axis=-1))
        # the nearest first (top_k keeps the lower index first among equals, as a stable sort would): a partial
        # sort, several times faster than argsort at N=48
        _, order = self.jax.lax.top_k(-dist, min(count, k))
        if count > k:
            pad = count - k
            order = jnp.concatenate([order, jnp.zeros((n, pad), dtype=order.dtype)], axis=1)
            mask = jnp.concatenate([jnp.ones((n, k), dtype=bool), jnp.zeros((n, pad), dtype=bool)], axis=1)
        else:
            mask = jnp.ones((n, count), dtype=bool)
        return order, mask

    def observations(self, state):
        """Every agent's observation of ``state``, in mpe2's layout, zero-padded to the widest: ``[n, obs_max]``."""
        jnp = self.jnp
        n = self.n
        pos, vel = state.p_pos, state.p_vel
        agent_pos = pos[:n]
        parts = []
        if self.task.prefix == "vel_pos":
            parts += [vel[:n], agent_pos]
        landmark_rel = pos[n:][None, :, :] - agent_pos[:, None, :]  # [n, m, 2]
        order, mask = self._nearest(landmark_rel, self.landmark_neighbors)
        chosen = jnp.take_along_axis(landmark_rel, order[:, :, None], axis=1) * mask[:, :, None]
        parts.append(chosen.reshape(n, -1))
        others = jnp.asarray(self.others)
        other_rel = agent_pos[others] - agent_pos[:, None, :]  # [n, n-1, 2]
        order, mask = self._nearest(other_rel, self.agent_neighbors)
        chosen = jnp.take_along_axis(other_rel, order[:, :, None], axis=1) * mask[:, :, None]
        parts.append(chosen.reshape(n, -1))
        index = jnp.take_along_axis(others, order, axis=1)  # [n, slots] agent ids
        if self.task.other_extra == "comm":
            parts.append((state.c[index] * mask[:, :, None]).reshape(n, -1))
        rows = self._pad_rows(parts)
        if self.task.other_extra == "good_vel":
            rows = self._with_good_velocities(rows, state, index, mask)
        if self.task.prefix == "goal":
            rows = self._with_goal(rows, state)
        return rows

    def _pad_rows(self, parts):
        jnp = self.jnp
        return jnp.concatenate(parts, axis=1) if parts else jnp.zeros((self.n, 0))

    def _with_good_velocities(self, rows, state, index, mask):
        jnp = self.jnp
        vel = state.p_vel[: self.n]
        good = jnp.asarray(~self.is_adversary)
        if self.agent_neighbors is None:
            # the good others' velocities only, in world order: a list of its own length per agent
            out = []
            for i in range(self.n):
                ids = [int(j) for j in self.others[i] if not self.is_adversary[j]]
                own = vel[jnp.asarray(ids, dtype=jnp.int32)].reshape(-1) if ids else jnp.zeros((0,))
                out.append(jnp.concatenate([rows[i], own]))
            return self._stack_padded(out)
        slot_vel = vel[index] * (good[index] & mask)[:, :, None]
        return jnp.concatenate([rows, slot_vel.reshape(self.n, -1)], axis=1)

    def _with_goal(self, rows, state):
        """simple_adversary: a good agent's observation starts with the goal's relative position; an adversary's
        has no prefix."""
        jnp = self.jnp
        goal_pos = state.p_pos[self.n + state.goal]
        out = []
        for i in range(self.n):
            if self.is_adversary[i]:
                out.append(rows[i])
            else:
                out.append(jnp.concatenate([goal_pos - state.p_pos[i], rows[i]]))
        return self._stack_padded(out)

    def _stack_padded(self, rows):
        jnp = self.jnp
        width = max(int(r.shape[0]) for r in rows)
        return jnp.stack([jnp.pad(r, (0, width - r.shape[0])) for r in rows])

    def padded(self, obs):
        """``[n, w]`` -> ``[n, obs_max]``."""
        jnp = self.jnp
        width = obs.shape[1]
        return obs if width == self.obs_max else jnp.pad(obs, ((0, 0), (0, self.obs_max - width)))

    # one copy ---------------------------------------------------------------------------------------

    def _strong(self, state):
        """``state`` with no weak-typed leaves (JaxMARL makes ``done`` and ``step`` from Python scalars): a step's
        output state then has the input's types exactly, and JAX compiles the step once."""
        jax = self.jax
        return jax.tree.map(lambda x: x.astype(x.dtype), state)

    def _reset(self, key):
        _, state = self.env.reset(key)
        state = self._strong(state)
        if self.task.jaxmarl_id == "MPE_simple_tag_v3":  # mpe2 places simple_tag's obstacles in [-0.9, 0.9]
            state = state.replace(p_pos=state.p_pos.at[self.n :].multiply(0.9))
        return state, self.padded(self.observations(state)).astype(self.jnp.float32)

    def _action_dict(self, action):
        return {a: action[i] for i, a in enumerate(self.agents)}

    def _rewards(self, state):
        jnp = self.jnp
        if self.task.jaxmarl_id == "MPE_simple_tag_v3":
            return self._tag_rewards(state)
        rewards = self.env.rewards(state)
        return jnp.stack([jnp.asarray(rewards[a], dtype=jnp.float32) for a in self.agents])

    def _tag_rewards(self, state):
        """simple_tag's rewards as mpe2 gives them for any number of good agents: -10 to a good agent for each
        adversary touching it and its out-of-bounds penalty; to every adversary, +10 for each touching pair.
        (JaxMARL 0.2.0 indexes the collisions of the first good agent only.)"""
        jnp = self.jnp
        n = self.n
        pos = state.p_pos[:n]
        rad = jnp.asarray(self.env.rad[:n])
        adversary = jnp.asarray(self.is_adversary)
        dist = jnp.sqrt(jnp.sum(jnp.square(pos[:, None] - pos[None]), axis=-1))
        touching = (dist < rad[:, None] + rad[None]) & adversary[None, :] & ~adversary[:, None]  # [good, adversary]
        caught = jnp.sum(touching, axis=1)
        x = jnp.abs(pos)
        penalty = jnp.where(x < 0.9, 0.0, jnp.where(x < 1.0, (x - 0.9) * 10, jnp.minimum(jnp.exp(2 * x - 2), 10.0)))
        bound = jnp.sum(penalty, axis=1)
        good = -10.0 * caught - bound
        return jnp.where(adversary, 10.0 * jnp.sum(touching), good).astype(jnp.float32)

    def _step_one(self, key, state, t, returns, action):
        """One copy's step, without the reset: the key to go on with and the one to reset with, the stepped
        state and its observation, the reward, and the step count and return after it."""
        jax, jnp = self.jax, self.jnp
        key, step_key, reset_key = jax.random.split(key, 3)
        _, stepped, _, _, _ = self.env.step_env(step_key, state, self._action_dict(action))
        stepped = self._strong(stepped)
        reward = self._rewards(stepped)
        last_obs = self.padded(self.observations(stepped)).astype(jnp.float32)
        return key, reset_key, stepped, last_obs, reward, t + 1, returns + reward

    def _step(self, keys, state, t, returns, actions):
        """Every copy's step with auto-reset: ``(keys, state, t, returns)`` after it, and the observations to act
        on next (the reset ones where an episode ended), the rewards, which episodes ended, their last
        observations and positions, their returns and lengths, and every copy's positions after the step. The
        resets are computed only in a step where some episode ends (one in ``max_cycles``)."""
        jax, jnp = self.jax, self.jnp
        keys, reset_keys, stepped, last_obs, reward, t, returns = jax.vmap(self._step_one)(
            keys, state, t, returns, actions
        )
        done = t >= self.max_cycles

        def reset_ended(_):
            fresh, fresh_obs = jax.vmap(self._reset)(reset_keys)

            def pick(a, b):
                return jnp.where(done.reshape(done.shape + (1,) * (a.ndim - 1)), a, b)

            return jax.tree.map(pick, fresh, stepped), pick(fresh_obs, last_obs)

        new_state, obs = jax.lax.cond(jnp.any(done), reset_ended, lambda _: (stepped, last_obs), None)
        # the agents' positions after the step (the reset ones where an episode ended) come out of this call too:
        # read from the carried state instead, they would cost an op-by-op slice of JAX per step
        positions = new_state.p_pos[:, : self.n]
        out = (obs, reward, done, last_obs, stepped.p_pos[:, : self.n], returns, t, positions)
        t_next = jnp.where(done, 0, t).astype(jnp.int32)  # the carry keeps its dtypes: one compilation
        returns_next = jnp.where(done[:, None], 0.0, returns).astype(jnp.float32)
        return (keys, new_state, t_next, returns_next), out

    def observation_spaces(self) -> dict[str, spaces.Box]:
        return {
            a: spaces.Box(-np.inf, np.inf, shape=(w,), dtype=np.float32) for a, w in zip(self.agents, self.obs_widths)
        }

    def action_spaces(self) -> dict[str, spaces.Space]:
        if self.continuous:
            return {a: spaces.Box(0.0, 1.0, shape=(5,), dtype=np.float32) for a in self.agents}
        return {a: spaces.Discrete(5) for a in self.agents}


@functools.lru_cache(maxsize=32)
def _model(task_id: str, jaxmarl_kwargs: tuple, ours: tuple, threads: int | None) -> _Model:
    return _Model(TASKS[task_id], jaxmarl_kwargs, ours, threads)


def _jax_device(jax, device: Any):
    """``None`` / ``"cpu"`` / ``"cuda"`` / ``"cuda:1"`` / ``"gpu"`` / a JAX device -> a JAX device."""
    if device is None:
        return jax.devices()[0]
    if not isinstance(device, str):
        if hasattr(device, "platform"):
            return device
        device = str(device)
    platform, _, index = device.partition(":")
    platform = {"cuda": "gpu"}.get(platform, platform)
    if platform not in ("cpu", "gpu", "tpu"):
        raise ValueError(f"device must be 'cpu', 'cuda', 'cuda:N', 'gpu' or a JAX device, got {device!r}")
    try:
        devices = jax.devices(platform)
    except RuntimeError:
        raise ValueError(f"device={device!r} was asked for, but JAX sees no {platform} device") from None
    i = int(index) if index else 0
    if i >= len(devices):
        raise ValueError(f"device={device!r}: JAX sees {len(devices)} {platform} device(s)")
    return devices[i]


class JaxMarlVecEnv(MultiAgentVecEnv):
    """All copies of one task on JaxMARL as a :class:`MultiAgentVecEnv` (see the module doc and
    :func:`make_jaxmarl_env`)."""

    steps_asynchronously = True  # step_async dispatches the jitted step; step_wait waits for its outputs

    def __init__(self, model: _Model, n_envs: int, device=None, group_of: Mapping[str, str] | None = None):
        self.model = model
        jax = model.jax
        self.device = _jax_device(jax, device)
        groups = AgentGroups.from_spaces(
            model.agents, model.observation_spaces(), model.action_spaces(), group_of=group_of
        )
        super().__init__(int(n_envs), groups)
        self.continuous_actions = model.continuous
        self.max_cycles = model.max_cycles
        self.has_positions = True
        self.reset_infos = [{} for _ in range(self.num_envs)]
        self._start = time.time()
        names = model.agents
        never = np.zeros(len(names), dtype=bool)
        never.setflags(write=False)
        no_agent_infos = types.MappingProxyType({a: types.MappingProxyType({}) for a in names})
        # Most steps end no episode: every copy's info is then this one read-only mapping, so a step makes no
        # new dicts for Python's garbage collector to pass over (thousands per step at thousands of copies).
        self._quiet_info = types.MappingProxyType(
            {"terminated": never, "truncated": never, "agent_infos": no_agent_infos}
        )
        self._no_agent_infos = no_agent_infos
        self._carry = None
        self._obs = None
        self._current_positions = None
        self._in_flight = None
        self._entropy = int(np.random.SeedSequence().entropy % (2**63))

    # randomness ------------------------------------------------------------------------------------------

    def _keys(self, seeds: list[int | None]):
        jax = self.model.jax
        keys = []
        for e, seed in enumerate(seeds):
            if seed is None:
                seed = (self._entropy + e) % (2**63)
            keys.append(jax.random.key_data(jax.random.PRNGKey(int(seed) % (2**63))))
        return jax.device_put(np.stack([np.asarray(k) for k in keys]), self.device)

    # the vec env -------------------------------------------------------------------------------------------

    def reset(self, seed: int | None = None, options: dict | None = None) -> np.ndarray:
        """Reset every copy; copy ``e`` is seeded with ``seed + e`` (or the seeds given to :meth:`seed`), else
        from fresh entropy the first time and from its own stream after that."""
        jax, jnp = self.model.jax, self.model.jnp
        seeds = self._seeds_for(seed)
        # no seeds: each copy goes on with its own stream
        keys = self._carry[0] if self._carry is not None and all(s is None for s in seeds) else self._keys(seeds)
        split = jax.vmap(lambda k: jax.random.split(k))(keys)
        keys, reset_keys = split[:, 0], split[:, 1]
        state, obs = self.model.reset_batch(reset_keys)
        t = jax.device_put(jnp.zeros(self.num_envs, dtype=jnp.int32), self.device)
        returns = jax.device_put(jnp.zeros((self.num_envs, self.n_agents), dtype=jnp.float32), self.device)
        self._carry = (keys, state, t, returns)
        self._in_flight = None
        self._obs = obs
        self._current_positions = None
        self._reset_seeds()
        self._reset_options()
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return np.array(obs)

    def step_async(self, actions: np.ndarray) -> None:
        if self._carry is None:
            raise RuntimeError("Call reset() before step()")
        actions = self.check_actions(actions)
        dtype = np.float32 if self.continuous_actions else np.int32
        if self.continuous_actions and actions.ndim == 3 and actions.shape[2] != 5:
            actions = actions[:, :, :5]
        # JAX dispatches the jitted step and returns at once: it computes until step_wait reads its outputs
        self._in_flight = self.model.step_batch(*self._carry, np.ascontiguousarray(actions, dtype=dtype))

    def step_wait(self):
        if self._in_flight is None:
            raise RuntimeError("step_wait() without a step_async() before it")
        try:
            self._run_while_stepping()
        except BaseException:
            self._in_flight = None  # the step is dropped: the env stays at the state of its last step
            raise
        (carry, out), self._in_flight = self._in_flight, None
        self._carry = carry
        obs, reward, done, last_obs, last_positions, returns, lengths, positions = out
        self._obs = obs
        self._current_positions = positions
        dones = np.asarray(done)
        rewards = np.array(reward)
        obs_np = np.array(obs)
        if not dones.any():
            return obs_np, rewards, dones.copy(), QuietInfos([self._quiet_info] * self.num_envs)
        return obs_np, rewards, dones.copy(), self._ended_infos(dones, last_obs, last_positions, returns, lengths)

    def _ended_infos(self, dones, last_obs, last_positions, returns, lengths) -> EndedInfos:
        """The infos of a step where some episodes ended: SB3's per-copy dict for each of those, the shared quiet
        one for the others, and the ended copies' arrays stacked (:class:`EndedInfos`). Every array is converted
        once for all the ended copies, each dict holding its own rows (at a thousand copies a Python loop of
        per-copy conversions cost more than the simulation's step)."""
        finished = np.flatnonzero(dones)
        last_obs = np.array(np.asarray(last_obs)[finished])
        final_positions = np.asarray(last_positions)[finished].astype(np.float64)
        agent_returns = np.asarray(returns)[finished].astype(np.float64)
        totals = agent_returns.sum(axis=1).tolist()
        group_totals = [(g.name, agent_returns[:, g.indices].sum(axis=1).tolist()) for g in self.agent_groups]
        lengths = np.asarray(lengths)[finished].tolist()
        n = self.n_agents
        terminated = np.zeros((len(finished), n), dtype=bool)
        truncated = np.ones((len(finished), n), dtype=bool)
        infos: list[Any] = [self._quiet_info] * self.num_envs
        now = round(time.time() - self._start, 6)
        no_agent_infos = self._no_agent_infos
        for row, e in enumerate(finished.tolist()):
            infos[e] = {
                "terminated": terminated[row],
                "truncated": truncated[row],
                "agent_infos": no_agent_infos,
                "terminal_observation": last_obs[row],
                "TimeLimit.truncated": True,
                "final_positions": final_positions[row],
                "episode": {
                    "r": totals[row],
                    "l": lengths[row],
                    "t": now,
                    "agent_returns": agent_returns[row],
                    "group_returns": {name: values[row] for name, values in group_totals},
                },
            }
        return EndedInfos(infos, finished, last_obs, final_positions, terminated, truncated)

    def _positions(self) -> np.ndarray | None:
        if self._carry is None:
            return None
        if self._current_positions is None:  # after a reset or a restore: from the state
            self._current_positions = self._carry[1].p_pos[:, : self.n_agents]
        return np.asarray(self._current_positions, dtype=np.float64)

    @property
    def state(self):
        """The JAX state of every copy (JaxMARL's MPE ``State``, each leaf with the copies on axis 0)."""
        return None if self._carry is None else self._carry[1]

    # exact resume ------------------------------------------------------------------------------------------

    def _capture_copies(self) -> list[list[dict[str, Any]]]:
        if self._carry is None:
            raise TypeError("JaxMarlVecEnv has no state before its first reset()")
        keys, state, t, returns = (self.model.jax.device_get(x) for x in self._carry)
        leaves = {f.name: getattr(state, f.name) for f in dataclasses.fields(state)}
        arrays = {name: np.asarray(value) for name, value in leaves.items() if value is not None}
        return [
            [
                {
                    "jaxmarl_state": {name: value[e].copy() for name, value in arrays.items()},
                    "key": np.asarray(keys[e]).copy(),
                    "t": int(t[e]),
                    "returns": np.asarray(returns[e]).copy(),
                }
            ]
            for e in range(self.num_envs)
        ]

    def _restore_copies(self, copies: list[list[dict[str, Any]]]) -> None:
        jax, jnp = self.model.jax, self.model.jnp
        if self._carry is None:
            self.reset()
        rows = [copy[0] for copy in copies]
        _, state, _, _ = self._carry
        names = rows[0]["jaxmarl_state"].keys()
        like = {name: getattr(state, name) for name in names}  # this env's leaves: their shapes and dtypes

        def stacked(name):
            value = np.stack([np.asarray(r["jaxmarl_state"][name]) for r in rows])
            return jnp.asarray(value.reshape(like[name].shape).astype(like[name].dtype))

        state = state.replace(**{name: stacked(name) for name in names})
        keys = jnp.asarray(np.stack([np.asarray(r["key"]) for r in rows]).reshape(self._carry[0].shape))
        t = jnp.asarray(np.array([r["t"] for r in rows], dtype=np.int32))
        returns = jnp.asarray(np.stack([r["returns"] for r in rows]).astype(np.float32))
        self._carry = jax.device_put((keys, state, t, returns), self.device)
        self._in_flight = None
        self._obs = self.model.obs_batch(state)
        self._current_positions = None

    def current_observations(self) -> np.ndarray:
        """The observation of every copy's current state, ``[n_envs, n_agents, obs_max]``."""
        return np.array(self._obs)

    # SB3's VecEnv methods ----------------------------------------------------------------------------------

    def close(self) -> None:
        self._carry = None
        self._in_flight = None
        self._current_positions = None

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """An attribute of JaxMARL's environment (one holds every copy), once per index."""
        value = (
            getattr(self.model.env, attr_name, None)
            if attr_name == "render_mode"
            else getattr(self.model.env, attr_name)
        )
        return [value] * len(self._get_indices(indices))

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        raise AttributeError(
            f"JaxMarlVecEnv cannot set {attr_name!r}: JaxMARL's environment is shared by every env of these "
            "arguments and compiled with them; make a new env with the argument instead"
        )

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs):
        result = getattr(self.model.env, method_name)(*method_args, **method_kwargs)
        return [result] * len(self._get_indices(indices))

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        return [False] * len(self._get_indices(indices))

    def get_images(self):
        raise NotImplementedError("JaxMarlVecEnv does not render; render the same policy on make_mpe_env")


def make_jaxmarl_env(
    env_id: str,
    n_envs: int = 1,
    seed: int | None = None,
    device: Any = None,
    group_of: Mapping[str, str] | None = None,
    **env_kwargs,
) -> JaxMarlVecEnv:
    """``n_envs`` copies of an mpe2 task on JaxMARL's MPE, stepped together in one jitted call, as a multi-agent
    vec env: the same interface as :func:`wrappers.make_mpe_env`'s result and the same observations, so a policy
    trained on one runs on the other.

    Example: ``make_jaxmarl_env("simple_spread_v4", n_envs=64, N=48, num_agent_neighbors=4,
    num_landmark_neighbors=4)``.

    :param env_id: an mpe2 id (``"simple_spread_v4"``, ``"simple_tag_v4"``, ``"simple_adversary_v3"``) or its
        PettingZoo registry id (``"mpe/simple_spread-v4"``)
    :param n_envs: number of copies
    :param seed: if given, copy ``e`` is seeded with ``seed + e`` at the first reset
    :param device: where JAX simulates: ``None`` (JAX's default device), ``"cpu"``, ``"cuda"`` / ``"cuda:N"``
    :param group_of: optional agent -> group mapping (default: by name, ``adversary_0`` -> ``adversary``)
    :param env_kwargs: mpe2's arguments and names: ``N`` (simple_spread, simple_adversary), ``num_good``,
        ``num_adversaries``, ``num_obstacles`` (simple_tag), ``local_ratio`` (simple_spread), ``max_cycles``,
        ``continuous_actions``, ``num_agent_neighbors``, ``num_landmark_neighbors``; ``radius``, ``knn_mode``
        other than ``"compact"``, ``curriculum`` and ``terminate_on_success`` are mpe2's only
    :raises ImportError: if JaxMARL is not installed (``pip install "sb3-maddpgk[jaxmarl]"``)
    :raises ValueError: for an id without this backend, an argument mpe2 does not take, a bad value, or one only
        mpe2 supports, before JAX is imported
    """
    check_int("n_envs", n_envs)
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer))):
        raise ValueError(f"seed must be an integer or None, got {seed!r}")
    task, jaxmarl_kwargs, ours = task_arguments(env_id, env_kwargs)
    for key in _IGNORED:
        env_kwargs.pop(key, None)
    name = resolve_env(env_id).id
    model = _model(name, tuple(sorted(jaxmarl_kwargs.items())), tuple(sorted(ours.items())), _torch_threads())
    venv = JaxMarlVecEnv(model, n_envs, device=device, group_of=group_of)
    if seed is not None:
        venv.seed(int(seed))
    return venv


__all__ = ["INSTALL_HINT", "TASKS", "JaxMarlVecEnv", "make_jaxmarl_env", "task_arguments", "xla_thread_flags"]
