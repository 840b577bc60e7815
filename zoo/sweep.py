"""Run many trainings: algorithms x environments x environment arguments x seeds (``python -m zoo.sweep``).

Each run is ``python -m zoo.train ...`` in its own process, so runs are isolated and can be killed;
its output goes to ``<run dir>/sweep.log``. A failed run does not stop the others, whatever its failure:
an exit status other than 0 (a Python error), a signal (``killed by SIGKILL``, as the kernel's OOM killer
sends), ``--timeout``, or a command that cannot start. The sweep ends with a table of every run, also
written to ``sweep.csv``; a failed run's row has its ``log_tail``, the Python traceback its log ends with
(else its last lines of output), also printed below the table.

Running the same command again skips the runs whose model (``<run dir>/<env id>.zip``) exists and
starts every other one over, a failed one from scratch: ``zoo.train`` without ``--resume`` removes the
checkpoints of an earlier attempt, so each finished run is its seed trained straight through. (To
continue a stopped run from its checkpoint instead, run the command in the first line of its
``sweep.log`` with ``--resume`` before running the sweep again.)

Ctrl-C or SIGTERM stops the sweep: its runs get SIGTERM (``zoo.train`` then stops after its current
rollout's updates and saves a checkpoint it resumes from exactly), a second SIGTERM after half a grace
period (it stops at once), then SIGKILL; the table names the runs stopped and those not started.
Exit status: 0 every run finished (now or before), 1 some run failed or was busy, 2 bad arguments
(nothing run), 130 stopped.

A run's folder is written by one process at a time (:mod:`zoo.run_lock`): the sweep locks it before it writes
the run's ``sweep.log`` and hands the lock to the run. A run whose folder another process writes (a second sweep
of the same runs, on this machine or another sharing the file system) is not run and not counted as failed: it
is ``busy``, its row naming that process.

Example, three sizes of simple_spread, two algorithms, three seeds, two at a time::

    python -m zoo.sweep --algos maddpgk maddpg --envs simple_spread_v4 --env-kwargs-grid N:3,5,7 \\
        --seeds 0 1 2 -n 250000 --jobs 2

``--backend ray`` sends each run to a Ray cluster as a task of ``--threads`` CPUs (``--address``
of a running cluster, or a local one). The checkout and the log folder must then be at the same
path on every node (a shared file system), as the runs write their results there.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import itertools
import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sb3_maddpgk.common.checks import check_int
from zoo import tables
from zoo.checks import check_ints
from zoo.config import BACKENDS as SIMULATORS
from zoo.run_lock import RunFolderBusy, RunLock, lock_run_folder
from zoo.runs import check_run_name, is_finished, kwargs_label, model_name, run_dir
from zoo.signals import EXIT_INTERRUPTED, sigterm_as_keyboard_interrupt
from zoo.threads import blas_thread_env
from zoo.yaml_io import load_yaml, to_yaml

REPO_ROOT = Path(__file__).resolve().parents[1]
"""The checkout the runs start in, so that ``-m zoo.train`` finds the zoo wherever the sweep was started."""

TRAIN_COMMAND: tuple[str, ...] = (sys.executable, "-m", "zoo.train")
"""What a run executes; the run's arguments follow."""

LOG_NAME = "sweep.log"
"""A run's standard output and error, in its run folder."""

CSV_NAME = "sweep.csv"
"""The sweep's table, in the log folder unless ``--csv`` says otherwise."""

BACKENDS = ("local", "ray")

TAIL_LINES = 12
"""A failed run's log tail: at most this many of its last lines."""

_TAIL_BYTES = 64 * 1024
_CELL_CHARS = 100
_POLL_S = 0.2
_GRACE_S = 10.0


@dataclass
class Run:
    """One training of the sweep."""

    algo: str
    env_id: str
    env_kwargs: dict[str, Any]
    seed: int
    name: str
    path: Path
    command: list[str]

    @property
    def finished(self) -> bool:
        """Whether its model exists."""
        return is_finished(self.path, self.env_id)


STATUSES = ("finished", "skipped", "failed", "busy", "stopped", "pending")
"""What can become of a run (see :class:`RunResult`)."""


@dataclass
class RunResult:
    """What became of a run: ``status`` is ``finished``, ``skipped`` (finished before), ``failed``
    (see ``error``, ``tail`` and the log), ``busy`` (not run: another process writes its folder, named in
    ``error``), ``stopped`` (by Ctrl-C or SIGTERM of the sweep: while it ran, or on Ray, while it ran or waited)
    or ``pending`` (not started)."""

    run: Run
    status: str
    seconds: float = 0.0
    returncode: int | None = None
    error: str = ""
    log: Path | None = field(default=None)
    tail: str = ""
    """Of a failed run, the end of its output: its last Python traceback, else its last lines (:func:`log_tail`)."""
    error_line: str = ""
    """Of a run that exited with an error status of its own, the last line of its output, e.g. a Python
    exception's type and message (empty when the run was killed, timed out or stopped)."""

    @property
    def message(self) -> str:
        """``error``, then ``error_line`` if any: ``exit code 1: ValueError: ...``."""
        return f"{self.error}: {self.error_line}" if self.error_line else self.error


def parse_grid(specs: Sequence[str]) -> list[dict[str, Any]]:
    """Every combination of ``KEY:V1,V2,...`` specs, values read as YAML scalars:
    ``["N:3,5", "max_cycles:25,50"]`` -> ``[{N: 3, max_cycles: 25}, {N: 3, max_cycles: 50}, ...]``;
    no spec -> ``[{}]``.
    """
    axes: dict[str, list[Any]] = {}
    for spec in specs:
        key, sep, text = spec.partition(":")
        key = key.strip()
        values = [load_yaml(part) for part in text.split(",") if part.strip()]
        if not sep or not key or not values:
            raise ValueError(f"expected KEY:V1,V2,... (e.g. 'N:3,5,7'), got {spec!r}")
        if key in axes:
            raise ValueError(f"{key!r} appears twice in the grid {list(specs)}")
        if len(set(map(repr, values))) != len(values):
            raise ValueError(f"{spec!r} repeats a value")
        axes[key] = values
    return [dict(zip(axes, combination)) for combination in itertools.product(*axes.values())]


def run_name(env_id: str, env_kwargs: Mapping[str, Any], seed: int) -> str:
    """``<env id>[_<kwargs label>]_s<seed>``, e.g. ``simple_spread_v4_N3_s0``."""
    label = kwargs_label(env_kwargs)
    return check_run_name(f"{env_id}_{label}_s{seed}" if label else f"{env_id}_s{seed}")


def train_command(
    algo: str,
    env_id: str,
    env_kwargs: Mapping[str, Any],
    seed: int,
    log_folder: str | Path,
    name: str,
    n_timesteps: int | None = None,
    hyperparams: Sequence[str] = (),
    threads: int | None = 1,
    prefix: Sequence[str] = TRAIN_COMMAND,
    train_args: Sequence[str] = (),
) -> list[str]:
    """The command line of one run: ``prefix --algo A --env E [--env-kwargs K:V ...] --seed S
    --log-folder LOG --run-name NAME [-n T] [--hyperparams K:V ...] [--threads N] [train_args ...]``.

    :param train_args: further ``zoo.train`` arguments, e.g. ``["--eval-freq", "10000"]``
    """
    command = [*prefix, "--algo", algo, "--env", env_id]
    if env_kwargs:
        command += ["--env-kwargs", *(f"{key}:{to_yaml(value, flow=True)}" for key, value in env_kwargs.items())]
    command += ["--seed", str(seed), "--log-folder", str(log_folder), "--run-name", name]
    if n_timesteps is not None:
        command += ["-n", str(n_timesteps)]
    if hyperparams:
        command += ["--hyperparams", *hyperparams]
    if threads is not None:
        command += ["--threads", str(threads)]
    return command + list(train_args)


def expand(
    algos: Sequence[str],
    envs: Sequence[str],
    seeds: Sequence[int],
    log_folder: str | Path,
    env_kwargs_grid: Sequence[Mapping[str, Any]] = ({},),
    env_kwargs: Mapping[str, Any] | None = None,
    n_timesteps: int | None = None,
    hyperparams: Sequence[str] = (),
    threads: int | None = 1,
    prefix: Sequence[str] = TRAIN_COMMAND,
    train_args: Sequence[str] = (),
) -> list[Run]:
    """The runs of a sweep, algorithm-major: ``algos x envs x env_kwargs_grid x seeds``.

    :param env_kwargs_grid: environment arguments of each point (see :func:`parse_grid`)
    :param env_kwargs: arguments every run gets besides its grid point's
    :param hyperparams: ``KEY:VALUE`` overrides passed to every run
    :param threads: torch threads of each run (``--threads``); None passes none
    :param prefix: the command a run's arguments follow (tests give a stand-in for ``zoo.train``)
    :param train_args: further ``zoo.train`` arguments of every run (see :func:`train_command`)
    """
    for name, values in (("algos", algos), ("envs", envs)):
        if isinstance(values, str) or not values:
            raise ValueError(f"{name} must be a non-empty list, got {values!r}")
    check_ints("seeds", seeds)
    check_int("threads", threads, allow_none=True)
    check_int("n_timesteps", n_timesteps, allow_none=True)
    from zoo.config import zoo_env_id

    envs = [zoo_env_id(env) for env in envs]  # run names use canonical ids, whichever spelling was given
    log_folder = Path(log_folder).resolve()
    fixed = dict(env_kwargs or {})
    runs: list[Run] = []
    seen: dict[Path, Run] = {}
    for algo, env_id, point, seed in itertools.product(algos, envs, env_kwargs_grid, seeds):
        clash = sorted(set(fixed) & set(point))
        if clash:
            raise ValueError(f"env_kwargs {clash} are both fixed ({fixed}) and in the grid ({dict(point)})")
        kwargs = {**fixed, **point}
        name = run_name(env_id, kwargs, seed)
        path = run_dir(log_folder, algo, env_id, name)
        if path in seen:
            raise ValueError(f"the sweep has the run {algo}/{name} twice")
        command = train_command(
            algo, env_id, kwargs, seed, log_folder, name, n_timesteps, hyperparams, threads, prefix, train_args
        )
        seen[path] = Run(algo, env_id, kwargs, seed, name, path, command)
        runs.append(seen[path])
    return runs


def log_tail(output: str, max_lines: int = TAIL_LINES) -> str:
    """The end of a run's output that says why it ended: from its last ``Traceback (most recent call last):``
    on, else its last lines; at most ``max_lines`` (the last), leaving out blank lines and the lines of
    ``^`` or ``~`` marks under a traceback's source lines."""
    check_int("max_lines", max_lines)
    lines = output.splitlines()
    starts = [i for i, line in enumerate(lines) if line.startswith("Traceback (most recent call last):")]
    lines = [line.rstrip() for line in lines[starts[-1] if starts else 0 :] if line.strip(" \t^~")]
    return "\n".join(lines[-max_lines:])


def _read_output(log: Path, start: int) -> str:
    """The last ``_TAIL_BYTES`` of what the run wrote to its log after ``start`` ("" if it cannot be read)."""
    try:
        with open(log, "rb") as f:
            size = f.seek(0, os.SEEK_END)
            f.seek(max(start, size - _TAIL_BYTES))
            return f.read().decode(errors="replace")
    except OSError:
        return ""


def exit_error(returncode: int) -> str:
    """What a process's return code says: ``exit code 1``, ``killed by SIGKILL`` (a negative code), ..."""
    if returncode >= 0:
        interrupted = " (stopped by Ctrl-C or SIGTERM)" if returncode == EXIT_INTERRUPTED else ""
        return f"exit code {returncode}{interrupted}"
    try:
        return f"killed by {signal.Signals(-returncode).name}"
    except ValueError:
        return f"killed by signal {-returncode}"


def _child_env(command: Sequence[str], lock: RunLock) -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("PYTHONUNBUFFERED", "1")
    env.update(lock.child_env())
    if "--threads" in command:
        # BLAS pools start before torch reads --threads: keep them to the run's share too, whatever count this
        # process was given (the run's own flag says how many CPUs it may use).
        env.update(blas_thread_env(command[command.index("--threads") + 1]))
    return env


def _stop(process: subprocess.Popen) -> None:
    """SIGTERM, on which ``zoo.train`` stops after its current rollout's updates and saves a checkpoint it
    resumes from exactly; after half the grace period a second SIGTERM, on which it stops at once and saves
    a checkpoint without its training state (a run stuck inside a step); after the other half SIGKILL to the
    run's process group, which holds any processes it started."""
    for _ in range(2):
        process.terminate()
        try:
            process.wait(_GRACE_S / 2)
            return
        except subprocess.TimeoutExpired:
            pass
    try:
        os.killpg(process.pid, signal.SIGKILL)
    except (AttributeError, ProcessLookupError, PermissionError):
        process.kill()
    process.wait()


def run_one(run: Run, timeout: float | None = None, stop: threading.Event | None = None) -> RunResult:
    """Execute one run (unless finished) with its output in ``<run dir>/sweep.log``; a run that fails,
    whichever way, gives a ``failed`` result rather than an exception (an interrupt is raised again), and a run
    whose folder another process writes a ``busy`` one, its folder left as it was.

    The run's process gets a session of its own, so that Ctrl-C at the terminal reaches only the sweep,
    which stops the run once: a run sent SIGINT by the terminal and then SIGTERM by the sweep while it
    saves its checkpoint would die without it.

    :param timeout: seconds after which the run is stopped and counted as failed
    :param stop: when set, the run is stopped and counted as ``stopped``
    """
    if run.finished:
        return RunResult(run, "skipped")
    start = time.monotonic()
    try:
        run.path.mkdir(parents=True, exist_ok=True)
        # Held until the run has ended, and handed to it: no other sweep or run starts on the folder meanwhile,
        # nor writes over this run's log.
        lock = lock_run_folder(run.path, shlex.join(run.command))
    except RunFolderBusy as error:
        return RunResult(run, "busy", time.monotonic() - start, None, str(error))
    except OSError as error:
        return RunResult(run, "failed", time.monotonic() - start, None, f"cannot start: {error}")
    with lock:
        return _run_locked(run, lock, start, timeout, stop)


def _run_locked(
    run: Run, lock: RunLock, start: float, timeout: float | None, stop: threading.Event | None
) -> RunResult:
    """:func:`run_one` once the run's folder is locked by ``lock``."""
    log = run.path / LOG_NAME
    try:
        out = open(log, "w")  # noqa: SIM115
    except OSError as error:
        return RunResult(run, "failed", time.monotonic() - start, None, f"cannot start: {error}")
    error, status = "", "failed"
    with out:
        out.write(f"$ {shlex.join(run.command)}\n")
        out.flush()
        output_start = out.tell()
        try:
            process = subprocess.Popen(
                run.command,
                stdout=out,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                cwd=REPO_ROOT,
                env=_child_env(run.command, lock),
                pass_fds=() if lock.fileno() is None else (lock.fileno(),),
                start_new_session=True,
            )
        except OSError as error:
            out.write(f"# cannot start: {error}\n")
            return RunResult(run, "failed", time.monotonic() - start, None, f"cannot start: {error}", log)
        try:
            while process.poll() is None:
                if stop is not None and stop.is_set():
                    error, status = "stopped", "stopped"
                elif timeout is not None and time.monotonic() - start > timeout:
                    error = f"timed out after {timeout:g} s"
                if error:
                    _stop(process)
                    break
                time.sleep(_POLL_S)
        except BaseException:
            # An interrupt (Ctrl-C, ray.cancel) must not leave the training running.
            _stop(process)
            raise
        seconds = time.monotonic() - start
        returncode = process.returncode
        # Only a run that exited with an error of its own has had its last word.
        exited_in_error = not error and returncode > 0
        if not error and returncode != 0:
            error = exit_error(returncode)
        if not error and not run.finished:
            error = f"exit code 0 but no {model_name(run.env_id)}"
        tail = log_tail(_read_output(log, output_start)) if error else ""
        error_line = tail.rsplit("\n", 1)[-1] if exited_in_error else ""
        out.write(f"\n# {error or 'finished'} after {seconds:.1f} s\n")
    return RunResult(run, status if error else "finished", seconds, returncode, error, log, tail, error_line)


def _pending(runs: Sequence[Run]) -> tuple[list[RunResult | None], list[int]]:
    results: list[RunResult | None] = [RunResult(run, "skipped") if run.finished else None for run in runs]
    return results, [i for i, result in enumerate(results) if result is None]


def run_local(
    runs: Sequence[Run],
    jobs: int = 1,
    timeout: float | None = None,
    on_result: Callable[[RunResult], None] | None = None,
) -> list[RunResult]:
    """Execute runs ``jobs`` at a time on this machine; results in the order of ``runs``.

    On an interrupt (Ctrl-C) the runs that have not started are not started, the running ones are
    stopped (``stopped`` results, given to ``on_result``), and the interrupt is raised again.

    :param on_result: called with each result as it comes (skipped runs first)
    """
    check_int("jobs", jobs)
    results, todo = _pending(runs)
    for result in results:
        if result is not None and on_result is not None:
            on_result(result)
    stop = threading.Event()

    def collect(future: concurrent.futures.Future) -> None:
        i = futures.pop(future)
        try:
            results[i] = future.result()
        except Exception as error:
            # A fault of the sweep's own with one run must not end the others.
            results[i] = RunResult(runs[i], "failed", error=f"{type(error).__name__}: {error}")
        if on_result is not None:
            on_result(results[i])

    # Threads suffice: each only waits on its run's process.
    with concurrent.futures.ThreadPoolExecutor(max_workers=jobs) as pool:
        futures = {pool.submit(run_one, runs[i], timeout, stop): i for i in todo}
        try:
            for future in concurrent.futures.as_completed(list(futures)):
                collect(future)
        except BaseException:
            stop.set()
            for future in list(futures):
                if future.cancel():
                    del futures[future]
            for future in concurrent.futures.as_completed(list(futures)):
                collect(future)
            raise
    return results  # type: ignore[return-value]


def run_ray(
    runs: Sequence[Run],
    address: str | None = None,
    timeout: float | None = None,
    on_result: Callable[[RunResult], None] | None = None,
    cpus_per_run: float = 1,
    **init_kwargs: Any,
) -> list[RunResult]:
    """Execute runs as Ray tasks of ``cpus_per_run`` CPUs; results in the order of ``runs``.

    Connects with ``ray.init(address=address, **init_kwargs)`` unless Ray is already initialised
    (``address=None`` starts a local cluster), and shuts down only what it started. On an interrupt
    (Ctrl-C) the tasks are cancelled, which stops their runs, and the interrupt is raised again once
    they have ended (or after the grace period); each gives a ``stopped`` result, started or not.
    """
    import ray

    results, todo = _pending(runs)
    for result in results:
        if result is not None and on_result is not None:
            on_result(result)
    if not todo:
        return results  # type: ignore[return-value]
    started = not ray.is_initialized()
    if started:
        ray.init(address=address, **init_kwargs)
    try:
        # Workers start elsewhere than this process: show them the checkout, as Python shows it here.
        path = os.pathsep.join(p for p in (str(REPO_ROOT), os.environ.get("PYTHONPATH")) if p)
        task = ray.remote(num_cpus=cpus_per_run, runtime_env={"env_vars": {"PYTHONPATH": path}})(run_one)
        refs = {task.remote(runs[i], timeout): i for i in todo}
        pending = list(refs)
        try:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for ref in done:
                    i = refs[ref]
                    try:
                        results[i] = ray.get(ref)
                    except ray.exceptions.RayError as error:
                        # E.g. its worker died: the run's own log may say nothing of it.
                        results[i] = RunResult(
                            runs[i], "failed", error=f"ray: {type(error).__name__}", tail=log_tail(str(error))
                        )
                    if on_result is not None:
                        on_result(results[i])
        except BaseException:
            for ref in pending:
                ray.cancel(ref)
            # A cancelled task stops its run; wait for that rather than shut the cluster down under it.
            if pending:
                ray.wait(pending, num_returns=len(pending), timeout=2 * _GRACE_S)
            for ref in pending:
                # Ray does not tell a cancelled task that was running from one still queued.
                results[refs[ref]] = RunResult(runs[refs[ref]], "stopped", error="stopped: its Ray task was cancelled")
                if on_result is not None:
                    on_result(results[refs[ref]])
            raise
    finally:
        if started:
            ray.shutdown()
    return results  # type: ignore[return-value]


CSV_COLUMNS = (
    "algo",
    "env",
    "env_kwargs",
    "seed",
    "status",
    "seconds",
    "run_dir",
    "returncode",
    "error",
    "log",
    "log_tail",
)


def result_rows(results: Sequence[RunResult]) -> list[dict[str, Any]]:
    """One row per run, with :data:`CSV_COLUMNS`; ``error`` is :attr:`RunResult.message`, ``log_tail``
    the lines of :attr:`RunResult.tail`."""
    return [
        {
            "algo": r.run.algo,
            "env": r.run.env_id,
            "env_kwargs": to_yaml(r.run.env_kwargs, flow=True),
            "seed": r.run.seed,
            "status": r.status,
            "seconds": f"{r.seconds:.1f}",
            "run_dir": str(r.run.path),
            "returncode": "" if r.returncode is None else r.returncode,
            "error": r.message,
            "log": "" if r.log is None else str(r.log),
            "log_tail": r.tail,
        }
        for r in results
    ]


def write_csv(path: str | Path, results: Sequence[RunResult]) -> Path:
    """Write the sweep's table atomically."""
    return tables.write_csv(path, result_rows(results), CSV_COLUMNS)


def _cell(text: str) -> str:
    return text if len(text) <= _CELL_CHARS else text[: _CELL_CHARS - 3] + "..."


def summary_table(results: Sequence[RunResult]) -> str:
    """The results as a Markdown table, then the counts, each failed run with its log and its log's tail,
    each busy run with the process that writes its folder, and the runs not finished (stopped or not started)."""
    rows = [{**row, "error": _cell(row["error"])} for row in result_rows(results)]
    lines = [tables.markdown_table(rows, ("algo", "env", "env_kwargs", "seed", "status", "seconds", "error")), ""]
    counts = {status: sum(r.status == status for r in results) for status in STATUSES}
    words = {"skipped": "skipped (finished before)", "pending": "not started"}
    shown = [f"{n} {words.get(status, status)}" for status, n in counts.items() if n or status in STATUSES[:3]]
    lines.append(f"{len(results)} runs: " + ", ".join(shown))
    for r in results:
        if r.status == "failed":
            lines.append(f"failed: {r.run.algo}/{r.run.name}: {r.error}" + (f"; log: {r.log}" if r.log else ""))
            lines += [f"    {line}" for line in r.tail.splitlines()]
        elif r.status == "busy":
            lines.append(f"busy: {r.run.algo}/{r.run.name}: {r.error}")
    unfinished = [
        f"{r.run.algo}/{r.run.name} ({words[r.status] if r.status == 'pending' else r.status})"
        for r in results
        if r.status in ("stopped", "pending")
    ]
    if unfinished:
        lines.append("not finished: " + ", ".join(unfinished))
    return "\n".join(lines)


def check_hyperparams(runs: Sequence[Run], hyperparams: Sequence[str]) -> None:
    """Load the hyperparameters of each distinct (algorithm, environment, arguments) of the runs with
    ``hyperparams`` on top, so that a bad one fails before any run starts."""
    from zoo.config import load_hyperparams

    distinct = {(r.algo, r.env_id, kwargs_label(r.env_kwargs)): r for r in runs}
    for run in distinct.values():
        load_hyperparams(run.algo, run.env_id, run.env_kwargs, hyperparams)


def make_parser() -> argparse.ArgumentParser:
    from zoo.config import env_arg

    parser = argparse.ArgumentParser(
        prog="python -m zoo.sweep", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--algos", nargs="+", default=["maddpgk"], help="algorithms (zoo/hyperparams/<algo>.yml)")
    parser.add_argument("--envs", nargs="+", required=True, type=env_arg, help="environment ids, e.g. simple_spread_v4")
    parser.add_argument(
        "--env-kwargs-grid",
        nargs="+",
        default=[],
        metavar="KEY:V1,V2",
        help="environment arguments to sweep, every combination: N:3,5,7 max_cycles:25,50",
    )
    parser.add_argument(
        "--env-kwargs", nargs="+", default=[], metavar="KEY:VALUE", help="environment arguments of every run"
    )
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    parser.add_argument("-f", "--log-folder", default="logs", help="runs go to <log folder>/<algo>/<run name>")
    parser.add_argument("-n", "--n-timesteps", type=int, default=None, help="steps of each run (default: its YAML)")
    parser.add_argument(
        "--hyperparams", nargs="+", default=[], metavar="KEY:VALUE", help="overrides for every run: learning_rate:0.001"
    )
    parser.add_argument("--threads", type=int, default=1, help="torch threads (and CPUs) of each run")
    parser.add_argument("--eval-freq", type=int, default=None, help="zoo.train's --eval-freq for every run")
    parser.add_argument("--eval-episodes", type=int, default=None, help="zoo.train's --eval-episodes for every run")
    parser.add_argument("--save-freq", type=int, default=None, help="zoo.train's --save-freq for every run")
    parser.add_argument(
        "--eval-backend",
        default=None,
        choices=SIMULATORS,
        help="zoo.train's --eval-backend for every run (the simulator of its evaluations; default mpe2)",
    )
    parser.add_argument("--backend", choices=BACKENDS, default="local")
    parser.add_argument(
        "--jobs",
        type=int,
        default=None,
        help="runs at a time (local; with ray and no --address, the local cluster's CPUs); default: CPUs / threads",
    )
    parser.add_argument("--address", default=None, help="Ray cluster to join ('auto', 'ray://host:10001', ...)")
    parser.add_argument("--timeout", type=float, default=None, help="seconds after which a run is stopped as failed")
    parser.add_argument("--csv", default=None, help=f"the sweep's table (default: <log folder>/{CSV_NAME})")
    parser.add_argument(
        "--train-command",
        default=shlex.join(TRAIN_COMMAND),
        help="what each run executes, its arguments following (default: %(default)s)",
    )
    parser.add_argument("--dry-run", action="store_true", help="print the commands and run nothing")
    return parser


def _plan_runs(args: argparse.Namespace) -> list[Run]:
    """The runs of the parsed command line, every argument and hyperparameter checked.

    :raises ValueError: a bad argument or hyperparameter, named in the message
    """
    from zoo.config import parse_kv

    for flag, least in (("threads", 1), ("eval_episodes", 1), ("jobs", 1)):
        value = getattr(args, flag)
        if value is not None and value < least:
            raise ValueError(f"--{flag.replace('_', '-')} must be >= {least}, got {value}")
    if args.timeout is not None and not args.timeout > 0:
        raise ValueError(f"--timeout must be a number of seconds > 0, got {args.timeout}")
    try:
        prefix = shlex.split(args.train_command)
    except ValueError as error:
        raise ValueError(f"--train-command {args.train_command!r}: {error}") from None
    if not prefix:
        raise ValueError(f"--train-command must name a program, got {args.train_command!r}")
    train_args = []
    for flag in ("eval_freq", "eval_episodes", "save_freq", "eval_backend"):
        if getattr(args, flag) is not None:
            train_args += [f"--{flag.replace('_', '-')}", str(getattr(args, flag))]
    runs = expand(
        args.algos,
        args.envs,
        args.seeds,
        args.log_folder,
        parse_grid(args.env_kwargs_grid),
        parse_kv(args.env_kwargs),
        args.n_timesteps,
        args.hyperparams,
        args.threads,
        prefix,
        train_args,
    )
    check_hyperparams(runs, args.hyperparams)
    return runs


def main(argv: Sequence[str] | None = None) -> int:
    """The command line; returns the exit status: 0 when every run is finished, 1 when a run failed or was busy,
    :data:`~zoo.signals.EXIT_INTERRUPTED` (130) when Ctrl-C or SIGTERM stopped the sweep. Bad arguments
    exit with status 2 (``SystemExit``, as argparse's), before any run starts."""
    parser = make_parser()
    args = parser.parse_args(argv)
    try:
        runs = _plan_runs(args)
    except (ValueError, TypeError) as error:
        parser.error(str(error))
    if args.dry_run:
        for run in runs:
            print(f"# finished, skipped: {shlex.join(run.command)}" if run.finished else shlex.join(run.command))
        return 0
    jobs = args.jobs if args.jobs is not None else max(1, (os.cpu_count() or 1) // args.threads)
    csv_path = Path(args.csv) if args.csv else Path(args.log_folder) / CSV_NAME
    results = [RunResult(run, "pending") for run in runs]
    # Results from Ray hold copies of the runs, so runs are known by folder.
    index = {run.path: i for i, run in enumerate(runs)}
    done = itertools.count(1)

    def report(result: RunResult) -> None:
        results[index[result.run.path]] = result
        why = f"  {_cell(result.message)}" if result.status in ("failed", "busy", "stopped") else ""
        why += f"; log: {result.log}" if why and result.log is not None else ""
        print(
            f"[{next(done)}/{len(runs)}] {result.status:8} {result.run.algo}/{result.run.name} "
            f"{result.seconds:.1f} s{why}",
            flush=True,
        )
        write_csv(csv_path, results)

    interrupted = False
    try:
        with sigterm_as_keyboard_interrupt():
            if args.backend == "ray":
                init_kwargs = {"num_cpus": args.jobs} if args.address is None and args.jobs is not None else {}
                run_ray(runs, args.address, args.timeout, report, cpus_per_run=args.threads, **init_kwargs)
            else:
                run_local(runs, jobs, args.timeout, report)
    except KeyboardInterrupt:
        interrupted = True
    write_csv(csv_path, results)
    print(summary_table(results))
    print(f"table: {csv_path}")
    retry = [r for r in results if r.status in ("failed", "stopped", "pending")]
    if retry:
        finished = sum(r.status in ("finished", "skipped") for r in results)
        print(
            f"{'interrupted: ' if interrupted else ''}{len(retry)} runs not finished: the same command runs them "
            f"again, from scratch, and skips the {finished} finished"
        )
    busy = sum(r.status == "busy" for r in results)
    if busy:
        # Not retried here: the other process is running them, and the same command skips them once it has.
        print(
            f"{busy} runs not run: another process writes their folders (named above); the same command runs "
            "them once it has ended, unless it finished them"
        )
    if interrupted:
        return EXIT_INTERRUPTED
    return 1 if any(r.status in ("failed", "busy") for r in results) else 0


if __name__ == "__main__":
    sys.exit(main())
