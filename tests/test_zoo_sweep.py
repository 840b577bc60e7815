import csv
import os
import shlex
import sys

import pytest

from zoo import sweep
from zoo.utils import atomic_write_text, get_latest_run_id, model_name, run_dir

# Stands in for zoo.train: prints, then writes the model, except for seed 1 (fails) and seed 9 (hangs).
FAKE_TRAIN = """
import pathlib, sys, time
args = dict(zip(sys.argv[1::2], sys.argv[2::2]))
print("training", args["--run-name"], flush=True)
if args["--seed"] == "1":
    sys.exit("diverged")
if args["--seed"] == "9":
    time.sleep(60)
path = pathlib.Path(args["--log-folder"]) / args["--algo"] / args["--run-name"]
(path / (args["--env"] + ".zip")).write_bytes(b"model")
"""
FAKE = (sys.executable, "-c", FAKE_TRAIN)


def fake_runs(log_folder, seeds=(0, 1, 2), **kwargs):
    return sweep.expand(["maddpgk"], ["simple_spread_v4"], list(seeds), log_folder, prefix=FAKE, **kwargs)


def test_parse_grid_is_the_product_of_its_axes():
    assert sweep.parse_grid([]) == [{}]
    assert sweep.parse_grid(["N:3,5", "continuous_actions:false,true"]) == [
        {"N": 3, "continuous_actions": False},
        {"N": 3, "continuous_actions": True},
        {"N": 5, "continuous_actions": False},
        {"N": 5, "continuous_actions": True},
    ]
    with pytest.raises(ValueError, match=r"expected KEY:V1,V2,.*got 'N=3'"):
        sweep.parse_grid(["N=3"])
    with pytest.raises(ValueError, match="'N' appears twice"):
        sweep.parse_grid(["N:3", "N:5"])


def test_expand_builds_every_run_with_its_command(tmp_path):
    runs = sweep.expand(
        ["maddpgk", "maddpg"],
        ["simple_spread_v4", "simple_adversary_v3"],
        [0, 1],
        tmp_path,
        sweep.parse_grid(["N:3,5"]),
        env_kwargs={"max_cycles": 25},
        n_timesteps=1000,
        hyperparams=["learning_rate:0.001"],
    )
    assert len(runs) == 2 * 2 * 2 * 2
    first = runs[0]
    assert (first.algo, first.env_id, first.env_kwargs, first.seed) == (
        "maddpgk",
        "simple_spread_v4",
        {"max_cycles": 25, "N": 3},
        0,
    )
    assert first.name == "simple_spread_v4_N3_max_cycles25_s0"
    assert first.path == tmp_path.resolve() / "maddpgk" / first.name
    assert first.command == [
        *sweep.TRAIN_COMMAND,
        "--algo", "maddpgk", "--env", "simple_spread_v4", "--env-kwargs", "max_cycles:25", "N:3",
        "--seed", "0", "--log-folder", str(tmp_path.resolve()), "--run-name", first.name,
        "-n", "1000", "--hyperparams", "learning_rate:0.001", "--threads", "1",
    ]  # fmt: skip
    assert len({run.path for run in runs}) == len(runs)
    assert sweep.run_name("simple_spread_v4", {}, 2) == "simple_spread_v4_s2"


def test_expand_names_runs_by_canonical_ids_and_rejects_retired_ones(tmp_path):
    (run,) = sweep.expand(["maddpgk"], ["mpe/simple_spread-v4"], [0], tmp_path, [{"N": 3}])
    assert run.env_id == "simple_spread_v4" and run.name == "simple_spread_v4_N3_s0"
    assert run.command[run.command.index("--env") + 1] == "simple_spread_v4"
    with pytest.raises(ValueError, match="'simple_spread_v3' is not in the installed mpe2"):
        sweep.expand(["maddpgk"], ["simple_spread_v3"], [0], tmp_path)


def test_expand_rejects_duplicates_and_clashes(tmp_path):
    with pytest.raises(ValueError, match=r"seeds repeats a value: \[0, 0\]"):
        fake_runs(tmp_path, seeds=(0, 0))
    with pytest.raises(ValueError, match="the sweep has the run maddpgk/simple_spread_v4_s0 twice"):
        sweep.expand(["maddpgk", "maddpgk"], ["simple_spread_v4"], [0], tmp_path)
    with pytest.raises(ValueError, match=r"\['N'\] are both fixed"):
        fake_runs(tmp_path, env_kwargs_grid=[{"N": 3}], env_kwargs={"N": 5})
    with pytest.raises(ValueError, match="seeds must be integers >= 0"):
        fake_runs(tmp_path, seeds=(-1,))


def test_local_backend_reports_the_failed_run_and_finishes_the_others(tmp_path):
    runs = fake_runs(tmp_path)
    seen = []
    results = sweep.run_local(runs, jobs=2, on_result=seen.append)
    assert [r.status for r in results] == ["finished", "failed", "finished"]
    assert len(seen) == 3
    failed = results[1]
    assert failed.returncode == 1 and failed.error == "exit code 1"
    log = failed.log.read_text()
    assert failed.log == runs[1].path / "sweep.log"
    assert "training simple_spread_v4_s1" in log and "diverged" in log and log.startswith("$ ")
    for run in (runs[0], runs[2]):
        assert (run.path / model_name("simple_spread_v4")).is_file()
    csv_path = sweep.write_csv(tmp_path / "sweep.csv", results)
    with open(csv_path) as f:
        rows = list(csv.DictReader(f))
    assert [(row["seed"], row["status"]) for row in rows] == [("0", "finished"), ("1", "failed"), ("2", "finished")]
    assert list(rows[0])[:7] == ["algo", "env", "env_kwargs", "seed", "status", "seconds", "run_dir"]
    assert "1 failed" in sweep.summary_table(results) and str(failed.log) in sweep.summary_table(results)


def test_a_second_sweep_skips_finished_runs(tmp_path):
    sweep.run_local(fake_runs(tmp_path), jobs=2)
    results = sweep.run_local(fake_runs(tmp_path), jobs=2)
    assert [r.status for r in results] == ["skipped", "failed", "skipped"]
    assert results[0].seconds == 0.0


def test_timeout_stops_the_run_and_counts_it_failed(tmp_path):
    (result,) = sweep.run_local(fake_runs(tmp_path, seeds=(9,)), timeout=0.5)
    assert result.status == "failed" and result.error == "timed out after 0.5 s"
    assert result.seconds < 30


def test_a_run_that_writes_no_model_failed(tmp_path):
    run = sweep.expand(["maddpgk"], ["simple_spread_v4"], [0], tmp_path, prefix=(sys.executable, "-c", "pass"))[0]
    result = sweep.run_one(run)
    assert result.status == "failed" and result.error == "exit code 0 but no simple_spread_v4.zip"


def test_a_command_that_cannot_start_failed(tmp_path):
    (run,) = sweep.expand(["maddpgk"], ["simple_spread_v4"], [0], tmp_path, prefix=(str(tmp_path / "no-such"),))
    result = sweep.run_one(run)
    assert result.status == "failed" and result.error.startswith("cannot start:")


def test_main_runs_the_sweep_writes_csv_and_fails_if_a_run_failed(tmp_path, capsys):
    argv = ["--envs", "simple_spread_v4", "--env-kwargs-grid", "N:3", "--seeds", "0", "1", "-f", str(tmp_path)]
    argv += ["--jobs", "2", "--train-command", shlex.join(FAKE)]
    assert sweep.main(argv) == 1
    out = capsys.readouterr().out
    assert "2 runs: 1 finished, 0 skipped, 1 failed" in out
    with open(tmp_path / "sweep.csv") as f:
        assert [row["status"] for row in csv.DictReader(f)] == ["finished", "failed"]


def test_dry_run_prints_the_commands_and_runs_nothing(tmp_path, capsys):
    argv = ["--algos", "maddpgk", "maddpg", "--envs", "simple_spread_v4", "--env-kwargs-grid", "N:3,5"]
    argv += ["-f", str(tmp_path), "-n", "100", "--dry-run"]
    assert sweep.main(argv) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 4
    assert "-m zoo.train --algo maddpgk --env simple_spread_v4 --env-kwargs N:3 --seed 0" in lines[0]
    assert "--run-name simple_spread_v4_N5_s0 -n 100 --threads 1" in lines[1]
    assert not any(tmp_path.iterdir())


def test_evaluation_and_checkpoint_flags_reach_every_run(tmp_path, capsys):
    argv = ["--envs", "simple_spread_v4", "--seeds", "0", "1", "-f", str(tmp_path), "--dry-run"]
    argv += ["--eval-freq", "500", "--eval-episodes", "3", "--save-freq", "1000"]
    assert sweep.main(argv) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 2
    for line in lines:
        command = shlex.split(line)
        assert command[command.index("--eval-freq") + 1] == "500"
        assert command[command.index("--eval-episodes") + 1] == "3"
        assert command[command.index("--save-freq") + 1] == "1000"
    with pytest.raises(ValueError, match="--eval-episodes must be >= 1, got 0"):
        sweep.main([*argv[:7], "--eval-episodes", "0"])


def test_main_checks_hyperparameters_before_running(tmp_path):
    with pytest.raises(ValueError, match="Unknown hyperparameter 'k' for maddpg"):
        sweep.main(["--algos", "maddpg", "--envs", "simple_spread_v4", "-f", str(tmp_path), "--hyperparams", "k:1"])


@pytest.mark.slow
def test_ray_backend_runs_each_run_as_a_task(tmp_path):
    ray = pytest.importorskip("ray")
    runs = fake_runs(tmp_path, seeds=(0, 1))
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    try:
        results = sweep.run_ray(runs)
        again = sweep.run_ray(runs)
    finally:
        ray.shutdown()
    assert [r.status for r in results] == ["finished", "failed"]
    assert results[1].log == runs[1].path / "sweep.log" and "diverged" in results[1].log.read_text()
    assert [r.status for r in again] == ["skipped", "failed"]


def test_run_dir_takes_the_next_free_id(tmp_path):
    assert run_dir(tmp_path, "maddpgk", "simple_spread_v4") == tmp_path / "maddpgk" / "simple_spread_v4_1"
    for name in ("simple_spread_v4_1", "simple_spread_v4_4", "simple_spread_v4_x", "simple_tag_v4_9"):
        (tmp_path / "maddpgk" / name).mkdir(parents=True)
    assert get_latest_run_id(tmp_path / "maddpgk", "simple_spread_v4") == 4
    created = run_dir(tmp_path, "maddpgk", "simple_spread_v4", create=True)
    assert created == tmp_path / "maddpgk" / "simple_spread_v4_5" and created.is_dir()
    assert run_dir(tmp_path, "maddpgk", "simple_spread_v4", "mine") == tmp_path / "maddpgk" / "mine"
    with pytest.raises(ValueError, match="must be one folder name"):
        run_dir(tmp_path, "maddpgk", "simple_spread_v4", "../escape")


def test_atomic_write_replaces_whole_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "deep" / "table.csv"
    atomic_write_text(path, "old")
    atomic_write_text(path, "new")
    assert path.read_text() == "new"
    assert os.listdir(path.parent) == ["table.csv"]
