"""Run many trainings: algorithms x environments x environment arguments x seeds (``python -m zoo.sweep``).

Each run is ``python -m zoo.train ...`` in its own process, so runs are isolated and can be killed;
its output goes to ``<run dir>/sweep.log``. A sweep can be stopped and started again: a run whose
model (``<run dir>/<env id>.zip``) exists is skipped. A failed run does not stop the others; the
sweep ends with a table, writes ``sweep.csv`` and exits non-zero if any run failed.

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
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from zoo import tables
from zoo.utils import (
    check_int,
    check_ints,
    check_run_name,
    is_finished,
    kwargs_label,
    load_yaml,
    model_name,
    run_dir,
    to_yaml,
)

REPO_ROOT = Path(__file__).resolve().parents[1]
"""The checkout the runs start in, so that ``-m zoo.train`` finds the zoo wherever the sweep was started."""

TRAIN_COMMAND: tuple[str, ...] = (sys.executable, "-m", "zoo.train")
"""What a run executes; the run's arguments follow."""

LOG_NAME = "sweep.log"
"""A run's standard output and error, in its run folder."""

CSV_NAME = "sweep.csv"
"""The sweep's table, in the log folder unless ``--csv`` says otherwise."""

BACKENDS = ("local", "ray")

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


@dataclass
class RunResult:
    """What became of a run: ``status`` is ``finished``, ``skipped`` (finished before), ``failed``
    (see ``error`` and the log) or ``pending`` (not yet done)."""

    run: Run
    status: str
    seconds: float = 0.0
    returncode: int | None = None
    error: str = ""
    log: Path | None = field(default=None)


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


def _child_env(command: Sequence[str]) -> dict[str, str]:
    env = dict(os.environ)
    env.setdefault("PYTHONUNBUFFERED", "1")
    if "--threads" in command:
        # BLAS pools start before torch reads --threads; keep them to the run's share too.
        threads = command[command.index("--threads") + 1]
        env.setdefault("OMP_NUM_THREADS", threads)
        env.setdefault("MKL_NUM_THREADS", threads)
    return env


def _stop(process: subprocess.Popen) -> None:
    process.terminate()
    try:
        process.wait(_GRACE_S)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


def run_one(run: Run, timeout: float | None = None, stop: threading.Event | None = None) -> RunResult:
    """Execute one run (unless finished) with its output in ``<run dir>/sweep.log``.

    :param timeout: seconds after which the run is stopped and counted as failed
    :param stop: when set, the run is stopped and counted as failed
    """
    if run.finished:
        return RunResult(run, "skipped")
    run.path.mkdir(parents=True, exist_ok=True)
    log = run.path / LOG_NAME
    start = time.monotonic()
    error = ""
    with open(log, "w") as out:
        out.write(f"$ {shlex.join(run.command)}\n")
        out.flush()
        try:
            process = subprocess.Popen(
                run.command,
                stdout=out,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                cwd=REPO_ROOT,
                env=_child_env(run.command),
            )
        except OSError as error:
            out.write(f"# cannot start: {error}\n")
            return RunResult(run, "failed", time.monotonic() - start, None, f"cannot start: {error}", log)
        try:
            while process.poll() is None:
                if stop is not None and stop.is_set():
                    error = "stopped"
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
        if not error and returncode != 0:
            error = f"exit code {returncode}"
        if not error and not run.finished:
            error = f"exit code 0 but no {model_name(run.env_id)}"
        out.write(f"\n# {error or 'finished'} after {seconds:.1f} s\n")
    return RunResult(run, "failed" if error else "finished", seconds, returncode, error, log)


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

    :param on_result: called with each result as it comes (skipped runs first)
    """
    check_int("jobs", jobs)
    results, todo = _pending(runs)
    for result in results:
        if result is not None and on_result is not None:
            on_result(result)
    stop = threading.Event()
    # Threads suffice: each only waits on its run's process.
    with concurrent.futures.ThreadPoolExecutor(max_workers=jobs) as pool:
        futures = {pool.submit(run_one, runs[i], timeout, stop): i for i in todo}
        try:
            for future in concurrent.futures.as_completed(futures):
                results[futures[future]] = future.result()
                if on_result is not None:
                    on_result(results[futures[future]])
        except BaseException:
            stop.set()
            for future in futures:
                future.cancel()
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
    (``address=None`` starts a local cluster), and shuts down only what it started.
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
                        results[i] = RunResult(runs[i], "failed", error=f"ray: {error}")
                    if on_result is not None:
                        on_result(results[i])
        except BaseException:
            for ref in pending:
                ray.cancel(ref)
            raise
    finally:
        if started:
            ray.shutdown()
    return results  # type: ignore[return-value]


CSV_COLUMNS = ("algo", "env", "env_kwargs", "seed", "status", "seconds", "run_dir", "returncode", "error", "log")


def result_rows(results: Sequence[RunResult]) -> list[dict[str, Any]]:
    """One row per run, with :data:`CSV_COLUMNS`."""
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
            "error": r.error,
            "log": "" if r.log is None else str(r.log),
        }
        for r in results
    ]


def write_csv(path: str | Path, results: Sequence[RunResult]) -> Path:
    """Write the sweep's table atomically."""
    return tables.write_csv(path, result_rows(results), CSV_COLUMNS)


def summary_table(results: Sequence[RunResult]) -> str:
    """The results as a Markdown table, with counts and the logs of failed runs below."""
    lines = [
        tables.markdown_table(result_rows(results), ("algo", "env", "env_kwargs", "seed", "status", "seconds", "error"))
    ]
    counts = {status: sum(r.status == status for r in results) for status in ("finished", "skipped", "failed")}
    lines.append("")
    lines.append(f"{len(results)} runs: " + ", ".join(f"{n} {status}" for status, n in counts.items()))
    lines += [f"failed: {r.run.algo}/{r.run.name}: {r.error}; log: {r.log}" for r in results if r.status == "failed"]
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


def main(argv: Sequence[str] | None = None) -> int:
    """The command line; returns the exit status (1 if any run failed)."""
    from zoo.config import parse_kv

    args = make_parser().parse_args(argv)
    if args.threads < 1:
        raise ValueError(f"--threads must be >= 1, got {args.threads}")
    if args.eval_episodes is not None and args.eval_episodes < 1:
        raise ValueError(f"--eval-episodes must be >= 1, got {args.eval_episodes}")
    train_args = []
    for flag in ("eval_freq", "eval_episodes", "save_freq"):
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
        shlex.split(args.train_command),
        train_args,
    )
    check_hyperparams(runs, args.hyperparams)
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
        where = f"  log: {result.log}" if result.status == "failed" else ""
        print(
            f"[{next(done)}/{len(runs)}] {result.status:8} {result.run.algo}/{result.run.name} "
            f"{result.seconds:.1f} s{where}",
            flush=True,
        )
        write_csv(csv_path, results)

    if args.backend == "ray":
        init_kwargs = {"num_cpus": args.jobs} if args.address is None and args.jobs is not None else {}
        final = run_ray(runs, args.address, args.timeout, report, cpus_per_run=args.threads, **init_kwargs)
    else:
        final = run_local(runs, jobs, args.timeout, report)
    write_csv(csv_path, final)
    print(summary_table(final))
    print(f"table: {csv_path}")
    return 1 if any(r.status == "failed" for r in final) else 0


if __name__ == "__main__":
    sys.exit(main())
