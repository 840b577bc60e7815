"""Policy of MADDPG-K: per-group batched actors and critics, with their target copies."""

from __future__ import annotations

from collections.abc import Mapping
from contextlib import nullcontext
from typing import Any

import numpy as np
import torch as th
import torch.nn.functional as F
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from sb3_maddpgk.common.action_heads import ActionHead, make_action_head
from sb3_maddpgk.common.agent_groups import AgentGroup, AgentGroups
from sb3_maddpgk.common.checks import check_int, non_finite_message
from sb3_maddpgk.common.memory import require_memory
from sb3_maddpgk.common.torch_layers import BatchedMLP

DEFAULT_NET_ARCH = [64, 64]


class GroupActor(nn.Module):
    """The actors of one group's m agents, one MLP each, evaluated as one batched network.

    :param n_agents: number of agents m in the group
    :param obs_dim: true observation width of the group
    :param action_head: turns the raw output into critic and env actions; its ``action_dim`` is the
        output width
    :param net_arch: hidden layer widths
    :param activation_fn: activation between layers
    :param share_parameters: whether the group's agents share one network
    :param agent_id: whether a shared network also sees the agent's one-hot index in the group
    """

    optimizer: th.optim.Optimizer

    def __init__(
        self,
        n_agents: int,
        obs_dim: int,
        action_head: ActionHead,
        net_arch: list[int],
        activation_fn: type[nn.Module] = nn.ReLU,
        share_parameters: bool = False,
        agent_id: bool = False,
    ):
        super().__init__()
        self.action_head = action_head
        self.mlp = BatchedMLP(
            n_agents, obs_dim, action_head.action_dim, net_arch, activation_fn, share_parameters, agent_id
        )

    def forward(self, obs: th.Tensor) -> th.Tensor:
        """:param obs: ``[m, B, obs_dim]``
        :return: raw output (logits or pre-activation) ``[m, B, action_dim]``
        """
        return self.mlp(obs)

    def critic_action(self, obs: th.Tensor, explore: bool = True) -> th.Tensor:
        """:return: the actions as critics consume them, ``[m, B, action_dim]``, differentiable"""
        return self.action_head.critic_action(self(obs), explore=explore)

    def env_action(self, obs: th.Tensor, deterministic: bool = False) -> th.Tensor:
        """:return: ``[m, B]`` int64 for ``Discrete`` groups, ``[m, B, action_dim]`` float for ``Box``
        groups
        """
        return self.action_head.env_action(self(obs), deterministic=deterministic)


class GroupCritic(nn.Module):
    """The critics of one group's m agents, one Q-network each, evaluated as one batched network.

    :param n_agents: number of agents m in the group
    :param input_dim: width of one critic input (observations and actions of the agent and the agents it
        sees, as the algorithm lays them out)
    :param net_arch: hidden layer widths
    :param activation_fn: activation between layers
    :param share_parameters: whether the group's agents share one network
    :param agent_id: whether a shared network also sees the agent's one-hot index in the group
    """

    optimizer: th.optim.Optimizer

    def __init__(
        self,
        n_agents: int,
        input_dim: int,
        net_arch: list[int],
        activation_fn: type[nn.Module] = nn.ReLU,
        share_parameters: bool = False,
        agent_id: bool = False,
    ):
        super().__init__()
        self.mlp = BatchedMLP(n_agents, input_dim, 1, net_arch, activation_fn, share_parameters, agent_id)

    def forward(
        self, x: th.Tensor, delta: th.Tensor | None = None, delta_columns: th.Tensor | None = None
    ) -> th.Tensor:
        """:param x: critic inputs ``[m, B, input_dim]``
        :param delta: ``[m, B, c]`` changes to the columns ``delta_columns`` (``[m, c]``) of each agent's input,
            applied after the first layer (see :meth:`BatchedMLP.forward`)
        :return: Q-values ``[m, B]``
        """
        return self.mlp(x, delta, delta_columns).squeeze(-1)


def _split_net_arch(net_arch: list[int] | dict[str, list[int]] | None) -> tuple[list[int], list[int]]:
    if net_arch is None:
        return list(DEFAULT_NET_ARCH), list(DEFAULT_NET_ARCH)
    if isinstance(net_arch, Mapping):
        if set(net_arch) != {"pi", "qf"}:
            raise ValueError(
                f"net_arch as a dict must have exactly the keys 'pi' (actor) and 'qf' (critic), got {dict(net_arch)}"
            )
        return list(net_arch["pi"]), list(net_arch["qf"])
    if isinstance(net_arch, (list, tuple)):
        return list(net_arch), list(net_arch)
    raise TypeError(f"net_arch must be a list of ints, dict(pi=[...], qf=[...]) or None, got {net_arch!r}")


def _per_group(value: Any, names: tuple[str, ...], what: str, default: Any) -> dict[str, Any]:
    if isinstance(value, Mapping):
        unknown = sorted(set(value) - set(names))
        if unknown:
            raise ValueError(f"{what} names groups {unknown} that do not exist; groups are {list(names)}")
        return {name: value.get(name, default) for name in names}
    return {name: value for name in names}


class MADDPGKPolicy(BasePolicy):
    """Actors, critics and their targets for MADDPG-K, batched per group of agents.

    Each agent i has its own actor mu_i(o_i) and its own critic Q_i; the agents of a group (same
    observation and action spaces) are stored as one :class:`GroupActor` and one :class:`GroupCritic` with
    stacked weights. Modules are held in ``nn.ModuleDict`` keyed by group name, so dotted names resolve
    (``policy.actors.adversary.optimizer``) for Stable-Baselines3's save machinery; see
    :meth:`optimizer_attributes`. Each group actor and each group critic has its own optimiser over its
    stacked weights, which for Adam is exactly one independent Adam per agent (the group loss must be the
    sum of the agents' losses; see :mod:`sb3_maddpgk.common.torch_layers`).

    Stacked arrays put agents on axis 1 (``agent_groups.agents`` order), zero-padded to the widest group:

    - observations ``[B, n, obs_max]``; a group's networks read only ``[:, group.indices, :group.obs_dim]``;
    - env actions: ``[B, n]`` int64 when every group is ``Discrete``; otherwise ``[B, n, action_max]``
      float32, a ``Box`` group's action in its first ``action_dim`` columns and a ``Discrete`` group's
      integer in column 0, the rest zeros;
    - critic actions (one-hot for ``Discrete``): ``[B, n, action_max]`` float32, zero-padded.

    ``action_max`` is ``agent_groups.action_max`` (a ``Discrete(n)`` action counts n, its one-hot width).

    :param observation_space: the stacked observation space, a ``Box`` of shape ``(n, obs_max)``
    :param action_space: the stacked action space (kept for Stable-Baselines3; the per-group truth comes
        from ``agent_groups``)
    :param lr_schedule: learning rate schedule; the optimisers start at ``lr_schedule(1)``
    :param agent_groups: the agents, their groups and spaces
    :param critic_input_dims: width of one critic input for each group (decided by the algorithm: it
        depends on k and on the layout of the neighbours' observations and actions)
    :param net_arch: hidden layers of actors and critics: a list for both, ``dict(pi=[...], qf=[...])``
        for each, or ``None`` for ``[64, 64]`` (the paper's)
    :param activation_fn: activation between layers
    :param share_parameters: whether the agents of a group share one actor and one critic; a bool for
        every group or a dict group -> bool (groups it omits do not share)
    :param agent_id: whether shared networks also see the agent's one-hot index within its group (applies
        to the groups that share parameters)
    :param action_mode: how actor outputs become actions: ``"gumbel"`` (``Discrete``), ``"tanh"`` or
        ``"softmax"`` (``Box``), ``None`` for the default of the space (``"gumbel"``, ``"tanh"``); a str for
        every group or a dict group -> mode (see :mod:`sb3_maddpgk.common.action_heads`)
    :param gumbel_hard: straight-through one-hot Gumbel-softmax (``True``) or the soft sample (``False``)
        for ``"gumbel"`` groups
    :param gumbel_temperature: temperature of the Gumbel-softmax (``"gumbel"``) and of the relaxed
        softmax (``"softmax"``)
    :param optimizer_class: optimiser of every actor and critic
    :param optimizer_kwargs: keyword arguments of the optimiser, excluding the learning rate
    :param normalize_images: kept for Stable-Baselines3; observations here are vectors
    """

    actors: nn.ModuleDict
    critics: nn.ModuleDict
    actor_targets: nn.ModuleDict
    critic_targets: nn.ModuleDict

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        lr_schedule: Schedule,
        agent_groups: AgentGroups,
        critic_input_dims: Mapping[str, int],
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        share_parameters: bool | Mapping[str, bool] = False,
        agent_id: bool = False,
        action_mode: str | Mapping[str, str | None] | None = None,
        gumbel_hard: bool = True,
        gumbel_temperature: float = 1.0,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = False,
    ):
        super().__init__(
            observation_space,
            action_space,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            normalize_images=normalize_images,
            squash_output=False,
        )
        if not isinstance(agent_groups, AgentGroups):
            raise TypeError(f"agent_groups must be an AgentGroups, got {type(agent_groups).__name__}")
        names = agent_groups.names
        for name in names:
            if "." in name or name == "":
                raise ValueError(f"Group name {name!r} cannot name a module: it must be non-empty and have no '.'")
        expected_obs_shape = (agent_groups.n_agents, agent_groups.obs_max)
        if not isinstance(observation_space, spaces.Box) or observation_space.shape != expected_obs_shape:
            raise ValueError(
                f"observation_space must be the stacked Box of shape {expected_obs_shape} "
                f"(agents, widest observation), got {observation_space!r}"
            )
        if not isinstance(critic_input_dims, Mapping) or set(critic_input_dims) != set(names):
            raise ValueError(
                f"critic_input_dims must map every group {list(names)} to its critic input width, "
                f"got {critic_input_dims!r}"
            )
        for name, dim in critic_input_dims.items():
            check_int(f"critic_input_dims[{name!r}]", dim)

        self.agent_groups = agent_groups
        self.critic_input_dims = {name: int(critic_input_dims[name]) for name in names}
        self.net_arch = net_arch
        self.actor_arch, self.critic_arch = _split_net_arch(net_arch)
        self.activation_fn = activation_fn
        self.share_parameters: dict[str, bool] = {
            name: bool(v) for name, v in _per_group(share_parameters, names, "share_parameters", False).items()
        }
        if agent_id and not any(self.share_parameters.values()):
            raise ValueError("agent_id=True needs share_parameters for at least one group")
        self.agent_id = bool(agent_id)
        self.gumbel_hard = bool(gumbel_hard)
        self.gumbel_temperature = gumbel_temperature
        modes = _per_group(action_mode, names, "action_mode", None)
        self.action_heads: dict[str, ActionHead] = {}
        for group in agent_groups:
            mode = modes[group.name]
            try:
                self.action_heads[group.name] = make_action_head(
                    group.action_space, mode, **self._head_kwargs(group, mode)
                )
            except ValueError as error:
                head = f"action_mode {mode!r}" if mode is not None else "the action head"
                raise ValueError(f"{head} of group {group.name!r}: {error}") from error
        self.action_modes: dict[str, str] = {name: head.mode for name, head in self.action_heads.items()}

        # Non-persistent buffers follow the policy across devices without entering its state_dict.
        for group in agent_groups:
            self.register_buffer(f"_indices_{group.name}", th.tensor(group.indices, dtype=th.int64), persistent=False)
        # Where a group's agents are consecutive, its first agent (None otherwise): plain ints, decided once.
        self._group_starts: dict[str, int | None] = {
            group.name: int(group.indices[0])
            if np.array_equal(group.indices, np.arange(group.indices[0], group.indices[0] + group.size))
            else None
            for group in agent_groups
        }
        order = np.concatenate([group.indices for group in agent_groups])
        self._grouped_order = not np.array_equal(order, np.arange(agent_groups.n_agents))
        self.register_buffer("_ungroup", th.as_tensor(np.argsort(order)), persistent=False)

        self._check_memory()
        self._build(lr_schedule)

    def _check_memory(self) -> None:
        """Refuse networks whose weights would not fit the available RAM, before any is allocated: the online
        networks, their targets and their gradients, in float32 (an optimiser's state comes on top)."""
        with th.device("meta"):  # shapes without memory
            networks = [make(group) for group in self.agent_groups for make in (self.make_actor, self.make_critic)]
        weights = sum(p.numel() for network in networks for p in network.parameters())
        require_memory(
            f"net_arch={self.net_arch!r} gives {weights} weights, which with their targets and gradients",
            3 * 4 * weights,
            verb="need",
        )

    def _head_kwargs(self, group: AgentGroup, mode: str | None) -> dict[str, Any]:
        if mode == "gumbel" or (mode is None and group.discrete):
            return {"hard": self.gumbel_hard, "temperature": self.gumbel_temperature}
        if mode == "softmax":
            return {"temperature": self.gumbel_temperature}
        return {}

    def make_actor(self, group: AgentGroup) -> GroupActor:
        share = self.share_parameters[group.name]
        return GroupActor(
            group.size,
            group.obs_dim,
            self.action_heads[group.name],
            self.actor_arch,
            self.activation_fn,
            share_parameters=share,
            agent_id=self.agent_id and share,
        )

    def make_critic(self, group: AgentGroup) -> GroupCritic:
        share = self.share_parameters[group.name]
        return GroupCritic(
            group.size,
            self.critic_input_dims[group.name],
            self.critic_arch,
            self.activation_fn,
            share_parameters=share,
            agent_id=self.agent_id and share,
        )

    def _optimizer_settings(self) -> dict[str, Any]:
        """``optimizer_kwargs``, with Adam and AdamW made fused (one kernel for all of a network's tensors) unless
        the kwargs choose an implementation (``fused`` or ``foreach``)."""
        settings = dict(self.optimizer_kwargs)
        if self.optimizer_class in (th.optim.Adam, th.optim.AdamW) and not {"fused", "foreach"} & set(settings):
            settings["fused"] = True
        return settings

    def _build(self, lr_schedule: Schedule) -> None:
        self.actors = nn.ModuleDict()
        self.actor_targets = nn.ModuleDict()
        self.critics = nn.ModuleDict()
        self.critic_targets = nn.ModuleDict()
        settings = self._optimizer_settings()
        for group in self.agent_groups:
            name = group.name
            self.actors[name] = self.make_actor(group)
            self.actor_targets[name] = self.make_actor(group)
            self.actor_targets[name].load_state_dict(self.actors[name].state_dict())
            self.actors[name].optimizer = self.optimizer_class(
                self.actors[name].parameters(), lr=lr_schedule(1), **settings
            )
            self.critics[name] = self.make_critic(group)
            self.critic_targets[name] = self.make_critic(group)
            self.critic_targets[name].load_state_dict(self.critics[name].state_dict())
            self.critics[name].optimizer = self.optimizer_class(
                self.critics[name].parameters(), lr=lr_schedule(1), **settings
            )
        # Targets only ever evaluate; they follow the online networks through polyak updates.
        self.actor_targets.train(False)
        self.critic_targets.train(False)

    @property
    def optimizers(self) -> list[th.optim.Optimizer]:
        """Every optimiser: the group actors' then the group critics', in group order."""
        return [self.actors[n].optimizer for n in self.agent_groups.names] + [
            self.critics[n].optimizer for n in self.agent_groups.names
        ]

    def optimizer_attributes(self) -> list[str]:
        """Dotted names of the optimisers relative to the policy (``"actors.adversary.optimizer"``, ...)."""
        names = self.agent_groups.names
        return [f"actors.{n}.optimizer" for n in names] + [f"critics.{n}.optimizer" for n in names]

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            dict(
                lr_schedule=self._dummy_schedule,
                agent_groups=self.agent_groups,
                critic_input_dims=dict(self.critic_input_dims),
                net_arch=self.net_arch,
                activation_fn=self.activation_fn,
                share_parameters=dict(self.share_parameters),
                agent_id=self.agent_id,
                action_mode=dict(self.action_modes),
                gumbel_hard=self.gumbel_hard,
                gumbel_temperature=self.gumbel_temperature,
                optimizer_class=self.optimizer_class,
                optimizer_kwargs=self.optimizer_kwargs,
            )
        )
        return data

    def set_training_mode(self, mode: bool) -> None:
        """Put the online actors and critics in training or evaluation mode; targets stay in evaluation."""
        self.actors.train(mode)
        self.critics.train(mode)
        self.training = mode

    def group_indices(self, name: str) -> th.Tensor:
        """Positions of a group's agents on the agent axis, as an int64 tensor on the policy's device."""
        return getattr(self, f"_indices_{name}")

    def group_observations(self, observations: th.Tensor, name: str) -> th.Tensor:
        """One group's true observations out of stacked ones.

        :param observations: ``[B, n, obs_max]``
        :param name: the group
        :return: ``[m, B, obs_dim]``, the layout of the group's batched networks
        """
        group = self.agent_groups[name]
        start = self._group_starts[name]
        if start is not None:  # a run of consecutive agents is a view, not a copy
            mine = observations.narrow(1, start, group.size)
        else:
            mine = observations.index_select(1, self.group_indices(name))
        return mine[..., : group.obs_dim].transpose(0, 1)

    def _check_observations(self, observations: th.Tensor) -> th.Tensor:
        expected = tuple(self.observation_space.shape)
        if observations.dim() != 3 or tuple(observations.shape[1:]) != expected:
            raise ValueError(
                f"Expected stacked observations of shape [B, {expected[0]}, {expected[1]}] "
                f"(batch, agents, widest observation), got {list(observations.shape)}"
            )
        return observations.float()

    def _ungroup_agents(self, grouped: th.Tensor) -> th.Tensor:
        # grouped: the groups' agents concatenated on axis 1 in group order; back to environment order.
        return grouped.index_select(1, self._ungroup) if self._grouped_order else grouped

    def _env_action_layout(self, batch: int, device: th.device) -> th.Tensor:
        n = self.agent_groups.n_agents
        if self.agent_groups.all_discrete:
            return th.zeros(batch, n, dtype=th.int64, device=device)
        return th.zeros(batch, n, self.agent_groups.action_max, dtype=th.float32, device=device)

    def _place_env_actions(self, out: th.Tensor, group: AgentGroup, actions: th.Tensor) -> None:
        # actions: [B, m] (Discrete) or [B, m, d] (Box)
        idx = self.group_indices(group.name)
        if self.agent_groups.all_discrete:
            out[:, idx] = actions
        elif group.discrete:
            out[:, idx, 0] = actions.to(out.dtype)
        else:
            out[:, idx, : group.action_dim] = actions.to(out.dtype)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        """Env actions of every agent.

        :param observation: stacked observations ``[B, n, obs_max]``
        :param deterministic: greedy actions (argmax for ``"gumbel"``, plain softmax for ``"softmax"``)
            instead of sampled ones; ``"tanh"`` groups are deterministic either way (their exploration noise
            is added by the algorithm)
        :return: ``[B, n]`` int64 when every group is ``Discrete``, else ``[B, n, action_max]`` float32
            (a ``Discrete`` group's integer in column 0), ``Box`` actions within their bounds
        """
        obs = self._check_observations(observation)
        out = self._env_action_layout(obs.shape[0], obs.device)
        for group in self.agent_groups:
            actions = self.actors[group.name].env_action(self.group_observations(obs, group.name), deterministic)
            self._place_env_actions(out, group, actions.transpose(0, 1))
        return out

    def forward(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self._predict(observation, deterministic=deterministic)

    def critic_actions(self, observations: th.Tensor, target: bool = False, explore: bool = True) -> th.Tensor:
        """Every agent's action as critics consume it, from the online or the target actors.

        :param observations: stacked observations ``[B, n, obs_max]``
        :param target: use the target actors (computed without gradient) instead of the online ones
            (differentiable with respect to the online actors' weights)
        :param explore: sample (Gumbel noise) rather than act greedily; see
            :meth:`sb3_maddpgk.common.action_heads.ActionHead.critic_action`
        :return: ``[B, n, action_max]`` float32, each group's critic form zero-padded to ``action_max``
        """
        obs = self._check_observations(observations)
        actors = self.actor_targets if target else self.actors
        width = self.agent_groups.action_max
        parts = []
        with th.no_grad() if target else nullcontext():
            for group in self.agent_groups:
                actions = actors[group.name].critic_action(self.group_observations(obs, group.name), explore)
                if group.action_dim < width:
                    actions = F.pad(actions, (0, width - group.action_dim))
                parts.append(actions.transpose(0, 1))
            return self._ungroup_agents(parts[0] if len(parts) == 1 else th.cat(parts, dim=1))

    def to_critic_form(self, actions: th.Tensor) -> th.Tensor:
        """Stacked env actions (as :meth:`_predict` lays them out) in critic form.

        :param actions: ``[B, n]`` integers when every group is ``Discrete``, else ``[B, n, action_max]``
        :return: ``[B, n, action_max]`` float32 (one-hot for ``Discrete`` groups, ``[-1, 1]`` for ``"tanh"``)
        """
        n, width = self.agent_groups.n_agents, self.agent_groups.action_max
        expected = (n,) if self.agent_groups.all_discrete else (n, width)
        if actions.dim() != len(expected) + 1 or tuple(actions.shape[1:]) != expected:
            raise ValueError(
                f"Expected stacked env actions of shape [B, {', '.join(map(str, expected))}], got {list(actions.shape)}"
            )
        parts = []
        for group in self.agent_groups:
            mine = actions.index_select(1, self.group_indices(group.name))
            if not self.agent_groups.all_discrete:
                mine = mine[..., 0] if group.discrete else mine[..., : group.action_dim]
            critic = self.action_heads[group.name].to_critic_form(mine)
            parts.append(F.pad(critic.float(), (0, width - group.action_dim)))
        return self._ungroup_agents(th.cat(parts, dim=1))

    def to_env_form(self, critic_actions: th.Tensor) -> th.Tensor:
        """Stacked critic-form actions (e.g. :meth:`critic_actions` plus exploration noise) in env form.

        :param critic_actions: ``[B, n, action_max]``
        :return: stacked env actions, laid out as :meth:`_predict` returns them
        """
        n, width = self.agent_groups.n_agents, self.agent_groups.action_max
        if critic_actions.dim() != 3 or tuple(critic_actions.shape[1:]) != (n, width):
            raise ValueError(
                f"Expected stacked critic actions of shape [B, {n}, {width}], got {list(critic_actions.shape)}"
            )
        out = self._env_action_layout(critic_actions.shape[0], critic_actions.device)
        for group in self.agent_groups:
            mine = critic_actions.index_select(1, self.group_indices(group.name))[..., : group.action_dim]
            self._place_env_actions(out, group, self.action_heads[group.name].from_critic_form(mine.detach()))
        return out

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray | dict[str, np.ndarray], tuple[np.ndarray, ...] | None]:
        """Env actions for stacked observations, or for a dict agent -> observation.

        :param observation: ``[n, obs_max]`` or ``[B, n, obs_max]`` stacked (zero-padded) observations, or
            a dict mapping every agent to its observation ``[obs_dim]`` or ``[B, obs_dim]``
        :param state: unused (no recurrent policies), returned as is
        :param episode_start: unused
        :param deterministic: greedy instead of sampled actions (see :meth:`_predict`)
        :return: the actions and ``state``; actions are laid out as :meth:`_predict` returns them (without
            the batch axis for an unbatched observation), or, for a dict observation, a dict agent ->
            action (an integer or ``[B]`` integers for ``Discrete``, ``[d]`` or ``[B, d]`` for ``Box``)
        """
        self.set_training_mode(False)
        if isinstance(observation, tuple) and len(observation) == 2 and isinstance(observation[1], dict):
            raise ValueError(
                "predict() got a tuple (obs, info): pass the observation only (Gym's reset() returns both)"
            )
        as_dict = isinstance(observation, Mapping)
        stacked = self.stack_observations(observation) if as_dict else np.asarray(observation, dtype=np.float32)
        expected = tuple(self.observation_space.shape)
        if stacked.shape == expected:
            vectorized = False
            stacked = stacked[None]
        elif stacked.ndim == 3 and stacked.shape[1:] == expected:
            vectorized = True
        else:
            raise ValueError(
                f"Unexpected observation shape {stacked.shape}: expected {expected} (agents, widest "
                f"observation) or (n_envs, {expected[0]}, {expected[1]})"
            )
        problem = non_finite_message("The observation", stacked, self.agent_groups.agents)
        if problem is not None:
            raise ValueError(f"{problem}: the actors would choose actions from it. Check the env's observations")
        with th.no_grad():
            actions = self._predict(th.as_tensor(stacked, device=self.device), deterministic=deterministic)
        actions = actions.cpu().numpy()
        if not vectorized:
            actions = actions[0]
        if as_dict:
            return self.unstack_actions(actions), state
        return actions, state

    def stack_observations(self, observations: Mapping[str, np.ndarray]) -> np.ndarray:
        """Stack a dict agent -> observation (``[obs_dim]`` or ``[B, obs_dim]``) into ``[..., n, obs_max]``,
        zero-padding each observation to ``obs_max``."""
        agents = self.agent_groups.agents
        if set(observations) != set(agents):
            raise ValueError(f"Expected observations for exactly the agents {list(agents)}, got {list(observations)}")
        rows = []
        for agent in agents:
            obs = np.asarray(observations[agent], dtype=np.float32)
            width = self.agent_groups.observation_space(agent).shape[0]
            if obs.ndim not in (1, 2) or obs.shape[-1] != width:
                raise ValueError(
                    f"Observation of agent {agent!r} has shape {obs.shape}: expected ({width},) or (B, {width})"
                )
            rows.append(np.pad(obs, [(0, 0)] * (obs.ndim - 1) + [(0, self.agent_groups.obs_max - width)]))
        shapes = {row.shape for row in rows}
        if len(shapes) != 1:
            raise ValueError(f"Agents' observations have different batch shapes: {sorted(shapes)}")
        return np.stack(rows, axis=-2)

    def unstack_actions(self, actions: np.ndarray) -> dict[str, np.ndarray]:
        """Split stacked env actions (``[n, ...]`` or ``[B, n, ...]``) into a dict agent -> action."""
        batch_axes = actions.ndim - (1 if self.agent_groups.all_discrete else 2)
        result = {}
        for group in self.agent_groups:
            for agent, i in zip(group.agents, group.indices, strict=True):
                action = actions[(slice(None),) * batch_axes + (int(i),)]
                if not self.agent_groups.all_discrete:
                    action = action[..., 0].astype(np.int64) if group.discrete else action[..., : group.action_dim]
                result[agent] = action
        return result


MlpPolicy = MADDPGKPolicy
