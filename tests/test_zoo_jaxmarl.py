"""The zoo on the jaxmarl backend: zoo.train's runs (trained on JaxMARL, evaluated on mpe2, resumed exactly), the
backend's checks, zoo.reproduce's plans and dry run, and zoo.references on JaxMARL.

Every JAX env here is simple_spread N=3 with 4 copies: JAX compiles it once for the whole file."""

import numpy as np
import pytest

from tests.zoo_fast import sigterm_fresh_runs_at, tiny_hyperparams
from zoo import estimate, experiment, references, reproduce, sweep, train
from zoo.config import load_hyperparams
from zoo.runs import load_monitor, load_run_config, run_dir

HYPERPARAMS = tiny_hyperparams(learning_starts=100, train_freq=5, buffer_size=2000)
"""With 4 copies: a rollout of 5 steps of each is 20 transitions; learning from step 100."""
STEPS, STOP_AT = 400, 200


def argv(log_folder, name, *extra):
    return [
        "--algo", "maddpgk", "--env", "simple_spread_v4", "--env-kwargs", "N:3", "--seed", "4",
        "-f", str(log_folder), "--run-name", name, "-n", str(STEPS), "--eval-freq", "200", "--eval-episodes", "2",
        "--backend", "jaxmarl", "--n-envs", "4", "--verbose", "0", *HYPERPARAMS, *extra,
    ]  # fmt: skip


def test_a_jaxmarl_run_trains_saves_evaluates_on_mpe2_and_resumes_exactly(tmp_path, monkeypatch):
    pytest.importorskip("jaxmarl")
    from wrappers.jaxmarl import JaxMarlVecEnv

    made = []
    make_train_env, make_eval_env = experiment.make_train_env, experiment.make_eval_env
    monkeypatch.setattr(experiment, "make_train_env", lambda *a, **k: made.append(make_train_env(*a, **k)) or made[-1])
    monkeypatch.setattr(experiment, "make_eval_env", lambda *a, **k: made.append(make_eval_env(*a, **k)) or made[-1])
    assert train.main(argv(tmp_path, "whole")) == 0
    assert isinstance(made[0], JaxMarlVecEnv) and made[0].num_envs == 4
    # the evaluation env is mpe2's, its world there to read
    assert not isinstance(made[1], JaxMarlVecEnv) and made[1].num_envs == 1 and made[1].get_attr("world")
    whole = run_dir(tmp_path, "maddpgk", "simple_spread_v4", "whole")
    config = load_run_config(whole)
    assert (config["hyperparams"]["backend"], config["hyperparams"]["n_envs"]) == ("jaxmarl", 4)
    assert (whole / "simple_spread_v4.zip").is_file()
    with np.load(whole / "evaluations.npz") as evaluations:
        assert evaluations["timesteps"].tolist() == [200, 400]
        assert (evaluations["ep_lengths"] == 25).all()

    sigterm_fresh_runs_at(monkeypatch, STOP_AT)
    assert train.main(argv(tmp_path, "stopped")) == train.EXIT_INTERRUPTED
    stopped = run_dir(tmp_path, "maddpgk", "simple_spread_v4", "stopped")
    # The JAX state of every copy is in the training state: the resume goes on mid-episode.
    assert (stopped / "checkpoints" / "interrupted_training_state.npz").is_file()
    assert train.main(argv(tmp_path, "stopped", "--resume")) == 0
    episodes = [load_monitor(path / "monitor.csv") for path in (whole, stopped)]
    assert len(episodes[0]["r"]) == STEPS // 25
    np.testing.assert_allclose(episodes[1]["r"], episodes[0]["r"], rtol=1e-5)
    with np.load(whole / "evaluations.npz") as a, np.load(stopped / "evaluations.npz") as b:
        np.testing.assert_allclose(b["results"], a["results"], rtol=1e-5)


def test_jaxmarl_with_subproc_is_refused_before_anything_runs(tmp_path, capsys):
    with pytest.raises(SystemExit) as error:
        train.main(argv(tmp_path, "run", "--vec", "subproc"))
    assert error.value.code == 2
    assert "error: --vec subproc with backend jaxmarl: JaxMARL steps every copy in one jitted call" in (
        capsys.readouterr().err
    )
    assert not any(tmp_path.iterdir())


def test_a_bad_backend_names_the_value_and_the_choices(tmp_path):
    message = r"^backend: expected one of \['mpe2', 'jaxmarl'\], got 'pybullet'$"
    with pytest.raises(ValueError, match=message):
        train.prepare(["--algo", "maddpgk", "--env", "simple_spread_v4", "--hyperparams", "backend:pybullet"])
    conf = tmp_path / "maddpgk.yml"
    conf.write_text(
        (reproduce.TUNED_DIR.parent / "maddpgk.yml")
        .read_text()
        .replace("default:\n", "default:\n  backend: pybullet\n")
    )
    with pytest.raises(ValueError, match=message):
        load_hyperparams("maddpgk", "simple_spread_v4", {"N": 3}, [], conf)


# ------------------------------------------------------------------------------------------------ zoo.reproduce


def _arg(command, flag):
    return command[command.index(flag) + 1]


def test_a_jaxmarl_plan_trains_at_the_papers_gradient_steps_per_transition_in_its_own_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    planned = reproduce.plan("spread", "quick", backend="jaxmarl", sizes=[3], seeds=[0])
    assert planned.folder == (reproduce.default_log_folder("quick", "jaxmarl")).resolve()
    assert planned.folder.name == "quick-jaxmarl" and (planned.backend, planned.n_envs) == ("jaxmarl", 64)
    for run in planned.runs:
        start = run.command.index("--hyperparams") + 1
        assert run.command[start : start + 5] == [
            "learning_starts:1024",
            "backend:jaxmarl",
            "n_envs:64",
            "train_freq:25",
            "gradient_steps:16",
        ]
    assert reproduce.plan("spread", "quick").folder.name == "quick"
    # 32 copies: 25 steps of each are 800 transitions, 8 gradient steps: 100 transitions each, as the paper's.
    other = reproduce.plan("tag", "quick", seeds=[0], backend="jaxmarl", n_envs=32)
    assert other.folder.name == "quick-jaxmarl-32envs"
    assert other.hyperparams[other.runs[0].path][-3:] == ("n_envs:32", "train_freq:25", "gradient_steps:8")
    # A tuned schedule of 10 steps and 4 gradient steps (2.5 transitions each) keeps its ratio at 64 copies.
    tuned = reproduce.backend_overrides(
        "maddpgk", "simple_spread_v4", {"N": 3}, ["train_freq:10", "gradient_steps:4"], None, 64
    )
    assert tuned[2:] == ("train_freq:5", "gradient_steps:128")
    with pytest.raises(ValueError, match=r"n_envs=8 is for backend 'jaxmarl'"):
        reproduce.plan("spread", "quick", n_envs=8)
    with pytest.raises(ValueError, match=r"unknown backend 'vmas'; expected one of \['mpe2', 'jaxmarl'\]"):
        reproduce.plan("spread", "quick", backend="vmas")
    with pytest.raises(ValueError, match=r"'MADDPG-K lookahead 1 s' ranks neighbours by metric: lookahead"):
        reproduce.check_plan(reproduce.plan("ablation-metric", "quick", tmp_path, backend="jaxmarl"))


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--backend", "mpe2", "jaxmarl"], "--backend mpe2 jaxmarl names two simulators, ['mpe2', 'jaxmarl']"),
        (["--backend", "ray", "--backend", "local"], "names two executors, ['ray', 'local']"),
        (["--n-envs", "8"], "--n-envs 8 is for --backend jaxmarl"),
        (["--backend", "jaxmarl", "--n-envs", "0"], "--n-envs must be >= 1, got 0"),
    ],
)
def test_reproduce_refuses_bad_backends_naming_them(tmp_path, capsys, extra, message):
    with pytest.raises(SystemExit) as error:
        reproduce.main(["spread", "--dry-run", "-f", str(tmp_path / "logs"), *extra])
    assert error.value.code == 2
    assert message in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_dry_run_on_jaxmarl_lists_its_runs_and_the_cpu_hours_of_each_backend(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sweep, "run_local", lambda *a, **k: pytest.fail("a dry run started runs"))
    rates = []
    for backend, update in (("mpe2", 500.0), ("jaxmarl", 2000.0)):
        planned = reproduce.plan("spread", "paper", sizes=[3], seeds=[0], observations=["full"], backend=backend)
        for key, _ in estimate.rate_keys(planned).values():
            rates.append(estimate.StepRate(key, 1000.0, update, 1600, 3200, "2024-01-02T03:04:05+00:00", "test"))
    estimate.write_rates(tmp_path / "rates.csv", rates)
    argv = ["spread", "--budget", "paper", "--sizes", "3", "--seeds", "0", "--observations", "full", "--dry-run"]
    argv += [
        "--backend",
        "jaxmarl",
        "--rates",
        str(tmp_path / "rates.csv"),
        "--out",
        str(tmp_path / "out"),
        "--cpus",
        "1",
    ]
    assert reproduce.main(argv) == 0
    out = capsys.readouterr().out
    schedule = "backend:jaxmarl n_envs:64 train_freq:25 gradient_steps:16"
    assert f"trained on jaxmarl, evaluated on mpe2: --hyperparams {schedule}" in out
    with open(tmp_path / "out" / "spread_estimate.csv") as f:
        commands = [line for line in f.read().splitlines()[1:]]
    assert len(commands) == 2 and all(schedule in line and "paper-jaxmarl" in line for line in commands)
    hours = {u: (25_600 / 1000 + (1_250_000 - 25_600) / u) / 3600 for u in (500.0, 2000.0)}
    assert f"| mpe2 | 1 | 2 | {2 * hours[500.0]:.1f} |" in out
    assert f"| jaxmarl | 64 | 2 | {2 * hours[2000.0]:.1f} |" in out


def test_calibration_on_jaxmarl_times_whole_rollouts_of_every_copy():
    pytest.importorskip("jaxmarl")
    overrides = ["batch_size:32", "train_freq:5", "policy_kwargs:{net_arch: [16]}", "backend:jaxmarl", "n_envs:4"]
    hyperparams = load_hyperparams("maddpgk", "simple_spread_v4", {"N": 3}, overrides)
    rate = estimate.calibrate("maddpgk", "simple_spread_v4", hyperparams, warmup_steps=30, update_steps=50)
    # rollouts of 5 steps of 4 copies: 20 transitions
    assert (rate.warmup_steps, rate.update_steps) == (40, 60)
    assert rate.warmup > 0 and rate.update > 0
    assert "backend: jaxmarl" in rate.key.settings and "n_envs: 4" in rate.key.settings


# ------------------------------------------------------------------------------------------------ zoo.references


def test_references_on_jaxmarl_rank_reference_over_noop_over_random():
    pytest.importorskip("jaxmarl")
    results = {
        policy: references.evaluate_reference(policy, "simple_spread_v4", {"N": 3}, 12, 1000, "jaxmarl", 4)["return"]
        for policy in references.POLICIES
    }
    assert all(len(returns) == 12 for returns in results.values())
    assert results["reference"].mean() > results["no-op"].mean() > results["random"].mean()
    # episode i from seed 1000 + i, whatever batch of copies it falls in: the 6th of 6 from 1000 is the 1st from 1005
    later = references.evaluate_reference("no-op", "simple_spread_v4", {"N": 3}, 1, 1005, "jaxmarl", 4)["return"]
    sixth = references.evaluate_reference("no-op", "simple_spread_v4", {"N": 3}, 6, 1000, "jaxmarl", 4)["return"]
    assert later[0] == pytest.approx(sixth[5]) and sixth[0] == pytest.approx(results["no-op"][0])


def test_the_reference_reads_the_jaxmarl_state():
    pytest.importorskip("jaxmarl")
    from wrappers.jaxmarl import make_jaxmarl_env

    venv = make_jaxmarl_env("simple_spread_v4", n_envs=4, seed=3, N=3)
    policy = references.SpreadReference(venv)
    with pytest.raises(RuntimeError, match="Call reset"):
        policy.predict(None)
    venv.reset()
    scenes = policy.scenes()
    np.testing.assert_allclose(np.stack([scene.positions for scene in scenes]), venv.positions(), rtol=1e-6)
    assert scenes[0].landmarks.shape == (3, 2) and scenes[0].coast == pytest.approx(0.1 / 0.25)
    actions, _ = policy.predict(None)
    assert actions.shape == (4, 3) and set(np.unique(actions)) <= {0, 1, 2, 3, 4}


def test_references_cli_checks_jaxmarl_arguments_before_any_episode(tmp_path, capsys):
    out = tmp_path / "r.csv"
    argv = ["--envs", "simple_spread_v4", "--env-kwargs-grid", "radius:0.5", "--backend", "jaxmarl", "--out", str(out)]
    with pytest.raises(SystemExit):
        references.main(argv)
    assert "radius=0.5 is not supported on the JaxMARL backend" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        references.main(["--envs", "simple_spread_v4", "--N", "3", "--n-envs", "8", "--out", str(out)])
    assert "--n-envs 8 is for --backend jaxmarl" in capsys.readouterr().err
    assert not out.exists()


def test_merge_rows_replaces_the_same_point_backend_and_policy():
    old = [
        {"env": "simple_spread_v4", "env_kwargs": "{N: 3}", "policy": "no-op", "return_mean": "1"},
        {
            "env": "simple_spread_v4",
            "env_kwargs": "{N: 3}",
            "policy": "no-op",
            "backend": "jaxmarl",
            "return_mean": "2",
        },
    ]
    new = [{"env": "simple_spread_v4", "env_kwargs": "{N: 3}", "policy": "no-op", "backend": "mpe2", "return_mean": 3}]
    merged = references.merge_rows(old, new)
    assert [(row.get("backend"), row["return_mean"]) for row in merged] == [("jaxmarl", "2"), ("mpe2", 3)]
