import json
import os
import signal

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.save_util import save_to_pkl

from sb3_maddpgk import MADDPGK
from sb3_maddpgk.common.buffers import NeighborReplayBuffer
from sb3_maddpgk.common.neighbors import Embedding, Lookahead
from tests.zoo_fast import FAST_HYPERPARAMS
from wrappers.mpe import make_mpe_env
from zoo import algos, callbacks, enjoy, train
from zoo.experiment import ExperimentManager
from zoo.runs import load_monitor, load_run_config, run_dir
from zoo.yaml_io import load_yaml


def argv(log_folder, *extra, n=200, name="spread_s0"):
    return [
        "--algo", "maddpgk", "--env", "simple_spread_v4", "--env-kwargs", "N:3", "--seed", "0",
        "-f", str(log_folder), "--run-name", name, "-n", str(n), "--eval-freq", "100", "--eval-episodes", "2",
        *FAST_HYPERPARAMS, "--verbose", "0", *extra,
    ]  # fmt: skip


def test_smoke_run_writes_the_whole_layout(tmp_path):
    assert train.main(argv(tmp_path, "--save-freq", "100")) == 0
    path = run_dir(tmp_path, "maddpgk", "simple_spread_v4", "spread_s0")

    config = load_run_config(path)
    assert (config["algo"], config["env"], config["seed"], config["env_kwargs"]) == (
        "maddpgk",
        "simple_spread_v4",
        0,
        {"N": 3},
    )
    assert config["hyperparams"]["n_timesteps"] == 200
    assert config["hyperparams"]["env_kwargs"]["N"] == 3
    args = load_yaml((path / "args.yml").read_text())
    assert args["algo"] == "maddpgk" and args["run_name"] == "spread_s0" and args["n_timesteps"] == 200
    assert "-m zoo.train --algo maddpgk" in (path / "command.txt").read_text()

    first = (path / "monitor.csv").read_text().splitlines()[:2]
    assert json.loads(first[0][1:])["env_id"] == "simple_spread_v4"
    assert first[1] == "r,l,t,r_agent"
    episodes = load_monitor(path / "monitor.csv")
    # 200 steps of 25-step episodes.
    assert len(episodes["r"]) == 8 and (episodes["l"] == 25).all()
    np.testing.assert_allclose(episodes["r"], episodes["r_agent"], rtol=1e-5)

    with np.load(path / "evaluations.npz") as evaluations:
        assert evaluations["timesteps"].tolist() == [100, 200]
        assert evaluations["results"].shape == (2, 2)
        assert evaluations["ep_lengths"].shape == (2, 2) and (evaluations["ep_lengths"] == 25).all()

    checkpoints = path / "checkpoints"
    assert (checkpoints / "rl_model_100_steps.zip").is_file() and (checkpoints / "rl_model_200_steps.zip").is_file()
    # Only the newest periodic checkpoint keeps its (large) replay buffer.
    assert sorted(p.name for p in checkpoints.glob("*.pkl")) == ["rl_model_replay_buffer_200_steps.pkl"]

    model = MADDPGK.load(path / "simple_spread_v4.zip")
    assert model.num_timesteps == 200 and model.k == 2 and model.batch_size == 32
    # No temporary file of an atomic write is left behind.
    assert not [p for p in path.rglob(".*")]


def test_interrupted_run_resumes_where_it_stopped(tmp_path, monkeypatch):
    on_step = callbacks.MonitorCallback._on_step

    def stop_at_100(self):
        # A Ctrl-C at a known step, so the checkpoint's step count is exact.
        if self.num_timesteps >= 100:
            raise KeyboardInterrupt
        return on_step(self)

    monkeypatch.setattr(callbacks.MonitorCallback, "_on_step", stop_at_100)
    assert train.main(argv(tmp_path)) == train.EXIT_INTERRUPTED
    path = run_dir(tmp_path, "maddpgk", "simple_spread_v4", "spread_s0")
    assert not (path / "simple_spread_v4.zip").exists()
    assert (path / "checkpoints" / "interrupted_replay_buffer.pkl").is_file()
    assert callbacks.checkpoint_steps(path / "checkpoints" / "interrupted.zip") == 100
    assert len(load_monitor(path / "monitor.csv")["r"]) == 3  # episodes ending at 25, 50, 75

    monkeypatch.setattr(callbacks.MonitorCallback, "_on_step", on_step)
    assert train.main(argv(tmp_path, "--resume")) == 0
    model = MADDPGK.load(path / "simple_spread_v4.zip")
    assert model.num_timesteps == 200
    lines = (path / "command.txt").read_text().splitlines()
    assert len(lines) == 2 and "--resume" not in lines[0] and lines[1].endswith("--resume")
    episodes = load_monitor(path / "monitor.csv")
    assert len(episodes["r"]) == 3 + 4 and (episodes["l"] == 25).all()
    with np.load(path / "evaluations.npz") as evaluations:
        # The stop came before the evaluation due at step 100.
        assert evaluations["timesteps"].tolist() == [200]


def interrupt_at_50(tmp_path, monkeypatch):
    """A 100-step run stopped by Ctrl-C at step 50 (it saves its interrupted checkpoint); later runs go unstopped."""
    on_step = callbacks.MonitorCallback._on_step
    monkeypatch.setattr(
        callbacks.MonitorCallback,
        "_on_step",
        lambda self: (_ for _ in ()).throw(KeyboardInterrupt) if self.num_timesteps >= 50 else on_step(self),
    )
    assert train.main(argv(tmp_path, n=100)) == train.EXIT_INTERRUPTED
    monkeypatch.setattr(callbacks.MonitorCallback, "_on_step", on_step)


def test_resume_keeps_the_replay_buffer(tmp_path, monkeypatch):
    sizes = []
    learn = MADDPGK.learn

    def record_buffer(self, *args, **kwargs):
        sizes.append((self.num_timesteps, self.replay_buffer.size()))
        return learn(self, *args, **kwargs)

    interrupt_at_50(tmp_path, monkeypatch)
    monkeypatch.setattr(MADDPGK, "learn", record_buffer)
    assert train.main(argv(tmp_path, "--resume", n=100)) == 0
    # The interrupted step had been counted but not stored, so the buffer holds one transition less.
    assert sizes == [(50, 49)]


def test_resume_reads_an_older_pickled_buffer_only_with_allow_pickle(tmp_path, monkeypatch, capsys):
    interrupt_at_50(tmp_path, monkeypatch)
    checkpoints = run_dir(tmp_path, "maddpgk", "simple_spread_v4", "spread_s0") / "checkpoints"
    buffer = checkpoints / "interrupted_replay_buffer.pkl"
    save_to_pkl(buffer, NeighborReplayBuffer.load(buffer))  # as an older version wrote it
    with pytest.raises(SystemExit) as error:
        train.main(argv(tmp_path, "--resume", n=100))
    assert error.value.code == 2
    err = capsys.readouterr().err
    assert f"{buffer} is not plain data" in err and "add --allow-pickle" in err
    with pytest.warns(UserWarning, match="read as a pickle"):
        assert train.main(argv(tmp_path, "--resume", "--allow-pickle", n=100)) == 0


def test_resume_without_checkpoint_fails_before_training(tmp_path, capsys):
    with pytest.raises(SystemExit) as error:
        train.main(argv(tmp_path, "--resume"))
    assert error.value.code == 2
    assert "no checkpoint" in capsys.readouterr().err


def test_resume_refuses_other_hyperparameters(tmp_path, monkeypatch, capsys):
    interrupt_at_50(tmp_path, monkeypatch)
    with pytest.raises(SystemExit):
        train.main(argv(tmp_path, "--resume", "--hyperparams", "learning_rate:0.5", n=100))
    assert "hyperparameters ['learning_rate'] differ" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--hyperparams", "not_a_key:1"], "Unknown hyperparameter 'not_a_key'"),
        (["--hyperparams", "batch_size:many"], "batch_size: expected an integer >= 1, got 'many'"),
        (["--hyperparams", "batch_size"], "expected KEY:VALUE"),
        (["--env-kwargs", "M:3"], "takes no argument 'M'"),
        (["--hyperparams", "train_freq:[1, month]"], "train_freq: expected an integer >= 1 or [n, step | episode]"),
        (["--eval-episodes", "0"], "--eval-episodes must be >= 1, got 0"),
        (["--hyperparams", "k:{adversary: 1}"], "adversary"),
        (["--hyperparams", "metric:manhattan"], "metric: expected one of ['euclidean', 'lookahead'], got 'manhattan'"),
        (["--hyperparams", "metric:lookahead", "lookahead_horizon:0"], "lookahead_horizon: expected a number > 0"),
        (["--hyperparams", "lookahead_horizon:2"], "lookahead_horizon: only used with metric: lookahead"),
    ],
)
def test_bad_config_fails_before_training(tmp_path, capsys, extra, message):
    with pytest.raises(SystemExit) as error:
        train.main(argv(tmp_path, *extra))
    assert error.value.code == 2
    assert message in capsys.readouterr().err
    assert not tmp_path.joinpath("maddpgk").exists()


def test_a_lookahead_run_ranks_by_velocities_in_training_evaluation_and_enjoy(tmp_path, monkeypatch, capsys):
    args, hyperparams = train.prepare(argv(tmp_path, "--hyperparams", "metric:lookahead", "lookahead_horizon:0.5"))
    experiment = ExperimentManager(args, hyperparams, "python -m zoo.train ...")
    model = experiment.setup_experiment()
    assert model.metric == Embedding(Lookahead(0.5))
    for env in (experiment.env, experiment.eval_env):
        env.reset()
        assert env.positions().shape == (1, 3, 4)  # [p_x, p_y, v_x, v_y]
    assert experiment.learn(model)
    experiment.save_trained_model(model)
    config = load_run_config(experiment.path)
    assert config["hyperparams"]["metric"] == "lookahead" and config["hyperparams"]["lookahead_horizon"] == 0.5
    assert MADDPGK.load(experiment.path / "simple_spread_v4.zip").metric == Embedding(Lookahead(0.5))

    played = []
    evaluate = enjoy.evaluate

    def record_env(model, env, *args, **kwargs):
        env.reset()
        played.append((model.metric, env.positions().shape))
        return evaluate(model, env, *args, **kwargs)

    monkeypatch.setattr(enjoy, "evaluate", record_env)
    enjoy_argv = ["--algo", "maddpgk", "--env", "simple_spread_v4", "-f", str(tmp_path), "--run-name", "spread_s0"]
    assert enjoy.main([*enjoy_argv, "--n-episodes", "1", "--no-render"]) == 0
    assert played == [(Embedding(Lookahead(0.5)), (1, 3, 4))]
    assert "1 episode, deterministic actions" in capsys.readouterr().out


def test_unknown_env_and_algo_fail_before_training(tmp_path, capsys):
    bad_env = argv(tmp_path)
    bad_env[bad_env.index("simple_spread_v4")] = "simple_nothing_v0"
    with pytest.raises(SystemExit):
        train.main(bad_env)
    assert "Unknown environment 'simple_nothing_v0'" in capsys.readouterr().err
    bad_algo = argv(tmp_path)
    bad_algo[bad_algo.index("maddpgk")] = "ppo"
    with pytest.raises(SystemExit):
        train.main(bad_algo)
    assert "invalid choice: 'ppo'" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_a_registry_id_trains_under_the_canonical_name(tmp_path):
    args = argv(tmp_path, name=None, n=100)
    args[args.index("simple_spread_v4")] = "mpe/simple_spread-v4"
    del args[args.index("--run-name") : args.index("--run-name") + 2]
    assert train.main(args) == 0
    path = tmp_path / "maddpgk" / "simple_spread_v4_1"
    assert load_run_config(path)["env"] == "simple_spread_v4"
    assert (path / "simple_spread_v4.zip").is_file()


@pytest.mark.parametrize(
    "retired, replacement", [("simple_spread_v3", "simple_spread_v4"), ("mpe/simple_tag-v3", "simple_tag_v4")]
)
def test_a_retired_id_fails_before_training_naming_its_replacement(tmp_path, capsys, retired, replacement):
    args = argv(tmp_path)
    args[args.index("simple_spread_v4")] = retired
    with pytest.raises(SystemExit) as error:
        train.main(args)
    assert error.value.code == 2
    err = capsys.readouterr().err
    assert f"argument --env: '{retired}' is not in the installed mpe2" in err and f"it has '{replacement}'" in err
    assert not any(tmp_path.iterdir())


def test_sb3_train_freq_forms_run(tmp_path):
    args = argv(tmp_path, "--hyperparams", "train_freq:[1, episode]", "gradient_steps:-1", n=100)
    assert train.main(args) == 0
    model = MADDPGK.load(run_dir(tmp_path, "maddpgk", "simple_spread_v4", "spread_s0") / "simple_spread_v4.zip")
    assert (model.train_freq.frequency, model.train_freq.unit.value, model.gradient_steps) == (1, "episode", -1)
    # learning starts after 50 steps: the episodes ending at 75 and 100 each bring 25 gradient steps
    assert model._n_updates == 50


def test_action_noise_has_the_stacked_action_shape():
    noise = algos.make_action_noise({"type": "normal", "sigma": 0.2}, n_agents=3, action_max=5)
    assert noise().shape == (3, 5)
    noise = algos.make_action_noise({"type": "ornstein-uhlenbeck", "sigma": 0.2, "theta": 0.1}, 2, 4)
    assert noise().shape == (2, 4)
    assert algos.make_action_noise(None, 3, 5) is None


def test_a_non_finite_loss_keeps_the_last_good_checkpoint(tmp_path, monkeypatch, capsys):
    run = run_dir(tmp_path, "maddpgk", "simple_spread_v4", "spread_s0")
    train_step = MADDPGK.train

    def diverge_after_150(self, gradient_steps, batch_size):
        if self.num_timesteps > 150:
            self.replay_buffer.storage["rewards"][:] = np.inf
        return train_step(self, gradient_steps, batch_size)

    monkeypatch.setattr(MADDPGK, "train", diverge_after_150)
    assert train.main(argv(tmp_path, "--save-freq", "100")) == 1
    err = capsys.readouterr().err
    good = run / "checkpoints" / "rl_model_100_steps.zip"
    assert "\nFloatingPointError: The critic loss of group 'agent' is inf at timestep 175 (update 5)" in err
    assert f"the last good checkpoint is {good} (continue with --resume)" in err
    # Nothing was written after the error: no interrupted checkpoint, no final model.
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == [
        "rl_model_100_steps.zip",
        "rl_model_replay_buffer_100_steps.pkl",
    ]
    assert not (run / "simple_spread_v4.zip").exists()
    assert MADDPGK.load(good).num_timesteps == 100


def test_a_checkpoint_of_non_finite_weights_is_refused_and_the_old_one_kept(tmp_path):
    model = algos.create_model("maddpgk", make_mpe_env("simple_spread_v4"), {"batch_size": 8}, seed=0)
    path = tmp_path / "rl_model_10_steps.zip"
    callbacks.save_checkpoint(model, path)
    saved = path.read_bytes()
    with th.no_grad():
        next(model.policy.critics.parameters()).view(-1)[0] = float("nan")
    with pytest.raises(FloatingPointError, match=r"parameter critics\.\S+ is not finite at step 0: not saved"):
        callbacks.save_checkpoint(model, path)
    assert path.read_bytes() == saved


def test_an_env_worker_that_dies_ends_the_run_with_its_model_and_buffer_saved(tmp_path, monkeypatch, capsys):
    from sb3_maddpgk.common.vec_env import EnvWorkerError, SubprocPettingZooVecEnv

    step_wait = SubprocPettingZooVecEnv.step_wait

    def kill_worker_at_120(self):
        if getattr(self, "_steps", 0) == 120:
            os.kill(self.processes[0].pid, signal.SIGKILL)
        self._steps = getattr(self, "_steps", 0) + 1
        return step_wait(self)

    monkeypatch.setattr(SubprocPettingZooVecEnv, "step_wait", kill_worker_at_120)
    with pytest.raises(EnvWorkerError, match=r"Env worker 0 \(simple_spread_v4\) was killed by signal SIGKILL"):
        train.main(argv(tmp_path, "--vec", "subproc", "--eval-freq", "-1"))
    run = run_dir(tmp_path, "maddpgk", "simple_spread_v4", "spread_s0")
    saved = run / "checkpoints" / "interrupted.zip"
    assert f"An env worker failed at 120 steps; saved {saved}" in capsys.readouterr().err
    model = MADDPGK.load(saved, env=make_mpe_env("simple_spread_v4"))
    model.load_replay_buffer(run / "checkpoints" / "interrupted_replay_buffer.pkl")
    assert model.num_timesteps == 120 and model.replay_buffer.size() == 120


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        # NumPy takes seeds below 2**32 (SB3 seeds it with --seed): the run failed in setting up its model
        (["--seed", str(2**32)], r"^--seed must be in \[0, 2\*\*32 - 1\], got 4294967296$"),
        # th.set_num_threads overflowed after every check had passed
        (["--threads", str(10**20)], r"^--threads must be between 1 and \d+ \(the CPUs of this machine\), got 10{20}$"),
        (["--eval-episodes", str(2**63)], r"^--eval-episodes must be at most 2\*\*63 - 1, got 9223372036854775808$"),
        (["-n", str(2**63)], r"^--n-timesteps must be at most 2\*\*63 - 1, got 9223372036854775808$"),
        (["--n-envs", str(2**63)], r"^--n-envs must be at most 2\*\*63 - 1"),
        (["--eval-freq", str(2**63)], r"^--eval-freq must be at most 2\*\*63 - 1"),
        (["--save-freq", str(-(2**63) - 1)], r"^--save-freq must be at least -2\*\*63"),
        # torch's own error came from inside SB3's get_device, with a traceback
        (["--device", "bogus"], r"^--device 'bogus' is not a torch device: Expected one of cpu, cuda"),
        (["--device", "meta"], r"^--device 'meta' holds no data: expected cpu, cuda or another device with memory"),
        # torch's message quotes the string raw, here over two lines
        (["--device", "\n"], r"^--device '\\n' is not a torch device: Invalid device string: '\\n'$"),
        (["--run-name", "../x"], r"^--run-name '../x' names the run's folder: use letters, digits"),
        (["--hyperparams", "batch_size"], r"^--hyperparams: expected KEY:VALUE \(e.g. 'learning_rate:0.001'\), got"),
        (["--env-kwargs", "N=5"], r"^--env-kwargs: expected KEY:VALUE \(e.g. 'N:5'\), got 'N=5'$"),
    ],
)
def test_bad_flags_are_named_before_anything_is_made(tmp_path, extra, message):
    with pytest.raises(ValueError, match=message):
        train.prepare(argv(tmp_path, *extra))
    assert not any(tmp_path.iterdir())


def test_folders_that_are_files_are_named(tmp_path):
    file = tmp_path / "file"
    file.write_text("")
    with pytest.raises(ValueError, match=rf"^--log-folder '{file}/logs': '{file}' is a file, not a folder$"):
        train.prepare(argv(tmp_path, "-f", str(file / "logs")))
    with pytest.raises(ValueError, match=rf"^--tensorboard-log '{file}': '{file}' is a file, not a folder$"):
        train.prepare(argv(tmp_path, "--tensorboard-log", str(file)))


def test_an_unreadable_conf_file_is_named(tmp_path):
    path = tmp_path / "latin1.yml"
    path.write_bytes("default: {n_timesteps: 100}  # déjà\n".encode("latin-1"))
    with pytest.raises(ValueError, match=rf"^cannot read {path}: 'utf-8' codec can't decode byte 0xe9"):
        train.prepare(argv(tmp_path, "--conf-file", str(path)))


def test_the_largest_seed_numpy_takes_sets_up_a_run(tmp_path):
    args, hyperparams = train.prepare(argv(tmp_path, "--seed", str(2**32 - 1), "--device", "cpu"))
    experiment = ExperimentManager(args, hyperparams, "command")
    model = experiment.setup_experiment()
    experiment.close()
    assert model.seed == 2**32 - 1 and model.device.type == "cpu"


def test_an_unreadable_value_is_one_line_of_usage_error(tmp_path, capsys):
    with pytest.raises(SystemExit) as error:
        train.main(argv(tmp_path, "--hyperparams", "policy_kwargs:{net_arch: [8}"))
    assert error.value.code == 2
    err = capsys.readouterr().err
    assert err.splitlines()[-1] == (
        "python -m zoo.train: error: policy_kwargs: cannot read '{net_arch: [8}' as a YAML value: "
        "while parsing a flow sequence: expected ',' or ']', but got '}' (line 1, column 14)"
    )
    assert "Traceback" not in err


@pytest.mark.parametrize(
    "override, message",
    [
        ("buffer_size:1e15", "A NeighborReplayBuffer of buffer_size=1000000000000000"),
        ("batch_size:1e13", "batch_size=10000000000000: a sampled batch needs"),
        ("policy_kwargs:{net_arch: [100000000]}", "net_arch=[100000000] gives"),
    ],
)
def test_sizes_beyond_memory_are_one_line_of_usage_error(tmp_path, capsys, override, message):
    # the buffer's MemoryError reached the user as a traceback
    with pytest.raises(SystemExit) as error:
        train.main(argv(tmp_path, "--hyperparams", override))
    assert error.value.code == 2
    err = capsys.readouterr().err
    assert err.splitlines()[-1].startswith("python -m zoo.train: error: maddpgk on simple_spread_v4: ")
    assert message in err.splitlines()[-1] and "Traceback" not in err
    assert not tmp_path.joinpath("maddpgk").exists()


def test_a_run_started_again_from_scratch_drops_the_earlier_attempts_evaluations(tmp_path):
    assert train.main(argv(tmp_path)) == 0
    path = run_dir(tmp_path, "maddpgk", "simple_spread_v4", "spread_s0")
    assert (path / "evaluations.npz").is_file()
    # An attempt that did not finish (no final model), started again without --resume and never evaluated: no
    # evaluation of the first attempt is left.
    (path / "simple_spread_v4.zip").unlink()
    (path / "checkpoints").mkdir(exist_ok=True)
    (path / "checkpoints" / "interrupted_training_state.npz").write_bytes(b"an earlier attempt's")
    assert train.main(argv(tmp_path, "--eval-freq", "-1")) == 0
    assert not (path / "evaluations.npz").exists()
    assert not (path / "checkpoints" / "interrupted_training_state.npz").exists()
    assert len(load_monitor(path / "monitor.csv")["r"]) == 8
