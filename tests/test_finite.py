"""Non-finite losses stop training with an error that says where and what to try."""

import numpy as np
import pytest
import torch as th

from sb3_maddpgk import MADDPGK
from wrappers import make_mpe_env


def _model(**kwargs):
    return MADDPGK("MlpPolicy", make_mpe_env("simple_spread_v4", N=3, seed=0), seed=0, batch_size=64, **kwargs)


def test_a_non_finite_reward_stops_the_critic_step_before_it_changes_the_weights():
    model = _model(learning_starts=100, train_freq=100)
    model.learn(200)
    model.replay_buffer.storage["rewards"][:] = np.nan
    before = [p.detach().clone() for p in model.policy.parameters()]
    with pytest.raises(FloatingPointError, match=r"critic loss of group '\w+' is nan at timestep 200") as error:
        model.train(gradient_steps=1, batch_size=64)
    message = str(error.value)
    assert "lower learning_rate" in message and "192 of this batch's 192 rewards are not finite" in message
    assert all(th.equal(a, b) for a, b in zip(before, model.policy.parameters(), strict=True))


@pytest.mark.slow
def test_a_huge_learning_rate_fails_loudly_instead_of_training_on():
    model = _model(learning_rate=1e8, learning_starts=200, train_freq=20)
    with pytest.raises(FloatingPointError, match=r"loss of group .* learning rate too large \(now 1e\+08\)"):
        model.learn(3000)
    assert model.num_timesteps < 3000


class NanRewardAt:
    """Wraps a PettingZoo parallel env: agent_1's reward is NaN at one step of the env's life."""

    def __init__(self, env, step):
        self.env, self.step_at, self.steps = env, step, 0

    def __getattr__(self, name):
        return getattr(self.env, name)

    def reset(self, *args, **kwargs):
        return self.env.reset(*args, **kwargs)

    def step(self, actions):
        obs, rewards, terminations, truncations, infos = self.env.step(actions)
        self.steps += 1
        if self.steps == self.step_at:
            rewards = {**rewards, "agent_1": float("nan")}
        return obs, rewards, terminations, truncations, infos


def _nan_reward_env(step):
    from sb3_maddpgk.common.vec_env import PettingZooVecEnv
    from wrappers.mpe import make_mpe_parallel_env

    return PettingZooVecEnv([lambda: NanRewardAt(make_mpe_parallel_env("simple_spread_v4", N=3), step)])


def test_check_finite_names_the_step_the_agent_and_the_source():
    model = MADDPGK("MlpPolicy", _nan_reward_env(30), learning_starts=10, train_freq=10, check_finite=True)
    with pytest.raises(FloatingPointError) as error:
        model.learn(100)
    assert str(error.value) == (
        "check_finite at step 30: The reward the env returned holds 1 NaN and 0 inf of 3 values, "
        "the first in env copy 0, agent 'agent_1'"
    )
    assert model.replay_buffer.size() == 29  # the step was not stored


def test_without_check_finite_a_nan_reward_is_stored_and_caught_by_the_loss_check():
    model = MADDPGK("MlpPolicy", _nan_reward_env(30), learning_starts=20, train_freq=20, batch_size=32)
    with pytest.raises(FloatingPointError, match=r"critic loss .* \(1 of this batch.s 96 rewards are not finite\)"):
        model.learn(200)


def test_check_finite_catches_actors_with_non_finite_weights():
    env = make_mpe_env("simple_spread_v4", N=3, seed=0, continuous_actions=True)
    model = MADDPGK("MlpPolicy", env, learning_starts=0, train_freq=10, check_finite=True, numpy_actors=False)
    with th.no_grad():
        next(model.policy.actors.parameters()).fill_(float("inf"))
    with pytest.raises(FloatingPointError, match=r"step 0: The actions the actors chose .* env copy 0, agent"):
        model.learn(20)


def test_check_finite_must_be_a_bool():
    with pytest.raises(TypeError, match="check_finite must be True or False, got 'yes'"):
        _model(check_finite="yes")


def test_predict_refuses_non_finite_observations():
    model = _model()
    obs = np.zeros(model.observation_space.shape, dtype=np.float32)
    model.predict(obs)
    obs[2, 4] = np.nan
    with pytest.raises(
        ValueError,
        match=r"observation holds 1 NaN and 0 inf of \d+ values, the first in env copy "
        r"0, agent 'agent_2', column 4",
    ):
        model.predict(obs)
    with pytest.raises(ValueError, match="holds 54 NaN and 0 inf of 54 values"):
        model.predict({agent: np.full(18, np.nan) for agent in model.agent_groups.agents})
