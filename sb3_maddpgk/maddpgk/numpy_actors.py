"""The online actors as numpy arrays, to choose the actions of a collection step on the CPU.

One env step asks the actors for a handful of tiny matrix products ([n, B, 18] by [18, 64] at N=3, B=1):
torch spends several microseconds of dispatch on each of the ~40 calls that takes, numpy about one. The
weights are copied from the policy (:meth:`NumpyActors.from_policy`) and compared with the policy's by
their in-place version counters (:meth:`NumpyActors.stale`), so an update, ``load_state_dict`` or
``set_parameters`` is noticed at the next step. Exploration noise is drawn from numpy's global generator,
which SB3's ``set_random_seed`` seeds.

It covers the actors that :func:`supported` accepts (ReLU or Tanh between the layers, any action mode) and
leaves every other case, and all of training, to the torch modules.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from torch import nn

from sb3_maddpgk.common.action_heads import GumbelSoftmaxHead, SoftmaxHead, TanhHead
from sb3_maddpgk.common.torch_layers import BatchedLinear

_ACTIVATIONS = {nn.ReLU: lambda x: np.maximum(x, 0.0, out=x), nn.Tanh: lambda x: np.tanh(x, out=x)}


def supported(policy) -> bool:
    """Whether every group's actor can run here: on the CPU, with an activation :data:`_ACTIVATIONS` has."""
    return policy.device.type == "cpu" and policy.activation_fn in _ACTIVATIONS


@dataclass
class _GroupActor:
    name: str
    indices: np.ndarray  # the group's agents on the agent axis
    obs_dim: int
    action_dim: int
    layers: list[tuple[np.ndarray, np.ndarray]]  # ([m or 1, in, out], [m or 1, 1, out])
    activation: object
    share_parameters: bool
    agent_id: bool
    head: object
    whole: bool  # the group is every agent, in order, at the full stacked widths: no gather, no scatter

    def __post_init__(self):
        self.one_hot = np.eye(self.action_dim, dtype=np.float32)

    def raw(self, obs: np.ndarray) -> np.ndarray:
        """:param obs: ``[m, B, obs_dim]`` :return: ``[m, B, action_dim]``"""
        m, batch, _ = obs.shape
        x = obs
        if self.agent_id:
            x = np.concatenate([x, np.broadcast_to(np.eye(m, dtype=x.dtype)[:, None, :], (m, batch, m))], axis=-1)
        if self.share_parameters:
            x = x.reshape(1, m * batch, x.shape[-1])
        last = len(self.layers) - 1
        for i, (weight, bias) in enumerate(self.layers):
            x = np.matmul(x, weight)
            x += bias
            if i < last:
                x = self.activation(x)
        return x.reshape(m, batch, self.action_dim)


def _gumbel(shape: tuple[int, ...]) -> np.ndarray:
    # -log(E), E ~ Exp(1), as the torch heads draw it
    return -np.log(np.random.standard_exponential(shape)).astype(np.float32)


def _softmax(x: np.ndarray) -> np.ndarray:
    x = x - x.max(axis=-1, keepdims=True)
    np.exp(x, out=x)
    x /= x.sum(axis=-1, keepdims=True)
    return x


class NumpyActors:
    """The policy's online actors, choosing critic-form and env-form actions as the torch policy does.

    :param policy: a :class:`~sb3_maddpgk.maddpgk.policies.MADDPGKPolicy` that :func:`supported` accepts
    """

    def __init__(self, policy):
        if not supported(policy):
            raise ValueError(
                f"NumpyActors runs CPU actors with ReLU or Tanh activations, not {policy.activation_fn.__name__} "
                f"on {policy.device}"
            )
        groups = policy.agent_groups
        self.n_agents, self.action_max, self.all_discrete = groups.n_agents, groups.action_max, groups.all_discrete
        every = np.arange(groups.n_agents)
        self._policy = policy
        self._parameters = list(policy.actors.parameters())
        self._versions = self._current_versions()
        self.groups: list[_GroupActor] = []
        for group in groups:
            actor = policy.actors[group.name]
            mlp = actor.mlp
            layers = [
                (layer.weight.detach().numpy().copy(), layer.bias.detach().numpy().copy())
                for layer in mlp.net
                if isinstance(layer, BatchedLinear)
            ]
            self.groups.append(
                _GroupActor(
                    group.name,
                    np.asarray(group.indices),
                    group.obs_dim,
                    group.action_dim,
                    layers,
                    _ACTIVATIONS[policy.activation_fn],
                    mlp.share_parameters,
                    mlp.agent_id,
                    actor.action_head,
                    np.array_equal(group.indices, every)
                    and group.obs_dim == groups.obs_max
                    and group.action_dim == groups.action_max,
                )
            )
        # every group samples one-hots (hard Gumbel): the env's integers are the sampled indices themselves
        self.all_hard = all(isinstance(g.head, GumbelSoftmaxHead) and g.head.hard for g in self.groups)
        # for one_hots: the number each agent's actions start from, and how many it has
        self._start = np.zeros(self.n_agents, dtype=np.int64)
        self._width = np.zeros(self.n_agents, dtype=np.int64)
        for group in self.groups:
            self._start[group.indices] = group.head.start if isinstance(group.head, GumbelSoftmaxHead) else 0
            self._width[group.indices] = group.action_dim

    def _current_versions(self) -> tuple[int, ...]:
        return tuple(p._version for p in self._parameters)

    def stale(self, policy) -> bool:
        """Whether ``policy`` is another policy, its actors left the CPU, or their weights changed since this copy
        was made (``load_state_dict``, SB3's ``set_parameters`` and unfused optimisers write in place, which raises
        the version counters; a fused optimiser's step does not, so the algorithm drops its copy after an update)."""
        return (
            policy is not self._policy
            or self._current_versions() != self._versions
            or self._parameters[0].device.type != "cpu"
        )

    def act(self, observations: np.ndarray, explore: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """The env actions and the critic actions of one choice: :meth:`env_actions` of :meth:`critic_actions`,
        with the same random draws. Where every group samples one-hots from a single agent axis (simple_spread's
        one group, one env), the sampled indices are the env actions, without a second pass.

        :param observations: ``[B, n, obs_max]``
        :return: ``[B, n]`` int64 (all ``Discrete``) or ``[B, n, action_max]`` float32, and ``[B, n, action_max]``
        """
        obs = np.asarray(observations, dtype=np.float32)
        if len(self.groups) == 1 and self.all_hard and self.groups[0].whole and obs.shape[0] == 1:
            group = self.groups[0]
            raw = group.raw(obs.transpose(1, 0, 2))  # [n, 1, a]: for one env the view is laid out as the gather
            choice = (raw + _gumbel(raw.shape) if explore else raw).argmax(axis=-1)  # [n, 1]
            return choice.T + group.head.start, group.one_hot[choice.T]
        critic_actions = self.critic_actions(obs, explore)
        return self.env_actions(critic_actions), critic_actions

    def critic_actions(self, observations: np.ndarray, explore: bool = True) -> np.ndarray:
        """As :meth:`MADDPGKPolicy.critic_actions` with the online actors, without gradient.

        :param observations: ``[B, n, obs_max]``
        :param explore: sample (Gumbel noise) rather than act greedily, as the torch heads do
        :return: ``[B, n, action_max]`` float32
        """
        obs = np.asarray(observations, dtype=np.float32)
        out = np.zeros((obs.shape[0], self.n_agents, self.action_max), dtype=np.float32)
        for group in self.groups:
            raw = group.raw(obs[:, group.indices, : group.obs_dim].transpose(1, 0, 2))
            out[:, group.indices, : group.action_dim] = self._critic_form(group.head, raw, explore).transpose(1, 0, 2)
        return out

    @staticmethod
    def _critic_form(head, raw: np.ndarray, explore: bool) -> np.ndarray:
        if isinstance(head, TanhHead):
            return np.tanh(raw)
        noisy = raw + _gumbel(raw.shape) if explore else raw
        if isinstance(head, GumbelSoftmaxHead) and head.hard:
            return np.eye(raw.shape[-1], dtype=np.float32)[noisy.argmax(axis=-1)]
        if isinstance(head, (GumbelSoftmaxHead, SoftmaxHead)):
            return _softmax(noisy / head.temperature)
        raise TypeError(f"No numpy form for {head!r}")

    def one_hots(self, env_actions: np.ndarray) -> np.ndarray:
        """As :meth:`MADDPGKPolicy.to_critic_form` where every group is ``Discrete``: ``[B, n]`` integers to
        ``[B, n, action_max]`` float32 one-hots (the uniform actions before ``learning_starts``).

        :raises ValueError: if a group is not ``Discrete``, or an action is out of its range
        """
        if not self.all_discrete:
            raise ValueError("one_hots needs every group Discrete; use the policy's to_critic_form")
        choice = np.asarray(env_actions) - self._start
        if choice.ndim != 2 or choice.shape[1] != self.n_agents or choice.min() < 0 or (choice >= self._width).any():
            raise ValueError(
                f"Expected [B, {self.n_agents}] integer actions within each agent's Discrete space, got {env_actions!r}"
            )
        # a 1 at each action, scattered into zeros (a tenth of the cost of gathering rows of an identity)
        out = np.zeros((choice.shape[0] * self.n_agents, self.action_max), dtype=np.float32)
        out[np.arange(out.shape[0]), choice.reshape(-1)] = 1.0
        return out.reshape(choice.shape[0], self.n_agents, self.action_max)

    def env_actions(self, critic_actions: np.ndarray) -> np.ndarray:
        """As :meth:`MADDPGKPolicy.to_env_form`: ``[B, n]`` int64 when every group is ``Discrete``, else
        ``[B, n, action_max]`` float32."""
        batch = critic_actions.shape[0]
        if self.all_discrete:
            out = np.zeros((batch, self.n_agents), dtype=np.int64)
        else:
            out = np.zeros((batch, self.n_agents, self.action_max), dtype=np.float32)
        for group in self.groups:
            mine = critic_actions[:, group.indices, : group.action_dim]
            head = group.head
            if isinstance(head, GumbelSoftmaxHead):
                actions = mine.argmax(axis=-1) + head.start
                if self.all_discrete:
                    out[:, group.indices] = actions
                else:
                    out[:, group.indices, 0] = actions
            elif isinstance(head, TanhHead):
                out[:, group.indices, : group.action_dim] = head.unscale(np.clip(mine, -1.0, 1.0))
            else:
                out[:, group.indices, : group.action_dim] = mine
        return out
