"""MADDPG-K: MADDPG whose critics see only each agent's k nearest agents."""

from __future__ import annotations

import math
import types
import warnings
from collections.abc import Callable, Mapping
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
import torch.nn.functional as F
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.noise import ActionNoise, NormalActionNoise
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import MaybeCallback, Schedule
from stable_baselines3.common.utils import check_for_correct_spaces, safe_mean

from sb3_maddpgk.common.agent_groups import AgentGroups, sample_actions
from sb3_maddpgk.common.buffers import NeighborReplayBuffer, NeighborReplayBufferSamples
from sb3_maddpgk.common.checks import (
    check_flag,
    check_fraction,
    check_int,
    check_number,
    check_train_freq,
    non_finite_message,
)
from sb3_maddpgk.common.critic_inputs import (
    critic_input_dim,
    critic_layout,
    gather_critic_input,
    own_action_columns,
)
from sb3_maddpgk.common.evaluation import check_eval_envs
from sb3_maddpgk.common.memory import require_memory
from sb3_maddpgk.common.neighbors import NeighborSearch, validate_k
from sb3_maddpgk.common.persistence import PersistenceMixin
from sb3_maddpgk.common.torch_layers import clip_grad_norm_per_member
from sb3_maddpgk.common.vec_env import EndedInfos, MultiAgentVecEnv, QuietInfos, as_multi_agent_vec_env
from sb3_maddpgk.maddpgk.numpy_actors import NumpyActors
from sb3_maddpgk.maddpgk.numpy_actors import supported as numpy_actors_supported
from sb3_maddpgk.maddpgk.policies import MADDPGKPolicy
from sb3_maddpgk.version import __version__

SelfMADDPGK = TypeVar("SelfMADDPGK", bound="MADDPGK")

COMPILE_KEYS = ("backend", "mode", "options")
"""The ``torch.compile`` arguments ``compile`` may set (it always compiles whole graphs of fixed shapes)."""


def own_code(function: Callable) -> Callable:
    """``function`` (a function or a bound method) running a copy of its code object: the same behaviour, and a
    torch.compile cache of its own (dynamo keeps compiled graphs on the code object)."""
    bound = getattr(function, "__self__", None)
    plain = getattr(function, "__func__", function)
    copy = types.FunctionType(
        plain.__code__.replace(), plain.__globals__, plain.__name__, plain.__defaults__, plain.__closure__
    )
    copy.__kwdefaults__ = plain.__kwdefaults__
    copy.__qualname__ = plain.__qualname__
    return copy if bound is None else types.MethodType(copy, bound)


def compile_settings(compile: bool | Mapping[str, Any]) -> dict[str, Any]:
    """``torch.compile``'s keyword arguments for the ``compile`` option: none for True, the given ones for a dict.

    :raises TypeError: if ``compile`` is neither a bool nor a dict
    :raises ValueError: if the dict has a key other than those of :data:`COMPILE_KEYS`
    """
    if isinstance(compile, bool):
        return {}
    if not isinstance(compile, Mapping):
        raise TypeError(
            f"compile must be a bool or a dict of torch.compile arguments {list(COMPILE_KEYS)}, got {compile!r}"
        )
    unknown = sorted(set(compile) - set(COMPILE_KEYS))
    if unknown:
        raise ValueError(
            f"compile={dict(compile)!r}: {unknown} are not torch.compile arguments it takes; use {list(COMPILE_KEYS)} "
            "(fullgraph and dynamic are fixed: whole graphs, fixed shapes)"
        )
    return dict(compile)


class MADDPGK(PersistenceMixin, OffPolicyAlgorithm):
    """MADDPG-K: each agent's centralised critic sees only the agent and its ``k`` nearest agents.

    Paper: "Scalable Neighborhood-Based Multi-Agent Actor-Critic" (Jensen & Goppelsroeder), built on
    MADDPG (Lowe et al., 2017, https://arxiv.org/abs/1706.02275). Each agent i has its own actor
    mu_i(o_i) and critic Q_i. The critic input of agent i is ``[o_i, a_i, o_j1, a_j1, ...]`` for the
    agent itself and then its neighbours by increasing distance (ties by lower index). The neighbour
    index sets of the current and of the next state are computed once per environment step and stored
    in the replay buffer; training gathers rows by index and never measures a distance.

    Conventions for ``k``:

    - ``k: int``: neighbours **excluding** the agent itself (the paper's convention; the paper's code
      counted the agent, so its K=3 is ``k=2``); ``k >= n - 1`` means every agent, sorted by distance.
    - ``k: dict[group, int]``: the ``k_g`` nearest agents of each group g, as blocks: the agent's own
      group first (the agent at its head), then the other groups in the environment's order.
    - ``k=None``: MADDPG, every agent in a fixed order (see :class:`MADDPG`).
    - ``k=0``: independent DDPG, the critic sees the agent alone (see :class:`IDDPG`).

    A timestep is one step of one environment copy (every agent acting once), as in SB3.

    :param policy: the policy model to use (``"MlpPolicy"`` or :class:`MADDPGKPolicy`)
    :param env: a multi-agent vec env (``wrappers.make_mpe_env``) or a PettingZoo ``ParallelEnv``
        (wrapped in-process); positions are needed unless ``k`` is ``None`` or ``0``
    :param learning_rate: learning rate of every Adam, constant or a schedule of the remaining progress
    :param buffer_size: replay buffer size, in transitions
    :param learning_starts: timesteps of uniformly random actions before learning (the paper's
        "maximum entropy" warm-up; its code used 1024 episodes = 25,600 steps)
    :param batch_size: minibatch size of each gradient step
    :param tau: soft update coefficient of the target networks
    :param gamma: discount factor
    :param train_freq: update every ``train_freq`` steps of the vec env (an update every 100 env steps
        in the paper), or SB3's ``(n, "step")`` / ``(n, "episode")`` (episodes need ``n_envs=1``)
    :param gradient_steps: gradient steps per update (each one updates every agent once); ``-1``: as many
        as env steps were collected since the last update, ``0``: none
    :param action_noise: exploration noise added to the actions of ``tanh`` groups, in ``[-1, 1]`` units,
        shape ``(n_agents, action_max)``; ``None`` gives ``NormalActionNoise(0, 0.1)`` where ``tanh``
        groups exist. Discrete and ``softmax`` groups explore through their Gumbel sampling.
    :param replay_buffer_class: replay buffer class (default :class:`NeighborReplayBuffer`)
    :param replay_buffer_kwargs: keyword arguments of the replay buffer
    :param tensorboard_log: log folder for TensorBoard (``None``: no logging)
    :param policy_kwargs: keyword arguments of the policy (``net_arch``, ``activation_fn``,
        ``share_parameters``, ``agent_id``, ``action_mode``, ``gumbel_hard``, ``gumbel_temperature``, ...)
    :param verbose: 0 none, 1 training information, 2 debug
    :param seed: seed of the random generators (python, numpy, torch, env)
    :param device: device of the networks (``"auto"``, ``"cpu"``, ``"cuda"``)
    :param k: neighbours in each critic's input (see above)
    :param neighbor_search: neighbour search strategy: ``"auto"``, ``"brute"``, ``"kdtree"`` or ``"grid"``
    :param metric: ``"euclidean"`` on positions, a distance callable, or a
        :class:`~sb3_maddpgk.common.neighbors.Embedding`, such as
        ``Embedding(Lookahead(1.0))`` (neighbours by where agents will be in 1 s, on an env made with
        ``position_fn=wrappers.mpe_positions_and_velocities``)
    :param max_grad_norm: each agent's gradient norm is clipped to this (``None``: no clipping)
    :param actor_regularization: weight of the mean squared actor output (logits), as in MADDPG's code
    :param stats_window_size: window of the rollout logging averages, in episodes
    :param numpy_actors: choose the collection actions with a numpy copy of the actors where they run on the
        CPU (several times cheaper than torch's per-call cost for networks this small; refreshed whenever the
        weights change); False always uses the torch modules
    :param check_finite: check every step's observations, rewards, positions and the actors' actions for NaN
        and inf, as SB3's ``VecCheckNan`` does for a single-agent env, and raise ``FloatingPointError`` naming
        the step, the env copy and the agent at the first one (a few ``np.isfinite`` calls a step). The losses
        are always checked.
    :param compile: compile the update's tensor work with ``torch.compile`` into whole graphs (inductor's fused
        kernels; made at the first update, seconds to tens of seconds on a CPU): True, False, or a dict of
        ``torch.compile``'s ``backend``, ``mode`` (``"reduce-overhead"``: CUDA graphs) and ``options``. The same
        computation either way; random draws differ (inductor has its own generator unless
        ``options={"fallback_random": True}``)
    :param _init_setup_model: whether or not to build the networks at the creation of the instance
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MADDPGKPolicy}
    policy: MADDPGKPolicy
    replay_buffer: NeighborReplayBuffer
    env: MultiAgentVecEnv

    def __init__(
        self,
        policy: str | type[MADDPGKPolicy],
        env: Any,
        learning_rate: float | Schedule = 1e-2,
        buffer_size: int = 100_000,
        learning_starts: int = 1024,
        batch_size: int = 1024,
        tau: float = 0.01,
        gamma: float = 0.95,
        train_freq: int | tuple[int, str] = 100,
        gradient_steps: int = 1,
        action_noise: ActionNoise | None = None,
        replay_buffer_class: type[NeighborReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        k: int | Mapping[str, int] | None = 2,
        neighbor_search: str = "auto",
        metric: Any = "euclidean",
        max_grad_norm: float | None = 0.5,
        actor_regularization: float = 1e-3,
        stats_window_size: int = 100,
        numpy_actors: bool = True,
        check_finite: bool = False,
        compile: bool | Mapping[str, Any] = False,
        _init_setup_model: bool = True,
    ):
        if env is not None:
            env = as_multi_agent_vec_env(env)
        check_int("buffer_size", buffer_size)
        check_int("batch_size", batch_size)
        if env is not None:
            require_memory(
                f"batch_size={batch_size}: a sampled batch",
                batch_size * NeighborReplayBuffer.bytes_per_transition(env.agent_groups, None),
            )
        check_int("learning_starts", learning_starts, minimum=0)
        check_int("gradient_steps", gradient_steps, minimum=-1)
        train_freq = check_train_freq(train_freq)
        check_fraction("tau", tau, low_open=True)
        check_fraction("gamma", gamma)
        check_number("max_grad_norm", max_grad_norm, positive=True, allow_none=True)
        check_number("actor_regularization", actor_regularization)
        check_flag("check_finite", check_finite)
        compile_settings(compile)
        if action_noise is not None and not isinstance(action_noise, ActionNoise):
            raise TypeError(f"action_noise must be an SB3 ActionNoise or None, got {type(action_noise).__name__}")
        if replay_buffer_class is not None and not (
            isinstance(replay_buffer_class, type) and issubclass(replay_buffer_class, NeighborReplayBuffer)
        ):  # SB3's ReplayBuffer stores one reward per env and no neighbour sets
            raise TypeError(
                f"replay_buffer_class must be NeighborReplayBuffer or a subclass, got {replay_buffer_class!r}"
            )

        super().__init__(
            policy,
            env,
            learning_rate,
            buffer_size=int(buffer_size),
            learning_starts=int(learning_starts),
            batch_size=int(batch_size),
            tau=float(tau),
            gamma=float(gamma),
            train_freq=train_freq,
            gradient_steps=int(gradient_steps),
            action_noise=action_noise,
            replay_buffer_class=replay_buffer_class or NeighborReplayBuffer,
            replay_buffer_kwargs=replay_buffer_kwargs,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            support_multi_env=True,
            monitor_wrapper=False,
            seed=seed,
            sde_support=False,
            supported_action_spaces=(spaces.MultiDiscrete, spaces.Box),
        )
        self.k = k
        self.neighbor_search = neighbor_search
        self.metric = metric
        self.max_grad_norm = max_grad_norm
        self.actor_regularization = float(actor_regularization)
        self.sb3_maddpgk_version = __version__
        self.sb3_maddpgk_save_format = self.SAVE_FORMAT
        self.agent_groups: AgentGroups | None = env.agent_groups if env is not None else None
        self._last_neighbors: np.ndarray | None = None
        self._pending_transition: tuple | None = None
        self.numpy_actors = bool(numpy_actors)
        self.check_finite = bool(check_finite)
        self.compile = dict(compile) if isinstance(compile, Mapping) else bool(compile)
        self._compiled_for: tuple | None = None
        self._update_fns: dict[Any, Any] | None = None
        self._target_pairs: tuple[list, list] | None = None
        self._actor_copy: NumpyActors | None = None
        self._stop_requested = False
        if self.agent_groups is not None:
            self._check_k()
        if _init_setup_model:
            self._setup_model()

    # set-up ------------------------------------------------------------------------------------------

    def _check_k(self) -> None:
        """Validate ``k`` against the groups and make sure positions exist where the metric needs them."""
        self.k = validate_k(self.k, self.agent_groups)
        if self.env is not None and self._needs_positions() and not self._env_has_positions(self.env):
            raise ValueError(
                f"k={self.k!r} needs agent positions, but the env reports none. Wrap the PettingZoo env with "
                "wrappers.AgentPositions (or make it with wrappers.make_mpe_env), or use k=None (MADDPG) or k=0."
            )

    def _needs_positions(self) -> bool:
        if self.k is None:
            return False
        counts = self.k.values() if isinstance(self.k, dict) else [self.k]
        return any(c > 0 for c in counts)

    @staticmethod
    def _env_has_positions(env: MultiAgentVecEnv) -> bool:
        if not env.has_positions:
            env.reset()
        return env.has_positions

    def _setup_model(self) -> None:
        # OffPolicyAlgorithm's builds the buffer and the policy from the spaces alone; both need the agent groups.
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        groups = self.agent_groups
        if groups is None:
            raise ValueError("MADDPGK needs an env to set up its model (or load it with MADDPGK.load(path, env))")
        self.k = validate_k(self.k, groups)
        self.search = NeighborSearch(self.k, groups, strategy=self.neighbor_search, metric=self.metric)
        self.critic_layouts = critic_layout(groups, self.k)
        self.group_neighbor_widths = {g.name: sum(b.count for b in self.critic_layouts[g.name]) for g in groups}
        dynamic = self._needs_positions()
        # k=None gathers in fixed order and k=0 sees only the agent: neither needs stored index sets.
        if self.k is None:
            self._static_neighbors: th.Tensor | None = None
        else:
            self._static_neighbors = th.arange(groups.n_agents, device=self.device)[None, :, None]
        self._dynamic_neighbors = dynamic
        # Large gather intermediates, written again at every update instead of allocated (not saved).
        self._gather_workspace: dict[tuple[str, str], dict] = {
            (when, group.name): {} for group in groups for when in ("now", "next")
        }
        if self.replay_buffer is None:
            self.replay_buffer = self.replay_buffer_class(
                self.buffer_size,
                self.observation_space,
                self.action_space,
                device=self.device,
                n_envs=self.n_envs,
                **{"agent_groups": groups, "neighbor_width": self.search.width if dynamic else None},
                **self.replay_buffer_kwargs,
            )
        policy_kwargs = dict(self.policy_kwargs)
        policy_kwargs.setdefault("agent_groups", groups)
        policy_kwargs.setdefault(
            "critic_input_dims",
            {name: critic_input_dim(groups, layout) for name, layout in self.critic_layouts.items()},
        )
        self.policy = self.policy_class(self.observation_space, self.action_space, self.lr_schedule, **policy_kwargs)
        self.policy = self.policy.to(self.device)
        self._tanh_mask = np.zeros((groups.n_agents, groups.action_max), dtype=np.float32)
        for group in groups:
            if self.policy.action_modes[group.name] == "tanh":
                self._tanh_mask[group.indices, : group.action_dim] = 1.0
        self._has_tanh = bool(self._tanh_mask.any())
        if self.action_noise is None and self._tanh_mask.any():
            self.action_noise = NormalActionNoise(np.zeros(self._tanh_mask.shape), 0.1 * np.ones(self._tanh_mask.shape))
        self._convert_train_freq()

    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            "replay_buffer",
            "search",
            "_static_neighbors",
            "_last_neighbors",
            "_pending_transition",
            "_actor_copy",
            "_gather_workspace",
            "_stop_requested",
            "_compiled_for",
            "_update_fns",
            "_target_pairs",
        ]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", *(f"policy.{name}" for name in self.policy.optimizer_attributes())], []

    # collection --------------------------------------------------------------------------------------

    def _neighbors(self, positions: np.ndarray) -> np.ndarray | None:
        return self.search(positions) if self._dynamic_neighbors else None

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> tuple[int, BaseCallback]:
        team_reward_evals = check_eval_envs(callback, self.env)
        reset = reset_num_timesteps or self._last_obs is None
        with warnings.catch_warnings():
            if team_reward_evals:
                warnings.filterwarnings("ignore", "Training and eval env are not of the same type", UserWarning)
            total_timesteps, callback = super()._setup_learn(
                total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
            )
        if reset or self._last_neighbors is None:
            self._last_neighbors = self._neighbors(self.env.positions()) if self._dynamic_neighbors else None
        if self.check_finite and self._last_obs is not None:
            problem = non_finite_message(
                "The observation the env's reset returned", self._last_obs, self.agent_groups.agents
            )
            if problem is not None:
                raise FloatingPointError(f"check_finite at step {self.num_timesteps}: {problem}")
        return total_timesteps, callback

    def _sample_action(
        self, learning_starts: int, action_noise: ActionNoise | None = None, n_envs: int = 1
    ) -> tuple[np.ndarray, np.ndarray]:
        """Env actions, and the same actions as critics consume them (the buffer stores the latter); see
        :meth:`_choose_action`. With ``check_finite``, checked before the env sees them."""
        env_actions, critic_actions = self._choose_action(learning_starts, action_noise, n_envs)
        if self.check_finite:
            problem = non_finite_message(
                "The actions the actors chose (their weights or the observations hold NaN or inf)",
                critic_actions,
                self.agent_groups.agents,
            )
            if problem is not None:
                raise FloatingPointError(f"check_finite at step {self.num_timesteps}: {problem}")
        return env_actions, critic_actions

    def _choose_action(
        self, learning_starts: int, action_noise: ActionNoise | None = None, n_envs: int = 1
    ) -> tuple[np.ndarray, np.ndarray]:
        """Env actions, and the same actions as critics consume them.

        Before ``learning_starts``, uniform random actions; then the actors' exploring actions, with
        ``action_noise`` on ``tanh`` groups only, clamped to [-1, 1].
        """
        if self.num_timesteps < learning_starts:
            env_actions = sample_actions(self.action_space, n_envs)  # SB3 samples env by env; the same draws
            actors = self._numpy_actors()
            if actors is not None and actors.all_discrete:
                return env_actions, actors.one_hots(env_actions)
            with th.no_grad():
                critic_actions = self.policy.to_critic_form(th.as_tensor(env_actions, device=self.device))
            return env_actions, critic_actions.cpu().numpy()
        actors = self._numpy_actors()
        if actors is not None:
            if action_noise is None or not self._has_tanh:
                return actors.act(self._last_obs, explore=True)
            critic_actions = actors.critic_actions(self._last_obs, explore=True)
            critic_actions = np.clip(critic_actions + self._masked_noise(action_noise, n_envs), -1.0, 1.0)
            return actors.env_actions(critic_actions), critic_actions
        with th.no_grad():
            obs = th.as_tensor(self._last_obs, device=self.device)
            critic_actions = self.policy.critic_actions(obs, target=False, explore=True)
            if action_noise is not None and self._has_tanh:
                noise = th.as_tensor(self._masked_noise(action_noise, n_envs), device=self.device)
                critic_actions = (critic_actions + noise).clamp(-1.0, 1.0)
            env_actions = self.policy.to_env_form(critic_actions)
        return env_actions.cpu().numpy(), critic_actions.cpu().numpy()

    def _masked_noise(self, action_noise: ActionNoise, n_envs: int) -> np.ndarray:
        # SB3 vectorizes the noise over envs when there are several; one env's comes unbatched
        noise = np.asarray(action_noise()).reshape(n_envs, *self._tanh_mask.shape) * self._tanh_mask
        return noise.astype(np.float32)

    def _numpy_actors(self) -> NumpyActors | None:
        """The online actors as numpy arrays where they can run so (the CPU; see :mod:`.numpy_actors`), rebuilt
        whenever the policy's actor weights have changed; None to choose actions with torch."""
        if not self.numpy_actors:
            return None
        copy = self._actor_copy
        if copy is not None and not copy.stale(self.policy):  # the common case: checked first, it is the cheaper
            return copy
        self._actor_copy = NumpyActors(self.policy) if numpy_actors_supported(self.policy) else None
        return self._actor_copy

    def _update_info_buffer(self, infos: list[dict[str, Any]], dones: np.ndarray | None = None) -> None:
        """SB3's episode statistics from a step's infos, except where the vec env marks them as holding none
        (:class:`~sb3_maddpgk.common.vec_env.QuietInfos`: no episode ended in any copy) or says which do
        (:class:`~sb3_maddpgk.common.vec_env.EndedInfos`: only those are read)."""
        if type(infos) is QuietInfos:
            return
        if type(infos) is EndedInfos:  # what SB3's pass would keep: the last episodes, as many as its window holds
            window = self.ep_info_buffer.maxlen
            finished = infos.finished if window is None else infos.finished[-window:]
            self.ep_info_buffer.extend(infos[e]["episode"] for e in finished.tolist())
            return
        super()._update_info_buffer(infos, dones)

    def _store_transition(
        self,
        replay_buffer: ReplayBuffer,
        buffer_action: np.ndarray,
        new_obs: np.ndarray,
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """Store the step with the neighbour sets of the current and the next state; where an episode ended,
        the next state is its true last one (``terminal_observation``, ``final_positions``), not the reset one,
        and only termination (not truncation) is stored as done.

        On an env that :attr:`~sb3_maddpgk.common.vec_env.MultiAgentVecEnv.steps_asynchronously`, the neighbour
        search and the buffer write run during the next step, while the env computes it
        (:meth:`~sb3_maddpgk.common.vec_env.MultiAgentVecEnv.while_stepping`); the buffer then holds the same
        transitions in the same order at every callback's ``on_step`` and whenever ``collect_rollouts`` returns.
        """
        n_envs, n_agents = self.n_envs, self.agent_groups.n_agents
        if self.check_finite:
            self._check_step_finite(new_obs, reward, dones, infos)
        next_obs = new_obs
        terminated = np.zeros((n_envs, n_agents), dtype=bool)
        truncated = np.zeros((n_envs, n_agents), dtype=bool)
        positions = self.env.positions() if self._dynamic_neighbors else None
        next_positions = positions
        done_envs = np.flatnonzero(dones)
        if len(done_envs):
            next_obs = new_obs.copy()
            if positions is not None:
                next_positions = positions.copy()
            if type(infos) is EndedInfos and np.array_equal(infos.finished, done_envs):  # stacked: no per-copy pass
                next_obs[done_envs] = infos.terminal_observations
                if positions is not None:
                    next_positions[done_envs] = infos.final_positions
                terminated[done_envs] = infos.terminated
                truncated[done_envs] = infos.truncated
            else:
                for e in done_envs:
                    next_obs[e] = infos[e]["terminal_observation"]
                    if positions is not None:
                        next_positions[e] = infos[e]["final_positions"]
                    terminated[e] = infos[e]["terminated"]
                    truncated[e] = infos[e]["truncated"]
        transition = (replay_buffer, self._last_obs, next_obs, buffer_action, reward, terminated, truncated)
        reset_positions = positions if len(done_envs) else None
        self._last_obs = new_obs
        self._write_pending_transition()  # one the env's step did not run (a vec env that never calls it)
        if getattr(type(self.env), "steps_asynchronously", False):
            self._pending_transition = (transition, next_positions, reset_positions)
            self.env.while_stepping(self._write_pending_transition)
        else:
            self._write_transition(transition, next_positions, reset_positions)

    def _write_transition(self, transition: tuple, next_positions, reset_positions) -> None:
        """Add one step to the buffer with the neighbour sets of its state and next state, and keep those of
        the state the agents act from next (``reset_positions`` where some episode ended and was reset)."""
        replay_buffer, *arrays = transition
        next_neighbors = self._neighbors(next_positions)
        replay_buffer.add(*arrays, self._last_neighbors, next_neighbors)  # type: ignore[call-arg]
        if self._dynamic_neighbors:
            self._last_neighbors = next_neighbors if reset_positions is None else self._neighbors(reset_positions)

    def _write_pending_transition(self) -> None:
        """Write the step :meth:`_store_transition` left to run during the next env step, if it has not run."""
        pending, self._pending_transition = self._pending_transition, None
        if pending is not None:
            self._write_transition(*pending)

    def collect_rollouts(
        self, env, callback, train_freq, replay_buffer, action_noise=None, learning_starts=0, log_interval=None
    ):
        """SB3's (see :meth:`PersistenceMixin.collect_rollouts`); every step it collected is in the replay buffer
        when it returns, or raises."""
        try:
            return super().collect_rollouts(
                env, callback, train_freq, replay_buffer, action_noise, learning_starts, log_interval
            )
        finally:
            if self._pending_transition is not None:
                self.env.while_stepping(None)  # the env it was given to
                self._write_pending_transition()

    def _check_step_finite(self, new_obs, reward, dones, infos) -> None:
        """``check_finite``: the first NaN or inf of what the env returned."""
        agents = self.agent_groups.agents
        arrays = [
            ("the observation the env returned", new_obs),
            ("the reward the env returned", reward),
        ]
        if self._dynamic_neighbors:
            arrays.append(("the agent positions the env reported", self.env.positions()))
        done_envs = np.flatnonzero(dones)
        if len(done_envs):
            last = np.zeros_like(new_obs)
            for e in done_envs:
                last[e] = infos[e]["terminal_observation"]
            arrays.append(("the last observation of an episode the env returned", last))
        for what, values in arrays:
            problem = non_finite_message(what.capitalize(), values, agents)
            if problem is not None:
                raise FloatingPointError(f"check_finite at step {self.num_timesteps}: {problem}")

    # training ----------------------------------------------------------------------------------------

    def _group_neighbors(self, neighbors: th.Tensor | None, group, batch: int) -> th.Tensor | None:
        if self.k is None:
            return None
        width = self.group_neighbor_widths[group.name]
        rows = self.policy.group_indices(group.name)
        source = neighbors if neighbors is not None else self._static_neighbors.expand(batch, -1, -1)
        return source.index_select(1, rows)[:, :, :width]

    def _finite_loss(self, loss: th.Tensor, which: str, group: str, rewards: th.Tensor) -> float:
        """The loss as a float; a non-finite one stops training before its optimiser step, saying what to try."""
        value = loss.item()
        if not math.isfinite(value):
            finite = rewards[th.isfinite(rewards)]
            if finite.numel() == rewards.numel():
                seen = f"this batch's rewards span [{finite.min().item():.3g}, {finite.max().item():.3g}]"
            else:
                seen = f"{rewards.numel() - finite.numel()} of this batch's {rewards.numel()} rewards are not finite"
            raise FloatingPointError(
                f"The {which} loss of group {group!r} is {value} at timestep {self.num_timesteps} (update "
                f"{self._n_updates}); training stopped before this loss's optimiser step. Likely causes: a learning "
                f"rate too large (now {self.lr_schedule(self._current_progress_remaining):.3g}), or rewards of too "
                f"large a scale or not finite ({seen}): lower learning_rate, or scale the rewards down."
            )
        return value

    def _clipped_step(self, module: th.nn.Module, loss: th.Tensor, clip) -> None:
        module.optimizer.zero_grad()
        loss.backward(inputs=list(module.parameters()))
        if self.max_grad_norm is not None:
            clip(module, self.max_grad_norm)
        module.optimizer.step()

    def _update_functions(self) -> dict[str, Any]:
        """The tensor work of an update, as plain methods or, with ``compile``, compiled by ``torch.compile`` into
        whole graphs (made at the first update after a policy is built, not saved): ``"next_actions"``, and per
        group ``("critic_loss", name)``, ``("actor_loss", name)``, ``("clip_critic", name)``, ``("clip_actor", name)``.

        torch.compile keeps its graphs per code object, at most ``torch._dynamo.config.recompile_limit`` of them
        (8), and a graph of one model or group does not serve another: so each compiled function runs a copy of
        its code of its own, one graph each, however many models a process makes."""
        made_for = (
            self.policy,
            self.compile,
        )  # a loaded model, or compile changed (``MADDPGK.load(..., compile=True)``)
        if self._compiled_for != made_for:
            plain: dict[Any, Any] = {"next_actions": self._next_actions}
            for name in self.agent_groups.names:
                plain[("critic_loss", name)] = self._critic_loss
                plain[("actor_loss", name)] = self._actor_loss
                plain[("clip_critic", name)] = plain[("clip_actor", name)] = clip_grad_norm_per_member
            functions = dict(plain)
            if self.compile:
                settings = {"fullgraph": True, "dynamic": False, **compile_settings(self.compile)}
                functions = {key: th.compile(own_code(function), **settings) for key, function in plain.items()}
            self._update_fns, self._compiled_for = functions, made_for
            self._target_pairs = (
                [*self.policy.critic_targets.parameters(), *self.policy.actor_targets.parameters()],
                [*self.policy.critics.parameters(), *self.policy.actors.parameters()],
            )
        return self._update_fns

    def train(self, gradient_steps: int, batch_size: int) -> None:
        """Sample, compute targets through the next neighbour sets, update critics then actors, soft-update targets."""
        policy = self.policy
        policy.set_training_mode(True)
        self._update_learning_rate(policy.optimizers)
        functions = self._update_functions()
        targets, sources = self._target_pairs
        critic_losses: dict[str, list[float]] = {name: [] for name in self.agent_groups.names}
        actor_losses: dict[str, list[float]] = {name: [] for name in self.agent_groups.names}
        for _ in range(gradient_steps):
            self._n_updates += 1
            data = self.replay_buffer.sample(batch_size)
            with th.no_grad():
                next_actions = functions["next_actions"](data.next_observations)
            for group in self.agent_groups:
                name = group.name
                neighbors = self._group_neighbors(data.neighbors, group, batch_size)
                next_neighbors = self._group_neighbors(data.next_neighbors, group, batch_size)
                next_input, critic_input = self._critic_inputs(name, data, next_actions, neighbors, next_neighbors)
                loss = functions[("critic_loss", name)](name, next_input, critic_input, data.rewards, data.dones)
                critic_losses[name].append(self._finite_loss(loss, "critic", name, data.rewards) / group.size)
                self._clipped_step(policy.critics[name], loss, functions[("clip_critic", name)])

                columns = own_action_columns(neighbors, group, self.agent_groups, self.critic_layouts[name])
                # Rows that do not put each agent first make the own-action columns differ between samples:
                # that rare case gathers the input again, eagerly.
                actor_loss = functions[("actor_loss", name)] if columns is not None else self._actor_loss
                loss = actor_loss(name, data.observations, data.actions, critic_input, neighbors, columns)
                actor_losses[name].append(self._finite_loss(loss, "actor", name, data.rewards) / group.size)
                self._clipped_step(policy.actors[name], loss, functions[("clip_actor", name)])
            with th.no_grad():
                th._foreach_lerp_(targets, sources, self.tau)  # polyak_update of every target network at once
        if gradient_steps > 0:
            # new weights for collection: a fused optimiser's step leaves the version counters the copy compares
            self._actor_copy = None
        self._record_losses(critic_losses, actor_losses)

    def _next_actions(self, next_observations: th.Tensor) -> th.Tensor:
        """Every agent's next action from the target actors, as critics consume them."""
        return self.policy.critic_actions(next_observations, target=True, explore=True)

    def _critic_inputs(
        self, name: str, data: NeighborReplayBufferSamples, next_actions: th.Tensor, neighbors, next_neighbors
    ) -> tuple[th.Tensor, th.Tensor]:
        """The group's target critics' input, through the next neighbour sets and the next actions, and its critics'
        input, both gathered into the workspace (eagerly, also where the losses are compiled: a compiled graph would
        allocate the two largest tensors of an update anew at every call, and paging them in costs as much as the
        gather itself)."""
        group, layout = self.agent_groups[name], self.critic_layouts[name]
        with th.no_grad():
            next_input = gather_critic_input(
                data.next_observations,
                next_actions,
                next_neighbors,
                group,
                self.agent_groups,
                layout,
                workspace=self._gather_workspace[("next", name)],
            )
            critic_input = gather_critic_input(
                data.observations,
                data.actions,
                neighbors,
                group,
                self.agent_groups,
                layout,
                workspace=self._gather_workspace[("now", name)],
            )
        return next_input, critic_input

    def _critic_loss(
        self, name: str, next_input: th.Tensor, critic_input: th.Tensor, rewards: th.Tensor, dones: th.Tensor
    ) -> th.Tensor:
        """The group's critic loss towards ``r + gamma (1 - done) Q'(x', a')``.

        :param next_input: the target critics' input (:meth:`_critic_inputs`)
        :param critic_input: the critics' input
        :return: the loss, summed over the group's agents
        """
        policy = self.policy
        rows = policy.group_indices(name)
        with th.no_grad():
            next_q = policy.critic_targets[name](next_input)  # [m, B]
            target_q = rewards.index_select(1, rows).T + self.gamma * (1.0 - dones.index_select(1, rows).T) * next_q
        q = policy.critics[name](critic_input)
        # Each agent's loss is its own mean; summing keeps per-agent gradients (and their clipping) separate.
        return F.mse_loss(q, target_q, reduction="none").mean(dim=1).sum()

    def _actor_loss(
        self,
        name: str,
        observations: th.Tensor,
        actions: th.Tensor,
        critic_input: th.Tensor,
        neighbors: th.Tensor | None,
        columns: th.Tensor | None,
    ) -> th.Tensor:
        """The group's actor loss, up the gradient of their (updated) critics, where only each agent's own action is
        replaced by its actor's; the neighbours' come from the buffer.

        :param columns: where each agent's own action lies in its input (:func:`own_action_columns`), or None
        :return: the loss (summed over the group's agents)
        """
        policy, group, layout = self.policy, self.agent_groups[name], self.critic_layouts[name]
        actor = policy.actors[name]
        raw = actor(policy.group_observations(observations, name))
        own_actions = actor.action_head.critic_action(raw, explore=True)
        if columns is None:
            q_pi = policy.critics[name](
                gather_critic_input(observations, actions, neighbors, group, self.agent_groups, layout, own_actions)
            )
        else:
            # The same input, its own-action columns changed through the first layer alone: no second
            # gather, and the gradient reaches the actor through action_dim columns, not the whole input.
            stored = critic_input.gather(2, columns.unsqueeze(1).expand(-1, critic_input.shape[1], -1))
            q_pi = policy.critics[name](critic_input, own_actions - stored, columns)
        return (-q_pi.mean(dim=1) + self.actor_regularization * actor.action_head.regularizer(raw)).sum()

    def _record_losses(self, critic_losses: Mapping[str, list[float]], actor_losses: Mapping[str, list[float]]) -> None:
        """The per-agent mean losses of the update, over all agents and (with several groups) per group."""
        self.logger.record("train/n_updates", self._n_updates)
        sizes = {g.name: g.size for g in self.agent_groups}
        n = self.agent_groups.n_agents
        self.logger.record("train/actor_loss", sum(np.mean(v) * sizes[g] for g, v in actor_losses.items()) / n)
        self.logger.record("train/critic_loss", sum(np.mean(v) * sizes[g] for g, v in critic_losses.items()) / n)
        if len(self.agent_groups) > 1:
            for name in self.agent_groups.names:
                self.logger.record(f"train/actor_loss_{name}", np.mean(actor_losses[name]))
                self.logger.record(f"train/critic_loss_{name}", np.mean(critic_losses[name]))

    def learn(
        self: SelfMADDPGK,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "MADDPGK",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfMADDPGK:
        """SB3's off-policy ``learn``: collect ``train_freq``, then ``gradient_steps`` updates of every agent.

        :param total_timesteps: timesteps to train for (env steps of all copies together)
        :param callback: SB3 callback(s) called at every step
        :param log_interval: log every ``log_interval`` episodes
        :param tb_log_name: name of the TensorBoard run
        :param reset_num_timesteps: start counting from zero (``False`` continues a previous ``learn``)
        :param progress_bar: show a progress bar (tqdm and rich)
        """
        check_int("total_timesteps", total_timesteps)
        if self.env is None:
            raise ValueError("No env to learn from: pass env to MADDPGK(...) or to MADDPGK.load(path, env=env)")
        return super().learn(total_timesteps, callback, log_interval, tb_log_name, reset_num_timesteps, progress_bar)

    # logging -----------------------------------------------------------------------------------------

    def dump_logs(self) -> None:
        """SB3's rollout and time statistics, plus each group's mean episode return."""
        episodes = list(self.ep_info_buffer or [])
        for name in self.agent_groups.names:
            values = [ep["group_returns"][name] for ep in episodes if "group_returns" in ep]
            if values:
                self.logger.record(f"rollout/ep_rew_mean_{name}", safe_mean(values))
        super().dump_logs()

    # persistence -------------------------------------------------------------------------------------

    def set_env(self, env: Any, force_reset: bool = True) -> None:
        """Use another env with the same agents and spaces.

        :raises ValueError: if its agents, groups or spaces differ from the model's
        """
        env = as_multi_agent_vec_env(env)
        if self.agent_groups is not None and not self.agent_groups.same_layout(env.agent_groups):
            theirs, ours = env.agent_groups, self.agent_groups
            raise ValueError(
                f"The env's agents {list(theirs.agents)} (groups {list(theirs.names)}) or their spaces "
                f"differ from the model's {list(ours.agents)} (groups {list(ours.names)})"
            )
        check_for_correct_spaces(env, self.observation_space, self.action_space)
        if env.num_envs != self.n_envs:
            raise ValueError(
                f"The env has {env.num_envs} copies, the model's buffer was made for {self.n_envs}: "
                "make the model anew or load it with this env"
            )
        self.env = env
        self._check_k()
        if force_reset:
            self._last_obs = None
            self._last_neighbors = None
