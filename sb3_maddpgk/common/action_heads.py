"""How an actor's raw output becomes an action, for the critic and for the environment.

An actor emits one raw vector per agent (logits, or a pre-activation). Every head turns it into two forms:

- the *critic form*: what a centralised critic consumes, a float vector of width ``action_dim``,
  differentiable with respect to the raw output so that the actor can be trained through the critic;
- the *env form*: what the environment receives.

=========== ============== ====================================== ==================================
mode        action space   critic form                            env form
=========== ============== ====================================== ==================================
``gumbel``  ``Discrete``   Gumbel-softmax sample (one-hot with    integer: argmax of the logits, or
                           straight-through gradient by default)  a Gumbel-max (categorical) sample
``tanh``    ``Box``        ``tanh(raw)`` in [-1, 1]               rescaled to [low, high]
``softmax`` ``Box``        softmax of logits (+ Gumbel noise      the same vector
                           when exploring), as openai/maddpg
=========== ============== ====================================== ==================================

All methods work on any leading shape (``[..., action_dim]`` raw outputs), in particular the ``[m, B, d]``
outputs of batched actors.
"""

from __future__ import annotations

import numpy as np
import torch as th
import torch.nn.functional as F
from gymnasium import spaces

ACTION_MODES = ("gumbel", "tanh", "softmax")


def _one_hot_of_max(x: th.Tensor) -> th.Tensor:
    """One-hot of the argmax over the last axis, in ``x``'s dtype (``F.one_hot`` without its index check, which
    reads the indices back and so cannot be compiled)."""
    return th.zeros_like(x).scatter_(-1, x.argmax(dim=-1, keepdim=True), 1.0)


def _gumbel_noise_like(x: th.Tensor) -> th.Tensor:
    # -log(E), E ~ Exp(1), is a standard Gumbel sample; this is how torch's own gumbel_softmax draws it.
    return -th.empty_like(x).exponential_().log()


class ActionHead:
    """Common interface of the action heads; use :func:`make_action_head` to build one.

    :param action_space: the action space of one agent
    """

    mode: str = ""

    def __init__(self, action_space: spaces.Space):
        self.action_space = action_space

    @property
    def action_dim(self) -> int:
        """Width of the raw output and of the critic form."""
        raise NotImplementedError

    def critic_action(self, raw: th.Tensor, explore: bool = True) -> th.Tensor:
        """Critic form of the action, differentiable with respect to ``raw``.

        :param raw: actor output ``[..., action_dim]``
        :param explore: whether to sample (Gumbel noise) rather than act greedily; the ``tanh`` head
            ignores it, its exploration noise is added by the algorithm
        :return: ``[..., action_dim]`` float
        """
        raise NotImplementedError

    def env_action(self, raw: th.Tensor, deterministic: bool = False) -> th.Tensor:
        """Action as the environment takes it (no gradient).

        :param raw: actor output ``[..., action_dim]``
        :param deterministic: whether to act greedily instead of sampling
        """
        raise NotImplementedError

    def to_critic_form(self, env_actions: th.Tensor) -> th.Tensor:
        """Critic form of actions given in env form (e.g. taken from a replay buffer)."""
        raise NotImplementedError

    def from_critic_form(self, critic_actions: th.Tensor) -> th.Tensor:
        """Env form of actions given in critic form (e.g. after exploration noise was added)."""
        raise NotImplementedError

    def regularizer(self, raw: th.Tensor) -> th.Tensor:
        """Penalty on the raw output that keeps it from saturating (openai/maddpg's ``1e-3 * mean(p**2)``
        term, without its coefficient).

        :param raw: actor output ``[m, ..., action_dim]``
        :return: mean of ``raw ** 2`` over every axis but the first, ``[m]``: one value per member, so
            that a group's loss can be a sum of its members' losses
        """
        return raw.pow(2).reshape(raw.shape[0], -1).mean(dim=1)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.action_space})"


class GumbelSoftmaxHead(ActionHead):
    """Logits for a ``Discrete(n)`` space, trained through Gumbel-softmax samples.

    :param action_space: a ``Discrete`` space
    :param hard: straight-through estimator: the critic form is exactly one-hot in the forward pass while
        the gradient is that of the soft sample; ``False`` feeds the soft sample itself
    :param temperature: Gumbel-softmax temperature (lower is closer to one-hot, with noisier gradients)
    """

    mode = "gumbel"

    def __init__(self, action_space: spaces.Discrete, hard: bool = True, temperature: float = 1.0):
        if not isinstance(action_space, spaces.Discrete):
            raise TypeError(f"Action mode 'gumbel' needs a Discrete action space, got {action_space!r}")
        if not isinstance(temperature, (int, float)) or isinstance(temperature, bool) or temperature <= 0:
            raise ValueError(f"temperature must be a positive number, got {temperature!r}")
        super().__init__(action_space)
        self.hard = bool(hard)
        self.temperature = float(temperature)
        self.start = int(action_space.start)

    @property
    def action_dim(self) -> int:
        return int(self.action_space.n)

    def critic_action(self, raw: th.Tensor, explore: bool = True) -> th.Tensor:
        if explore and self.hard and not (th.is_grad_enabled() and raw.requires_grad):
            # Without a gradient the straight-through sample is just the one-hot of a Gumbel-max draw
            # (the same distribution as F.gumbel_softmax's forward value), at a fraction of the cost.
            return _one_hot_of_max(raw + _gumbel_noise_like(raw))
        if explore:
            return F.gumbel_softmax(raw, tau=self.temperature, hard=self.hard, dim=-1)
        soft = F.softmax(raw / self.temperature, dim=-1)
        if not self.hard:
            return soft
        return _one_hot_of_max(soft) - soft.detach() + soft

    def env_action(self, raw: th.Tensor, deterministic: bool = False) -> th.Tensor:
        """:return: ``[...]`` int64 actions (shifted by the space's ``start``)"""
        raw = raw.detach()
        if not deterministic:
            raw = raw + _gumbel_noise_like(raw)
        return raw.argmax(dim=-1) + self.start

    def to_critic_form(self, env_actions: th.Tensor) -> th.Tensor:
        """:param env_actions: integer actions ``[...]`` (or a float tensor holding integers)
        :return: one-hot ``[..., n]`` float32
        """
        return F.one_hot(env_actions.long() - self.start, self.action_dim).float()

    def from_critic_form(self, critic_actions: th.Tensor) -> th.Tensor:
        return critic_actions.argmax(dim=-1) + self.start


class TanhHead(ActionHead):
    """A bounded ``Box`` action squashed by ``tanh``, as Stable-Baselines3's DDPG does.

    The critic form is the squashed value in [-1, 1]; the algorithm adds its exploration noise there, clips
    to [-1, 1] and calls :meth:`unscale` (or :meth:`from_critic_form`) to get the env action. The
    regulariser is the mean squared *pre-tanh* output, which keeps the actor away from tanh's flat tails.

    :param action_space: a ``Box`` with finite bounds
    """

    mode = "tanh"

    def __init__(self, action_space: spaces.Box):
        if not isinstance(action_space, spaces.Box):
            raise TypeError(f"Action mode 'tanh' needs a Box action space, got {action_space!r}")
        if not (np.all(np.isfinite(action_space.low)) and np.all(np.isfinite(action_space.high))):
            raise ValueError(f"Action mode 'tanh' needs finite bounds to rescale [-1, 1] to, got {action_space!r}")
        super().__init__(action_space)
        self.low = np.asarray(action_space.low, dtype=np.float64).reshape(-1)
        self.high = np.asarray(action_space.high, dtype=np.float64).reshape(-1)

    @property
    def action_dim(self) -> int:
        return int(np.prod(self.action_space.shape))

    def _bounds_like(self, x):
        if isinstance(x, th.Tensor):
            dtype = x.dtype if x.is_floating_point() else th.float32
            return (
                th.as_tensor(self.low, dtype=dtype, device=x.device),
                th.as_tensor(self.high, dtype=dtype, device=x.device),
            )
        return self.low, self.high

    def scale(self, action):
        """Map env actions from [low, high] to [-1, 1] (tensor or array, any leading shape)."""
        low, high = self._bounds_like(action)
        return 2.0 * (action - low) / (high - low) - 1.0

    def unscale(self, scaled_action):
        """Map actions from [-1, 1] to [low, high] (tensor or array, any leading shape)."""
        low, high = self._bounds_like(scaled_action)
        return low + 0.5 * (scaled_action + 1.0) * (high - low)

    def critic_action(self, raw: th.Tensor, explore: bool = True) -> th.Tensor:
        return th.tanh(raw)

    def env_action(self, raw: th.Tensor, deterministic: bool = False) -> th.Tensor:
        """:return: ``[..., d]`` float in [low, high]; ``deterministic`` is ignored (the algorithm adds
        the noise)
        """
        return self.unscale(th.tanh(raw.detach()))

    def to_critic_form(self, env_actions: th.Tensor) -> th.Tensor:
        return self.scale(env_actions.float())

    def from_critic_form(self, critic_actions: th.Tensor) -> th.Tensor:
        return self.unscale(critic_actions.clamp(-1.0, 1.0))


class SoftmaxHead(ActionHead):
    """Relaxed-softmax policy of openai/maddpg (and the MADDPG-K paper's code) for a ``Box`` action.

    The action is ``softmax((logits + g) / temperature)`` with Gumbel noise ``g`` when exploring and
    ``softmax(logits / temperature)`` otherwise; critic and environment receive the same vector. It lies in
    the probability simplex, so the space must contain [0, 1]^d (MPE's ``Box(0, 1, (5,))`` does).

    :param action_space: a ``Box`` whose bounds contain [0, 1] in every coordinate
    :param temperature: softmax temperature
    """

    mode = "softmax"

    def __init__(self, action_space: spaces.Box, temperature: float = 1.0):
        if not isinstance(action_space, spaces.Box):
            raise TypeError(f"Action mode 'softmax' needs a Box action space, got {action_space!r}")
        if not (np.all(action_space.low <= 0.0) and np.all(action_space.high >= 1.0)):
            raise ValueError(
                "Action mode 'softmax' emits probability vectors, so the action space must contain [0, 1] "
                f"in every coordinate; got {action_space!r} (use action mode 'tanh' for other bounds)"
            )
        if not isinstance(temperature, (int, float)) or isinstance(temperature, bool) or temperature <= 0:
            raise ValueError(f"temperature must be a positive number, got {temperature!r}")
        super().__init__(action_space)
        self.temperature = float(temperature)

    @property
    def action_dim(self) -> int:
        return int(np.prod(self.action_space.shape))

    def critic_action(self, raw: th.Tensor, explore: bool = True) -> th.Tensor:
        if explore:
            raw = raw + _gumbel_noise_like(raw)
        return F.softmax(raw / self.temperature, dim=-1)

    def env_action(self, raw: th.Tensor, deterministic: bool = False) -> th.Tensor:
        """:return: ``[..., d]`` float probability vectors"""
        return self.critic_action(raw.detach(), explore=not deterministic)

    def to_critic_form(self, env_actions: th.Tensor) -> th.Tensor:
        return env_actions.float()

    def from_critic_form(self, critic_actions: th.Tensor) -> th.Tensor:
        return critic_actions


_HEADS: dict[str, type[ActionHead]] = {
    "gumbel": GumbelSoftmaxHead,
    "tanh": TanhHead,
    "softmax": SoftmaxHead,
}


def default_action_mode(action_space: spaces.Space) -> str:
    """``"gumbel"`` for ``Discrete``, ``"tanh"`` for ``Box``."""
    if isinstance(action_space, spaces.Discrete):
        return "gumbel"
    if isinstance(action_space, spaces.Box):
        return "tanh"
    raise TypeError(f"Unsupported action space {action_space!r}: expected Discrete or Box")


def make_action_head(action_space: spaces.Space, mode: str | None = None, **kwargs) -> ActionHead:
    """Build the action head for one agent's action space.

    :param action_space: ``Discrete`` or ``Box``
    :param mode: ``"gumbel"`` (``Discrete``), ``"tanh"`` or ``"softmax"`` (``Box``); ``None`` picks
        ``"gumbel"`` for ``Discrete`` and ``"tanh"`` for ``Box``
    :param kwargs: options of the head: ``hard`` and ``temperature`` for ``"gumbel"``, ``temperature``
        for ``"softmax"``
    :raises ValueError: for an unknown mode, or a mode that does not fit the space
    """
    if mode is None:
        mode = default_action_mode(action_space)
    if mode not in _HEADS:
        raise ValueError(f"Unknown action mode {mode!r}: expected one of {list(ACTION_MODES)} or None")
    expected = spaces.Discrete if mode == "gumbel" else spaces.Box
    if not isinstance(action_space, expected):
        raise ValueError(
            f"Action mode {mode!r} does not fit action space {action_space!r}: it needs a "
            f"{expected.__name__} space (Discrete: 'gumbel'; Box: 'tanh' or 'softmax')"
        )
    return _HEADS[mode](action_space, **kwargs)
