import math

import pytest

from sb3_maddpgk import MADDPGK, update_schedule
from wrappers import make_mpe_env


def test_paper_schedule_at_one_env():
    assert update_schedule(1) == {"train_freq": 100, "gradient_steps": 1}


@pytest.mark.parametrize("n_envs", [1, 2, 3, 7, 64, 100, 256, 1000, 1024, 4096])
@pytest.mark.parametrize("per_step", [1, 10, 100, 128])
def test_ratio_is_exact_and_the_period_shortest(n_envs, per_step):
    schedule = update_schedule(n_envs, per_step)
    freq, steps = schedule["train_freq"], schedule["gradient_steps"]
    assert steps * per_step == freq * n_envs  # one gradient step per `per_step` transitions, exactly
    assert math.gcd(freq, steps) == 1  # no shorter period gives the same ratio


def test_at_1024_envs():
    assert update_schedule(1024) == {"train_freq": 25, "gradient_steps": 256}
    assert update_schedule(1024, train_freq=50) == {"train_freq": 50, "gradient_steps": 512}
    with pytest.raises(ValueError, match=r"train_freq=10 at n_envs=1024 collects 10240 transitions .* multiple of 25"):
        update_schedule(1024, train_freq=10)


@pytest.mark.parametrize(
    "args, message",
    [
        ((0,), r"n_envs must be an integer >= 1, got 0"),
        ((4, 0), r"transitions_per_gradient_step must be an integer >= 1, got 0"),
        ((4, 100, 2.5), r"train_freq must be an integer >= 1 or None, got 2.5"),
    ],
)
def test_bad_arguments(args, message):
    with pytest.raises(ValueError, match=message):
        update_schedule(*args)


def test_learn_takes_one_gradient_step_per_transitions_asked():
    env = make_mpe_env("simple_spread_v4", N=2, n_envs=4, seed=0, max_cycles=10)
    schedule = update_schedule(env.num_envs, transitions_per_gradient_step=10)
    assert schedule == {"train_freq": 5, "gradient_steps": 2}
    model = MADDPGK("MlpPolicy", env, k=1, learning_starts=0, batch_size=16, seed=0, **schedule)
    model.learn(400)
    assert model._n_updates == 400 // 10
