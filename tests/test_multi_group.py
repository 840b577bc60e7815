"""Training with several agent groups: each group's targets use its own rewards, dones and layout.

The toy teams differ in observation and action widths, their rewards differ (``-(g + 1)|x| + 10 g``
for team ``g``), and in the copy that ends by termination only some teams terminate while the
others are truncated at the same step, so a target that reads another group's rows is wrong.
"""

import numpy as np
import pytest
import torch as th

from sb3_maddpgk import MADDPGK
from sb3_maddpgk.common.critic_inputs import SlotBlock, critic_layout
from tests.by_hand import (
    COMPILED,
    check_one_train_step,
    collect,
    critic_inputs,
    neighbor_rows,
    perturb_targets,
    whole_buffer,
)
from wrappers import make_mpe_env

TWO_TEAMS = (("red", 2, 3, 1), ("blue", 2, 2, 2))
THREE_TEAMS = (("lead", 1, 3, 2), ("chaser", 3, 2, 1), ("runner", 2, 4, 1))


def _check_rows_differ_by_group(model, terminating):
    """The scenario is only a test of per-group rows if those rows differ between groups."""
    data = whole_buffer(model.replay_buffer)
    groups = model.agent_groups
    rewards = {g.name: data.rewards[:, list(g.indices)] for g in groups}
    dones = {g.name: data.dones[:, list(g.indices)] for g in groups}
    for group in groups.names[1:]:
        assert not th.equal(rewards[group].mean(dim=1), rewards[groups.names[0]].mean(dim=1))
    ends = dones[terminating].all(dim=1)
    assert ends.any()
    for group in groups.names:
        if group != terminating:
            assert (dones[group][ends] == 0).all(), f"{group!r} is truncated where {terminating!r} terminates"


@pytest.mark.parametrize(
    "k, k_hand, padded",
    [
        ({"red": 1, "blue": 1}, [1, 1], False),
        ({"red": 0, "blue": 2}, [0, 2], False),
        (1, 1, True),
        (0, 0, False),
        (None, None, False),
    ],
)
@pytest.mark.parametrize("compile", [False, COMPILED], ids=["eager", "compiled"])
def test_two_groups_train_step_equals_the_step_by_hand(k, k_hand, padded, compile):
    model = collect(TWO_TEAMS, k, terminating=("red",), compile=compile)
    _check_rows_differ_by_group(model, "red")
    perturb_targets(model)
    check_one_train_step(model, TWO_TEAMS, k_hand, padded, terminating=("red",))


def test_three_group_layout_is_own_group_first_then_env_order():
    model = collect(THREE_TEAMS, {"lead": 1, "chaser": 2, "runner": 1}, terminating=("chaser",))
    # Groups 0 lead (obs 3, action 2), 1 chaser (2, 1), 2 runner (4, 1); the lead is alone in its group.
    layout = {
        "lead": (SlotBlock(0, 1), SlotBlock(1, 2), SlotBlock(2, 1)),
        "chaser": (SlotBlock(1, 3), SlotBlock(0, 1), SlotBlock(2, 1)),
        "runner": (SlotBlock(2, 2), SlotBlock(0, 1), SlotBlock(1, 2)),
    }
    assert critic_layout(model.agent_groups, model.k) == layout
    assert model.policy.critic_input_dims == {
        "lead": 1 * (3 + 2) + 2 * (2 + 1) + 1 * (4 + 1),
        "chaser": 3 * (2 + 1) + 1 * (3 + 2) + 1 * (4 + 1),
        "runner": 2 * (4 + 1) + 1 * (3 + 2) + 2 * (2 + 1),
    }


@pytest.mark.parametrize(
    "k, k_hand, padded",
    [
        ({"lead": 1, "chaser": 2, "runner": 1}, [1, 2, 1], False),
        ({"lead": 0, "chaser": 1, "runner": 2}, [0, 1, 2], False),
        (3, 3, True),
    ],
)
@pytest.mark.parametrize("compile", [False, COMPILED], ids=["eager", "compiled"])
def test_three_groups_train_step_equals_the_step_by_hand(k, k_hand, padded, compile):
    model = collect(THREE_TEAMS, k, terminating=("chaser",), compile=compile)
    _check_rows_differ_by_group(model, "chaser")
    perturb_targets(model)
    check_one_train_step(model, THREE_TEAMS, k_hand, padded, terminating=("chaser",))


def test_simple_world_comm_per_group_k_stores_block_rows_and_gathers_them(monkeypatch):
    env = make_mpe_env("simple_world_comm_v3", n_envs=2, seed=0, max_cycles=5)
    k = {"leadadversary": 1, "adversary": 2, "agent": 1}
    model = MADDPGK(
        "MlpPolicy",
        env,
        k=k,
        seed=0,
        learning_starts=10_000,
        train_freq=10,
        buffer_size=100,
        batch_size=20,
        policy_kwargs=dict(net_arch=[8]),
    )
    model.learn(20)
    groups = model.agent_groups
    assert groups.names == ("leadadversary", "adversary", "agent")
    assert critic_layout(groups, model.k) == {
        "leadadversary": (SlotBlock(0, 1), SlotBlock(1, 2), SlotBlock(2, 1)),
        "adversary": (SlotBlock(1, 3), SlotBlock(0, 1), SlotBlock(2, 1)),
        "agent": (SlotBlock(2, 2), SlotBlock(0, 1), SlotBlock(1, 2)),
    }
    # leadadversary: obs 34, Discrete(20); adversary: 34, Discrete(5); agent: 28, Discrete(5).
    assert model.policy.critic_input_dims == {
        "leadadversary": (34 + 20) + 2 * (34 + 5) + (28 + 5),
        "adversary": 3 * (34 + 5) + (34 + 20) + (28 + 5),
        "agent": 2 * (28 + 5) + (34 + 20) + 2 * (34 + 5),
    }
    data = whole_buffer(model.replay_buffer)
    team = np.array(groups.group_index)
    k_hand = [1, 2, 1]
    # Every agent observes its own position in columns 2:4.
    all_agents = list(range(groups.n_agents))
    for stored, obs in ((data.neighbors, data.observations), (data.next_neighbors, data.next_observations)):
        rows = neighbor_rows(obs[:, :, 2:4].numpy(), team, all_agents, k_hand)
        for b, sample in enumerate(rows):
            for i, row in enumerate(sample):
                assert stored[b, i, : len(row)].tolist() == row, (b, i)
    seen = {name: [] for name in groups.names}
    for name in groups.names:
        model.policy.critics[name].register_forward_hook(
            lambda module, args, out, name=name: seen[name].append(args[0].detach().clone())
        )
    monkeypatch.setattr(model.replay_buffer, "sample", lambda *args, **kwargs: data)
    model.train(gradient_steps=1, batch_size=data.observations.shape[0])
    for group in groups:
        rows = neighbor_rows(data.observations[:, :, 2:4].numpy(), team, list(group.indices), k_hand)
        # The first evaluation of a critic in a step is its own update, on the buffer's actions.
        th.testing.assert_close(seen[group.name][0], critic_inputs(data.observations, data.actions, rows, groups))
