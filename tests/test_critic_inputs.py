import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from sb3_maddpgk.common.agent_groups import AgentGroups
from sb3_maddpgk.common.critic_inputs import (
    SlotBlock,
    critic_input_dim,
    critic_layout,
    gather_critic_input,
    own_action_columns,
)
from sb3_maddpgk.common.neighbors import NeighborSearch


def _groups(spec):
    """Groups from (name, count, obs_dim, n_actions) in agent order."""
    agents, obs, act = [], {}, {}
    for name, count, obs_dim, n_actions in spec:
        for i in range(count):
            agent = f"{name}_{i}"
            agents.append(agent)
            obs[agent] = spaces.Box(-1, 1, (obs_dim,), np.float32)
            act[agent] = spaces.Discrete(n_actions)
    return AgentGroups.from_spaces(agents, obs, act)


def _batch(groups, batch):
    """Observations o[b, i, f] = 100 b + 10 i + f + 1 on each agent's true width, actions one-hot."""
    n = groups.n_agents
    obs = th.zeros(batch, n, groups.obs_max)
    act = th.zeros(batch, n, groups.action_max)
    for i in range(n):
        group = groups.groups[groups.group_index[i]]
        for b in range(batch):
            obs[b, i, : group.obs_dim] = th.arange(group.obs_dim) + 100 * b + 10 * i + 1
            act[b, i, (b + i) % group.action_dim] = 1.0
    return obs, act


def _neighbors(search, positions, group):
    rows = th.as_tensor(search(positions).astype(np.int64))
    return rows[:, th.tensor(group.indices), : search.group_widths[group.name]]


def test_line_of_four_agents_k2_written_out_by_hand():
    groups = _groups([("agent", 4, 2, 3)])
    positions = np.array([[[0.0], [1.0], [3.0], [7.0]]] * 2)
    search = NeighborSearch(2, groups)
    layout = critic_layout(groups, 2)["agent"]
    assert layout == (SlotBlock(0, 3),)
    assert critic_input_dim(groups, layout) == 3 * (2 + 3)
    obs, act = _batch(groups, 2)
    group = groups["agent"]
    got = gather_critic_input(obs, act, _neighbors(search, positions, group), group, groups, layout)
    assert got.shape == (4, 2, 15)
    # Neighbours by distance: 0 -> (1, 2), 1 -> (0, 2), 2 -> (1, 0), 3 -> (2, 1).
    # Sample 1, agent 2: slots agent 2, agent 1, agent 0, each [obs 2, one-hot action 3],
    # where agent i's action in sample b is (b + i) % 3.
    agent_2 = [121.0, 122.0] + [1.0, 0.0, 0.0]  # obs 100 + 20 + (1, 2); action (1 + 2) % 3 = 0
    agent_1 = [111.0, 112.0] + [0.0, 0.0, 1.0]  # action (1 + 1) % 3 = 2
    agent_0 = [101.0, 102.0] + [0.0, 1.0, 0.0]  # action (1 + 0) % 3 = 1
    expected = agent_2 + agent_1 + agent_0
    assert got[2, 1].tolist() == expected
    # Sample 0, agent 3: agent 3, agent 2, agent 1.
    assert got[3, 0].tolist() == [31.0, 32.0, 1, 0, 0, 21.0, 22.0, 0, 0, 1, 11.0, 12.0, 0, 1, 0]


def test_two_groups_int_k_slots_carry_padding_and_group_one_hot():
    groups = _groups([("adversary", 2, 3, 2), ("agent", 1, 2, 3)])
    layout = critic_layout(groups, 1)
    assert layout == {"adversary": (SlotBlock(None, 2),), "agent": (SlotBlock(None, 2),)}
    assert critic_input_dim(groups, layout["agent"]) == 2 * (3 + 3 + 2)
    positions = np.array([[[0.0], [5.0], [4.0]]])
    search = NeighborSearch(1, groups)
    obs, act = _batch(groups, 1)
    group = groups["agent"]
    got = gather_critic_input(obs, act, _neighbors(search, positions, group), group, groups, layout["agent"])
    # The agent (index 2, at 4) sees itself and adversary 1 (at 5). Its obs width 2 is padded to 3,
    # its Discrete(3) action fills action_max 3; adversary 1's Discrete(2) action is padded to 3.
    assert got.shape == (1, 1, 16)
    assert got[0, 0].tolist() == [
        21.0,
        22.0,
        0.0,
        0.0,
        0.0,
        1.0,
        0.0,
        1.0,  # agent: obs, action (0+2)%3 = 2, group 1
        11.0,
        12.0,
        13.0,
        0.0,
        1.0,
        0.0,
        1.0,
        0.0,  # adversary 1: obs, action (0+1)%2 = 1, group 0
    ]


def test_dict_k_blocks_have_true_widths_without_padding():
    groups = _groups([("adversary", 2, 3, 2), ("agent", 1, 2, 3)])
    k = {"adversary": 1, "agent": 1}
    layout = critic_layout(groups, k)
    assert layout == {
        "adversary": (SlotBlock(0, 2), SlotBlock(1, 1)),
        "agent": (SlotBlock(1, 1), SlotBlock(0, 1)),
    }
    assert critic_input_dim(groups, layout["adversary"]) == 2 * (3 + 2) + (2 + 3)
    assert critic_input_dim(groups, layout["agent"]) == (2 + 3) + (3 + 2)
    positions = np.array([[[0.0], [5.0], [4.0]]])
    search = NeighborSearch(k, groups)
    obs, act = _batch(groups, 1)
    group = groups["adversary"]
    got = gather_critic_input(obs, act, _neighbors(search, positions, group), group, groups, layout["adversary"])
    assert got.shape == (2, 1, 15)
    # Adversary 0: itself, adversary 1, then the agent.
    assert got[0, 0].tolist() == [1, 2, 3, 1, 0, 11, 12, 13, 0, 1, 21, 22, 0, 0, 1]
    assert got[1, 0].tolist() == [11, 12, 13, 0, 1, 1, 2, 3, 1, 0, 21, 22, 0, 0, 1]
    # A group with a count of 0 leaves no block.
    assert critic_layout(groups, {"agent": 1})["agent"] == (SlotBlock(1, 1),)


def test_k_none_is_every_agent_in_env_order_in_group_runs():
    groups = _groups([("adversary", 3, 4, 5), ("agent", 1, 3, 5)])
    layout = critic_layout(groups, None)
    assert layout["adversary"] == layout["agent"] == (SlotBlock(0, 3), SlotBlock(1, 1))
    assert critic_input_dim(groups, layout["agent"]) == 3 * (4 + 5) + (3 + 5)
    obs, act = _batch(groups, 2)
    group = groups["agent"]
    got = gather_critic_input(obs, act, None, group, groups, layout["agent"])
    expected = th.cat([th.cat([obs[1, i, :4], act[1, i]]) for i in range(3)] + [th.cat([obs[1, 3, :3], act[1, 3]])])
    assert th.equal(got[0, 1], expected)


def test_k0_and_single_group_layouts():
    groups = _groups([("adversary", 2, 3, 2), ("agent", 2, 2, 3)])
    assert critic_layout(groups, 0) == {"adversary": (SlotBlock(0, 1),), "agent": (SlotBlock(1, 1),)}
    assert critic_layout(groups, 10) == {"adversary": (SlotBlock(None, 4),), "agent": (SlotBlock(None, 4),)}
    one = _groups([("agent", 5, 6, 5)])
    assert critic_layout(one, 2) == {"agent": (SlotBlock(0, 3),)}
    assert critic_layout(one, 9) == {"agent": (SlotBlock(0, 5),)}
    with pytest.raises(ValueError, match="k must be >= 0"):
        critic_layout(one, -1)


def test_own_actions_replace_only_the_agents_own_slot_and_carry_the_gradient():
    groups = _groups([("agent", 4, 2, 3)])
    positions = np.array([[[0.0], [1.0], [3.0], [7.0]]] * 2)
    search = NeighborSearch(2, groups)
    layout = critic_layout(groups, 2)["agent"]
    group = groups["agent"]
    obs, act = _batch(groups, 2)
    rows = _neighbors(search, positions, group)
    base = gather_critic_input(obs, act, rows, group, groups, layout)
    own = th.full((4, 2, 3), 0.5, requires_grad=True)
    got = gather_critic_input(obs, act, rows, group, groups, layout, own_actions=own)
    # Self is slot 0: its action columns 2:5 change, nothing else does.
    assert th.equal(got[..., 2:5], own.detach())
    assert th.equal(got[..., :2], base[..., :2]) and th.equal(got[..., 5:], base[..., 5:])
    weights = th.randn_like(got)
    (got * weights).sum().backward()
    assert th.equal(own.grad, weights[..., 2:5])


def test_own_action_follows_the_agents_index_not_slot_zero():
    groups = _groups([("adversary", 2, 3, 2), ("agent", 1, 2, 3)])
    obs, act = _batch(groups, 1)
    # k=None: the agent (index 2) is the last slot; mixed int k: a row where self is not first.
    group = groups["agent"]
    layout = critic_layout(groups, None)["agent"]
    own = th.tensor([[[0.25, 0.5, 0.25]]], requires_grad=True)
    got = gather_critic_input(obs, act, None, group, groups, layout, own_actions=own)
    base = gather_critic_input(obs, act, None, group, groups, layout)
    assert th.equal(got[0, 0, -3:], own[0, 0].detach())
    assert th.equal(got[0, 0, :-3], base[0, 0, :-3])
    layout = critic_layout(groups, 1)["agent"]
    rows = th.tensor([[[0, 2]]])
    got = gather_critic_input(obs, act, rows, group, groups, layout, own_actions=own)
    base = gather_critic_input(obs, act, rows, group, groups, layout)
    # Slot 1 (width 8): obs 3, action padded to 3, one-hot 2; the agent's own action is 3 wide.
    assert th.equal(got[0, 0, 8 + 3 : 8 + 6], own[0, 0].detach())
    mask = th.ones(16, dtype=th.bool)
    mask[11:14] = False
    assert th.equal(got[0, 0, mask], base[0, 0, mask])
    got.sum().backward()
    assert th.equal(own.grad, th.ones_like(own))


def test_gather_rejects_mismatched_shapes():
    groups = _groups([("agent", 4, 2, 3)])
    layout = critic_layout(groups, 2)["agent"]
    group = groups["agent"]
    obs, act = _batch(groups, 2)
    rows = th.zeros(2, 4, 3, dtype=th.long)
    with pytest.raises(ValueError, match=r"neighbors must be \[B=2, m=4, K_g\]"):
        gather_critic_input(obs, act, rows[:1], group, groups, layout)
    with pytest.raises(ValueError, match="layout of group 'agent' has 3 slots"):
        gather_critic_input(obs, act, rows[..., :2], group, groups, layout)
    with pytest.raises(ValueError, match="own_actions must be"):
        gather_critic_input(obs, act, rows, group, groups, layout, own_actions=th.zeros(4, 2, 2))
    with pytest.raises(ValueError, match="observations have 3 agents"):
        gather_critic_input(obs[:, :3], act[:, :3], rows, group, groups, layout)
    with pytest.raises(ValueError, match="all 4 agents in order"):
        gather_critic_input(obs, act, None, group, groups, layout)


def test_three_groups_dict_k_blocks_and_values_of_groups_that_are_not_first():
    # Agents 0 lead_0 (obs 2, Discrete(2)); 1-3 adversary_0..2 (obs 3, Discrete(3)); 4-5 agent_0..1
    # (obs 1, Discrete(2)), on a line.
    groups = _groups([("lead", 1, 2, 2), ("adversary", 3, 3, 3), ("agent", 2, 1, 2)])
    k = {"lead": 1, "adversary": 2, "agent": 1}
    positions = np.array([[[0.0], [10.0], [4.0], [7.0], [9.0], [1.0]]])
    layout = critic_layout(groups, k)
    # Own group first (the agent at its head), then the other groups in environment order.
    assert layout == {
        "lead": (SlotBlock(0, 1), SlotBlock(1, 2), SlotBlock(2, 1)),
        "adversary": (SlotBlock(1, 3), SlotBlock(0, 1), SlotBlock(2, 1)),
        "agent": (SlotBlock(2, 2), SlotBlock(0, 1), SlotBlock(1, 2)),
    }
    search = NeighborSearch(k, groups)
    rows = search(positions)[0]
    assert rows[0, :4].tolist() == [0, 2, 3, 5]
    # adversary_2 (at 7) has adversary_0 (10) and adversary_1 (4) both 3 away: the lower index first.
    assert rows[1:4].tolist() == [[1, 3, 2, 0, 4], [2, 3, 1, 0, 5], [3, 1, 2, 0, 4]]
    assert rows[4:].tolist() == [[4, 5, 0, 1, 3], [5, 4, 0, 2, 3]]
    obs, act = _batch(groups, 1)
    adversary = groups["adversary"]
    got = gather_critic_input(
        obs, act, _neighbors(search, positions, adversary), adversary, groups, layout["adversary"]
    )
    assert got.shape == (3, 1, 3 * (3 + 3) + (2 + 2) + (1 + 2))
    # adversary_1: itself, adversary_2, adversary_0 [obs 3, one-hot of (b + i) % 3], the lead
    # [obs 2, one-hot of i % 2], agent_1 [obs 1, one-hot of i % 2].
    assert got[1, 0].tolist() == [
        *[21, 22, 23, 0, 0, 1],
        *[31, 32, 33, 1, 0, 0],
        *[11, 12, 13, 0, 1, 0],
        *[1, 2, 1, 0],
        *[51, 0, 1],
    ]
    agent = groups["agent"]
    got = gather_critic_input(obs, act, _neighbors(search, positions, agent), agent, groups, layout["agent"])
    assert got.shape == (2, 1, 2 * (1 + 2) + (2 + 2) + 2 * (3 + 3))
    # agent_0: itself, agent_1, the lead, adversary_0 (1 away), adversary_2 (2 away).
    assert got[0, 0].tolist() == [
        *[41, 1, 0],
        *[51, 0, 1],
        *[1, 2, 1, 0],
        *[11, 12, 13, 0, 1, 0],
        *[31, 32, 33, 1, 0, 0],
    ]


@pytest.mark.parametrize(
    "spec, k, name",
    [
        ([("agent", 4, 2, 3)], 2, "agent"),
        ([("agent", 4, 2, 3)], None, "agent"),
        ([("adversary", 2, 3, 2), ("agent", 2, 2, 3)], 1, "agent"),
        ([("adversary", 2, 3, 2), ("agent", 2, 2, 3)], None, "agent"),
        ([("adversary", 2, 3, 2), ("agent", 2, 2, 3)], {"adversary": 1, "agent": 1}, "adversary"),
    ],
)
def test_own_action_columns_are_where_own_actions_go(spec, k, name):
    groups = _groups(spec)
    group = groups[name]
    layout = critic_layout(groups, k)[name]
    obs, act = _batch(groups, 3)
    rows = None
    if k is not None:
        positions = np.random.default_rng(0).uniform(-1, 1, size=(3, groups.n_agents, 2))
        rows = _neighbors(NeighborSearch(k, groups), positions, group)
    columns = own_action_columns(rows, group, groups, layout)
    own = th.rand(group.size, 3, group.action_dim)
    base = gather_critic_input(obs, act, rows, group, groups, layout)
    got = gather_critic_input(obs, act, rows, group, groups, layout, own_actions=own)
    index = columns.unsqueeze(1).expand(-1, 3, -1)
    expected = base.scatter(2, index, own)
    assert th.equal(got, expected)
    assert not th.equal(got, base)


def test_own_action_columns_none_where_a_row_does_not_put_the_agent_first():
    groups = _groups([("agent", 3, 2, 3)])
    group = groups["agent"]
    layout = critic_layout(groups, 1)["agent"]
    rows = th.tensor([[[0, 1], [1, 0], [2, 0]], [[0, 1], [0, 1], [2, 1]]])
    assert own_action_columns(rows, group, groups, layout) is None
    assert own_action_columns(rows[:1], group, groups, layout).tolist() == [[2, 3, 4]] * 3


@pytest.mark.parametrize(
    "spec, k, name", [([("agent", 4, 2, 3)], 2, "agent"), ([("adversary", 2, 3, 2), ("agent", 2, 2, 3)], 1, "agent")]
)
def test_a_workspace_gives_the_same_inputs_and_reuses_its_memory(spec, k, name):
    groups = _groups(spec)
    group = groups[name]
    layout = critic_layout(groups, k)[name]
    search = NeighborSearch(k, groups)
    rng = np.random.default_rng(0)
    workspace = {}
    results = []
    for _ in range(2):
        obs, act = _batch(groups, 5)
        obs = obs + th.as_tensor(rng.normal(size=obs.shape), dtype=th.float32)
        rows = _neighbors(search, rng.uniform(-1, 1, size=(5, groups.n_agents, 2)), group)
        expected = gather_critic_input(obs, act, rows, group, groups, layout)
        got = gather_critic_input(obs, act, rows, group, groups, layout, workspace=workspace)
        assert th.equal(got, expected)
        results.append({key: tensor.data_ptr() for key, tensor in workspace.items()})
    assert set(results[0]) == {"features", "slots"} and results[0] == results[1]
    # Where gradients are recorded the workspace is left alone.
    own = th.rand(group.size, 5, group.action_dim, requires_grad=True)
    got = gather_critic_input(obs, act, rows, group, groups, layout, own_actions=own, workspace={})
    assert got.requires_grad
