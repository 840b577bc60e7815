"""SB3's own callbacks, evaluation and training schedules on MADDPGK, used as an SB3 user uses them."""

import os

import numpy as np
import pytest
from stable_baselines3.common.callbacks import (
    CallbackList,
    CheckpointCallback,
    EvalCallback,
    EveryNTimesteps,
    LogEveryNTimesteps,
    ProgressBarCallback,
    StopTrainingOnMaxEpisodes,
    StopTrainingOnNoModelImprovement,
    StopTrainingOnRewardThreshold,
)
from stable_baselines3.common.evaluation import evaluate_policy as sb3_evaluate_policy
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

from sb3_maddpgk import IDDPG, MADDPG, MADDPGK, TeamReward
from sb3_maddpgk.common.evaluation import evaluate_policy
from tests.conftest import spread, tiny
from wrappers import make_mpe_env

# Room for all of the up to 2,000 steps a run stopped by a callback may take.
FAST = tiny(buffer_size=2000)


@pytest.fixture
def model():
    return MADDPGK("MlpPolicy", spread(), seed=0, **FAST)


@pytest.mark.parametrize("model_class", [MADDPGK, MADDPG, IDDPG])
def test_every_sb3_callback_together(tmp_path, model_class):
    model = model_class("MlpPolicy", spread(), seed=0, **FAST)
    log_folder = tmp_path / "logs"
    checkpoint = CheckpointCallback(save_freq=100, save_path=log_folder, save_replay_buffer=True)
    eval_callback = EvalCallback(
        TeamReward(spread(seed=1000)),
        callback_on_new_best=StopTrainingOnRewardThreshold(reward_threshold=1e9, verbose=0),
        callback_after_eval=StopTrainingOnNoModelImprovement(max_no_improvement_evals=100, verbose=0),
        best_model_save_path=log_folder,
        log_path=log_folder,
        eval_freq=100,
        n_eval_episodes=2,
        warn=False,
    )
    every = EveryNTimesteps(
        n_steps=150, callback=CheckpointCallback(save_freq=1, save_path=log_folder, name_prefix="event")
    )
    callbacks = CallbackList(
        [checkpoint, eval_callback, every, LogEveryNTimesteps(n_steps=100), StopTrainingOnMaxEpisodes(max_episodes=100)]
    )
    model.learn(300, callback=callbacks)

    assert model.num_timesteps == 300
    assert os.path.isfile(log_folder / "rl_model_300_steps.zip")
    assert os.path.isfile(log_folder / "rl_model_replay_buffer_300_steps.pkl")
    assert os.path.isfile(log_folder / "best_model.zip")
    assert os.path.isfile(log_folder / "event_300_steps.zip")
    with np.load(log_folder / "evaluations.npz") as evaluations:
        assert evaluations["timesteps"].tolist() == [100, 200, 300]
        results = evaluations["results"]
    assert results.shape == (3, 2)
    assert eval_callback.best_mean_reward == pytest.approx(results.mean(axis=1).max())

    reloaded = model_class.load(log_folder / "rl_model_300_steps.zip", env=spread())
    reloaded.load_replay_buffer(log_folder / "rl_model_replay_buffer_300_steps.pkl")
    # SB3 calls the callbacks before it stores the step: the checkpoint at step 300 holds 299 transitions.
    assert reloaded.replay_buffer.size() == 299 and model.replay_buffer.size() == 300
    for name, stored in reloaded.replay_buffer.storage.items():
        np.testing.assert_array_equal(stored[:299], model.replay_buffer.storage[name][:299], err_msg=name)


def test_it_is_an_off_policy_algorithm(model):
    assert isinstance(model, OffPolicyAlgorithm)


def test_reward_threshold_stops_training_at_the_first_evaluation(model):
    stop = StopTrainingOnRewardThreshold(reward_threshold=-1e9, verbose=0)
    eval_callback = EvalCallback(
        TeamReward(spread(seed=1000)), callback_on_new_best=stop, eval_freq=100, n_eval_episodes=1
    )
    model.learn(1000, callback=eval_callback)
    assert model.num_timesteps == 100


def test_max_episodes_stops_training(model):
    model.learn(1000, callback=StopTrainingOnMaxEpisodes(max_episodes=2))
    assert model.num_timesteps == 50  # two 25-step episodes


def test_no_model_improvement_stops_training(model):
    stop = StopTrainingOnNoModelImprovement(max_no_improvement_evals=1, min_evals=0, verbose=0)
    eval_callback = EvalCallback(
        TeamReward(spread(seed=1000)), callback_after_eval=stop, eval_freq=50, n_eval_episodes=1, deterministic=True
    )
    model.learn(2000, callback=eval_callback)
    # It stops once two evaluations in a row bring no new best, long before 2000 steps.
    assert model.num_timesteps < 2000 and model.num_timesteps % 50 == 0
    assert stop.no_improvement_evals > stop.max_no_improvement_evals


def test_log_every_n_timesteps_dumps_sb3s_and_per_group_keys(tmp_path):
    from stable_baselines3.common.logger import configure

    model = MADDPGK("MlpPolicy", make_mpe_env("simple_tag_v4", seed=0), seed=0, k={"adversary": 2, "agent": 0}, **FAST)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(200, callback=LogEveryNTimesteps(n_steps=50), log_interval=None)
    model.logger.close()
    lines = (tmp_path / "progress.csv").read_text().splitlines()
    header = lines[0].split(",")
    assert {"rollout/ep_rew_mean", "rollout/ep_rew_mean_adversary", "rollout/ep_rew_mean_agent", "time/fps"} <= set(
        header
    )
    assert len(lines) - 1 == 4  # one dump every 50 steps


def test_progress_bar_callback(model, capsys):
    model.learn(100, callback=ProgressBarCallback())
    assert model.num_timesteps == 100


def test_train_freq_in_episodes():
    model = MADDPGK("MlpPolicy", spread(), seed=0, **{**FAST, "learning_starts": 0, "train_freq": (1, "episode")})
    model.learn(100)
    # One update after each 25-step episode.
    assert model._n_updates == 4
    model = MADDPGK("MlpPolicy", spread(), seed=0, **{**FAST, "learning_starts": 0, "train_freq": [2, "episode"]})
    model.learn(100)
    assert model._n_updates == 2


def test_train_freq_in_episodes_needs_one_env():
    model = MADDPGK("MlpPolicy", spread(n_envs=2), seed=0, **{**FAST, "train_freq": (1, "episode")})
    with pytest.raises(AssertionError, match="You must use only one env when doing episodic training"):
        model.learn(100)


@pytest.mark.parametrize(
    "train_freq, message",
    [
        ((1, "epoch"), r'train_freq must be an int or \(n, "step" \| "episode"\), got \(1, \'epoch\'\)'),
        (0, "train_freq must be an integer >= 1, got 0"),
        ((0, "step"), r"train_freq\[0\] must be an integer >= 1, got 0"),
    ],
)
def test_bad_train_freq_is_named(train_freq, message):
    with pytest.raises(ValueError, match=message):
        MADDPGK("MlpPolicy", spread(), train_freq=train_freq)


def test_gradient_steps_minus_one_does_as_many_as_steps_collected():
    model = MADDPGK("MlpPolicy", spread(n_envs=2), seed=0, **{**FAST, "learning_starts": 0, "train_freq": 10})
    model.gradient_steps = -1
    model.learn(100)
    # Five rollouts of 10 vec-env steps, each 20 transitions: 20 gradient steps after each.
    assert model._n_updates == 5 * 20
    zero = MADDPGK("MlpPolicy", spread(), seed=0, **{**FAST, "gradient_steps": 0})
    zero.learn(100)
    assert zero._n_updates == 0
    with pytest.raises(ValueError, match="gradient_steps must be an integer >= -1, got -2"):
        MADDPGK("MlpPolicy", spread(), gradient_steps=-2)


def test_sb3_evaluate_policy_on_team_reward_equals_ours(model):
    model.learn(100)
    ours = evaluate_policy(model, spread(seed=7), n_eval_episodes=3, return_episode_rewards=True)
    theirs = sb3_evaluate_policy(model, TeamReward(spread(seed=7)), n_eval_episodes=3, return_episode_rewards=True)
    assert ours == theirs
    # the team reward is the sum of the agents' rewards, step by step
    env = TeamReward(spread(seed=3))
    raw = spread(seed=3)
    np.testing.assert_array_equal(env.reset(), raw.reset())
    actions = np.array([[1, 2, 3]])
    _, team, dones, infos = env.step(actions)
    _, rewards, _, _ = raw.step(actions)
    np.testing.assert_allclose(team, rewards.sum(axis=1), rtol=1e-6)
    np.testing.assert_array_equal(infos[0]["agent_rewards"], rewards[0])
    assert team.shape == (1,) and dones.shape == (1,)


def test_episode_ends_are_per_copy_and_per_group_returns_stay_in_the_info():
    env = TeamReward(make_mpe_env("simple_tag_v4", n_envs=2, seed=0, max_cycles=3))
    env.reset()
    for _ in range(3):
        _, team, dones, infos = env.step(np.zeros((2, 4), dtype=np.int64))
    assert dones.tolist() == [True, True]
    for info in infos:
        episode = info["episode"]
        assert set(episode["group_returns"]) == {"adversary", "agent"}
        assert episode["r"] == pytest.approx(sum(episode["group_returns"].values()))


def test_eval_callback_on_the_raw_env_says_to_wrap_it(model):
    callback = CallbackList([EvalCallback(spread(seed=1000), eval_freq=50)])
    with pytest.raises(ValueError, match=r"EvalCallback\(TeamReward\(eval_env\), \.\.\.\)"):
        model.learn(100, callback=callback)
    assert model.num_timesteps == 0


def test_team_reward_is_for_evaluation_not_training():
    with pytest.raises(TypeError, match=r"train on the multi-agent vec env it wraps \(env.venv\)"):
        MADDPGK("MlpPolicy", TeamReward(spread()))
    with pytest.raises(TypeError, match="TeamReward wraps a sb3_maddpgk MultiAgentVecEnv, got list"):
        TeamReward([])
