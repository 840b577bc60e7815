import csv
import time

import numpy as np
import optuna
import pytest
from optuna.trial import TrialState

from zoo import callbacks, optimize, train
from zoo.config import ALGOS, check_hyperparams_file, load_hyperparams, read_hyperparams_file, validate_hyperparams
from zoo.yaml_io import load_yaml

STUDY = "maddpgk_simple_spread_v4"


def argv(log_folder, *extra, n=300, tune=True):
    # Tiny budgets: a trial is a few seconds on one core.
    return [
        "--algo", "maddpgk", "--env", "simple_spread_v4", "--seed", "0", "-f", str(log_folder), "-n", str(n),
        "--hyperparams", "learning_starts:50", "buffer_size:1000", "--eval-episodes", "1", "--verbose", "0",
        *(["--optimize", "--n-evaluations", "2"] if tune else []), *extra,
    ]  # fmt: skip


def load_study(log_folder, name=STUDY, db="simple_spread_v4.db"):
    storage = f"sqlite:///{log_folder / 'maddpgk' / 'optuna' / db}"
    return optuna.load_study(study_name=name, storage=storage)


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


class AlwaysPrune(optuna.pruners.BasePruner):
    def prune(self, study, trial):
        return True


def test_study_runs_resumes_and_writes_its_outputs(tmp_path, capsys):
    assert train.main(argv(tmp_path, "--n-trials", "2")) == 0
    study = load_study(tmp_path)
    assert [trial.state for trial in study.trials] == [TrialState.COMPLETE] * 2
    for trial in study.trials:
        # Two evaluations, reported as steps 1 and 2; the value is the last one's mean return.
        assert sorted(trial.intermediate_values) == [1, 2]
        assert trial.value == trial.intermediate_values[2]
        # Without --trial-seeds, one model of --seed: no per-seed attributes.
        assert trial.user_attrs == {"timesteps": 300}
    settings = study.user_attrs["settings"]
    assert settings["n_evaluations"] == 2 and settings["eval_episodes"] == 1
    assert "trial_seeds" not in settings
    assert settings["hyperparams"]["n_timesteps"] == 300 and settings["hyperparams"]["learning_starts"] == 50

    out = tmp_path / "maddpgk" / "optuna" / STUDY
    rows = read_csv(out / "trials.csv")
    assert [row["number"] for row in rows] == ["0", "1"]
    assert [row["state"] for row in rows] == ["COMPLETE", "COMPLETE"]
    assert [float(row["value"]) for row in rows] == [trial.value for trial in study.trials]
    assert rows[0]["params_net_arch"] == study.trials[0].params["net_arch"]
    assert float(rows[0]["params_learning_rate"]) == study.trials[0].params["learning_rate"]
    assert float(rows[0]["duration"]) > 0

    # best.yml is an entry of a hyperparameter file, checked as the shipped files are.
    best = study.best_trial
    entries = read_hyperparams_file(out / "best.yml")
    assert list(entries) == ["simple_spread_v4"]
    entry = entries["simple_spread_v4"]
    assert entry["learning_rate"] == best.params["learning_rate"] and entry["k"] == best.params["k"]
    assert entry["policy_kwargs"] == {"net_arch": optimize.NET_ARCHS[best.params["net_arch"]]}
    assert "n_timesteps" not in entry and "learning_starts" not in entry
    checked = check_hyperparams_file("maddpgk", out / "best.yml")["simple_spread_v4"]
    assert checked["batch_size"] == best.params["batch_size"]
    shipped = load_hyperparams("maddpgk", "simple_spread_v4", overrides=entry)
    assert shipped["policy_kwargs"]["activation_fn"].__name__ == "ReLU"
    assert (out / "best.yml").read_text().startswith(f"# Best trial {best.number} of the study {STUDY}")
    assert not list(out.glob(".*"))

    # The same command with a cap of 3 continues the study with one trial; the seeded sampler does not
    # draw the first trials' samples again.
    first = [(trial.params, trial.value) for trial in study.trials]
    assert train.main(argv(tmp_path, "--n-trials", "2", "--max-total-trials", "3")) == 0
    study = load_study(tmp_path)
    assert len(study.trials) == 3 and study.trials[2].state == TrialState.COMPLETE
    assert [(trial.params, trial.value) for trial in study.trials[:2]] == first
    assert study.trials[2].params["learning_rate"] not in {params["learning_rate"] for params, _ in first}
    assert len(read_csv(out / "trials.csv")) == 3
    # Capped: nothing more runs, the outputs are written again.
    (out / "trials.csv").unlink()
    assert train.main(argv(tmp_path, "--max-total-trials", "3")) == 0
    assert len(load_study(tmp_path).trials) == 3 and len(read_csv(out / "trials.csv")) == 3

    # A study refuses trials run with other settings, whose values would not compare.
    capsys.readouterr()
    with pytest.raises(SystemExit) as error:
        train.main(argv(tmp_path, n=400))
    assert error.value.code == 2
    assert "['hyperparams.n_timesteps'] differ" in capsys.readouterr().err
    with pytest.raises(SystemExit) as error:
        train.main(argv(tmp_path, "--trial-seeds", "0", "1"))
    assert error.value.code == 2
    assert "['trial_seeds'] differ (its trials were scored on --seed alone, without --trial-seeds)" in (
        capsys.readouterr().err
    )
    assert len(load_study(tmp_path).trials) == 3


FIXED = {
    "net_arch": "small", "learning_rate": 1e-3, "batch_size": 64, "tau": 0.01, "gamma": 0.95, "train_freq": 1,
    "gradient_steps": 1, "max_grad_norm": 1.0, "actor_regularization": 1e-3, "k": 1,
}  # fmt: skip
"""One sample of MADDPG-K's hyperparameters, for trials enqueued with it."""


def test_study_on_several_seeds_scores_a_trial_by_the_mean_over_its_seeds(tmp_path, capsys):
    # The seeds in any order: the study keeps them sorted.
    assert train.main(argv(tmp_path, "--n-trials", "2", "--trial-seeds", "1", "0")) == 0
    study = load_study(tmp_path)
    assert [trial.state for trial in study.trials] == [TrialState.COMPLETE] * 2
    for trial in study.trials:
        returns = [trial.user_attrs["seed_0_return"], trial.user_attrs["seed_1_return"]]
        assert trial.value == np.mean(returns)
        assert sorted(trial.intermediate_values) == [1, 2] and trial.intermediate_values[2] == trial.value
        # Two models, each on its own seeds.
        assert returns[0] != returns[1]
        assert trial.user_attrs["timesteps"] == 300
    assert study.user_attrs["settings"]["trial_seeds"] == [0, 1]

    out = tmp_path / "maddpgk" / "optuna" / STUDY
    rows = read_csv(out / "trials.csv")
    for row, trial in zip(rows, study.trials, strict=True):
        assert float(row["user_attrs_seed_0_return"]) == trial.user_attrs["seed_0_return"]
        assert float(row["user_attrs_seed_1_return"]) == trial.user_attrs["seed_1_return"]
    best = study.best_trial
    assert check_hyperparams_file("maddpgk", out / "best.yml")["simple_spread_v4"]["k"] == best.params["k"]
    assert f"mean team return {best.value:.6g} (mean over --trial-seeds 0 1)." in (out / "best.yml").read_text()

    # The same seeds continue the study (here capped: nothing more runs); others are refused.
    assert train.main(argv(tmp_path, "--trial-seeds", "0", "1", "--max-total-trials", "2")) == 0
    for extra in (["--trial-seeds", "0", "2"], ["--trial-seeds", "0"], []):
        capsys.readouterr()
        with pytest.raises(SystemExit) as error:
            train.main(argv(tmp_path, *extra))
        assert error.value.code == 2
        assert "['trial_seeds'] differ (its trials were scored on --trial-seeds 0 1)" in capsys.readouterr().err
    assert len(load_study(tmp_path).trials) == 2


def recording_envs(monkeypatch):
    """Record the seed of every training and evaluation env a trial makes, and which envs were closed."""
    made = {"train": [], "eval": [], "open": []}

    def recorded(make, kind, seed_of):
        def make_and_record(*args, **kwargs):
            env = make(*args, **kwargs)
            made[kind].append(seed_of(args, kwargs))
            made["open"].append(env)
            close = env.close

            def close_and_record():
                made["open"].remove(env)
                close()

            env.close = close_and_record
            return env

        return make_and_record

    monkeypatch.setattr(optimize, "make_mpe_env", recorded(optimize.make_mpe_env, "train", lambda a, kw: kw["seed"]))
    monkeypatch.setattr(optimize, "make_eval_env", recorded(optimize.make_eval_env, "eval", lambda a, kw: a[1]))
    return made


def test_several_seeds_train_in_lockstep_and_report_the_mean_over_seeds(tmp_path, monkeypatch):
    evaluated = []

    def known_return(self):
        # A stub evaluation: 10 * seed + the evaluation's number for the model of that seed.
        self.n_done = getattr(self, "n_done", 0) + 1
        self.last_mean_reward = 10.0 * self.model.seed + self.n_done
        evaluated.append((self.model.seed, self.model.num_timesteps))
        return True

    monkeypatch.setattr(callbacks.EvalCallback, "evaluate", known_return)
    made = recording_envs(monkeypatch)
    args, hyperparams = train.prepare(argv(tmp_path, "--trial-seeds", "3", "0"))
    objective = optimize.Objective(args, hyperparams, n_evaluations=2)
    study = optuna.create_study(direction="maximize", pruner=optuna.pruners.NopPruner())
    study.enqueue_trial(FIXED)
    study.optimize(objective, n_trials=1)
    trial = study.trials[0]
    # Evaluation 1 of both seeds, then evaluation 2 of both (train_freq 1: at the periods' ends exactly).
    assert evaluated == [(0, 150), (3, 150), (0, 300), (3, 300)]
    assert trial.intermediate_values == {1: (1 + 31) / 2, 2: (2 + 32) / 2}
    assert trial.value == 17.0
    assert trial.user_attrs == {"seed_0_return": 2.0, "seed_3_return": 32.0, "timesteps": 300}
    # One training env and one evaluation env per seed (the latter seeded seed + EVAL_SEED_OFFSET), all closed.
    assert made["train"] == [0, 3] and made["eval"] == [0, 3] and made["open"] == []

    # Pruning sees the mean over seeds, and the trial keeps the seeds' returns of its last evaluation.
    evaluated.clear()
    study = optuna.create_study(direction="maximize", pruner=AlwaysPrune())
    study.enqueue_trial(FIXED)
    trial = study.ask()
    with pytest.raises(optuna.TrialPruned, match=r"pruned at evaluation 1 \(150 steps\)"):
        objective(trial)
    study.tell(trial, state=TrialState.PRUNED)
    assert evaluated == [(0, 150), (3, 150)]
    assert study.trials[0].intermediate_values == {1: 16.0}
    assert study.trials[0].user_attrs == {"seed_0_return": 1.0, "seed_3_return": 31.0, "timesteps": 150}
    assert made["open"] == []


def test_each_seed_trains_as_it_would_beside_other_seeds(tmp_path):
    # A model seeds the global generators (python's, NumPy's, torch's) and draws from them as it trains; each
    # gets its own back before it trains, so seed 1's model is the same beside seed 0 as beside seed 2.
    def seed_1_return(*seeds):
        args, hyperparams = train.prepare(argv(tmp_path, "--trial-seeds", *seeds))
        study = optuna.create_study(direction="maximize")
        study.enqueue_trial(FIXED)
        study.optimize(optimize.Objective(args, hyperparams, n_evaluations=1), n_trials=1)
        return study.trials[0].user_attrs["seed_1_return"]

    assert seed_1_return("0", "1") == seed_1_return("1", "2")


def test_a_failing_seed_fails_the_trial(tmp_path, monkeypatch):
    create_model = optimize.create_model

    def second_seed_fails(algo, env, hyperparams, **kwargs):
        if kwargs["seed"] == 1:
            raise ValueError("cannot build this model")
        return create_model(algo, env, hyperparams, **kwargs)

    monkeypatch.setattr(optimize, "create_model", second_seed_fails)
    made = recording_envs(monkeypatch)
    args, hyperparams = train.prepare(argv(tmp_path, "--trial-seeds", "0", "1", "2"))
    study = optuna.create_study(direction="maximize")
    study.optimize(optimize.Objective(args, hyperparams, n_evaluations=2), n_trials=1, catch=optimize.CAUGHT)
    assert study.trials[0].state == TrialState.FAIL
    assert study.trials[0].user_attrs == {"error": "ValueError: cannot build this model (seed 1)"}
    # Seed 2 was never built; what seeds 0 and 1 made is closed.
    assert made["train"] == [0, 1] and made["eval"] == [0, 1] and made["open"] == []


@pytest.mark.parametrize("sampler", ["random", "tpe"])
@pytest.mark.parametrize("algo", ALGOS)
@pytest.mark.parametrize("n_agents", [1, 3, 9])
def test_sampled_hyperparams_always_validate(sampler, algo, n_agents):
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(direction="maximize", sampler=optimize.make_sampler(sampler, 10, seed=0))
    seen = set()
    for i in range(60):
        trial = study.ask()
        sample = optimize.SAMPLERS[algo](trial, n_agents)
        # The checks of a hyperparameter file, alone and merged over the shipped file's entries.
        assert validate_hyperparams(algo, "simple_spread_v4", sample) == sample
        load_hyperparams(algo, "simple_spread_v4", overrides=sample)
        assert 1e-4 <= sample["learning_rate"] <= 5e-2
        assert sample["policy_kwargs"]["net_arch"] in optimize.NET_ARCHS.values()
        if algo == "maddpgk":
            assert sample["k"] in optimize.k_choices(n_agents)
            assert sample["k"] < n_agents or sample["k"] == 0
        else:
            assert "k" not in sample
        # best.yml rebuilds a sample from the trial's parameters.
        assert optimize.SAMPLERS[algo](optuna.trial.FixedTrial(trial.params), n_agents) == sample
        seen.add(trial.params["net_arch"])
        study.tell(trial, float(-i % 7))
    assert seen == set(optimize.NET_ARCHS)


def test_storage_passwords_are_masked():
    assert optimize.shown_url("postgresql://tuner:s3cret@db.example:5432/optuna") == (
        "postgresql://tuner:***@db.example:5432/optuna"
    )
    assert optimize.shown_url("sqlite:///logs/maddpgk/optuna/simple_spread_v4.db") == (
        "sqlite:///logs/maddpgk/optuna/simple_spread_v4.db"
    )
    with pytest.raises(ValueError) as error:
        optimize._open_storage("nosuchdb://tuner:s3cret@host/db")
    assert "s3cret" not in str(error.value) and "nosuchdb://tuner:***@host/db" in str(error.value)


def test_k_choices_fit_the_environment():
    assert optimize.k_choices(1) == [0]
    assert optimize.k_choices(3) == [1, 2]
    assert optimize.k_choices(9) == [1, 2, 3, 4, 6, 8]
    assert optimize.k_choices(None) == list(optimize.K_CHOICES)
    with pytest.raises(ValueError, match="n_agents must be an integer >= 1, got 0"):
        optimize.k_choices(0)


def test_samplers_and_pruners_by_name():
    tpe = optimize.make_sampler("tpe", 5, 0)
    # rl-zoo's TPE: multivariate, random for the first trials.
    assert isinstance(tpe, optuna.samplers.TPESampler) and tpe._multivariate and tpe._n_startup_trials == 5
    assert isinstance(optimize.make_sampler("random", 5, 0), optuna.samplers.RandomSampler)
    median = optimize.make_pruner("median", 5, n_evaluations=9)
    assert isinstance(median, optuna.pruners.MedianPruner)
    assert median._n_startup_trials == 5
    assert isinstance(optimize.make_pruner("halving"), optuna.pruners.SuccessiveHalvingPruner)
    assert isinstance(optimize.make_pruner("none"), optuna.pruners.NopPruner)
    with pytest.raises(ValueError, match="Unknown sampler 'grid'"):
        optimize.make_sampler("grid")
    with pytest.raises(ValueError, match="Unknown pruner 'hyperband'"):
        optimize.make_pruner("hyperband")


def test_median_pruner_spares_the_first_third_of_the_evaluations():
    study = optuna.create_study(direction="maximize", pruner=optimize.make_pruner("median", 1, n_evaluations=6))
    good = study.ask()
    for step in range(1, 7):
        good.report(0.0, step)
    study.tell(good, 0.0)
    bad = study.ask()
    verdicts = []
    for step in range(1, 7):
        bad.report(-10.0, step)
        verdicts.append(bad.should_prune())
    # 6 evaluations: the first 2 are never pruned, a trial below the median is pruned from the 3rd.
    assert verdicts == [False, False, True, True, True, True]


def test_pruned_trial_stops_training_at_the_evaluation(tmp_path):
    args, hyperparams = train.prepare(argv(tmp_path))
    objective = optimize.Objective(args, hyperparams, n_evaluations=2)
    study = optuna.create_study(direction="maximize", pruner=AlwaysPrune(), sampler=optuna.samplers.RandomSampler(0))
    trial = study.ask()
    with pytest.raises(optuna.TrialPruned, match=r"pruned at evaluation 1 \(150 steps\)"):
        objective(trial)
    # Stopped at the first evaluation, half-way, not trained to the end.
    assert trial.user_attrs["timesteps"] == 150
    study.tell(trial, state=TrialState.PRUNED)
    assert list(study.trials[0].intermediate_values) == [1]


def test_failed_trial_is_recorded_and_the_study_goes_on(tmp_path, monkeypatch):
    sample = optimize.SAMPLERS["maddpgk"]

    def first_fails(trial, n_agents=None):
        params = sample(trial, n_agents)
        # A k naming a group the environment lacks passes the file checks; the algorithm rejects it.
        return {**params, "k": {"nobody": 1}} if trial.number == 0 else params

    monkeypatch.setitem(optimize.SAMPLERS, "maddpgk", first_fails)
    args, hyperparams = train.prepare(argv(tmp_path))
    study = optuna.create_study(direction="maximize", sampler=optuna.samplers.RandomSampler(0))
    study.optimize(optimize.Objective(args, hyperparams, n_evaluations=1), n_trials=2, catch=optimize.CAUGHT)
    assert [trial.state for trial in study.trials] == [TrialState.FAIL, TrialState.COMPLETE]
    assert study.trials[0].user_attrs["error"] == (
        "ValueError: k names unknown groups ['nobody']; the groups are ['agent']"
    )
    assert "error" not in study.trials[1].user_attrs


def test_study_without_a_completed_trial_exits_1(tmp_path, monkeypatch, capsys):
    sample = optimize.SAMPLERS["maddpgk"]

    def always_fails(trial, n_agents=None):
        params = sample(trial, n_agents)
        return params if isinstance(trial, optimize._FirstChoiceTrial) else {**params, "k": {"nobody": 1}}

    monkeypatch.setitem(optimize.SAMPLERS, "maddpgk", always_fails)
    storage = f"sqlite:///{tmp_path / 'shared' / 'studies.db'}"
    assert train.main(argv(tmp_path, "--n-trials", "2", "--storage", storage, "--study-name", "mine")) == 1
    study = optuna.load_study(study_name="mine", storage=storage)
    assert [trial.state for trial in study.trials] == [TrialState.FAIL] * 2
    out = tmp_path / "maddpgk" / "optuna" / "mine"
    rows = read_csv(out / "trials.csv")
    assert [row["state"] for row in rows] == ["FAIL", "FAIL"]
    assert [row["value"] for row in rows] == ["", ""]
    assert all("unknown groups ['nobody']" in row["user_attrs_error"] for row in rows)
    assert not (out / "best.yml").exists()
    assert "No trial of the study mine completed" in capsys.readouterr().err


def test_interrupted_study_keeps_its_trials_and_writes_its_outputs(tmp_path, monkeypatch, capsys):
    evaluate = callbacks.TrialEvalCallback.evaluate

    def stop_in_second_trial(self):
        if self.trial.number == 1:
            raise KeyboardInterrupt
        return evaluate(self)

    monkeypatch.setattr(callbacks.TrialEvalCallback, "evaluate", stop_in_second_trial)
    assert train.main(argv(tmp_path, "--n-trials", "3")) == train.EXIT_INTERRUPTED
    assert "Interrupted" in capsys.readouterr().err
    study = load_study(tmp_path)
    # The stopped trial is failed, not left running; no third trial started.
    assert [trial.state for trial in study.trials] == [TrialState.COMPLETE, TrialState.FAIL]
    out = tmp_path / "maddpgk" / "optuna" / STUDY
    assert [row["state"] for row in read_csv(out / "trials.csv")] == ["COMPLETE", "FAIL"]
    assert "# Best trial 0 of" in (out / "best.yml").read_text()


def test_names_follow_the_env_kwargs(tmp_path):
    args, hyperparams = train.prepare(argv(tmp_path, "--env-kwargs", "N:5"))
    assert optimize.default_study_name(args) == "maddpgk_simple_spread_v4_N5"
    assert optimize.default_storage(args) == f"sqlite:///{tmp_path}/maddpgk/optuna/simple_spread_v4_N5.db"
    study = optuna.create_study(direction="maximize")
    trial = study.ask()
    sample = optimize.SAMPLERS["maddpgk"](trial, 5)
    study.tell(trial, 1.0)
    # A variant entry, named and matched by its env_kwargs.
    name, entry = optimize.best_entry(args, study.best_trial, 5)
    assert name == "simple_spread_v4_N5" and entry == {"env_kwargs": {"N": 5}, **sample}
    study.set_user_attr("settings", optimize.study_settings(args, hyperparams, 2))
    text = optimize.best_yaml(args, study, "sqlite:///x.db", 5)
    assert load_yaml(text) == {"simple_spread_v4_N5": entry}
    assert "Tuned with n_timesteps 300 and --hyperparams {learning_starts: 50, buffer_size: 1000}" in text


ENTRY_FILE = """
default:
  learning_rate: 0.01
simple_spread_v4_N3:
  env_kwargs: {N: 3}
  n_timesteps: 150000
  learning_rate: 0.002
  batch_size: 64
  train_freq: 10
  max_grad_norm: 10
  policy_kwargs: {net_arch: [128, 128]}
  k: 1
"""


def test_an_enqueued_entry_runs_first_once_per_study(tmp_path):
    conf = tmp_path / "tuned.yml"
    conf.write_text(ENTRY_FILE)
    spec = f"{conf}:simple_spread_v4_N3"
    logs = tmp_path / "logs"
    assert train.main(argv(logs, "--n-trials", "2", "--enqueue-trial", spec)) == 0
    study = load_study(logs)
    first, second = study.trials
    # The entry's sampled keys, as the sampler names them (net_arch by name, 10 as the choice 10.0); the keys
    # it leaves out are sampled; its env_kwargs and n_timesteps are not the study's (300 steps at N=3's default).
    assert {key: first.params[key] for key in ("learning_rate", "batch_size", "train_freq", "k")} == {
        "learning_rate": 0.002, "batch_size": 64, "train_freq": 10, "k": 1,
    }  # fmt: skip
    assert first.params["net_arch"] == "medium" and first.params["max_grad_norm"] == 10.0
    assert set(first.params) == set(optimize.search_space("maddpgk", 3))
    assert first.user_attrs["enqueued_from"] == spec and first.user_attrs["timesteps"] == 300
    assert first.state == TrialState.COMPLETE and "enqueued_from" not in second.user_attrs
    # Running the same command again does not queue the entry a second time.
    assert train.main(argv(logs, "--n-trials", "1", "--enqueue-trial", spec)) == 0
    study = load_study(logs)
    assert len(study.trials) == 3
    assert [trial.user_attrs.get("enqueued_from") for trial in study.trials] == [spec, None, None]


def test_an_entry_maps_to_the_sampled_parameters():
    assert optimize.entry_trial_params("maddpg", {"policy_kwargs": {"net_arch": [64, 64, 64]}, "gamma": 0.9}) == {
        "net_arch": "deep", "gamma": 0.9,
    }  # fmt: skip
    # MADDPG samples no k; the entry's k is not its to run.
    assert "k" not in optimize.entry_trial_params("maddpg", {"k": 1, "tau": 0.05})
    with pytest.raises(ValueError, match=r"learning_rate 0.5 is outside .* expected a number in \[0.0001, 0.05\]"):
        optimize.entry_trial_params("maddpgk", {"learning_rate": 0.5})
    with pytest.raises(ValueError, match=r"k 4 is outside .* expected one of \[1, 2\]"):
        optimize.entry_trial_params("maddpgk", {"k": 4}, n_agents=3)
    with pytest.raises(ValueError, match=r"batch_size True is outside"):
        optimize.entry_trial_params("maddpgk", {"batch_size": True})
    with pytest.raises(ValueError, match=r"the entry sets none of the hyperparameters --optimize samples"):
        optimize.entry_trial_params("maddpgk", {"env_kwargs": {"N": 5}, "n_timesteps": 1000})
    with pytest.raises(ValueError, match=r"net_arch \[32\] is none of the sampler's choices \(small: \[64, 64\]"):
        optimize.entry_trial_params("maddpgk", {"policy_kwargs": {"net_arch": [32]}})


def test_updates_per_step_counts_gradient_steps_per_transition():
    assert optimize.updates_per_step({"train_freq": 10, "gradient_steps": 4}) == 0.4
    assert optimize.updates_per_step({"train_freq": (25, "step"), "gradient_steps": 2, "n_envs": 4}) == 0.02
    assert optimize.updates_per_step({"train_freq": 100, "gradient_steps": -1, "n_envs": 2}) == 1.0
    with pytest.raises(ValueError, match=r"train_freq \(1, 'episode'\) counts episodes"):
        optimize.updates_per_step({"train_freq": (1, "episode"), "gradient_steps": 1})


@pytest.mark.parametrize("trial_seeds", [[], ["--trial-seeds", "0", "1"]])
def test_a_sample_above_the_update_cap_is_pruned_before_it_trains(tmp_path, monkeypatch, trial_seeds):
    # The paper's default makes 1 gradient step per 100 environment steps: above a cap of 0.005, within 0.02.
    # A trial makes its evaluation envs after its sample passes the cap (the study's setup makes none).
    built, real = [], optimize.make_eval_env

    def recording(*args, **kwargs):
        built.append(args[1])
        return real(*args, **kwargs)

    monkeypatch.setattr(optimize, "make_eval_env", recording)
    paper = ["--enqueue-trial", "zoo/hyperparams/maddpgk.yml:default", "--n-trials", "1", *trial_seeds]
    assert train.main(argv(tmp_path, *paper, "--max-updates-per-step", "0.005")) == 1  # no trial completed
    (trial,) = load_study(tmp_path).trials
    assert trial.state == TrialState.PRUNED and trial.params["train_freq"] == 100 and built == []
    assert trial.user_attrs["pruned"] == "0.01 gradient steps per environment step, above --max-updates-per-step 0.005"
    rows = read_csv(tmp_path / "maddpgk" / "optuna" / STUDY / "trials.csv")
    assert rows[0]["user_attrs_pruned"] == trial.user_attrs["pruned"]
    # Under a cap no sample exceeds (at most 4 gradient steps per step), the next trial trains.
    assert train.main(argv(tmp_path, "--n-trials", "1", "--max-updates-per-step", "4", *trial_seeds)) == 0
    assert load_study(tmp_path).trials[1].state == TrialState.COMPLETE and built


def test_no_trial_starts_after_the_optimization_timeout(tmp_path, monkeypatch):
    # Each trial lasts at least 1 s; with a 0.5 s timeout the first runs and finishes, and no other starts.
    call = optimize.Objective.__call__

    def slow(self, trial):
        value = call(self, trial)
        time.sleep(1.0)
        return value

    monkeypatch.setattr(optimize.Objective, "__call__", slow)
    assert train.main(argv(tmp_path, "--n-trials", "3", "--optimization-timeout", "0.5")) == 0
    assert [trial.state for trial in load_study(tmp_path).trials] == [TrialState.COMPLETE]


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--n-trials", "0"], "--n-trials must be >= 1, got 0"),
        (["--max-total-trials", "0"], "--max-total-trials must be >= 1, got 0"),
        (["--optimization-timeout", "0"], "--optimization-timeout must be a positive number of seconds, got 0.0"),
        (["--optimization-timeout", "nan"], "--optimization-timeout must be a positive number of seconds, got nan"),
        (["--optimization-timeout", "1h"], "argument --optimization-timeout: invalid float value: '1h'"),
        (["--max-updates-per-step", "0"], "--max-updates-per-step must be a positive number, got 0.0"),
        (["--max-updates-per-step", "inf"], "--max-updates-per-step must be a positive number, got inf"),
        (["--n-jobs", "0"], "--n-jobs must be >= 1, got 0"),
        (["--n-startup-trials", "-1"], "--n-startup-trials must be >= 0, got -1"),
        (["--n-evaluations", "0"], "--n-evaluations must be >= 1, got 0"),
        (["--n-evaluations", "301"], "--n-evaluations 301: expected at most n_timesteps // n_envs = 300"),
        (["--trial-seeds", "0", "-1"], "--trial-seeds must be integers >= 0, got -1 in [0, -1]"),
        (["--trial-seeds", "0", "1", "0"], "--trial-seeds repeats a value: [0, 1, 0]"),
        (["--trial-seeds", "0", "x"], "argument --trial-seeds: invalid int value: 'x'"),
        (["--trial-seeds"], "argument --trial-seeds: expected at least one argument"),
        (["--trial-seeds", str(2**32)], "--trial-seeds must be in [0, 2**32 - 1] as --seed, got 4294967296"),
        (["--sampler", "nope"], "argument --sampler: invalid choice: 'nope'"),
        (["--pruner", "nope"], "argument --pruner: invalid choice: 'nope'"),
        (["--resume"], "--optimize cannot be combined with --resume"),
        (["--resume", "--run-name", "spread"], "--optimize cannot be combined with --resume"),
        (["--storage", "study.db"], "--storage must be a database URL such as sqlite:///study.db"),
        (["--storage", "nosuchdb://host/db"], "--storage 'nosuchdb://host/db': cannot open the database"),
        (["--study-name", "a/b"], "--study-name 'a/b' names the study's output folder"),
        (["--hyperparams", "gamma:0.9"], "--hyperparams sets ['gamma'], which --optimize samples"),
        (["--enqueue-trial", "nofile.yml:x"], "--enqueue-trial 'nofile.yml:x': cannot read nofile.yml"),
        (
            ["--enqueue-trial", "zoo/hyperparams/tuned/maddpgk.yml"],
            "holds 6 entries besides default (['simple_spread_v4', 'simple_spread_v4_N3', 'simple_spread_v4_N5', "
            "'simple_tag_v4', 'simple_adversary_v3', 'simple_adversary_v3_N3']); name one as FILE:ENTRY",
        ),
        (
            ["--enqueue-trial", "zoo/hyperparams/tuned/maddpgk.yml:simple_spread_v4_N9"],
            "zoo/hyperparams/tuned/maddpgk.yml has no entry 'simple_spread_v4_N9'",
        ),
        (
            ["--enqueue-trial", "zoo/hyperparams/maddpgk.yml:simple_tag_v4"],
            # one k per group is not what --optimize samples (one k for every group)
            "k {'adversary': 2, 'agent': 1} is outside what --optimize samples: expected one of [1, 2]",
        ),
        (["--hyperparams", "policy_kwargs:{net_arch: [8]}"], "sets ['policy_kwargs.net_arch']"),
        (
            ["--hyperparams", "policy_kwargs:{share_parameters: {nobody: true}}"],
            "maddpgk on simple_spread_v4: share_parameters names groups ['nobody']",
        ),
    ],
)
def test_bad_tuning_input_fails_before_any_work(tmp_path, capsys, extra, message):
    with pytest.raises(SystemExit) as error:
        train.main(argv(tmp_path, *extra))
    assert error.value.code == 2
    assert message in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_tuning_flags_need_optimize(tmp_path, capsys):
    with pytest.raises(SystemExit) as error:
        train.main(argv(tmp_path, "--n-trials", "5", tune=False))
    assert error.value.code == 2
    assert "--n-trials 5 is for hyperparameter tuning: add --optimize" in capsys.readouterr().err
    with pytest.raises(SystemExit) as error:
        train.main(argv(tmp_path, "--trial-seeds", "0", "1", tune=False))
    assert error.value.code == 2
    assert "--trial-seeds [0, 1] is for hyperparameter tuning: add --optimize" in capsys.readouterr().err
    with pytest.raises(SystemExit) as error:
        train.main(argv(tmp_path, "--enqueue-trial", "zoo/hyperparams/maddpgk.yml:default", tune=False))
    assert error.value.code == 2
    assert "--enqueue-trial ['zoo/hyperparams/maddpgk.yml:default'] is for hyperparameter tuning" in (
        capsys.readouterr().err
    )
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize(
    "where, message",
    [
        # sqlalchemy's message spans two lines ("(Background on this error at: ...)")
        ("", "unable to open database file"),
        # the folder of the database could not be made: FileExistsError, with a traceback
        ("/file/study.db", "[Errno 17] File exists"),
    ],
)
def test_a_database_that_cannot_open_is_one_line_of_usage_error(tmp_path, capsys, where, message):
    (tmp_path / "file").write_text("")
    url = f"sqlite:///{tmp_path}{where}"
    with pytest.raises(SystemExit) as error:
        train.main(argv(tmp_path, "--storage", url))
    assert error.value.code == 2
    lines = capsys.readouterr().err.splitlines()
    assert lines[-1].startswith(f"python -m zoo.train: error: --storage '{url}': cannot open the database: ")
    assert message in lines[-1]
