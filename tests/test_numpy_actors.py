"""The numpy copy of the actors chooses what the torch actors choose, and follows their weights."""

import numpy as np
import pytest
import torch as th

from sb3_maddpgk import MADDPGK
from sb3_maddpgk.maddpgk.numpy_actors import NumpyActors, supported
from wrappers import make_mpe_env

CASES = {
    "discrete": (lambda: make_mpe_env("simple_spread_v4", N=3, n_envs=2, seed=0), {}),
    "two groups": (lambda: make_mpe_env("simple_tag_v4", n_envs=2, seed=0), {"k": {"adversary": 2, "agent": 1}}),
    "tanh": (lambda: make_mpe_env("simple_spread_v4", N=3, seed=0, continuous_actions=True), {}),
    "softmax": (
        lambda: make_mpe_env("simple_spread_v4", N=3, seed=0, continuous_actions=True),
        {"policy_kwargs": {"action_mode": "softmax", "gumbel_temperature": 0.5}},
    ),
    "shared, agent id, soft": (
        lambda: make_mpe_env("simple_spread_v4", N=3, seed=0),
        {"policy_kwargs": {"share_parameters": True, "agent_id": True, "gumbel_hard": False}},
    ),
    "tanh activation": (
        lambda: make_mpe_env("simple_adversary_v3", N=2, n_envs=3, seed=0),
        {"policy_kwargs": {"activation_fn": th.nn.Tanh, "net_arch": [16, 8]}},
    ),
}


def _model(case, **extra):
    make_env, kwargs = CASES[case]
    return MADDPGK(
        "MlpPolicy", make_env(), seed=0, learning_starts=0, batch_size=16, buffer_size=500, **kwargs, **extra
    )


def _torch(model, obs, explore=False):
    with th.no_grad():
        return model.policy.critic_actions(th.as_tensor(obs), explore=explore).numpy()


@pytest.mark.parametrize("case", sorted(CASES))
def test_greedy_actions_equal_the_torch_actors(case):
    model = _model(case)
    obs = model.env.reset() + np.random.default_rng(0).normal(size=model.observation_space.shape).astype(np.float32)
    actors = NumpyActors(model.policy)
    ours = actors.critic_actions(obs, explore=False)
    np.testing.assert_allclose(ours, _torch(model, obs), atol=1e-6)
    np.testing.assert_array_equal(actors.env_actions(ours), model.policy.to_env_form(th.as_tensor(ours)).numpy())


def test_a_changed_policy_makes_the_copy_stale_and_it_is_rebuilt():
    model = _model("discrete")
    model.learn(60)  # stores transitions and updates the actors
    copy = model._numpy_actors()
    assert copy is model._numpy_actors()  # unchanged weights: the same copy
    obs = model.env.reset()
    model.train(gradient_steps=1, batch_size=16)  # a fused Adam step: the version counters stay as they were
    assert model.policy.actors["agent"].optimizer.param_groups[0]["fused"]
    fresh = model._numpy_actors()
    assert fresh is not copy and not fresh.stale(model.policy)
    np.testing.assert_allclose(fresh.critic_actions(obs, explore=False), _torch(model, obs), atol=1e-6)
    # loading other weights is noticed too
    other = MADDPGK("MlpPolicy", make_mpe_env("simple_spread_v4", N=3, n_envs=2), seed=5)
    model.policy.load_state_dict(other.policy.state_dict())
    assert fresh.stale(model.policy)
    np.testing.assert_allclose(model._numpy_actors().critic_actions(obs, explore=False), _torch(model, obs), atol=1e-6)


def test_exploring_samples_follow_the_actors_distribution():
    model = _model("discrete")
    actors = NumpyActors(model.policy)
    obs = np.repeat(model.env.reset()[:1], 20_000, axis=0)
    np.random.seed(0)
    counts = actors.critic_actions(obs, explore=True).mean(axis=0)  # [n, 5] frequencies of each one-hot
    with th.no_grad():
        probabilities = th.softmax(model.policy.actors["agent"](th.as_tensor(obs[:1]).transpose(0, 1)), -1)
    np.testing.assert_allclose(counts, probabilities[:, 0].numpy(), atol=0.015)
    np.testing.assert_array_equal(counts.sum(axis=-1), np.ones(3))


def test_collection_uses_the_copy_only_where_it_can_run():
    model = _model("discrete")
    assert supported(model.policy) and model._numpy_actors() is not None
    assert _model("discrete", numpy_actors=False)._numpy_actors() is None
    elu = _model("discrete", policy_kwargs={"activation_fn": th.nn.ELU})
    assert not supported(elu.policy) and elu._numpy_actors() is None
    with pytest.raises(ValueError, match="NumpyActors runs CPU actors with ReLU or Tanh activations, not ELU"):
        NumpyActors(elu.policy)
    for m in (model, elu):
        m.learn(200)  # one rollout of train_freq=100 steps of 2 copies, then an update
        assert m.replay_buffer.size() == 100 and m._n_updates == 1


def test_seeded_collection_is_reproducible():
    # The seed is set when a model is made, so each model learns before the next is made.
    first = _model("tanh")
    first.learn(200)
    second = _model("tanh")
    second.learn(200)
    for name, stored in first.replay_buffer.storage.items():
        np.testing.assert_array_equal(stored, second.replay_buffer.storage[name], err_msg=name)


@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("explore", [True, False])
def test_one_choice_gives_the_env_form_of_the_critic_actions_with_the_same_draws(case, explore):
    model = _model(case)
    actors = NumpyActors(model.policy)
    obs = model.env.reset() + np.random.default_rng(1).normal(size=model.observation_space.shape).astype(np.float32)
    for batch in (obs[:1], obs):  # one env takes the single-pass path where it applies
        np.random.seed(3)
        env_actions, critic_actions = actors.act(batch, explore=explore)
        np.random.seed(3)
        expected = actors.critic_actions(batch, explore=explore)
        np.testing.assert_array_equal(critic_actions, expected)
        np.testing.assert_array_equal(env_actions, actors.env_actions(expected))
        assert env_actions.dtype == actors.env_actions(expected).dtype
        assert critic_actions.dtype == np.float32


def test_single_pass_choice_stores_what_the_two_pass_choice_stores(monkeypatch):
    def run():
        model = MADDPGK("MlpPolicy", make_mpe_env("simple_spread_v4", N=3, seed=0), seed=0, learning_starts=50)
        model.learn(250)
        copy = model._numpy_actors()
        assert copy.all_hard and copy.groups[0].whole  # simple_spread with one env: the single-pass case
        return model.replay_buffer.storage

    fast = run()
    monkeypatch.setattr(
        NumpyActors, "act", lambda self, obs, explore=True: (self.env_actions(a := self.critic_actions(obs)), a)
    )
    general = run()
    for name, stored in fast.items():
        np.testing.assert_array_equal(stored, general[name], err_msg=name)


@pytest.mark.parametrize("case", ["discrete", "two groups", "shared, agent id, soft"])
def test_one_hots_of_uniform_actions_equal_the_policys_critic_form(case):
    model = _model(case)
    actors = NumpyActors(model.policy)
    env_actions = np.stack([model.action_space.sample() for _ in range(7)])
    expected = model.policy.to_critic_form(th.as_tensor(env_actions)).numpy()
    ours = actors.one_hots(env_actions)
    assert ours.dtype == np.float32
    np.testing.assert_array_equal(ours, expected)
    with pytest.raises(ValueError, match="integer actions within each agent's Discrete space"):
        actors.one_hots(env_actions + 5)


def test_one_hots_need_discrete_groups():
    with pytest.raises(ValueError, match="one_hots needs every group Discrete"):
        NumpyActors(_model("tanh").policy).one_hots(np.zeros((1, 3), dtype=np.int64))


def test_warm_up_stores_what_the_torch_critic_form_stores():
    def run(numpy_actors):
        model = MADDPGK(
            "MlpPolicy", make_mpe_env("simple_tag_v4", seed=0), seed=0, learning_starts=300, numpy_actors=numpy_actors
        )
        model.learn(120)  # uniform actions only
        assert (model._actor_copy is not None) == numpy_actors
        return model.replay_buffer.storage

    fast, general = run(True), run(False)
    for name, stored in fast.items():
        np.testing.assert_array_equal(stored, general[name], err_msg=name)
