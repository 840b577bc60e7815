"""What each critic sees: the layout of its input, and the gather that builds it from a batch.

A critic's input is a sequence of *slots*, one per agent it sees, concatenated in slot order.
Slots come in blocks (:class:`SlotBlock`) whose agents share a width:

- a block of group ``g`` (``SlotBlock(group=g, count=c)``): each slot is
  ``[obs (obs_dim of g), action (action_dim of g)]``, the group's true widths, no padding;
- a block of any group (``SlotBlock(group=None, count=c)``): each slot is
  ``[obs (obs_max), action (action_max), group one-hot (len(groups))]``, observations and actions
  zero-padded to the widest group, the one-hot saying whose they are.

So the input of a critic whose layout is ``(SlotBlock(0, 2), SlotBlock(None, 1))`` over two
groups is ``[o_a, a_a, o_b, a_b, o_c (padded), a_c (padded), onehot_c]`` for the agents ``a, b, c``
named by its neighbour row, in that order. Which agent fills a slot comes from the neighbour
index sets (:mod:`sb3_maddpgk.common.neighbors`); for ``k=None`` it is slot ``j`` = agent ``j``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch as th

from sb3_maddpgk.common.agent_groups import AgentGroup, AgentGroups
from sb3_maddpgk.common.neighbors import group_blocks, validate_k


@dataclass(frozen=True)
class SlotBlock:
    """``count`` consecutive slots of a critic input.

    :param group: number of the group whose agents fill these slots (each slot then has that
        group's true ``obs_dim + action_dim`` features), or ``None`` for agents of any group
        (each slot: padded observation, padded action, group one-hot)
    :param count: number of slots
    """

    group: int | None
    count: int


def critic_layout(groups: AgentGroups, k) -> dict[str, tuple[SlotBlock, ...]]:
    """Slot blocks of the critic of each group's agents.

    - ``k=None`` (MADDPG): every agent in environment order; consecutive agents of one group
      form one block (simple_tag: ``adversary x 3, agent x 1``).
    - ``k: int`` with one group: one block of ``min(k, n - 1) + 1`` slots of that group.
    - ``k: int`` with several groups: one block of ``min(k, n - 1) + 1`` slots of any group;
      ``k=0`` is one slot of the agent's own group.
    - ``k: dict``: the own-group block (the agent and its nearest own-group agents), then one
      block per other group in environment order, those with a count of 0 left out.

    :param groups: the agent groups
    :param k: as for :class:`~sb3_maddpgk.common.neighbors.NeighborSearch`
    :return: group name -> its agents' critic layout
    """
    k = validate_k(k, groups)
    n = groups.n_agents
    if k is None:
        runs: list[SlotBlock] = []
        for g in groups.group_index.tolist():
            if runs and runs[-1].group == g:
                runs[-1] = SlotBlock(g, runs[-1].count + 1)
            else:
                runs.append(SlotBlock(g, 1))
        return {name: tuple(runs) for name in groups.names}
    if isinstance(k, dict):
        return {name: tuple(SlotBlock(h, c) for h, c in row if c > 0) for name, row in group_blocks(groups, k).items()}
    width = min(k, n - 1) + 1
    if groups.homogeneous:
        return {groups.names[0]: (SlotBlock(0, width),)}
    if k == 0:
        return {name: (SlotBlock(g, 1),) for g, name in enumerate(groups.names)}
    return {name: (SlotBlock(None, width),) for name in groups.names}


def slot_width(groups: AgentGroups, block: SlotBlock) -> int:
    """Features in one slot of a block."""
    if block.group is None:
        return groups.obs_max + groups.action_max + len(groups)
    group = groups.groups[block.group]
    return group.obs_dim + group.action_dim


def critic_input_dim(groups: AgentGroups, layout_of_group: tuple[SlotBlock, ...]) -> int:
    """Width of a critic input with this layout: the sum of its slots' widths.

    :param groups: the agent groups
    :param layout_of_group: one group's entry of :func:`critic_layout`
    """
    return sum(block.count * slot_width(groups, block) for block in layout_of_group)


def gather_critic_input(
    observations: th.Tensor,
    actions: th.Tensor,
    neighbors: th.Tensor | None,
    group: AgentGroup,
    groups: AgentGroups,
    layout: tuple[SlotBlock, ...],
    own_actions: th.Tensor | None = None,
    workspace: dict | None = None,
) -> th.Tensor:
    """Critic inputs of every agent of one group, for a whole batch, by indexing only.

    :param observations: ``[B, n, obs_max]`` stacked (padded) observations
    :param actions: ``[B, n, action_max]`` stacked actions as the critic consumes them (one-hot
        for ``Discrete``)
    :param neighbors: ``[B, m, K_g]`` int64 neighbour rows of this group's ``m`` agents
        (``neighbors[:, group.indices, :K_g]`` of the buffer's), with ``K_g`` the total count of
        ``layout``; ``None`` for every agent in environment order (``k=None``)
    :param group: the group whose critics these inputs are for
    :param groups: all agent groups
    :param layout: the group's layout (:func:`critic_layout`)
    :param own_actions: ``[m, B, action_dim]`` actions that replace, in each agent's own input,
        only its own action (the slot whose agent is itself); the neighbours' actions stay as
        given. Gradients flow to them (MADDPG's actor update).
    :param workspace: a dict the caller keeps between calls, where the gather keeps its large intermediate
        tensors and writes into them again next time instead of allocating (fresh memory of this size is
        paged in at every allocation: about as costly as the gather itself). The result may then be a view of
        the workspace, valid until the next call with the same dict. Ignored where gradients are recorded.
    :return: ``[m, B, critic_input_dim(groups, layout)]``; for ``neighbors=None`` without
        ``own_actions`` every agent's input is the same, and this is one ``[B, D]`` input
        expanded (a view, not a copy)
    """
    if observations.dim() != 3 or actions.dim() != 3 or observations.shape[:2] != actions.shape[:2]:
        raise ValueError(
            f"Expected observations [B, n, obs_max] and actions [B, n, action_max], got "
            f"{tuple(observations.shape)} and {tuple(actions.shape)}"
        )
    batch, n = observations.shape[:2]
    if n != groups.n_agents:
        raise ValueError(f"observations have {n} agents, the groups have {groups.n_agents}")
    device = observations.device
    m = group.size
    total = sum(block.count for block in layout)
    if own_actions is not None and tuple(own_actions.shape) != (m, batch, group.action_dim):
        raise ValueError(
            f"own_actions must be [m={m}, B={batch}, action_dim={group.action_dim}], got {tuple(own_actions.shape)}"
        )
    if neighbors is None:
        if total != n:
            raise ValueError(f"neighbors=None means all {n} agents in order, but the layout has {total} slots")
        return _gather_fixed_order(observations, actions, group, groups, layout, own_actions)
    if neighbors.dim() != 3 or neighbors.shape[0] != batch or neighbors.shape[1] != m:
        raise ValueError(
            f"neighbors must be [B={batch}, m={m}, K_g] for group {group.name!r}, got {tuple(neighbors.shape)}"
        )
    if neighbors.shape[2] < total:
        raise ValueError(
            f"The layout of group {group.name!r} has {total} slots, neighbors only {neighbors.shape[2]} columns"
        )
    rows = neighbors[:, :, :total].transpose(0, 1).long()
    obs_max, action_max = groups.obs_max, groups.action_max
    if own_actions is not None or (th.is_grad_enabled() and (observations.requires_grad or actions.requires_grad)):
        workspace = None
    width = obs_max + action_max
    features = th.cat(
        [observations, actions.to(observations.dtype)],
        dim=-1,
        out=_scratch(workspace, "features", (batch, n, width), observations),
    ).reshape(batch * n, width)
    # Row r of sample b is features[b * n + r]: one flat take instead of two index tensors.
    flat = (rows + (th.arange(batch, device=device) * n)[None, :, None]).reshape(-1)
    # index_select on a contiguous table is several times faster than advanced indexing on CPU.
    slots = th.index_select(
        features, 0, flat, out=_scratch(workspace, "slots", (flat.shape[0], width), observations)
    ).reshape(*rows.shape, width)
    if own_actions is not None:
        own = th.tensor(group.indices.tolist(), device=device)[:, None]
        own_cols = slice(obs_max, obs_max + group.action_dim)
        if bool((rows[:, :, 0] == own).all()):
            # Neighbour search puts the agent itself in slot 0: write its action there (autograd
            # records the copy, so gradients reach own_actions).
            slots[:, :, 0, own_cols] = own_actions.to(slots.dtype)
        else:
            # The own action goes in wherever the slot's agent is the agent itself; only the first
            # action_dim action columns change (the rest are the zero padding of a narrower group).
            mine = th.nn.functional.pad(own_actions.to(slots.dtype), (obs_max, action_max - group.action_dim))
            columns = th.zeros(slots.shape[-1], dtype=th.bool, device=device)
            columns[own_cols] = True
            is_self = (rows == own[:, :, None]).unsqueeze(-1)
            slots = th.where(is_self & columns, mine.unsqueeze(2), slots)
    group_index = th.tensor(groups.group_index.tolist(), device=device)
    parts = []
    start = 0
    for block in layout:
        block_slots = slots[:, :, start : start + block.count]
        if block.group is None:
            ids = group_index[rows[:, :, start : start + block.count]]
            one_hot = th.nn.functional.one_hot(ids, len(groups)).to(slots.dtype)
            block_slots = th.cat([block_slots, one_hot], dim=-1)
        else:
            slot_group = groups.groups[block.group]
            if slot_group.obs_dim < obs_max or slot_group.action_dim < action_max:
                block_slots = th.cat(
                    [
                        block_slots[..., : slot_group.obs_dim],
                        block_slots[..., obs_max : obs_max + slot_group.action_dim],
                    ],
                    dim=-1,
                )
        parts.append(block_slots.reshape(m, batch, -1))
        start += block.count
    return parts[0] if len(parts) == 1 else th.cat(parts, dim=-1)


def _scratch(workspace: dict | None, key: str, shape: tuple[int, ...], like: th.Tensor) -> th.Tensor | None:
    """The workspace's tensor ``key`` of this shape (made on first use), or None without a workspace."""
    if workspace is None:
        return None
    tensor = workspace.get(key)
    if tensor is None or tuple(tensor.shape) != shape or tensor.dtype != like.dtype or tensor.device != like.device:
        tensor = workspace[key] = th.empty(shape, dtype=like.dtype, device=like.device)
    return tensor


def own_action_columns(
    neighbors: th.Tensor | None, group: AgentGroup, groups: AgentGroups, layout: tuple[SlotBlock, ...]
) -> th.Tensor | None:
    """Where each agent's own action lies in its critic input: ``[m, action_dim]`` column indices.

    With neighbour rows the agent is in slot 0 (neighbour search puts it first); for ``neighbors=None``
    (every agent in order) agent ``j`` is in slot ``j``. Replacing these columns is what
    :func:`gather_critic_input` does with ``own_actions``.

    :param neighbors: the neighbour rows given to :func:`gather_critic_input`, or None
    :return: the columns, or None where some row does not put the agent first (the columns then differ
        between samples; build the input with ``own_actions`` instead)
    """
    device = neighbors.device if neighbors is not None else None
    own = th.tensor(group.indices.tolist(), device=device)
    if neighbors is None:
        starts = th.cat(_action_starts(groups, layout))[own]
    else:
        if not bool((neighbors[:, :, 0] == own).all()):
            return None
        first = layout[0]
        start = groups.obs_max if first.group is None else groups.groups[first.group].obs_dim
        starts = th.full((group.size,), start, dtype=th.int64, device=device)
    return starts[:, None] + th.arange(group.action_dim, device=device)


def _slot_widths(groups: AgentGroups, block: SlotBlock) -> tuple[int, int]:
    if block.group is None:
        return groups.obs_max, groups.action_max
    return groups.groups[block.group].obs_dim, groups.groups[block.group].action_dim


def _action_starts(groups: AgentGroups, layout: tuple[SlotBlock, ...], device=None) -> list[th.Tensor]:
    """Column where each slot's action starts, block by block (slot j is agent j for ``k=None``)."""
    starts = []
    col = 0
    for block in layout:
        obs_w, _ = _slot_widths(groups, block)
        width = slot_width(groups, block)
        starts.append(col + obs_w + width * th.arange(block.count, device=device))
        col += block.count * width
    return starts


def _gather_fixed_order(observations, actions, group, groups, layout, own_actions):
    """``k=None``: every critic sees the same input, so it is built once and broadcast.

    Without ``own_actions`` the result is an expanded view shared by the group's agents.
    """
    batch = observations.shape[0]
    device = observations.device
    parts = []
    slot = 0
    for block in layout:
        agents = slice(slot, slot + block.count)
        obs_w, act_w = _slot_widths(groups, block)
        pieces = [observations[:, agents, :obs_w], actions[:, agents, :act_w].to(observations.dtype)]
        if block.group is None:
            ids = th.tensor(groups.group_index[agents].tolist(), device=device)
            pieces.append(th.nn.functional.one_hot(ids, len(groups)).to(observations.dtype).expand(batch, -1, -1))
        parts.append(th.cat(pieces, dim=-1).reshape(batch, -1))
        slot += block.count
    base = th.cat(parts, dim=-1)
    m = group.size
    if own_actions is None:
        return base.expand(m, batch, base.shape[-1])
    starts = th.cat(_action_starts(groups, layout, device))[th.tensor(group.indices.tolist(), device=device)]
    cols = (starts[:, None] + th.arange(group.action_dim, device=device)).unsqueeze(1).expand(m, batch, -1)
    return base.expand(m, batch, base.shape[-1]).scatter(2, cols, own_actions.to(base.dtype))
