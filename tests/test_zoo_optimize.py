import csv

import optuna
import pytest
from optuna.trial import TrialState

from zoo import callbacks, optimize, train
from zoo.config import ALGOS, check_hyperparams_file, load_hyperparams, read_hyperparams_file, validate_hyperparams
from zoo.utils import load_yaml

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
        assert trial.user_attrs["timesteps"] == 300
    settings = study.user_attrs["settings"]
    assert settings["n_evaluations"] == 2 and settings["eval_episodes"] == 1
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
    assert len(load_study(tmp_path).trials) == 3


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


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--n-trials", "0"], "--n-trials must be >= 1, got 0"),
        (["--max-total-trials", "0"], "--max-total-trials must be >= 1, got 0"),
        (["--n-jobs", "0"], "--n-jobs must be >= 1, got 0"),
        (["--n-startup-trials", "-1"], "--n-startup-trials must be >= 0, got -1"),
        (["--n-evaluations", "0"], "--n-evaluations must be >= 1, got 0"),
        (["--n-evaluations", "301"], "--n-evaluations 301: expected at most n_timesteps // n_envs = 300"),
        (["--sampler", "nope"], "argument --sampler: invalid choice: 'nope'"),
        (["--pruner", "nope"], "argument --pruner: invalid choice: 'nope'"),
        (["--resume"], "--optimize cannot be combined with --resume"),
        (["--resume", "--run-name", "spread"], "--optimize cannot be combined with --resume"),
        (["--storage", "study.db"], "--storage must be a database URL such as sqlite:///study.db"),
        (["--storage", "nosuchdb://host/db"], "--storage 'nosuchdb://host/db': cannot open the database"),
        (["--study-name", "a/b"], "--study-name 'a/b' names the study's output folder"),
        (["--hyperparams", "gamma:0.9"], "--hyperparams sets ['gamma'], which --optimize samples"),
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
