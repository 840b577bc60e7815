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
