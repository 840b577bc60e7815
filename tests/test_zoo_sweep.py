import csv
import json
import os
import shlex
import signal
import subprocess
import sys
import threading
import time

import pytest

from sb3_maddpgk.common.save_util import atomic_write_text
from tests.zoo_fast import FAST_HYPERPARAMS
from zoo import sweep
from zoo.runs import get_latest_run_id, model_name, run_dir
from zoo.signals import EXIT_INTERRUPTED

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

# Stands in for zoo.train, each call noted in <log folder>/calls.txt as "<seed> <pid>": a seed in
# $FAKE_RAISE raises (a traceback), in $FAKE_KILL kills itself with SIGKILL, in $FAKE_HANG sleeps.
FAULTY_TRAIN = """
import os, pathlib, signal, sys, time
args = dict(zip(sys.argv[1::2], sys.argv[2::2]))
seed, log_folder = args["--seed"], pathlib.Path(args["--log-folder"])
with open(log_folder / "calls.txt", "a") as calls:
    calls.write(f"{seed} {os.getpid()}\\n")
print("training", args["--run-name"], flush=True)

def update(seed):
    if seed in os.environ.get("FAKE_RAISE", "").split():
        raise RuntimeError(f"seed {seed} diverged")
    if seed in os.environ.get("FAKE_KILL", "").split():
        os.kill(os.getpid(), signal.SIGKILL)
    if seed in os.environ.get("FAKE_HANG", "").split():
        time.sleep(30)

update(seed)
(log_folder / args["--algo"] / args["--run-name"] / (args["--env"] + ".zip")).write_bytes(b"model")
"""
FAULTY = (sys.executable, "-c", FAULTY_TRAIN)


def calls(log_folder):
    """The seeds FAULTY_TRAIN was called with, sorted, and its process ids; both emptied."""
    path = log_folder / "calls.txt"
    if not path.is_file():
        return [], []
    lines = [line.split() for line in path.read_text().splitlines()]
    path.unlink()
    return sorted(int(seed) for seed, _ in lines), [int(pid) for _, pid in lines]


def running(pids):
    alive = []
    for pid in pids:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            continue
        alive.append(pid)
    return alive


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
    assert failed.tail == "training simple_spread_v4_s1\ndiverged" and failed.message == "exit code 1: diverged"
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
    assert "2 runs: 1 finished, 0 skipped (finished before), 1 failed" in out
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
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_info:
        sweep.main([*argv[:7], "--eval-episodes", "0"])
    assert exit_info.value.code == 2
    assert "--eval-episodes must be >= 1, got 0" in capsys.readouterr().err


def test_main_checks_hyperparameters_before_running(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        sweep.main(["--algos", "maddpg", "--envs", "simple_spread_v4", "-f", str(tmp_path), "--hyperparams", "k:1"])
    assert exit_info.value.code == 2
    assert "Unknown hyperparameter 'k' for maddpg" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--jobs", "0"], "--jobs must be >= 1, got 0"),
        (["--threads", "0"], "--threads must be >= 1, got 0"),
        (["--timeout", "0"], "--timeout must be a number of seconds > 0, got 0.0"),
        (["--train-command", ""], "--train-command must name a program, got ''"),
        (["--train-command", "python '-m"], '--train-command "python \'-m": No closing quotation'),
        (["--seeds", "0", "0"], r"seeds repeats a value: [0, 0]"),
    ],
)
def test_bad_arguments_exit_with_status_2_before_any_run(tmp_path, capsys, extra, message):
    with pytest.raises(SystemExit) as exit_info:
        sweep.main(["--envs", "simple_spread_v4", "-f", str(tmp_path), *extra])
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


@pytest.mark.slow
def test_ray_backend_runs_each_run_as_a_task(tmp_path, monkeypatch):
    ray = pytest.importorskip("ray")
    runs = sweep.expand(["maddpgk"], ["simple_spread_v4"], [0, 1, 2], tmp_path, prefix=FAULTY)
    # The workers of the cluster started here inherit this environment.
    monkeypatch.setenv("FAKE_RAISE", "1")
    monkeypatch.setenv("FAKE_KILL", "2")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        results = sweep.run_ray(runs)
        assert calls(tmp_path)[0] == [0, 1, 2]
        again = sweep.run_ray(runs)
    finally:
        ray.shutdown()
    assert [r.status for r in results] == ["finished", "failed", "failed"]
    assert results[1].log == runs[1].path / "sweep.log"
    assert results[1].message == "exit code 1: RuntimeError: seed 1 diverged"
    assert results[1].tail.startswith("Traceback (most recent call last):")
    assert results[2].message == "killed by SIGKILL"
    assert [r.status for r in again] == ["skipped", "failed", "failed"]
    assert calls(tmp_path)[0] == [1, 2]


def _default_sigint():
    # A shell's background job inherits SIGINT ignored, and Python then keeps it ignored: the sweep under
    # test must get Ctrl-C as a terminal would give it.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def interrupt_sweep(argv, started, env=None, timeout=120):
    """Run ``python -m zoo.sweep argv``, send it SIGINT once ``started()`` holds, and return its exit status
    and output."""
    process = subprocess.Popen(
        [sys.executable, "-m", "zoo.sweep", *argv],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        cwd=sweep.REPO_ROOT,
        env=env,
        preexec_fn=_default_sigint,
    )
    try:
        deadline = time.monotonic() + timeout
        while not started() and process.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
        process.send_signal(signal.SIGINT)
        out, _ = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    return process.returncode, out


@pytest.mark.slow
def test_ctrl_c_stops_the_tasks_of_the_ray_backend(tmp_path):
    pytest.importorskip("ray")
    argv = ["--envs", "simple_spread_v4", "--seeds", "0", "1", "2", "-f", str(tmp_path), "--backend", "ray"]
    argv += ["--jobs", "2", "--train-command", shlex.join(FAULTY)]
    env = {**os.environ, "FAKE_HANG": "1 2"}

    def two_hang():
        path = tmp_path / "calls.txt"
        return path.is_file() and len(path.read_text().splitlines()) == 3

    code, out = interrupt_sweep(argv, two_hang, env)
    assert code == EXIT_INTERRUPTED, out
    seeds, pids = calls(tmp_path)
    assert seeds == [0, 1, 2] and running(pids) == []
    assert "3 runs: 1 finished, 0 skipped (finished before), 0 failed, 2 stopped" in out
    assert "not finished: maddpgk/simple_spread_v4_s1 (stopped), maddpgk/simple_spread_v4_s2 (stopped)" in out


# A tiny real training: 400 steps, updates from step 50, a checkpoint at step 100.
REAL = ["--envs", "simple_spread_v4", "-n", "400", *FAST_HYPERPARAMS, "--eval-freq", "-1", "--save-freq", "100"]


@pytest.mark.slow
def test_a_real_run_that_fails_is_named_with_its_error_and_retried_from_scratch(tmp_path, capsys):
    """Four real zoo.train runs; tests.sweep_faults gives seed 1 NaN rewards from step 100, after its checkpoint
    there, so that the algorithm's FloatingPointError ends it at its next update."""
    argv = [*REAL, "--seeds", "0", "1", "2", "3", "-f", str(tmp_path), "--jobs", "2"]
    faults = ["--train-command", f"{shlex.quote(sys.executable)} -m tests.sweep_faults --nan-seeds 1"]
    assert sweep.main([*argv, *faults]) == 1
    out = capsys.readouterr().out
    assert "4 runs: 3 finished, 0 skipped (finished before), 1 failed" in out
    assert "| 1 | failed |" in out
    assert " | exit code 1: FloatingPointError: The critic loss of group 'agent' is nan at timestep " in out
    with open(tmp_path / "sweep.csv") as f:
        rows = list(csv.DictReader(f))
    assert [row["status"] for row in rows] == ["finished", "failed", "finished", "finished"]
    tail = rows[1]["log_tail"].splitlines()
    assert tail[-1].startswith("FloatingPointError: The critic loss") and "rewards are not finite" in tail[-1]
    run = tmp_path / "maddpgk" / "simple_spread_v4_s1"
    # zoo.train ends a non-finite loss without a traceback: its message says what and where.
    good = run / "checkpoints" / "rl_model_100_steps.zip"
    assert tail[-2] == (
        f"Training stopped on a non-finite value; the last good checkpoint is {good} (continue with --resume)"
    )
    assert f"    {tail[-1]}" in out
    assert (run / "checkpoints" / "rl_model_100_steps.zip").is_file()
    models = sorted(tmp_path.glob("maddpgk/*/simple_spread_v4.zip"))
    written = [model.stat().st_mtime_ns for model in models]
    assert len(models) == 3

    # The same command: the three finished are skipped, the failed one fails again.
    assert sweep.main([*argv, *faults]) == 1
    assert "4 runs: 0 finished, 3 skipped (finished before), 1 failed" in capsys.readouterr().out
    # Without the fault it finishes, from scratch: one command line in command.txt, not a resumed run's two.
    assert sweep.main(argv) == 0
    assert "4 runs: 1 finished, 3 skipped (finished before), 0 failed" in capsys.readouterr().out
    assert (run / "simple_spread_v4.zip").is_file()
    assert len((run / "command.txt").read_text().splitlines()) == 1
    assert [model.stat().st_mtime_ns for model in models] == written


@pytest.mark.slow
def test_ctrl_c_of_a_real_sweep_lets_the_run_save_its_checkpoint(tmp_path):
    argv = [*REAL, "--seeds", "0", "-f", str(tmp_path)]
    argv += ["--train-command", f"{shlex.quote(sys.executable)} -m tests.sweep_faults --hang-seeds 0 --fault-step 100"]
    log = tmp_path / "maddpgk" / "simple_spread_v4_s0" / "sweep.log"
    hanging_since = []

    def hanging():
        # The run hangs at step 100, right after its checkpoint there.
        if not hanging_since and (log.parent / "checkpoints" / "rl_model_100_steps.zip").is_file():
            hanging_since.append(time.monotonic())
        return bool(hanging_since) and time.monotonic() - hanging_since[0] > 1

    code, out = interrupt_sweep(argv, hanging)
    assert code == EXIT_INTERRUPTED, out
    assert "1 runs: 0 finished, 0 skipped (finished before), 0 failed, 1 stopped" in out
    # Only the sweep got the SIGINT; the run got one SIGTERM, on which it saved where it was.
    assert (log.parent / "checkpoints" / "interrupted.zip").is_file()
    assert "Interrupted at 100 steps" in log.read_text()


# Stands in for zoo.train: writes the BLAS thread counts it was started with, then its model.
THREADS_TRAIN = """
import json, os, pathlib, sys
args = dict(zip(sys.argv[1::2], sys.argv[2::2]))
path = pathlib.Path(args["--log-folder"]) / args["--algo"] / args["--run-name"]
names = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
(path / "threads.json").write_text(json.dumps({name: os.environ.get(name) for name in names}))
(path / (args["--env"] + ".zip")).write_bytes(b"model")
"""

# A sweep in a process that imported the benchmarks' shared module first, as zoo.reproduce does.
SWEEP_AFTER_BENCHMARK_IMPORT = """
import sys
import zoo.benchmark.common
from zoo import sweep
runs = sweep.expand(["maddpgk"], ["simple_spread_v4"], [0], sys.argv[1], threads=4, prefix=sys.argv[2:])
print(sweep.run_one(runs[0]).status)
"""


@pytest.mark.parametrize("given", [None, "1"])
def test_a_run_gets_its_threads_for_blas_whatever_the_sweep_imported_or_was_given(tmp_path, given):
    names = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
    env = {name: value for name, value in os.environ.items() if name not in names}
    env.update({name: given for name in names} if given is not None else {})
    command = [sys.executable, "-c", SWEEP_AFTER_BENCHMARK_IMPORT, str(tmp_path), sys.executable, "-c", THREADS_TRAIN]
    result = subprocess.run(command, capture_output=True, text=True, cwd=sweep.REPO_ROOT, env=env, timeout=120)
    assert result.stdout.strip() == "finished", result.stderr
    written = tmp_path / "maddpgk" / "simple_spread_v4_s0" / "threads.json"
    assert json.loads(written.read_text()) == {name: "4" for name in names}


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


def test_log_tail_is_the_last_traceback_else_the_last_lines():
    output = (
        "Using cpu device\n"
        "Traceback (most recent call last):\n"
        '  File "a.py", line 1, in <module>\n'
        "KeyError: 'x'\n"
        "\n"
        "During handling of the above exception, another exception occurred:\n"
        "\n"
        "Traceback (most recent call last):\n"
        '  File "a.py", line 3, in <module>\n'
        "    train(seed)\n"
        "    ^^^^^^^^^^^\n"
        "ValueError: seed 3 diverged\n"
    )
    assert sweep.log_tail(output) == (
        'Traceback (most recent call last):\n  File "a.py", line 3, in <module>\n    train(seed)\n'
        "ValueError: seed 3 diverged"
    )
    assert sweep.log_tail(output, max_lines=2) == "    train(seed)\nValueError: seed 3 diverged"
    assert sweep.log_tail("one\n\ntwo\nthree\n", max_lines=2) == "two\nthree"
    assert sweep.log_tail("") == ""
    with pytest.raises(ValueError, match="max_lines"):
        sweep.log_tail(output, max_lines=0)


def test_exit_error_names_the_signal_of_a_killed_run():
    assert sweep.exit_error(1) == "exit code 1"
    assert sweep.exit_error(-signal.SIGKILL) == "killed by SIGKILL"
    assert sweep.exit_error(-signal.SIGSEGV) == "killed by SIGSEGV"
    assert sweep.exit_error(EXIT_INTERRUPTED) == "exit code 130 (stopped by Ctrl-C or SIGTERM)"


def test_a_sweep_of_20_names_its_3_failed_runs_with_tracebacks_and_a_rerun_retries_only_them(
    tmp_path, monkeypatch, capsys
):
    monkeypatch.setattr(sweep, "TRAIN_COMMAND", FAULTY)
    monkeypatch.setenv("FAKE_RAISE", "3 7 11")
    argv = ["--envs", "simple_spread_v4", "--seeds", *map(str, range(20)), "-f", str(tmp_path), "--jobs", "4"]
    assert sweep.main(argv) == 1
    out = capsys.readouterr().out
    assert calls(tmp_path)[0] == list(range(20))
    assert "20 runs: 17 finished, 0 skipped (finished before), 3 failed" in out
    with open(tmp_path / "sweep.csv") as f:
        rows = {int(row["seed"]): row for row in csv.DictReader(f)}
    folder = tmp_path.resolve() / "maddpgk"
    for seed in (3, 7, 11):
        name = f"simple_spread_v4_s{seed}"
        assert f"| maddpgk | simple_spread_v4 | {{}} | {seed} | failed |" in out
        assert f" | exit code 1: RuntimeError: seed {seed} diverged |" in out
        # Below the table, the run's log and the traceback it ends with, as in the csv.
        tail = rows[seed]["log_tail"].splitlines()
        assert tail[0] == "Traceback (most recent call last):" and "in update" in tail[-2]
        assert tail[-1] == f"RuntimeError: seed {seed} diverged"
        assert (
            "\n".join(
                [f"failed: maddpgk/{name}: exit code 1; log: {folder / name / 'sweep.log'}"]
                + [f"    {line}" for line in tail]
            )
            in out
        )
    assert out.count("Traceback (most recent call last):") == 3
    assert "3 runs not finished: the same command runs them again, from scratch, and skips the 17 finished" in out
    assert sorted(seed for seed, row in rows.items() if row["status"] == "failed") == [3, 7, 11]
    assert all(rows[seed]["status"] == "finished" for seed in set(range(20)) - {3, 7, 11})
    assert rows[7]["error"] == "exit code 1: RuntimeError: seed 7 diverged" and rows[7]["returncode"] == "1"
    assert rows[7]["log_tail"].startswith("Traceback (most recent call last):\n")
    assert rows[7]["log_tail"].endswith("\nRuntimeError: seed 7 diverged")
    assert rows[7]["log"] == str(folder / "simple_spread_v4_s7" / "sweep.log")
    assert rows[0]["error"] == rows[0]["log_tail"] == ""

    # The same command again runs only the three, and says the others were finished before.
    assert sweep.main(argv) == 1
    out = capsys.readouterr().out
    assert calls(tmp_path)[0] == [3, 7, 11]
    assert "20 runs: 0 finished, 17 skipped (finished before), 3 failed" in out
    assert out.count("Traceback (most recent call last):") == 3
    # Once what failed is fixed, the three finish and nothing else runs.
    monkeypatch.delenv("FAKE_RAISE")
    assert sweep.main(argv) == 0
    assert calls(tmp_path)[0] == [3, 7, 11]
    assert "20 runs: 3 finished, 17 skipped (finished before), 0 failed" in capsys.readouterr().out
    with open(tmp_path / "sweep.csv") as f:
        assert {row["status"] for row in csv.DictReader(f)} == {"finished", "skipped"}


def test_every_kind_of_failure_is_a_failed_result_and_the_others_finish(tmp_path, monkeypatch):
    runs = sweep.expand(["maddpgk"], ["simple_spread_v4"], [0, 1, 2, 3, 4], tmp_path, prefix=FAULTY)
    monkeypatch.setenv("FAKE_RAISE", "1")
    monkeypatch.setenv("FAKE_KILL", "2")
    monkeypatch.setenv("FAKE_HANG", "3")
    runs[4].path.parent.mkdir(parents=True)
    runs[4].path.write_text("a file where the run's folder goes")
    results = sweep.run_local(runs, jobs=5, timeout=1.0)
    assert [r.status for r in results] == ["finished", "failed", "failed", "failed", "failed"]
    raised, killed, hung, blocked = results[1:]
    assert raised.message == "exit code 1: RuntimeError: seed 1 diverged"
    assert killed.returncode == -signal.SIGKILL and killed.message == "killed by SIGKILL"
    assert killed.tail == "training simple_spread_v4_s2"
    assert hung.message == "timed out after 1 s" and hung.returncode == -signal.SIGTERM
    assert blocked.message.startswith("cannot start: [Errno") and str(runs[4].path) in blocked.message
    assert blocked.log is None
    assert calls(tmp_path)[0] == [0, 1, 2, 3]
    summary = sweep.summary_table(results)
    assert "5 runs: 1 finished, 0 skipped (finished before), 4 failed" in summary
    assert "| killed by SIGKILL |" in summary and "| timed out after 1 s |" in summary
    assert summary.splitlines()[-1] == f"failed: maddpgk/simple_spread_v4_s4: {blocked.error}"


def test_ctrl_c_stops_the_running_runs_and_reports_those_not_finished(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(sweep, "TRAIN_COMMAND", FAULTY)
    # Ctrl-C raises KeyboardInterrupt here even where this process inherited SIGINT ignored.
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    monkeypatch.setenv("FAKE_HANG", "1 2 3")
    argv = ["--envs", "simple_spread_v4", "--seeds", "0", "1", "2", "3", "-f", str(tmp_path), "--jobs", "2"]

    def interrupt_once_two_hang():
        # Seed 0 finishes at once; the interrupt comes while seeds 1 and 2 run and 3 waits.
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            text = (tmp_path / "calls.txt").read_text() if (tmp_path / "calls.txt").is_file() else ""
            if len(text.splitlines()) == 3:
                os.kill(os.getpid(), signal.SIGINT)
                return
            time.sleep(0.05)

    trigger = threading.Thread(target=interrupt_once_two_hang)
    trigger.start()
    try:
        code = sweep.main(argv)
    finally:
        trigger.join()
        signal.signal(signal.SIGINT, previous)
    assert code == EXIT_INTERRUPTED
    seeds, pids = calls(tmp_path)
    assert seeds == [0, 1, 2] and running(pids) == []
    out = capsys.readouterr().out
    assert "4 runs: 1 finished, 0 skipped (finished before), 0 failed, 2 stopped, 1 not started" in out
    assert (
        "not finished: maddpgk/simple_spread_v4_s1 (stopped), maddpgk/simple_spread_v4_s2 (stopped), "
        "maddpgk/simple_spread_v4_s3 (not started)"
    ) in out
    with open(tmp_path / "sweep.csv") as f:
        assert [row["status"] for row in csv.DictReader(f)] == ["finished", "stopped", "stopped", "pending"]
    # The same command runs the three left.
    monkeypatch.delenv("FAKE_HANG")
    assert sweep.main(argv) == 0
    assert calls(tmp_path)[0] == [1, 2, 3]
