"""What a reproduction costs before it runs: measured step rates, and CPU-hours per run from them.

A run's cost has two phases: ``learning_starts`` steps of uniformly random actions without updates
(the warm-up), then steps with the actors' actions and an update every ``train_freq`` steps, whose cost
dominates. :func:`calibrate` trains a model with a run's hyperparameters (one torch thread, as the runs
use) for a few thousand steps of each phase and times them; a :class:`StepRate` holds what it measured,
and the rates CSV (:data:`RATES_CSV`, :func:`read_rates`, :func:`write_rates`) keeps them, with when and
where they were measured. A run's rates are those of its :class:`RateKey`: the algorithm, the
environment's arguments and the hyperparameters a step's cost depends on (:data:`COST_SETTINGS`).

The estimate of a run (:func:`run_seconds`) is ``warm-up steps / warm-up rate + the other steps / update
rate``, on one core; it leaves out the runs' evaluations (:func:`eval_steps`: 100 episodes of a paper run's
50 000) and the start of their processes. :func:`wall_hours` schedules the runs in their order onto a
number of slots, each run on the first that is free, as the sweep does.
"""

from __future__ import annotations

import csv
import heapq
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from sb3_maddpgk.common.checks import check_int
from zoo.sweep import REPO_ROOT
from zoo.tables import write_csv
from zoo.yaml_io import to_yaml

RATES_CSV = REPO_ROOT / "docs" / "results" / "step_rates.csv"
"""The committed step rates, written by ``python -m zoo.reproduce ... --calibrate``."""

COST_SETTINGS = ("n_envs", "train_freq", "gradient_steps", "batch_size", "net_arch", "k")
"""The hyperparameters a step's cost depends on (``net_arch`` from ``policy_kwargs``)."""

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
    """Time both phases of a run with checked ``hyperparams`` in this process (set its torch threads first).

    The model learns ``max(warmup_steps, batch_size)`` steps with ``learning_starts`` there (random actions,
    no updates), then ``update_steps`` more with the run's updates, both rounded up to whole ``train_freq``.
    """
    from wrappers.mpe import make_mpe_env
    from zoo.algos import create_model, env_position_fn
    from zoo.benchmark.common import machine_line

    check_int("warmup_steps", warmup_steps)
    check_int("update_steps", update_steps)
    hyperparams = dict(hyperparams)
    warmup_steps = max(warmup_steps, hyperparams["batch_size"])
    train_freq = hyperparams["train_freq"]
    if isinstance(train_freq, int):
        # Whole rollouts, so that every warm-up step is random and every update is timed.
        warmup_steps = -(-warmup_steps // train_freq) * train_freq
        update_steps = -(-update_steps // train_freq) * train_freq
    hyperparams["learning_starts"] = warmup_steps
    measured = datetime.now(timezone.utc).isoformat(timespec="seconds")
    env = make_mpe_env(
        env_id,
        n_envs=hyperparams.get("n_envs", 1),
        seed=seed,
        position_fn=env_position_fn(hyperparams),
        **hyperparams.get("env_kwargs", {}),
    )
    try:
        model = create_model(algo, env, hyperparams, seed=seed)
        start = time.perf_counter()
        model.learn(warmup_steps)
        warmup_seconds, warmed = time.perf_counter() - start, model.num_timesteps
        start = time.perf_counter()
        model.learn(update_steps, reset_num_timesteps=False)
        update_seconds, updated = time.perf_counter() - start, model.num_timesteps - warmed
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
