"""A run stopped by SIGTERM and resumed goes on exactly as the same run never stopped."""

import pickle
from operator import attrgetter

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

from sb3_maddpgk import MADDPGK
from sb3_maddpgk.common.buffers import NeighborReplayBuffer
from tests.conftest import random_actions, tiny
from tests.zoo_fast import sigterm_fresh_runs_at, tiny_hyperparams
from wrappers.mpe import make_mpe_env
from zoo import train
from zoo.runs import load_monitor, run_dir

# Learning from step 100, an update every 50 steps: the 1,000 steps after the stop hold 20 updates. The buffer
# holds every step of the run.
HYPERPARAMS = tiny_hyperparams(learning_starts=100, train_freq=50, buffer_size=2000)
STEPS, STOP_AT = 1800, 720


def argv(log_folder, name, *extra):
    return [
        "--algo", "maddpgk", "--env", "simple_spread_v4", "--env-kwargs", "N:3", "--seed", "4",
        "-f", str(log_folder), "--run-name", name, "-n", str(STEPS), "--eval-freq", "300", "--eval-episodes", "2",
        "--save-freq", str(STEPS), "--verbose", "0", *HYPERPARAMS, *extra,
    ]  # fmt: skip


def final_checkpoint(path):
    model = MADDPGK.load(path / "checkpoints" / f"rl_model_{STEPS}_steps.zip")
    buffer = NeighborReplayBuffer.load(path / "checkpoints" / f"rl_model_replay_buffer_{STEPS}_steps.pkl")
    return model, buffer


@pytest.mark.slow
def test_sigterm_then_resume_continues_exactly(tmp_path, monkeypatch, capsys):
    assert train.main(argv(tmp_path, "whole")) == 0

    sigterm_fresh_runs_at(monkeypatch, STOP_AT)
    assert train.main(argv(tmp_path, "stopped")) == train.EXIT_INTERRUPTED
    path = run_dir(tmp_path, "maddpgk", "simple_spread_v4", "stopped")
    stopped = MADDPGK.load(path / "checkpoints" / "interrupted.zip")
    # The stop waits for the rollout under way (50 steps) and its update.
    assert stopped.num_timesteps == 750
    assert (path / "checkpoints" / "interrupted_training_state.npz").is_file()
    assert "SIGTERM: stopping after the current rollout's updates" in capsys.readouterr().err

    # Other random draws in between must not matter: the state holds the generators.
    np.random.seed(123)
    th.manual_seed(123)
    assert train.main(argv(tmp_path, "stopped", "--resume")) == 0

    whole, whole_buffer = final_checkpoint(run_dir(tmp_path, "maddpgk", "simple_spread_v4", "whole"))
    resumed, resumed_buffer = final_checkpoint(path)
    assert resumed.num_timesteps == whole.num_timesteps == STEPS
    assert resumed._n_updates == whole._n_updates > 20
    # Every transition of both parts: the same observations, actions, rewards and neighbour sets.
    for name, stored in whole_buffer.storage.items():
        np.testing.assert_array_equal(resumed_buffer.storage[name][:STEPS], stored[:STEPS], err_msg=name)
    for (name, theirs), ours in zip(whole.policy.state_dict().items(), resumed.policy.state_dict().values()):
        th.testing.assert_close(ours, theirs, rtol=1e-6, atol=1e-7, msg=name)
    for attribute in resumed.policy.optimizer_attributes():
        ours = attrgetter(attribute)(resumed.policy).state_dict()["state"]
        theirs = attrgetter(attribute)(whole.policy).state_dict()["state"]
        assert len(theirs) > 0
        for key in theirs:
            th.testing.assert_close(ours[key]["exp_avg"], theirs[key]["exp_avg"], rtol=1e-6, atol=1e-7)

    # The evaluations after the stop see the episodes the whole run saw, and the monitor the same episodes.
    runs = [run_dir(tmp_path, "maddpgk", "simple_spread_v4", name) for name in ("whole", "stopped")]
    evaluations = [np.load(run / "evaluations.npz") for run in runs]
    np.testing.assert_array_equal(evaluations[0]["timesteps"], evaluations[1]["timesteps"])
    np.testing.assert_allclose(evaluations[0]["results"], evaluations[1]["results"], rtol=1e-6)
    monitors = [load_monitor(run / "monitor.csv") for run in runs]
    assert len(monitors[0]["r"]) == STEPS // 25
    np.testing.assert_allclose(monitors[1]["r"], monitors[0]["r"], rtol=1e-5)


def test_training_state_is_what_makes_the_resume_exact(tmp_path):
    """Without the training state (the model and buffer alone, SB3's way), the resumed run diverges."""
    kwargs = tiny(learning_starts=100, train_freq=50)

    class StopAt(BaseCallback):
        def _on_step(self):
            if self.num_timesteps == 300:
                self.model.request_stop()
            return True

    def run(with_state: bool):
        model = MADDPGK("MlpPolicy", make_mpe_env("simple_spread_v4", seed=1), seed=2, **kwargs)
        model.learn(600, callback=StopAt())
        assert model.num_timesteps == 300
        model.save(tmp_path / "m.zip")
        model.save_replay_buffer(tmp_path / "rb.pkl")
        model.save_training_state(tmp_path / "state.pkl")
        resumed = MADDPGK.load(tmp_path / "m.zip", env=make_mpe_env("simple_spread_v4", seed=99))
        resumed.load_replay_buffer(tmp_path / "rb.pkl")
        if with_state:
            resumed.load_training_state(tmp_path / "state.pkl")
        resumed.learn(300, reset_num_timesteps=False)
        return resumed.replay_buffer.storage["actions"][:600]

    whole = MADDPGK("MlpPolicy", make_mpe_env("simple_spread_v4", seed=1), seed=2, **kwargs).learn(600)
    actions = whole.replay_buffer.storage["actions"][:600]
    np.testing.assert_array_equal(run(with_state=True), actions)
    assert not np.array_equal(run(with_state=False)[300:], actions[300:])


def test_request_stop_before_learn_stops_at_once():
    model = MADDPGK(
        "MlpPolicy", make_mpe_env("simple_spread_v4", seed=0), learning_starts=10, batch_size=8, train_freq=10
    )
    model.request_stop()
    model.learn(100)
    assert model.num_timesteps == 0
    model.learn(50)  # the stop was used up
    assert model.num_timesteps == 50


def test_env_state_makes_another_copy_step_the_same():
    source = make_mpe_env("simple_spread_v4", n_envs=2, seed=0)
    source.reset()
    source.action_space.seed(0)
    for _ in range(30):  # mid-episode, after an episode end
        source.step(random_actions(source))
    target = make_mpe_env("simple_spread_v4", n_envs=2, seed=5)
    target.reset()
    target.set_env_state(source.get_env_state())
    for _ in range(40):
        actions = random_actions(source)
        (obs, rewards, dones, infos), (obs2, rewards2, dones2, infos2) = source.step(actions), target.step(actions)
        np.testing.assert_array_equal(obs2, obs)
        np.testing.assert_array_equal(rewards2, rewards)
        np.testing.assert_array_equal(dones2, dones)
        np.testing.assert_array_equal(target.positions(), source.positions())
        assert [i.get("episode", {}).get("r") for i in infos2] == [i.get("episode", {}).get("r") for i in infos]


def test_env_state_of_other_envs_is_refused_before_anything_changes():
    state = make_mpe_env("simple_spread_v4", n_envs=2, seed=0).get_env_state()
    one = make_mpe_env("simple_spread_v4", n_envs=1, seed=0)
    with pytest.raises(ValueError, match="holds 2 copies, this env has 1"):
        one.set_env_state(state)
    tag = make_mpe_env("simple_tag_v4", n_envs=2, seed=0)
    with pytest.raises(ValueError, match="state is of the agents"):
        tag.set_env_state({**state, "agents": list(tag.agent_groups.agents)[:2]})
    # Same agents, other environment (its raw env's type): refused, before any copy is written.
    spread, twin = (make_mpe_env("simple_spread_v4", n_envs=2, seed=3, N=3) for _ in range(2))
    spread.reset(), twin.reset()
    other = make_mpe_env("simple_spread_v4", n_envs=2, seed=0, N=3).get_env_state()
    with pytest.raises(ValueError, match="state of env copy 1 cannot be read"):
        spread.set_env_state({**other, "copies": [other["copies"][0], b"not a state"]})
    with pytest.raises(ValueError, match=r"state of env copy 0 is of the wrappers .*simple_tag"):
        spread.set_env_state({**other, "copies": [tag.get_env_state()["copies"][0], other["copies"][1]]})
    actions = np.ones((2, 3), dtype=int)
    np.testing.assert_array_equal(spread.step(actions)[0], twin.step(actions)[0])


def test_training_state_of_another_step_is_refused(tmp_path):
    model = MADDPGK("MlpPolicy", make_mpe_env("simple_spread_v4", seed=0), learning_starts=10, train_freq=10)
    model.learn(20)
    model.save_training_state(tmp_path / "state.pkl")
    model.learn(10, reset_num_timesteps=False)
    with pytest.raises(ValueError, match="state is of step 20, the model is at step 30"):
        model.load_training_state(tmp_path / "state.pkl")
    (tmp_path / "junk.pkl").write_bytes(b"not a pickle")
    with pytest.raises(ValueError, match="holds no training state"):
        model.load_training_state(tmp_path / "junk.pkl")
    with open(tmp_path / "other.pkl", "wb") as f:
        pickle.dump({"format": 99}, f)
    with pytest.raises(ValueError, match=r"holds no training state in plain data.*allow_pickle=True"):
        model.load_training_state(tmp_path / "other.pkl")
    with pytest.warns(UserWarning, match="read as a pickle"), pytest.raises(ValueError, match="format 1"):
        model.load_training_state(tmp_path / "other.pkl", allow_pickle=True)


def test_subprocess_env_state_is_captured_and_restored_in_the_workers():
    source = make_mpe_env("simple_spread_v4", n_envs=2, seed=0, vec="subproc")
    target = make_mpe_env("simple_spread_v4", n_envs=2, seed=9, vec="subproc")
    same_process = make_mpe_env("simple_spread_v4", n_envs=2, seed=9)
    try:
        source.reset(), target.reset(), same_process.reset()
        source.action_space.seed(1)
        for _ in range(10):
            source.step(random_actions(source))
        state = source.get_env_state()
        with pytest.raises(ValueError, match="state of env copy 1 cannot be read"):
            target.set_env_state({**state, "copies": [state["copies"][0], b"junk"]})
        target.set_env_state(state)
        same_process.set_env_state(state)  # a state moves between the two kinds of vec env
        for _ in range(20):
            actions = random_actions(source)
            obs = source.step(actions)[0]
            np.testing.assert_array_equal(target.step(actions)[0], obs)
            np.testing.assert_array_equal(same_process.step(actions)[0], obs)
    finally:
        source.close(), target.close()
