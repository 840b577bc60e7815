"""Batched per-agent networks: m independent MLPs stored as stacked weights and run as one batched matmul.

A group of m agents each has its own actor (and critic). Running m small ``nn.Linear`` MLPs costs m kernel
launches per layer; stacking their weights ``[m, in, out]`` and calling ``th.baddbmm`` once per layer
computes exactly the same thing in one launch. Every member keeps its own weights, its own optimiser state
and its own gradient clipping:

- Adam (and SGD, RMSprop, AdamW, ...) update each scalar from that scalar's gradient history only, so one
  such optimiser over the stacked weights is exactly m independent optimisers, one per member. This holds
  as long as the loss of the group is the **sum** of the members' losses (a mean over members would scale
  every member's gradient by 1/m, which gradient clipping, unlike Adam, does not ignore).
- :func:`clip_grad_norm_per_member` clips each member's gradient norm on its own, as m separate
  ``torch.nn.utils.clip_grad_norm_`` calls would.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import torch as th
from torch import nn

from sb3_maddpgk.common.checks import check_int


class BatchedLinear(nn.Module):
    """m independent affine layers ``y_j = x_j W_j + b_j`` evaluated with one ``th.baddbmm``.

    Each member is initialised as ``nn.Linear(in_features, out_features)`` would be, member after member,
    drawing from the global torch generator in the same order: under the same seed, member j equals the j-th
    of m ``nn.Linear`` layers created one after another.

    :param n_members: number of members m
    :param in_features: input width of each member
    :param out_features: output width of each member
    :param bias: whether each member has a bias
    """

    def __init__(self, n_members: int, in_features: int, out_features: int, bias: bool = True):
        super().__init__()
        for name, value in (
            ("n_members", n_members),
            ("in_features", in_features),
            ("out_features", out_features),
        ):
            check_int(name, value)
        self.n_members = n_members
        self.in_features = in_features
        self.out_features = out_features
        # [m, in, out] (not nn.Linear's [out, in]) so that x @ W needs no transpose inside baddbmm.
        self.weight = nn.Parameter(th.empty(n_members, in_features, out_features))
        if bias:
            self.bias = nn.Parameter(th.empty(n_members, 1, out_features))
        else:
            self.register_parameter("bias", None)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Initialise every member exactly as ``nn.Linear.reset_parameters`` does."""
        bound = 1.0 / math.sqrt(self.in_features)
        with th.no_grad():
            for j in range(self.n_members):
                # A fresh [out, in] tensor, filled in nn.Linear's memory order, keeps the random stream
                # identical to nn.Linear's (filling a transposed view need not).
                weight = th.empty(self.out_features, self.in_features, dtype=self.weight.dtype)
                nn.init.kaiming_uniform_(weight, a=math.sqrt(5))
                self.weight[j].copy_(weight.T)
                if self.bias is not None:
                    bias = th.empty(self.out_features, dtype=self.bias.dtype)
                    nn.init.uniform_(bias, -bound, bound)
                    self.bias[j, 0].copy_(bias)

    NARROW = 16
    """Layers with fewer outputs than this run as :class:`_NarrowProduct` (see :meth:`forward`)."""

    def forward(self, x: th.Tensor) -> th.Tensor:
        """:param x: ``[m, B, in]``
        :return: ``[m, B, out]``
        """
        if self.out_features < self.NARROW:
            return _NarrowProduct.apply(x, self.weight, self.bias)
        if self.bias is None:
            return th.bmm(x, self.weight)
        return th.baddbmm(self.bias, x, self.weight)

    def extra_repr(self) -> str:
        return (
            f"n_members={self.n_members}, in_features={self.in_features}, "
            f"out_features={self.out_features}, bias={self.bias is not None}"
        )


class _NarrowProduct(th.autograd.Function):
    """``x W + b`` for a layer of few outputs, each product in the orientation BLAS runs fast.

    A batched product whose result has few columns runs several times slower on the CPU than the same product
    with few rows: a 64 -> 5 layer over a batch of 1024 (one thread) takes 345 us as ``x W`` and 72 us as
    ``(W^T x^T)^T``, and its weight gradient 333 us as ``x^T g`` and 60 us as ``(g^T x)^T``. So the forward and
    the weight gradient compute the transposed products; the input gradient ``g W^T`` already has few rows in
    its inner dimension, and for one output it is a broadcast product.
    """

    @staticmethod
    def forward(x: th.Tensor, weight: th.Tensor, bias: th.Tensor | None) -> th.Tensor:
        weight_t, x_t = weight.transpose(1, 2), x.transpose(1, 2)
        out = th.bmm(weight_t, x_t) if bias is None else th.baddbmm(bias.transpose(1, 2), weight_t, x_t)
        # A fresh tensor, never a view of the product: the activation after a hidden layer may work in place.
        return out.transpose(1, 2).clone(memory_format=th.contiguous_format)

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        x, weight, bias = inputs
        ctx.save_for_backward(x, weight)
        ctx.has_bias = bias is not None

    @staticmethod
    def backward(ctx, grad: th.Tensor):
        x, weight = ctx.saved_tensors
        grad_x = grad_weight = grad_bias = None
        if ctx.needs_input_grad[0]:
            one_output = weight.shape[-1] == 1
            grad_x = grad * weight.transpose(1, 2) if one_output else th.bmm(grad, weight.transpose(1, 2))
        if ctx.needs_input_grad[1]:
            grad_weight = th.bmm(grad.transpose(1, 2), x).transpose(1, 2).contiguous()
        if ctx.has_bias and ctx.needs_input_grad[2]:
            grad_bias = grad.sum(dim=1, keepdim=True)
        return grad_x, grad_weight, grad_bias


class BatchedMLP(nn.Module):
    """m MLPs of the same shape, one per member (agent), evaluated together.

    Layers are ``BatchedLinear`` with ``activation_fn`` between them and none after the last.

    With ``share_parameters=True`` the members use one single set of weights (stored with m = 1), so the
    group is one network applied to every member's input; ``agent_id=True`` then appends the member's
    one-hot index to its input so that the shared network can still act differently per member.

    :param n_members: number of members m
    :param in_dim: input width of each member (without the agent id)
    :param out_dim: output width of each member
    :param net_arch: hidden layer widths; ``[]`` gives one affine layer
    :param activation_fn: activation between layers
    :param share_parameters: whether all members share one set of weights
    :param agent_id: whether to append the member's one-hot index to its input (only with shared weights)
    """

    def __init__(
        self,
        n_members: int,
        in_dim: int,
        out_dim: int,
        net_arch: list[int],
        activation_fn: type[nn.Module] = nn.ReLU,
        share_parameters: bool = False,
        agent_id: bool = False,
    ):
        super().__init__()
        check_int("n_members", n_members)
        if isinstance(net_arch, (str, bytes)) or not all(
            isinstance(h, int) and not isinstance(h, bool) and h > 0 for h in net_arch
        ):
            raise ValueError(f"net_arch must be a list of positive ints (hidden layer widths), got {net_arch!r}")
        if agent_id and not share_parameters:
            raise ValueError(
                "agent_id=True needs share_parameters=True: members with their own weights are distinct already"
            )
        self.n_members = n_members
        self.in_dim = in_dim
        self.out_dim = out_dim
        self.net_arch = list(net_arch)
        self.activation_fn = activation_fn
        self.share_parameters = share_parameters
        self.agent_id = agent_id
        self.n_stored = 1 if share_parameters else n_members

        widths = [in_dim + (n_members if agent_id else 0), *self.net_arch, out_dim]
        layers: list[nn.Module] = []
        for i, (w_in, w_out) in enumerate(zip(widths[:-1], widths[1:], strict=True)):
            layers.append(BatchedLinear(self.n_stored, w_in, w_out))
            if i < len(widths) - 2:
                # A ReLU may overwrite the layer's fresh output (no backward needs it): one pass over the
                # hidden activations fewer, and no new tensor to allocate.
                layers.append(nn.ReLU(inplace=True) if activation_fn is nn.ReLU else activation_fn())
        self.net = nn.Sequential(*layers)

    def forward(
        self, x: th.Tensor, delta: th.Tensor | None = None, delta_columns: th.Tensor | None = None
    ) -> th.Tensor:
        """:param x: ``[m, B, in_dim]``, or ``[m, in_dim]`` for a single sample per member
        :param delta: ``[m, B, c]``, added to the columns ``delta_columns`` of each member's input; the first
            layer then computes ``x W + delta W[delta_columns]``, so that the gradient reaches ``delta`` through
            a ``c``-column product instead of through the whole input (MADDPG's actor step changes only the
            agent's own action in an input of every agent's). Only with a batched ``x``.
        :param delta_columns: ``[m, c]`` int64, the input columns that ``delta`` changes, per member
        :return: ``[m, B, out_dim]`` (``[m, out_dim]`` for a ``[m, in_dim]`` input)
        """
        unbatched = x.dim() == 2
        if unbatched:
            x = x.unsqueeze(1)
        if x.dim() != 3 or x.shape[0] != self.n_members or x.shape[-1] != self.in_dim:
            raise ValueError(
                f"Expected input of shape [{self.n_members}, B, {self.in_dim}] or "
                f"[{self.n_members}, {self.in_dim}], got {tuple(x.shape)}"
            )
        m, batch, _ = x.shape
        if (delta is None) != (delta_columns is None):
            raise ValueError("delta and delta_columns go together: give both or neither")
        if delta is not None:
            columns = delta.shape[-1] if delta.dim() == 3 else None
            if unbatched or tuple(delta.shape[:2]) != (m, batch) or tuple(delta_columns.shape) != (m, columns):
                raise ValueError(
                    f"Expected delta [{m}, {batch}, c] and delta_columns [{m}, c] for input {tuple(x.shape)}, "
                    f"got {tuple(delta.shape)} and {tuple(delta_columns.shape)}"
                )
        if self.agent_id:
            ids = th.eye(m, dtype=x.dtype, device=x.device).unsqueeze(1).expand(m, batch, m)
            x = th.cat([x, ids], dim=-1)
        # Shared weights: one network for all members, the member axis folded into the batch.
        folded = (1, m * batch) if self.share_parameters else (m, batch)
        if delta is None:
            out = self.net(x.reshape(*folded, x.shape[-1]))
        else:
            first = self.net[0]
            weight = first.weight.expand(m, -1, -1) if self.share_parameters else first.weight
            rows = weight.gather(1, delta_columns.unsqueeze(-1).expand(-1, -1, weight.shape[-1]))  # [m, c, out]
            hidden = first(x.reshape(*folded, x.shape[-1])) + th.bmm(delta.to(x.dtype), rows).reshape(*folded, -1)
            out = self.net[1:](hidden)
        out = out.reshape(m, batch, self.out_dim)
        return out.squeeze(1) if unbatched else out


def _members_of(params: list[th.Tensor]) -> int:
    sizes = {p.shape[0] if p.dim() > 0 else None for p in params}
    if len(sizes) != 1 or None in sizes:
        shapes = sorted({tuple(p.shape) for p in params})
        raise ValueError(
            "Expected every parameter to be stacked along a common leading member axis "
            f"(as in BatchedLinear/BatchedMLP), got parameter shapes {shapes}"
        )
    return sizes.pop()


def clip_grad_norm_per_member(
    module_or_params: nn.Module | th.Tensor | Iterable[th.Tensor],
    max_norm: float,
    norm_type: float = 2.0,
) -> th.Tensor:
    """Clip each member's gradient norm independently, in place.

    Member j's gradient, taken over all of its parameters (every parameter's row j), is rescaled as
    ``torch.nn.utils.clip_grad_norm_(member_j_parameters, max_norm, norm_type)`` would rescale it, for all
    members at once. Parameters must all be stacked along a leading member axis of the same size m;
    shared parameters (m = 1) form a single member.

    :param module_or_params: a module, a parameter, or an iterable of parameters
    :param max_norm: largest gradient norm allowed per member
    :param norm_type: the p of the p-norm (``float("inf")`` for the max norm)
    :return: each member's total gradient norm before clipping, shape ``[m]`` (zeros when no gradient)
    """
    if isinstance(module_or_params, nn.Module):
        params = list(module_or_params.parameters())
    elif isinstance(module_or_params, th.Tensor):
        params = [module_or_params]
    else:
        params = list(module_or_params)
    if not params:
        raise ValueError("Expected at least one parameter to clip, got none")
    if not isinstance(max_norm, (int, float)) or isinstance(max_norm, bool) or max_norm < 0:
        raise ValueError(f"max_norm must be a non-negative number, got {max_norm!r}")
    n_members = _members_of(params)
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return th.zeros(n_members, device=params[0].device)
    per_param = th.stack(
        [th.linalg.vector_norm(g.detach().reshape(n_members, -1), norm_type, dim=1) for g in grads], dim=1
    )
    total = th.linalg.vector_norm(per_param, norm_type, dim=1)
    # Same coefficient and epsilon as torch.nn.utils.clip_grad_norm_.
    coef = th.clamp(max_norm / (total + 1e-6), max=1.0)
    for g in grads:
        g.detach().mul_(coef.to(g.dtype).reshape(n_members, *([1] * (g.dim() - 1))))
    return total
