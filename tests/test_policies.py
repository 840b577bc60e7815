import operator

import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from sb3_maddpgk.common.action_heads import (
    GumbelSoftmaxHead,
    SoftmaxHead,
    TanhHead,
    make_action_head,
)
from sb3_maddpgk.common.agent_groups import AgentGroups
from sb3_maddpgk.maddpgk.policies import GroupActor, GroupCritic, MADDPGKPolicy

OBS = spaces.Box(-np.inf, np.inf, (6,), np.float32)
WIDE_OBS = spaces.Box(-np.inf, np.inf, (8,), np.float32)
DISCRETE = spaces.Discrete(5)
BOX = spaces.Box(-1.0, 2.0, (3,), np.float32)


def one_group() -> AgentGroups:
    agents = ["agent_0", "agent_1", "agent_2"]
    return AgentGroups.from_spaces(agents, {a: OBS for a in agents}, {a: DISCRETE for a in agents})


def two_groups(agents=("adversary_0", "adversary_1", "agent_0")) -> AgentGroups:
    obs = {a: WIDE_OBS if a.startswith("adversary") else OBS for a in agents}
    act = {a: DISCRETE if a.startswith("adversary") else BOX for a in agents}
    return AgentGroups.from_spaces(list(agents), obs, act)


def make_policy(groups: AgentGroups, **kwargs) -> MADDPGKPolicy:
    obs_space = spaces.Box(-np.inf, np.inf, (groups.n_agents, groups.obs_max), np.float32)
    act_space = spaces.Box(-np.inf, np.inf, (groups.n_agents, groups.action_max), np.float32)
    dims = {g.name: 10 + i for i, g in enumerate(groups)}
    return MADDPGKPolicy(obs_space, act_space, lambda _: 1e-3, groups, dims, **kwargs)


def random_obs(groups: AgentGroups, batch: int = 4) -> th.Tensor:
    obs = th.zeros(batch, groups.n_agents, groups.obs_max)
    for g in groups:
        obs[:, g.indices.tolist(), : g.obs_dim] = th.randn(batch, g.size, g.obs_dim)
    return obs


def test_single_group_predict_shapes_and_dtypes():
    groups = one_group()
    policy = make_policy(groups)
    assert list(policy.actors) == ["agent"] and isinstance(policy.actors.agent, GroupActor)
    assert isinstance(policy.critics.agent, GroupCritic)
    obs = random_obs(groups)
    actions = policy._predict(obs, deterministic=True)
    assert actions.shape == (4, 3) and actions.dtype == th.int64
    assert ((actions >= 0) & (actions < 5)).all()
    batched, _ = policy.predict(obs.numpy(), deterministic=True)
    assert batched.shape == (4, 3) and batched.dtype == np.int64
    assert np.array_equal(batched, actions.numpy())
    single, _ = policy.predict(obs[0].numpy(), deterministic=True)
    assert single.shape == (3,) and np.array_equal(single, batched[0])
    assert policy.critics.agent(th.randn(3, 4, 10)).shape == (3, 4)


def test_two_groups_predict_layout_reads_true_slices_only():
    groups = two_groups()
    policy = make_policy(groups)
    assert policy.action_modes == {"adversary": "gumbel", "agent": "tanh"}
    obs = random_obs(groups, batch=16)
    actions = policy._predict(obs, deterministic=True)
    assert actions.shape == (16, 3, 5) and actions.dtype == th.float32
    adversary = actions[:, :2]
    assert th.equal(adversary[..., 0], adversary[..., 0].round())
    assert ((adversary[..., 0] >= 0) & (adversary[..., 0] < 5)).all()
    assert (adversary[..., 1:] == 0).all()
    agent = actions[:, 2]
    assert (agent[:, :3] >= -1.0).all() and (agent[:, :3] <= 2.0).all()
    assert (agent[:, 3:] == 0).all()
    # agent_0's observation is 6 wide: what lies in the padding columns must not matter.
    noisy = obs.clone()
    noisy[:, 2, 6:] = 100.0
    assert th.equal(policy._predict(noisy, deterministic=True), actions)


def test_deterministic_predict_is_deterministic_and_sampling_is_not():
    groups = one_group()
    policy = make_policy(groups)
    obs = random_obs(groups, batch=64)
    first = policy._predict(obs, deterministic=True)
    assert th.equal(policy._predict(obs, deterministic=True), first)
    samples = [policy._predict(obs, deterministic=False) for _ in range(3)]
    assert not all(th.equal(s, samples[0]) for s in samples[1:])


def test_critic_actions_shapes_and_gradient_flow():
    groups = two_groups()
    policy = make_policy(groups)
    obs = random_obs(groups, batch=7)
    actions = policy.critic_actions(obs, target=False, explore=True)
    assert actions.shape == (7, 3, 5) and actions.dtype == th.float32
    th.testing.assert_close(actions[:, :2].detach().sum(-1), th.ones(7, 2))
    assert set(actions[:, :2].detach().unique().tolist()) <= {0.0, 1.0}
    assert (actions[:, 2, :3].abs() <= 1).all() and (actions[:, 2, 3:] == 0).all()
    (actions * th.randn_like(actions)).sum().backward()
    for name in groups.names:
        grads = [p.grad for p in policy.actors[name].parameters()]
        assert all(g is not None for g in grads) and sum(g.abs().sum() for g in grads) > 0
        assert all(p.grad is None for p in policy.critics[name].parameters())
    target = policy.critic_actions(obs, target=True, explore=False)
    assert target.shape == (7, 3, 5) and not target.requires_grad


def test_critic_actions_put_each_agent_back_in_its_place():
    groups = two_groups(agents=("agent_0", "adversary_0", "agent_1", "adversary_1"))
    assert [list(g.indices) for g in groups] == [[0, 2], [1, 3]]
    policy = make_policy(groups)
    obs = random_obs(groups, batch=5)
    actions = policy.critic_actions(obs, explore=False)
    for g in groups:
        expected = policy.actors[g.name].critic_action(policy.group_observations(obs, g.name), explore=False)
        th.testing.assert_close(actions[:, g.indices.tolist(), : g.action_dim], expected.transpose(0, 1))
    env = policy._predict(obs, deterministic=True)
    th.testing.assert_close(policy.to_critic_form(env), actions.detach())
    th.testing.assert_close(policy.to_env_form(actions), env)


def test_targets_equal_online_networks_at_init_and_are_separate():
    groups = two_groups()
    policy = make_policy(groups)
    for online, target in ((policy.actors, policy.actor_targets), (policy.critics, policy.critic_targets)):
        for name in groups.names:
            assert online[name] is not target[name]
            for (k, a), (k2, b) in zip(
                online[name].state_dict().items(), target[name].state_dict().items(), strict=True
            ):
                assert k == k2 and th.equal(a, b) and a.data_ptr() != b.data_ptr()
    obs = random_obs(groups)
    th.testing.assert_close(
        policy.critic_actions(obs, explore=False), policy.critic_actions(obs, True, False)
    )
    with th.no_grad():
        next(policy.actors.adversary.parameters()).add_(1.0)
    assert not th.equal(
        next(policy.actors.adversary.parameters()), next(policy.actor_targets.adversary.parameters())
    )
    policy.set_training_mode(True)
    assert policy.actors.adversary.training and policy.critics.agent.training
    assert not policy.actor_targets.adversary.training and not policy.critic_targets.agent.training
    policy.set_training_mode(False)
    assert not policy.actors.adversary.training


def test_each_group_has_its_own_optimizers():
    groups = two_groups()
    policy = make_policy(groups)
    optimizers = policy.optimizers
    assert len(optimizers) == 4 and len({id(o) for o in optimizers}) == 4
    assert policy.optimizer_attributes() == [
        "actors.adversary.optimizer",
        "actors.agent.optimizer",
        "critics.adversary.optimizer",
        "critics.agent.optimizer",
    ]
    for attribute, optimizer in zip(policy.optimizer_attributes(), optimizers, strict=True):
        assert operator.attrgetter(attribute)(policy) is optimizer
        assert isinstance(optimizer, th.optim.Adam)
        assert optimizer.param_groups[0]["lr"] == 1e-3
    for kind in ("actors", "critics"):
        for name in groups.names:
            module = getattr(policy, kind)[name]
            in_optimizer = {id(p) for group in module.optimizer.param_groups for p in group["params"]}
            assert in_optimizer == {id(p) for p in module.parameters()}
    target_params = {id(p) for p in policy.actor_targets.parameters()} | {
        id(p) for p in policy.critic_targets.parameters()
    }
    assert not target_params & {id(p) for o in optimizers for g in o.param_groups for p in g["params"]}


def test_share_parameters_per_group_with_agent_id():
    groups = two_groups()
    policy = make_policy(groups, share_parameters={"adversary": True}, agent_id=True)
    assert policy.share_parameters == {"adversary": True, "agent": False}
    for module in (policy.actors.adversary, policy.critics.adversary, policy.actor_targets.adversary):
        assert all(p.shape[0] == 1 for p in module.parameters())
    assert policy.actors.adversary.mlp.agent_id and not policy.actors.agent.mlp.agent_id
    assert all(p.shape[0] == 1 for p in policy.actors.agent.parameters())  # a group of one agent
    first = policy.actors.adversary.mlp.net[0]
    assert first.in_features == 8 + 2
    obs = random_obs(groups)
    obs[:, 1] = obs[:, 0]
    logits = policy.actors.adversary(policy.group_observations(obs, "adversary"))
    assert not th.allclose(logits[0], logits[1])
    shared = make_policy(groups, share_parameters=True)
    same = shared.actors.adversary(shared.group_observations(obs, "adversary"))
    th.testing.assert_close(same[0], same[1])
    with pytest.raises(ValueError, match="agent_id=True needs share_parameters"):
        make_policy(groups, agent_id=True)


def test_constructor_parameters_round_trip(tmp_path):
    groups = two_groups()
    policy = make_policy(
        groups,
        net_arch=dict(pi=[16], qf=[32, 8]),
        action_mode={"agent": "softmax"},
        gumbel_temperature=0.7,
        share_parameters={"adversary": True},
    )
    params = policy._get_constructor_parameters()
    assert params["action_mode"] == {"adversary": "gumbel", "agent": "softmax"}
    assert params["critic_input_dims"] == {"adversary": 10, "agent": 11}
    rebuilt = MADDPGKPolicy(**params)
    rebuilt.load_state_dict(policy.state_dict())
    obs = random_obs(groups, batch=8)
    th.testing.assert_close(rebuilt._predict(obs, True), policy._predict(obs, True))
    th.manual_seed(1)
    sampled = policy._predict(obs, False)
    th.manual_seed(1)
    th.testing.assert_close(rebuilt._predict(obs, False), sampled)
    x = th.randn(1, 8, 11)
    th.testing.assert_close(rebuilt.critics.agent(x), policy.critics.agent(x))
    policy.save(str(tmp_path / "policy.pt"))
    loaded = MADDPGKPolicy.load(str(tmp_path / "policy.pt"), device="cpu")
    th.testing.assert_close(loaded._predict(obs, True), policy._predict(obs, True))
    assert loaded.agent_groups.same_layout(groups)


def test_softmax_mode_actions_are_probability_vectors():
    agents = ["agent_0", "agent_1"]
    unit_box = spaces.Box(0.0, 1.0, (5,), np.float32)
    groups = AgentGroups.from_spaces(agents, {a: OBS for a in agents}, {a: unit_box for a in agents})
    policy = make_policy(groups, action_mode="softmax")
    obs = random_obs(groups)
    actions = policy._predict(obs, deterministic=False)
    assert actions.shape == (4, 2, 5) and actions.dtype == th.float32
    th.testing.assert_close(actions.sum(-1), th.ones(4, 2))
    th.testing.assert_close(policy._predict(obs, True), policy.critic_actions(obs, explore=False).detach())


def test_predict_with_dict_observations_returns_dict_actions():
    groups = two_groups()
    policy = make_policy(groups)
    obs = random_obs(groups, batch=3)
    as_dict = {
        a: obs[:, i, : groups.observation_space(a).shape[0]].numpy() for i, a in enumerate(groups.agents)
    }
    actions, state = policy.predict(as_dict, deterministic=True)
    assert state is None and set(actions) == set(groups.agents)
    stacked, _ = policy.predict(obs.numpy(), deterministic=True)
    assert actions["adversary_0"].shape == (3,) and actions["adversary_0"].dtype == np.int64
    assert np.array_equal(actions["adversary_1"], stacked[:, 1, 0].astype(np.int64))
    assert actions["agent_0"].shape == (3, 3) and np.array_equal(actions["agent_0"], stacked[:, 2, :3])
    single, _ = policy.predict({a: v[0] for a, v in as_dict.items()}, deterministic=True)
    assert single["agent_0"].shape == (3,) and single["adversary_0"].shape == ()


def test_bad_input_raises_clear_errors():
    groups = two_groups()
    policy = make_policy(groups)
    with pytest.raises(ValueError, match=r"Unexpected observation shape \(4, 3, 6\)"):
        policy.predict(np.zeros((4, 3, 6), np.float32))
    with pytest.raises(ValueError, match=r"\[B, 3, 8\]"):
        policy.critic_actions(th.zeros(4, 2, 8))
    with pytest.raises(ValueError, match="exactly the agents"):
        policy.predict({"adversary_0": np.zeros(8)})
    with pytest.raises(ValueError, match="agent 'agent_0' has shape"):
        policy.predict({"adversary_0": np.zeros(8), "adversary_1": np.zeros(8), "agent_0": np.zeros(8)})
    with pytest.raises(ValueError, match="tuple"):
        policy.predict((np.zeros((3, 8)), {}))
    with pytest.raises(ValueError, match="critic_input_dims"):
        MADDPGKPolicy(policy.observation_space, policy.action_space, lambda _: 1e-3, groups, {"adversary": 4})
    with pytest.raises(ValueError, match=r"critic_input_dims\['agent'\]"):
        MADDPGKPolicy(
            policy.observation_space,
            policy.action_space,
            lambda _: 1e-3,
            groups,
            {"adversary": 4, "agent": 0},
        )
    with pytest.raises(ValueError, match="'tanh' does not fit"):
        make_policy(groups, action_mode="tanh")
    with pytest.raises(ValueError, match=r"groups \['defender'\] that do not exist"):
        make_policy(groups, action_mode={"defender": "gumbel"})
    with pytest.raises(ValueError, match="observation_space must be the stacked Box"):
        MADDPGKPolicy(
            spaces.Box(-1, 1, (3, 6)),
            policy.action_space,
            lambda _: 1e-3,
            groups,
            {"adversary": 4, "agent": 4},
        )
    with pytest.raises(ValueError, match="'pi'"):
        make_policy(groups, net_arch=dict(pi=[8]))
    with pytest.raises(TypeError, match="AgentGroups"):
        MADDPGKPolicy(policy.observation_space, policy.action_space, lambda _: 1e-3, [], {})
    with pytest.raises(ValueError, match="stacked env actions"):
        policy.to_critic_form(th.zeros(4, 3))


# Action heads


def test_gumbel_head_critic_action_is_one_hot_with_straight_through_gradient():
    head = make_action_head(spaces.Discrete(5))
    assert isinstance(head, GumbelSoftmaxHead) and head.action_dim == 5
    logits = th.randn(3, 4, 5, requires_grad=True)
    for explore in (True, False):
        action = head.critic_action(logits, explore=explore)
        assert action.shape == (3, 4, 5)
        assert set(action.detach().unique().tolist()) <= {0.0, 1.0}
        th.testing.assert_close(action.detach().sum(-1), th.ones(3, 4))
        (action * th.randn(5)).sum().backward()
        assert logits.grad is not None and logits.grad.abs().sum() > 0
        logits.grad = None
    greedy = head.critic_action(logits, explore=False).detach()
    assert th.equal(greedy.argmax(-1), logits.argmax(-1))


@pytest.mark.parametrize("explore", [True, False])
@pytest.mark.parametrize("temperature", [1.0, 0.5])
def test_straight_through_value_is_one_hot_and_gradient_is_the_soft_samples(explore, temperature):
    hard_head = make_action_head(spaces.Discrete(5), hard=True, temperature=temperature)
    soft_head = make_action_head(spaces.Discrete(5), hard=False, temperature=temperature)
    logits = th.randn(3, 4, 5)
    weights = th.randn(3, 4, 5)
    samples, grads = {}, {}
    for name, head in (("hard", hard_head), ("soft", soft_head)):
        x = logits.clone().requires_grad_(True)
        th.manual_seed(7)  # the same Gumbel noise for both
        samples[name] = head.critic_action(x, explore=explore)
        (samples[name] * weights).sum().backward()
        grads[name] = x.grad
    soft = samples["soft"].detach()
    assert ((soft > 0) & (soft < 1)).all()
    # Forward: exactly the one-hot of the soft sample's argmax; backward: exactly the soft sample's.
    assert th.equal(samples["hard"].detach(), th.nn.functional.one_hot(soft.argmax(-1), 5).float())
    th.testing.assert_close(grads["hard"], grads["soft"])
    # The soft sample's own gradient: softmax's Jacobian at that sample, over the temperature.
    expected = soft * (weights - (soft * weights).sum(-1, keepdim=True)) / temperature
    th.testing.assert_close(grads["soft"], expected)
    if not explore:
        th.testing.assert_close(soft, th.softmax(logits / temperature, -1))


def test_gumbel_head_soft_option_and_temperature():
    head = make_action_head(spaces.Discrete(4), "gumbel", hard=False, temperature=0.5)
    logits = th.randn(6, 4)
    soft = head.critic_action(logits)
    th.testing.assert_close(soft.sum(-1), th.ones(6))
    assert ((soft > 0) & (soft < 1)).any()
    th.testing.assert_close(head.critic_action(logits, explore=False), th.softmax(logits / 0.5, -1))
    with pytest.raises(ValueError, match="temperature"):
        make_action_head(spaces.Discrete(4), temperature=0.0)


def test_gumbel_head_env_actions_and_critic_form():
    head = make_action_head(spaces.Discrete(3, start=1))
    logits = th.tensor([[0.0, 5.0, 0.0], [9.0, 0.0, 0.0]])
    greedy = head.env_action(logits, deterministic=True)
    assert greedy.dtype == th.int64 and greedy.tolist() == [2, 1]
    th.manual_seed(0)
    samples = head.env_action(th.zeros(2000, 3))
    assert set(samples.unique().tolist()) == {1, 2, 3}
    one_hot = head.to_critic_form(greedy)
    assert one_hot.dtype == th.float32
    assert one_hot.tolist() == [[0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]
    assert th.equal(head.from_critic_form(one_hot), greedy)
    th.testing.assert_close(head.regularizer(logits[None]), (logits**2).mean().reshape(1))


def test_tanh_head_bounds_and_rescale_round_trip():
    space = spaces.Box(low=-2.0, high=3.0, shape=(2,))
    head = make_action_head(space)
    assert isinstance(head, TanhHead) and head.action_dim == 2
    raw = th.randn(3, 50, 2) * 10
    critic = head.critic_action(raw)
    assert critic.abs().max() <= 1.0
    env = head.env_action(raw, deterministic=True)
    assert (env >= -2.0).all() and (env <= 3.0).all()
    th.testing.assert_close(head.scale(env), critic)
    th.testing.assert_close(head.to_critic_form(env), critic)
    th.testing.assert_close(head.from_critic_form(critic), env)
    x = th.rand(4, 2) * 2 - 1
    th.testing.assert_close(head.scale(head.unscale(x)), x)
    assert head.unscale(-1.0 * th.ones(2)).tolist() == [-2.0, -2.0]
    assert head.unscale(th.ones(2)).tolist() == [3.0, 3.0]
    # Works on numpy too, for noise added outside torch.
    assert head.unscale(critic[0].numpy()).shape == (50, 2)
    th.testing.assert_close(head.regularizer(raw), (raw**2).mean(dim=(1, 2)))


def test_softmax_head_sums_to_one_and_env_form_is_critic_form():
    head = make_action_head(spaces.Box(0.0, 1.0, (5,)), "softmax")
    assert isinstance(head, SoftmaxHead)
    logits = th.randn(3, 4, 5, requires_grad=True)
    explore = head.critic_action(logits)
    th.testing.assert_close(explore.sum(-1), th.ones(3, 4))
    explore.sum().backward()
    greedy = head.critic_action(logits, explore=False)
    th.testing.assert_close(greedy, th.softmax(logits, -1))
    th.testing.assert_close(head.env_action(logits, deterministic=True), greedy.detach())
    env = head.env_action(logits, deterministic=False)
    assert not th.allclose(env, greedy.detach())
    assert th.equal(head.to_critic_form(env), env) and th.equal(head.from_critic_form(env), env)
    assert head.regularizer(logits).shape == (3,)


def test_make_action_head_rejects_mismatched_modes():
    with pytest.raises(ValueError, match="'gumbel' does not fit"):
        make_action_head(spaces.Box(0.0, 1.0, (5,)), "gumbel")
    with pytest.raises(ValueError, match="'tanh' does not fit"):
        make_action_head(spaces.Discrete(5), "tanh")
    with pytest.raises(ValueError, match="'softmax' does not fit"):
        make_action_head(spaces.Discrete(5), "softmax")
    with pytest.raises(ValueError, match="Unknown action mode 'beta'"):
        make_action_head(spaces.Discrete(5), "beta")
    with pytest.raises(ValueError, match="finite bounds"):
        make_action_head(spaces.Box(-float("inf"), float("inf"), (2,)), "tanh")
    with pytest.raises(ValueError, match=r"contain \[0, 1\]"):
        make_action_head(spaces.Box(-1.0, 0.5, (2,)), "softmax")
    with pytest.raises(TypeError, match="Unsupported action space"):
        make_action_head(spaces.MultiBinary(3))
    with pytest.raises(TypeError, match="unexpected keyword argument 'hard'"):
        make_action_head(spaces.Box(-1.0, 1.0, (2,)), "tanh", hard=True)


def test_networks_too_large_for_memory_are_refused_before_allocating():
    # 10**8 units: each actor's first layer alone has 4 * 10**8 weights; the networks once took the RAM
    with pytest.raises(MemoryError, match=r"net_arch=\[100000000\] gives \d+ weights, .* need \d+ bytes .* only"):
        make_policy(two_groups(), net_arch=[10**8])
    with pytest.raises(MemoryError, match=r"net_arch=\{'pi': \[8\], 'qf': \[100000, 100000\]\}"):
        make_policy(two_groups(), net_arch={"pi": [8], "qf": [10**5, 10**5]})


def test_an_action_mode_that_does_not_fit_names_the_key_and_group():
    # the error said "Action mode 'tanh' does not fit ...", naming neither action_mode nor the group
    with pytest.raises(ValueError, match=r"^action_mode 'tanh' of group 'adversary': Action mode 'tanh' does not fit"):
        make_policy(two_groups(), action_mode={"adversary": "tanh"})
