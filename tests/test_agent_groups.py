import numpy as np
import pytest
from gymnasium import spaces

from sb3_maddpgk.common.agent_groups import AgentGroups, group_name_of, sample_actions


def _box(n):
    return spaces.Box(-np.inf, np.inf, (n,), np.float32)


@pytest.mark.parametrize(
    "agent, group",
    [("adversary_0", "adversary"), ("agent_12", "agent"), ("leadadversary_0", "leadadversary"), ("speaker", "speaker")],
)
def test_group_name_strips_trailing_index(agent, group):
    assert group_name_of(agent) == group


def test_groups_from_names_with_slices_and_widths():
    agents = ["adversary_0", "adversary_1", "agent_0"]
    obs = {"adversary_0": _box(16), "adversary_1": _box(16), "agent_0": _box(14)}
    act = {a: spaces.Discrete(5) for a in agents}
    groups = AgentGroups.from_spaces(agents, obs, act)
    assert groups.names == ("adversary", "agent")
    assert groups["adversary"].indices.tolist() == [0, 1]
    assert groups["adversary"].slice == slice(0, 2)
    assert groups["agent"].obs_dim == 14 and groups["agent"].action_dim == 5
    assert groups.obs_max == 16 and groups.action_max == 5
    assert groups.group_index.tolist() == [0, 0, 1]
    assert groups.all_discrete and not groups.homogeneous


def test_group_mapping_overrides_names():
    agents = ["a_0", "a_1", "a_2"]
    obs = {a: _box(4) for a in agents}
    act = {a: spaces.Discrete(3) for a in agents}
    groups = AgentGroups.from_spaces(agents, obs, act, group_of={"a_1": "leader"})
    assert groups.names == ("a", "leader")
    assert groups["a"].indices.tolist() == [0, 2]
    assert groups["a"].slice is None


def test_mismatched_spaces_in_a_group_raise():
    agents = ["agent_0", "agent_1"]
    obs = {"agent_0": _box(4), "agent_1": _box(5)}
    act = {a: spaces.Discrete(3) for a in agents}
    with pytest.raises(ValueError, match="agent_0.*agent_1.*different observation spaces"):
        AgentGroups.from_spaces(agents, obs, act)


def test_bad_group_mapping_and_spaces_raise():
    agents = ["agent_0"]
    with pytest.raises(ValueError, match="not among the agents"):
        AgentGroups.from_spaces(agents, {"agent_0": _box(2)}, {"agent_0": spaces.Discrete(2)}, group_of={"x": "y"})
    with pytest.raises(TypeError, match="1-D gymnasium.spaces.Box"):
        AgentGroups.from_spaces(agents, {"agent_0": spaces.Discrete(2)}, {"agent_0": spaces.Discrete(2)})
    with pytest.raises(TypeError, match="Discrete or a 1-D Box"):
        AgentGroups.from_spaces(agents, {"agent_0": _box(2)}, {"agent_0": spaces.MultiBinary(2)})


@pytest.mark.parametrize(
    "space",
    [
        spaces.MultiDiscrete([5, 9, 2]),
        spaces.MultiDiscrete([3, 4], start=[1, -2]),
        spaces.Box(np.array([[0, -1], [0, 0]], np.float32), np.array([[1, 1], [4, 0]], np.float32)),
        spaces.Box(-np.inf, np.inf, shape=(2, 3), dtype=np.float32),  # unbounded: sampled one by one
        spaces.Discrete(4),
    ],
)
def test_sample_actions_draws_what_a_loop_of_sample_draws(space):
    space.seed(3)
    looped = np.stack([space.sample() for _ in range(17)])
    space.seed(3)
    batched = sample_actions(space, 17)
    assert batched.dtype == looped.dtype and batched.shape == (17, *space.shape)
    np.testing.assert_array_equal(batched, looped)
    assert all(space.contains(row) for row in batched)
    assert len(np.unique(batched.reshape(17, -1), axis=0)) > 1
