import numpy as np
from stable_baselines3.common import callbacks as sb3_callbacks

from sb3_maddpgk import MADDPGK
from tests.conftest import spread, tiny
from zoo import callbacks

FAST = tiny()


class Count(sb3_callbacks.BaseCallback):
    def _on_step(self):
        return True


def test_the_zoo_callbacks_are_sb3s():
    assert issubclass(callbacks.EvalCallback, sb3_callbacks.EvalCallback)
    assert issubclass(callbacks.TrialEvalCallback, callbacks.EvalCallback)
    assert issubclass(callbacks.CheckpointCallback, sb3_callbacks.CheckpointCallback)


def test_a_schedule_is_due_when_the_step_count_passes_a_multiple():
    schedule = callbacks.StepSchedule(25)
    schedule.start(37)  # a run resumed from an interrupted checkpoint keeps the multiples of 25
    assert [steps for steps in range(38, 101) if schedule.due(steps)] == [50, 75, 100]
    never = callbacks.StepSchedule(0)
    assert not any(never.due(steps) for steps in range(1, 100))


def test_schedules_count_the_steps_of_all_env_copies(tmp_path):
    model = MADDPGK("MlpPolicy", spread(n_envs=2), seed=0, **FAST)
    after = Count()
    evaluations = callbacks.EvalCallback(
        spread(seed=1000), callback_after_eval=after, n_eval_episodes=2, eval_freq=25, log_path=tmp_path, verbose=0
    )
    checkpoints = callbacks.CheckpointCallback(30, tmp_path / "checkpoints")
    model.learn(100, callback=[evaluations, checkpoints])
    # Two copies step 2, 4, ...: the step count passes 25, 50, 75, 100 at 26, 50, 76, 100.
    with np.load(tmp_path / "evaluations.npz") as data:
        assert data["timesteps"].tolist() == [26, 50, 76, 100]
        assert data["results"].shape == (4, 2) and (data["ep_lengths"] == 25).all()
        assert sorted(data.files) == ["ep_lengths", "results", "timesteps"]  # one group: no results_<group>
    assert after.n_calls == 4
    saved = sorted(p.name for p in (tmp_path / "checkpoints").iterdir())
    # Only the newest periodic checkpoint keeps its replay buffer; no temporary file is left.
    assert saved == [
        "rl_model_30_steps.zip",
        "rl_model_60_steps.zip",
        "rl_model_90_steps.zip",
        "rl_model_replay_buffer_90_steps.pkl",
    ]
    assert callbacks.newest_checkpoint(tmp_path / "checkpoints") == tmp_path / "checkpoints" / "rl_model_90_steps.zip"
    assert callbacks.checkpoint_steps(tmp_path / "checkpoints" / "rl_model_60_steps.zip") == 60


def test_eval_callback_saves_the_best_model_and_calls_callback_on_new_best(tmp_path, capsys):
    model = MADDPGK("MlpPolicy", spread(), seed=0, **FAST)
    # Every first evaluation is a new best, above this threshold: training stops there.
    stop = sb3_callbacks.StopTrainingOnRewardThreshold(reward_threshold=-1e9)
    evaluations = callbacks.EvalCallback(
        spread(seed=1000),
        callback_on_new_best=stop,
        n_eval_episodes=2,
        eval_freq=50,
        log_path=tmp_path,
        best_model_save_path=tmp_path / "best",
    )
    model.learn(200, callback=evaluations)
    assert model.num_timesteps == 50
    assert stop.parent is evaluations and evaluations.best_mean_reward == evaluations.last_mean_reward
    best = MADDPGK.load(tmp_path / "best" / "best_model.zip")
    assert best.num_timesteps == 50
    out = capsys.readouterr().out
    assert "Eval num_timesteps=50, team return " in out and "New best mean reward!" in out
    assert not [p for p in tmp_path.rglob(".*")]
