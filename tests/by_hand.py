"""What one training step of MADDPG-K must compute, written out with plain loops for small cases.

Everything here follows the method's definitions (neighbours by distance, self first, ties by
the lower index; per-group blocks; critic inputs slot by slot; targets
``r + gamma (1 - terminated) Q'``), never the library's own gather or search, so that the tests
that compare against it fail when the library drifts.
"""

from __future__ import annotations

import copy

import numpy as np
import torch as th

from sb3_maddpgk.common.buffers import NeighborReplayBufferSamples


def whole_buffer(buffer) -> NeighborReplayBufferSamples:
    """Every stored transition as one batch, row by row and, within a row, env by env."""
    size = buffer.size()

    def take(name, dtype):
        array = buffer.storage[name][:size]
        return th.as_tensor(array.reshape(size * buffer.n_envs, *array.shape[2:]).astype(dtype))

    has_neighbors = "neighbors" in buffer.storage
    return NeighborReplayBufferSamples(
        observations=take("observations", np.float32),
        actions=take("actions", np.float32),
        next_observations=take("next_observations", np.float32),
        dones=take("dones", np.float32),
        rewards=take("rewards", np.float32),
        neighbors=take("neighbors", np.int64) if has_neighbors else None,
        next_neighbors=take("next_neighbors", np.int64) if has_neighbors else None,
    )


def neighbor_row(x, team, i, k) -> list[int]:
    """Agent ``i``'s row for positions ``x[n]`` (on a line) or ``x[n, d]`` and team numbers ``team[n]``.

    ``k=None``: every agent in order; ``k: int``: the agent and its ``k`` nearest agents of any team;
    ``k: list`` (one count per team, in team order): the agent and the ``k[own]`` nearest of its own
    team, then, for every other team in order, its ``k[t]`` nearest agents of that team.
    """
    n = len(x)
    if k is None:
        return list(range(n))

    points = np.asarray(x, dtype=np.float64).reshape(n, -1)

    def by_distance(agents):
        return sorted(agents, key=lambda j: (float(((points[j] - points[i]) ** 2).sum()), j != i, j))

    if isinstance(k, int):
        return by_distance(range(n))[: k + 1]
    own = team[i]
    row = by_distance([j for j in range(n) if team[j] == own])[: k[own] + 1]
    for t, count in enumerate(k):
        if t != own:
            row += by_distance([j for j in range(n) if team[j] == t])[:count]
    return row


def neighbor_rows(x, team, agents, k) -> list[list[list[int]]]:
    """``rows[b][r]``: the row of ``agents[r]`` in sample ``b``, for positions ``x[B, n]`` or ``x[B, n, d]``."""
    return [[neighbor_row(xb, team, i, k) for i in agents] for xb in x]


def critic_inputs(obs, actions, rows, groups, padded=False) -> th.Tensor:
    """Critic inputs ``[m, B, D]`` slot by slot: ``rows[b][r]`` names the agents of row ``r``.

    Each slot is the agent's observation and action at its group's true widths, or, with ``padded``
    (an int ``k`` over several groups), both at the widest widths followed by the group's one-hot.
    """
    return critic_inputs_with_own(obs, actions, rows, groups, None, None, padded)


def tanh_actions(actors, obs, groups) -> th.Tensor:
    """``[B, n, action_max]`` critic-form actions of ``tanh`` actors on ``Box(-1, 1)`` spaces."""
    out = th.zeros(obs.shape[0], groups.n_agents, groups.action_max)
    with th.no_grad():
        for group in groups:
            idx = list(group.indices)
            raw = actors[group.name](obs[:, idx, : group.obs_dim].transpose(0, 1))
            out[:, idx, : group.action_dim] = th.tanh(raw).transpose(0, 1)
    return out


def sgd_step(module, loss_fn, lr) -> list[th.Tensor]:
    """Parameters of a copy of ``module`` after one plain SGD step on ``loss_fn(copy)``."""
    clone = copy.deepcopy(module)
    params = list(clone.parameters())
    grads = th.autograd.grad(loss_fn(clone), params)
    return [p.detach() - lr * g for p, g in zip(params, grads, strict=True)]


def critic_inputs_with_own(obs, actions, rows, groups, agents, own, padded=False) -> th.Tensor:
    """As :func:`critic_inputs`, with agent ``agents[r]``'s own action replaced by ``own[r]``
    (``[m, B, action_dim]``, differentiable) wherever it fills a slot of its own row ``r``; ``agents=None``
    replaces none."""
    batch, m = len(rows), len(rows[0])
    out = []
    for r in range(m):
        per_sample = []
        for b in range(batch):
            slots = []
            for j in rows[b][r]:
                g = int(groups.group_index[j])
                group = groups.groups[g]
                action = actions[b, j]
                if agents is not None and j == agents[r]:
                    action = th.nn.functional.pad(own[r, b], (0, groups.action_max - group.action_dim))
                if padded:
                    one_hot = th.zeros(len(groups))
                    one_hot[g] = 1.0
                    slots += [obs[b, j], action, one_hot]
                else:
                    slots += [obs[b, j, : group.obs_dim], action[: group.action_dim]]
            per_sample.append(th.cat(slots))
        out.append(th.stack(per_sample))
    return th.stack(out)


def load_parameters(module, parameters):
    """A copy of ``module`` holding ``parameters``."""
    clone = copy.deepcopy(module)
    with th.no_grad():
        for p, value in zip(clone.parameters(), parameters, strict=True):
            p.copy_(value)
    return clone


# A scenario: two copies of TeamLineWorld, one that ends its episodes by termination (of some teams,
# the others truncated at the same step), one by truncation only; random actions fill the buffer.

COMPILED = {"backend": "aot_eager"}
"""``compile`` for the core tests' compiled path: dynamo's whole graphs and AOT autograd's backward, run by torch's
own kernels (inductor's code generation would add tens of seconds per model; ``tests/test_compile.py`` runs it)."""

ROWS = 12  # steps of each copy
GAMMA = 0.9
LR = 0.05


def two_copies(teams, terminating=None):
    from sb3_maddpgk.common.vec_env import PettingZooVecEnv
    from tests.toy_envs import TeamLineWorld

    return PettingZooVecEnv(
        [
            lambda: TeamLineWorld(teams, max_cycles=10, terminate_at=3, terminating=terminating),
            lambda: TeamLineWorld(teams, max_cycles=2),
        ]
    )


def collect(teams, k, terminating=None, **kwargs):
    """A model whose buffer holds ``ROWS`` steps of both copies, trained with plain SGD, no clipping."""
    from sb3_maddpgk import MADDPGK

    settings = dict(
        seed=0,
        learning_rate=LR,
        gamma=GAMMA,
        learning_starts=10_000,
        train_freq=ROWS,
        buffer_size=1000,
        batch_size=2 * ROWS,
        max_grad_norm=None,
        policy_kwargs=dict(net_arch=[8], optimizer_class=th.optim.SGD),
    )
    settings.update(kwargs)
    model = MADDPGK("MlpPolicy", two_copies(teams, terminating), k=k, **settings)
    model.learn(2 * ROWS)
    assert model.replay_buffer.size() == ROWS
    return model


def perturb_targets(model, scale=0.1):
    """Move the target networks away from the online ones (they start equal)."""
    generator = th.Generator().manual_seed(1)
    with th.no_grad():
        for p in [*model.policy.actor_targets.parameters(), *model.policy.critic_targets.parameters()]:
            p.add_(scale * th.randn(p.shape, generator=generator))


def expected_transitions(data, groups, teams, terminating=None):
    """What ``two_copies`` must have stored, derived from the stored observations and actions alone.

    :return: next observations, rewards, terminated and truncated flags ``[B, n]``, all by hand
    """
    terminating = {name for name, *_ in teams} if terminating is None else set(terminating)
    team = np.array(groups.group_index)
    batch, n = data.observations.shape[:2]
    x = data.observations[:, :, 0].double()
    next_x = x + data.actions[:, :, 0].double()  # every team moves by its first action column
    next_obs = th.zeros_like(data.observations)
    for i in range(n):
        width = groups.groups[team[i]].obs_dim
        next_obs[:, i, :width] = (next_x[:, i : i + 1] * th.arange(1, width + 1)).float()
    rewards = (-(th.as_tensor(team) + 1) * next_x.abs() + 10 * th.as_tensor(team)).float()
    row, env = np.arange(batch) // 2, np.arange(batch) % 2
    ends_by_termination = (env == 0) & (row % 3 == 2)  # copy 0: terminate_at=3
    ends_by_time = (env == 1) & (row % 2 == 1)  # copy 1: max_cycles=2
    in_terminating = np.array([groups.names[t] in terminating for t in team])
    terminated = ends_by_termination[:, None] & in_terminating[None, :]
    truncated = (ends_by_termination[:, None] & ~in_terminating[None, :]) | ends_by_time[:, None]
    return next_obs, rewards, th.as_tensor(terminated), th.as_tensor(truncated)


def check_one_train_step(model, teams, k_hand, padded=False, terminating=None):
    """Run ``model.train(1, B)`` on the whole buffer and compare everything it computes with the by-hand
    step: the stored transitions, the target critics' inputs, the critics' and actors' new weights.

    :param k_hand: ``k`` as :func:`neighbor_row` takes it (``None``, an int, or a count per team)
    :param padded: the layout of an int ``k`` over several groups (padded slots with group one-hot)
    """
    groups, policy = model.agent_groups, model.policy
    data = whole_buffer(model.replay_buffer)
    batch = data.observations.shape[0]
    team = np.array(groups.group_index)

    # The buffer: true final observations, per-agent rewards, termination only as done.
    next_obs, rewards, terminated, truncated = expected_transitions(data, groups, teams, terminating)
    assert terminated.any() and truncated.any(), "the batch must hold both kinds of episode end"
    th.testing.assert_close(data.next_observations, next_obs, rtol=0, atol=1e-5)
    th.testing.assert_close(data.rewards, rewards, rtol=0, atol=1e-4)
    assert th.equal(data.dones, terminated.float()), "dones must be terminated, never truncated"
    x, next_x = data.observations[:, :, 0].numpy(), data.next_observations[:, :, 0].numpy()
    if data.neighbors is not None:
        all_agents = list(range(groups.n_agents))
        for stored, positions in ((data.neighbors, x), (data.next_neighbors, next_x)):
            rows = neighbor_rows(positions, team, all_agents, k_hand)
            for b in range(batch):
                for i in all_agents:
                    assert stored[b, i, : len(rows[b][i])].tolist() == rows[b][i], (b, i)
        assert not th.equal(data.neighbors, data.next_neighbors), "neighbour sets must change in the batch"

    # By hand: targets through the next neighbour sets and the target actors, then one SGD step each.
    next_actions = tanh_actions(policy.actor_targets, data.next_observations, groups)
    expected = {}
    for group in groups:
        agents = list(group.indices)
        rows = neighbor_rows(x, team, agents, k_hand)
        next_rows = neighbor_rows(next_x, team, agents, k_hand)
        next_input = critic_inputs(data.next_observations, next_actions, next_rows, groups, padded)
        with th.no_grad():
            next_q = policy.critic_targets[group.name](next_input)
        done = terminated[:, agents].T.float()
        y = rewards[:, agents].T + GAMMA * (1.0 - done) * next_q
        now_input = critic_inputs(data.observations, data.actions, rows, groups, padded)

        def critic_loss(critic, now_input=now_input, y=y):
            return ((critic(now_input) - y) ** 2).mean(dim=1).sum()

        critic = sgd_step(policy.critics[group.name], critic_loss, LR)
        updated = load_parameters(policy.critics[group.name], critic)
        own_obs = data.observations[:, agents, : group.obs_dim].transpose(0, 1)

        def actor_loss(actor, rows=rows, agents=agents, updated=updated, own_obs=own_obs):
            raw = actor(own_obs)
            inputs = critic_inputs_with_own(data.observations, data.actions, rows, groups, agents, th.tanh(raw), padded)
            regularizer = raw.pow(2).reshape(raw.shape[0], -1).mean(dim=1)
            return (-updated(inputs).mean(dim=1) + model.actor_regularization * regularizer).sum()

        actor = sgd_step(policy.actors[group.name], actor_loss, LR)
        expected[group.name] = next_input, critic, actor

    seen = {name: [] for name in groups.names}
    hooks = [
        policy.critic_targets[name].register_forward_hook(
            lambda module, args, out, name=name: seen[name].append(args[0].detach().clone())
        )
        for name in groups.names
    ]
    model.replay_buffer.sample = lambda *args, **kwargs: data
    try:
        model.train(gradient_steps=1, batch_size=batch)
    finally:
        del model.replay_buffer.sample
        for hook in hooks:
            hook.remove()

    for name, (next_input, critic, actor) in expected.items():
        assert len(seen[name]) == 1, f"the target critics of {name!r} were called {len(seen[name])} times"
        th.testing.assert_close(seen[name][0], next_input, msg=f"target critic input of {name!r}")
        for got, want in zip(policy.critics[name].parameters(), critic, strict=True):
            th.testing.assert_close(got.detach(), want, msg=f"critic of {name!r} after one step")
        for got, want in zip(policy.actors[name].parameters(), actor, strict=True):
            th.testing.assert_close(got.detach(), want, msg=f"actor of {name!r} after one step")
