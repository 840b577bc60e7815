"""What a reproduction costs before it runs: measured step rates, and CPU-hours per run from them.

A run's cost has two phases: ``learning_starts`` steps of uniformly random actions without updates
(the warm-up), then steps with the actors' actions and an update every ``train_freq`` steps, whose cost
dominates. :func:`calibrate` trains a model with a run's hyperparameters (one torch thread, as the runs
use) on the run's simulator (mpe2, or jaxmarl's copies for ``backend: jaxmarl``) for a few thousand steps of
each phase and times them in CPU seconds of its process; a :class:`StepRate` holds what it measured,
and the rates CSV (:data:`RATES_CSV`, :func:`read_rates`, :func:`write_rates`) keeps them, with when and
where they were measured. A run's rates are those of its :class:`RateKey`: the algorithm, the
environment's arguments and the hyperparameters a step's cost depends on (:data:`COST_SETTINGS`).

The estimate of a run (:func:`run_seconds`) is ``warm-up steps / warm-up rate + the other steps / update
rate``, on one core; it leaves out the runs' evaluations (:func:`eval_steps`: 100 episodes of a paper run's
50 000) and the start of their processes. :func:`wall_hours` schedules the runs in their order onto a
number of slots, each run on the first that is free, as the sweep does.

A figure's plan (:class:`zoo.figure_plan.Plan`) is estimated run by run (:func:`estimate_rows`, by line, N and
observations :func:`estimate_summary`), and :func:`dry_run` prints it all for ``python -m zoo.reproduce ... --dry-run``.
"""

from __future__ import annotations

import csv
import heapq
import math
import shlex
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from sb3_maddpgk.common.checks import check_int
from zoo.figure_plan import Plan
from zoo.runs import kwargs_label
from zoo.sweep import REPO_ROOT
from zoo.tables import markdown_table, write_csv
from zoo.yaml_io import to_yaml

RATES_CSV = REPO_ROOT / "docs" / "results" / "step_rates.csv"
"""The committed step rates, written by ``python -m zoo.reproduce ... --calibrate``."""

COST_SETTINGS = ("n_envs", "train_freq", "gradient_steps", "batch_size", "net_arch", "k", "backend")
"""The hyperparameters a step's cost depends on (``net_arch`` from ``policy_kwargs``; ``backend`` in a key only
where it is not mpe2, so that the rates measured before it was a setting keep their keys)."""

SIMULATOR_SETTINGS = ("backend", "n_envs", "train_freq", "gradient_steps")
"""The overrides that put a run on a simulator other than mpe2 (:func:`zoo.reproduce.backend_overrides`)."""

RATE_COLUMNS = (
    "algo",
    "env",
    "env_kwargs",
    "settings",
    "warmup_steps_per_s",
    "update_steps_per_s",
    "warmup_steps",
    "update_steps",
    "measured",
    "machine",
)

WARMUP_STEPS = 1024
"""Steps of the calibration's warm-up phase (at least one batch, so that the updates can start)."""

UPDATE_STEPS = 2000
"""Steps of the calibration's update phase (rounded up to whole ``train_freq``)."""


@dataclass(frozen=True)
class RateKey:
    """What a step rate is the rate of: algorithm, environment, its arguments, the cost settings (YAML)."""

    algo: str
    env_id: str
    env_kwargs: str
    settings: str

    def label(self) -> str:
        return f"{self.algo} {self.env_id} {self.env_kwargs} {self.settings}"


@dataclass(frozen=True)
class StepRate:
    """Steps per second of each phase, measured over ``warmup_steps`` and ``update_steps`` steps."""

    key: RateKey
    warmup: float
    update: float
    warmup_steps: int
    update_steps: int
    measured: str
    """When, UTC (ISO 8601, seconds)."""
    machine: str
    """Where (:func:`zoo.benchmark.common.machine_line`)."""


def rate_key(algo: str, env_id: str, hyperparams: Mapping[str, Any]) -> RateKey:
    """The key of a run with checked ``hyperparams`` (:func:`zoo.config.load_hyperparams`)."""
    settings = {
        "n_envs": hyperparams.get("n_envs", 1),
        "train_freq": hyperparams["train_freq"],
        "gradient_steps": hyperparams["gradient_steps"],
        "batch_size": hyperparams["batch_size"],
        "net_arch": (hyperparams.get("policy_kwargs") or {}).get("net_arch"),
        "k": hyperparams.get("k"),
    }
    backend = hyperparams.get("backend") or "mpe2"
    if backend != "mpe2":
        settings["backend"] = backend
    env_kwargs = dict(sorted((hyperparams.get("env_kwargs") or {}).items()))
    return RateKey(algo, env_id, to_yaml(env_kwargs, flow=True), to_yaml(settings, flow=True))


def _positive(path: Path, line: int, column: str, text: str, kind: type) -> Any:
    try:
        value = kind(text)
    except ValueError:
        value = None
    if value is None or not value > 0 or not math.isfinite(value):
        raise ValueError(f"{path}, line {line}: {column} must be a number > 0, got {text!r}")
    return value


def read_rates(path: str | Path) -> dict[RateKey, StepRate]:
    """The rates of a rates CSV by key; a missing file has none.

    :raises ValueError: a file without :data:`RATE_COLUMNS`, or a rate or step count that is not a number
        > 0, naming the line
    """
    path = Path(path)
    if not path.is_file():
        return {}
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        missing = [column for column in RATE_COLUMNS if column not in (reader.fieldnames or ())]
        if missing:
            raise ValueError(f"{path} lacks the columns {missing}; expected {list(RATE_COLUMNS)}")
        rates = {}
        for line, row in enumerate(reader, start=2):
            key = RateKey(row["algo"], row["env"], row["env_kwargs"], row["settings"])
            rates[key] = StepRate(
                key,
                _positive(path, line, "warmup_steps_per_s", row["warmup_steps_per_s"], float),
                _positive(path, line, "update_steps_per_s", row["update_steps_per_s"], float),
                _positive(path, line, "warmup_steps", row["warmup_steps"], int),
                _positive(path, line, "update_steps", row["update_steps"], int),
                row["measured"],
                row["machine"],
            )
    return rates


def write_rates(path: str | Path, rates: Sequence[StepRate]) -> Path:
    """Write rates as a rates CSV, atomically, sorted by key."""
    rows = [
        {
            "algo": rate.key.algo,
            "env": rate.key.env_id,
            "env_kwargs": rate.key.env_kwargs,
            "settings": rate.key.settings,
            "warmup_steps_per_s": f"{rate.warmup:.1f}",
            "update_steps_per_s": f"{rate.update:.1f}",
            "warmup_steps": rate.warmup_steps,
            "update_steps": rate.update_steps,
            "measured": rate.measured,
            "machine": rate.machine,
        }
        for rate in sorted(rates, key=lambda rate: (rate.key.env_id, rate.key.env_kwargs, rate.key.algo))
    ]
    return write_csv(path, rows, RATE_COLUMNS)


def calibrate(
    algo: str,
    env_id: str,
    hyperparams: Mapping[str, Any],
    warmup_steps: int = WARMUP_STEPS,
    update_steps: int = UPDATE_STEPS,
    seed: int = 0,
) -> StepRate:
    """Time both phases of a run with checked ``hyperparams`` in this process (set its torch threads first), on
    the run's simulator (``backend``: mpe2 or jaxmarl, whose reset and step JAX compiles before the timing).

    The model learns ``max(warmup_steps, batch_size)`` steps with ``learning_starts`` there (random actions,
    no updates), then ``update_steps`` more with the run's updates, both rounded up to whole rollouts
    (``train_freq`` steps of every one of the ``n_envs`` copies).
    """
    import numpy as np

    from zoo.algos import create_model, env_position_fn
    from zoo.benchmark.common import machine_line
    from zoo.experiment import make_train_env

    check_int("warmup_steps", warmup_steps)
    check_int("update_steps", update_steps)
    hyperparams = dict(hyperparams)
    warmup_steps = max(warmup_steps, hyperparams["batch_size"])
    train_freq = hyperparams["train_freq"]
    n_envs = int(hyperparams.get("n_envs", 1))
    if isinstance(train_freq, int):
        # Whole rollouts, so that every warm-up step is random and every update is timed.
        rollout = train_freq * n_envs
        warmup_steps = -(-warmup_steps // rollout) * rollout
        update_steps = -(-update_steps // rollout) * rollout
    hyperparams["learning_starts"] = warmup_steps
    measured = datetime.now(timezone.utc).isoformat(timespec="seconds")
    backend = hyperparams.get("backend") or "mpe2"
    env = make_train_env(
        env_id,
        backend,
        n_envs=n_envs,
        seed=seed,
        env_kwargs=hyperparams.get("env_kwargs", {}),
        position_fn=env_position_fn(hyperparams),
    )
    try:
        if backend != "mpe2":
            # JAX compiles the reset and the step at their first call, once per process: not timed.
            env.reset()
            env.step(np.stack([env.action_space.sample() for _ in range(env.num_envs)]))
        model = create_model(algo, env, hyperparams, seed=seed)
        # CPU seconds of this process, every thread: what a CPU-hour counts, and what the other processes of a
        # busy machine do not stretch as they stretch the wall clock.
        start = time.process_time()
        model.learn(warmup_steps)
        warmup_seconds, warmed = time.process_time() - start, model.num_timesteps
        start = time.process_time()
        model.learn(update_steps, reset_num_timesteps=False)
        update_seconds, updated = time.process_time() - start, model.num_timesteps - warmed
    finally:
        env.close()
    return StepRate(
        rate_key(algo, env_id, hyperparams),
        warmed / warmup_seconds,
        updated / update_seconds,
        warmed,
        updated,
        measured,
        machine_line(),
    )


def eval_steps(n_timesteps: int, eval_freq: int, eval_episodes: int, max_cycles: int) -> int:
    """Steps of a run's evaluations (one every ``eval_freq`` steps), which :func:`run_seconds` leaves out."""
    return (n_timesteps // eval_freq) * eval_episodes * max_cycles if eval_freq > 0 else 0


def run_seconds(n_timesteps: int, learning_starts: int, rate: StepRate) -> float:
    """Seconds of a run on one core: its warm-up steps at the warm-up rate, the rest at the update rate."""
    warmup = min(learning_starts, n_timesteps)
    return warmup / rate.warmup + (n_timesteps - warmup) / rate.update


def wall_hours(hours: Sequence[float], slots: int) -> float:
    """Hours until the last run ends when ``slots`` run at a time, each run (in order) on the first free slot."""
    check_int("slots", slots)
    free = [0.0] * min(slots, max(1, len(hours)))
    for duration in hours:
        heapq.heappush(free, heapq.heappop(free) + duration)
    return max(free)


def rate_keys(planned: Plan) -> dict[Path, tuple[RateKey, dict[str, Any]]]:
    """Each run's step-rate key and checked hyperparameters (the budget's overrides on top), by run folder."""
    from zoo.config import load_hyperparams

    loaded: dict[tuple[str, str, tuple[str, ...], Path | None], tuple[RateKey, dict[str, Any]]] = {}
    keys = {}
    for run in planned.runs:
        overrides = planned.hyperparams.get(run.path, planned.budget.hyperparams)
        conf = planned.conf_files.get(run.path)
        point = (run.algo, kwargs_label(run.env_kwargs), overrides, conf)
        if point not in loaded:
            hyperparams = load_hyperparams(run.algo, run.env_id, run.env_kwargs, overrides, conf)
            loaded[point] = rate_key(run.algo, run.env_id, hyperparams), hyperparams
        keys[run.path] = loaded[point]
    return keys


ESTIMATE_COLUMNS = (
    "line",
    "algo",
    "env",
    "env_kwargs",
    "seed",
    "steps",
    "learning_starts",
    "warmup_steps_per_s",
    "update_steps_per_s",
    "cpu_hours",
    "status",
)
"""The printed columns of :func:`estimate_rows` (``line``: an ablation's variant, else the algorithm); the CSV
adds ``figure``, ``N``, ``observations``, ``rates_measured`` and ``command``."""


def estimate_rows(planned: Plan, rates: Mapping[RateKey, StepRate]) -> list[dict[str, Any]]:
    """One row per run of the plan: what it trains and its CPU-hours on one core from ``rates``
    (:func:`zoo.estimate.run_seconds`); 0 for a finished run (the sweep skips it), None where ``rates``
    lacks the run's key."""
    keys = rate_keys(planned)
    rows = []
    for run in planned.runs:
        key, hyperparams = keys[run.path]
        rate = rates.get(key)
        hours = None if rate is None else run_seconds(planned.n_timesteps, hyperparams["learning_starts"], rate) / 3600
        rows.append(
            {
                "figure": planned.figure.name,
                "line": planned.labels.get(run.path, run.algo),
                "algo": run.algo,
                "env": run.env_id,
                "N": (hyperparams.get("env_kwargs") or {}).get("N", ""),
                "observations": planned.observations[run.path],
                "env_kwargs": to_yaml(run.env_kwargs, flow=True),
                "seed": run.seed,
                "steps": planned.n_timesteps,
                "learning_starts": hyperparams["learning_starts"],
                "warmup_steps_per_s": None if rate is None else round(rate.warmup, 1),
                "update_steps_per_s": None if rate is None else round(rate.update, 1),
                "cpu_hours": 0.0 if run.finished else hours,
                "status": "finished, skipped" if run.finished else "to run" if rate is not None else "no rate",
                "rates_measured": "" if rate is None else rate.measured,
                "command": shlex.join(run.command),
            }
        )
    return rows


def estimate_summary(rows: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """The rows of :func:`estimate_rows` by algorithm, N and observations: runs and CPU-hours (None where some
    run has no rate)."""
    groups: dict[tuple, list[Mapping[str, Any]]] = {}
    for row in rows:
        groups.setdefault((row.get("line", row["algo"]), row["algo"], row["N"], row["observations"]), []).append(row)
    summary = []
    for (line, algo, n, observations), mine in groups.items():
        hours = [row["cpu_hours"] for row in mine]
        known = None not in hours
        summary.append(
            {
                "line": line,
                "algo": algo,
                "N": n,
                "observations": observations,
                "runs": len(mine),
                "to_run": sum(row["status"] != "finished, skipped" for row in mine),
                "update_steps_per_s": mine[0]["update_steps_per_s"],
                "cpu_hours_per_run": max(hours) if known else None,
                "cpu_hours": sum(hours) if known else None,
            }
        )
    return summary


def _rates_line(path: Path, used: Sequence[StepRate]) -> str:
    where = path.relative_to(Path.cwd()) if path.is_relative_to(Path.cwd()) else path
    if not used:
        return f"step rates: {where}: none of this plan's"
    dates = sorted(rate.measured for rate in used)
    machines = "; ".join(sorted({rate.machine for rate in used}))
    return (
        f"step rates: {where}, {len(used)} measured from {dates[0]} to {dates[-1]} (UTC) "
        f"by --calibrate ({used[0].warmup_steps} warm-up and {used[0].update_steps} update steps each, one torch "
        f"thread) on {machines}"
    )


def _hours(value: float | None) -> str:
    return "missing" if value is None else f"{value:.1f}"


def _shown(rows: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    return [{key: "missing" if value is None else value for key, value in row.items()} for row in rows]


def backend_rows(
    compare: Mapping[str, Sequence[Plan] | str], rates: Mapping[RateKey, StepRate], slots: int
) -> list[dict[str, Any]]:
    """One row per simulator of ``compare`` (its plans of the same figures, or why it cannot run them): the runs,
    copies per run, CPU-hours of every run (finished or not: the whole reproduction on that simulator) and the
    wall-clock hours with ``slots`` runs at a time, the figures one after another; None where a rate is missing
    (``missing`` names the lines)."""
    rows = []
    for backend, plans in compare.items():
        if isinstance(plans, str):
            rows.append({"backend": backend, "copies_per_run": "", "runs": "", "cpu_hours": None, "wall_hours": None,
                         "missing": "", "note": plans})  # fmt: skip
            continue
        runs, cpu, wall, lacking = 0, 0.0, 0.0, []
        for planned in plans:
            keys = rate_keys(planned)
            hours = []
            for run in planned.runs:
                key, hyperparams = keys[run.path]
                rate = rates.get(key)
                if rate is None:
                    lacking.append(f"{planned.figure.name}: {run.algo} {to_yaml(run.env_kwargs, flow=True)}")
                else:
                    hours.append(run_seconds(planned.n_timesteps, hyperparams["learning_starts"], rate) / 3600)
            runs += len(planned.runs)
            cpu += sum(hours)
            wall += wall_hours(hours, slots) if hours else 0.0
        copies = sorted({planned.n_envs for planned in plans})
        rows.append(
            {
                "backend": backend,
                "copies_per_run": ", ".join(map(str, copies)),
                "runs": runs,
                "cpu_hours": None if lacking else cpu,
                "wall_hours": None if lacking else wall,
                "missing": ", ".join(dict.fromkeys(lacking)),
                "note": "",
            }
        )
    return rows


def _print_backends(rows: Sequence[Mapping[str, Any]], where: str, slots: int) -> None:
    print("\nCPU-hours on each simulator (every run of these figures, finished or not; evaluations left out):\n")
    shown = [
        {
            "backend": row["backend"],
            "copies per run": row["copies_per_run"],
            "runs": row["runs"],
            "CPU-hours": _hours(row["cpu_hours"]) if not row["note"] else "cannot run",
            f"wall-clock hours ({slots} at a time)": _hours(row["wall_hours"]) if not row["note"] else "",
        }
        for row in rows
    ]
    print(markdown_table(shown))
    for row in rows:
        if row["note"]:
            print(f"{row['backend']}: {row['note']}")
        elif row["missing"]:
            print(
                f"{row['backend']}: no estimate: no measured rate for {row['missing']} "
                f"(--backend {row['backend']} --calibrate measures them)"
            )
    print(f"(wall clock on {where}, the figures one after another)")


def dry_run(
    plans: Sequence[Plan],
    rates_path: str | Path,
    calibrate_missing: bool,
    cpus: int,
    slots: int,
    backend: str,
    out: Path | None,
    compare: Mapping[str, Sequence[Plan] | str] | None = None,
) -> list[dict[str, Any]]:
    """Print each plan's runs and their estimate, from the rates CSV; ``calibrate_missing`` measures the rates it lacks
    (adding them to it) first. Returns one row per figure (runs, CPU-hours, wall-clock hours).

    :param slots: runs at a time, for the wall-clock hours
    :param backend: where the runs run, ``local`` or ``ray`` (the wall clock's wording)
    :param out: where to write ``<figure>_estimate.csv`` (None: nowhere)
    :param compare: the same figures on each simulator (``mpe2``, ``jaxmarl``), planned, or why it cannot run
        them: their CPU-hours side by side after the rest (:func:`backend_rows`; only ``plans``' are calibrated)
    """
    from zoo.benchmark.common import set_single_thread

    rates_path = Path(rates_path)
    rates = read_rates(rates_path)
    needed: dict[RateKey, dict[str, Any]] = {}
    for planned in plans:
        keys = rate_keys(planned)
        for run in planned.runs:
            if not run.finished:
                key, hyperparams = keys[run.path]
                needed.setdefault(key, hyperparams)
    missing = [key for key in needed if key not in rates]
    if calibrate_missing and missing:
        # The runs train with one torch thread each; so does the calibration.
        set_single_thread(1)
        for i, key in enumerate(missing, start=1):
            rate = calibrate(key.algo, key.env_id, needed[key])
            rates[key] = rate
            print(
                f"[{i}/{len(missing)}] calibrated {key.algo} {key.env_id} {key.env_kwargs}: "
                f"{rate.warmup:.0f} steps/s warm-up, {rate.update:.0f} steps/s with updates",
                flush=True,
            )
            # Each rate is kept as it comes, so that a stopped calibration continues where it stopped.
            write_rates(rates_path, list(rates.values()))
    print(_rates_line(rates_path, [rates[key] for key in needed if key in rates]))
    where = f"a Ray cluster of {cpus} CPUs" if backend == "ray" else f"{cpus} CPUs"
    totals = []
    for planned in plans:
        rows = estimate_rows(planned, rates)
        name = planned.figure.name
        print(f"\n## {name}: {len(rows)} runs, {planned.budget.name} budget\n")
        if planned.backend != "mpe2":
            settings = sorted(
                {
                    " ".join(o for o in planned.hyperparams[run.path] if o.partition(":")[0] in SIMULATOR_SETTINGS)
                    for run in planned.runs
                }
            )
            print(f"trained on {planned.backend}, evaluated on mpe2: --hyperparams {'; '.join(settings)}\n")
        # A line is worth a column only in an ablation; elsewhere it is the algorithm.
        drop = () if planned.figure.variants else ("line",)
        print(markdown_table(_shown(rows), [column for column in ESTIMATE_COLUMNS if column not in drop]))
        print()
        summary = [{k: v for k, v in row.items() if k not in drop} for row in estimate_summary(rows)]
        print(markdown_table(_shown(summary)))
        hours = [row["cpu_hours"] for row in rows if row["status"] != "finished, skipped"]
        lacking = sorted({f"{row['line']} {row['env_kwargs']}" for row in rows if row["status"] == "no rate"})
        cpu = None if lacking else sum(hours)
        wall = None if lacking else wall_hours(hours, slots)
        print(f"\n{name}: {len(hours)} runs to run ({len(rows) - len(hours)} finished, skipped)")
        if lacking:
            print(f"{name}: no estimate: no measured rate for {', '.join(lacking)} (--calibrate measures them)")
        else:
            print(
                f"{name}: {cpu:.1f} CPU-hours (one core each); {wall:.1f} hours of wall clock on {where}, "
                f"{slots} runs at a time"
            )
        if out is not None:
            print(f"table: {write_csv(out / f'{name}_estimate.csv', rows)}")
        totals.append({"figure": name, "runs": len(rows), "to_run": len(hours), "cpu_hours": cpu, "wall_hours": wall})
    if len(totals) > 1:
        known = all(row["cpu_hours"] is not None for row in totals)
        cpu = sum(row["cpu_hours"] for row in totals) if known else None
        wall = sum(row["wall_hours"] for row in totals) if known else None
        print(
            f"\ntotal: {sum(row['to_run'] for row in totals)} runs to run, {_hours(cpu)} CPU-hours; "
            f"{_hours(wall)} hours of wall clock on {where}, the figures one after another"
        )
    if compare:
        _print_backends(backend_rows(compare, rates, slots), where, slots)
    return totals
