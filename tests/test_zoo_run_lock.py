"""One writer per run folder: a second zoo.train or sweep is refused, a killed writer's lock blocks no one."""

import csv
import json
import shlex
import signal
import socket
import subprocess
import sys

import pytest

from sb3_maddpgk import MADDPGK
from tests.zoo_fast import FAST_HYPERPARAMS
from zoo import callbacks, sweep, train
from zoo.run_lock import LOCK_NAME, RunFolderBusy, lock_run_folder, read_holder
from zoo.runs import run_dir

# Holds the lock of the run folder argv[1] until killed, as a run writing it would.
HOLD_LOCK = """
import sys, time
from zoo.run_lock import lock_run_folder
lock = lock_run_folder(sys.argv[1], "python -m zoo.train (the other writer)")
print("locked", flush=True)
time.sleep(600)
"""

# Stands in for zoo.train under a sweep: locks its folder as zoo.train does, notes who holds it, writes its model.
LOCKING_TRAIN = """
import json, os, pathlib, sys
from zoo.run_lock import lock_run_folder, read_holder
args = dict(zip(sys.argv[1::2], sys.argv[2::2]))
path = pathlib.Path(args["--log-folder"]) / args["--algo"] / args["--run-name"]
with lock_run_folder(path):
    (path / "holder.json").write_text(json.dumps({"pid": os.getpid(), "holder": read_holder(path)}))
(path / (args["--env"] + ".zip")).write_bytes(b"model")
"""
LOCKING = (sys.executable, "-c", LOCKING_TRAIN)


def hold_lock(path):
    """A process holding the lock of the run folder ``path`` (made if need be), once it holds it."""
    path.mkdir(parents=True, exist_ok=True)
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLD_LOCK, str(path)], stdout=subprocess.PIPE, text=True, cwd=sweep.REPO_ROOT
    )
    assert holder.stdout.readline() == "locked\n"
    return holder


def kill(holder):
    holder.send_signal(signal.SIGKILL)
    holder.wait()
    holder.stdout.close()


def train_argv(log_folder, *extra, name="spread_s0"):
    return [
        "--algo", "maddpgk", "--env", "simple_spread_v4", "--env-kwargs", "N:3", "--seed", "0",
        "-f", str(log_folder), "--run-name", name, "-n", "200", "--eval-freq", "-1",
        *FAST_HYPERPARAMS, "--verbose", "0", *extra,
    ]  # fmt: skip


def test_a_lock_is_refused_while_held_and_its_file_removed_on_release(tmp_path):
    holder = hold_lock(tmp_path)
    try:
        with pytest.raises(RunFolderBusy) as error:
            lock_run_folder(tmp_path)
    finally:
        kill(holder)
    assert error.value.path == tmp_path and error.value.holder["pid"] == holder.pid
    assert f"the run folder {tmp_path} is being written by pid {holder.pid} on {socket.gethostname()}" in str(
        error.value
    )
    # Killed: its lock file is left, locked by no one.
    assert read_holder(tmp_path)["pid"] == holder.pid
    with lock_run_folder(tmp_path, "mine") as lock:
        assert read_holder(tmp_path)["command"] == "mine"
        with pytest.raises(RunFolderBusy, match="mine"):
            lock_run_folder(tmp_path)
    assert lock.fileno() is None and not (tmp_path / LOCK_NAME).exists()
    with pytest.raises(ValueError, match="must exist"):
        lock_run_folder(tmp_path / "missing")


def test_a_second_writer_is_refused_before_it_writes_naming_the_folder_and_the_holder(tmp_path, capsys):
    path = run_dir(tmp_path, "maddpgk", "simple_spread_v4", "spread_s0")
    holder = hold_lock(path)
    try:
        assert train.main(train_argv(tmp_path)) == train.EXIT_BUSY
        assert train.main(train_argv(tmp_path, "--resume")) == train.EXIT_BUSY
    finally:
        kill(holder)
    err = capsys.readouterr().err
    assert f"the run folder {path} is being written by pid {holder.pid} on {socket.gethostname()}, started " in err
    assert "python -m zoo.train (the other writer)" in err
    assert [p.name for p in path.iterdir()] == [LOCK_NAME]


def test_the_lock_a_killed_writer_left_blocks_neither_a_resume_nor_a_new_start(tmp_path, monkeypatch):
    on_step = callbacks.MonitorCallback._on_step
    monkeypatch.setattr(
        callbacks.MonitorCallback,
        "_on_step",
        lambda self: (_ for _ in ()).throw(KeyboardInterrupt) if self.num_timesteps >= 100 else on_step(self),
    )
    assert train.main(train_argv(tmp_path)) == train.EXIT_INTERRUPTED
    monkeypatch.undo()
    path = run_dir(tmp_path, "maddpgk", "simple_spread_v4", "spread_s0")
    kill(hold_lock(path))
    assert (path / LOCK_NAME).is_file()
    assert train.main(train_argv(tmp_path, "--resume")) == 0
    assert MADDPGK.load(path / "simple_spread_v4.zip").num_timesteps == 200
    assert not [p for p in path.rglob(".*")]

    other = run_dir(tmp_path, "maddpgk", "simple_spread_v4", "spread_s1")
    kill(hold_lock(other))
    assert train.main(train_argv(tmp_path, name="spread_s1")) == 0
    assert not [p for p in other.rglob(".*")]


def test_a_run_that_fails_its_checks_leaves_none_of_the_folders_it_made_for_its_lock(tmp_path, capsys):
    with pytest.raises(SystemExit):
        train.main(train_argv(tmp_path / "logs", "--resume"))
    assert "no checkpoint" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_a_sweep_leaves_a_run_another_process_writes_busy_and_runs_it_once_that_has_ended(tmp_path, capsys):
    argv = [
        "--envs",
        "simple_spread_v4",
        "--seeds",
        "0",
        "2",
        "-f",
        str(tmp_path),
        "--train-command",
        shlex.join(LOCKING),
    ]
    path = tmp_path.resolve() / "maddpgk" / "simple_spread_v4_s0"
    holder = hold_lock(path)
    try:
        assert sweep.main(argv) == 1
    finally:
        kill(holder)
    out = capsys.readouterr().out
    assert "2 runs: 1 finished, 0 skipped (finished before), 0 failed, 1 busy" in out
    assert f"busy: maddpgk/simple_spread_v4_s0: the run folder {path} is being written by pid {holder.pid} on " in out
    assert "1 runs not run: another process writes their folders" in out
    with open(tmp_path / sweep.CSV_NAME, newline="") as f:
        assert [row["status"] for row in csv.DictReader(f)] == ["busy", "finished"]
    # Its folder as the other process left it: neither the sweep's log nor a model.
    assert [p.name for p in path.iterdir()] == [LOCK_NAME]

    assert sweep.main(argv) == 0
    assert (path / "simple_spread_v4.zip").is_file() and not (path / LOCK_NAME).exists()


def test_a_sweep_hands_its_lock_to_the_run_it_starts(tmp_path):
    (run,) = sweep.expand(["maddpgk"], ["simple_spread_v4"], [0], tmp_path, prefix=LOCKING)
    assert sweep.run_one(run).status == "finished"
    noted = json.loads((run.path / "holder.json").read_text())
    # Not refused by the sweep's lock, and named as the folder's writer while it ran.
    assert noted["holder"]["pid"] == noted["pid"] and noted["holder"]["command"].startswith(shlex.join(LOCKING))
    assert not (run.path / LOCK_NAME).exists()
