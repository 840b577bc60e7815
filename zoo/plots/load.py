"""Runs read into curves: a run's training episodes (``monitor.csv``, :func:`load_run`) or its deterministic
evaluations (``evaluations.npz``, :func:`load_evaluations`) as a :class:`RunCurve`, named by the environment,
group, seed and label its ``config.yml`` or its folder's name give it; :func:`find_runs` takes every run of
a log folder."""

from __future__ import annotations

import re
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from zoo.runs import EVALUATIONS_NAME, MONITOR_NAME, kwargs_label, load_monitor, load_run_config

X_AXES = {"steps": "environment steps", "episodes": "episodes", "time": "seconds"}
"""What the x axis may count, with its axis label."""

SOURCES = {"evaluations": "evaluation return", "training": "training episode return"}
"""What a curve may follow, with its y label: the deterministic evaluations or the training episodes."""


@dataclass
class RunCurve:
    """The episodes of one run: ``x`` at the end of each episode and the team return ``returns``."""

    algo: str
    env_id: str
    group: str
    seed: int | None
    x: np.ndarray
    returns: np.ndarray
    label: str = ""
    path: Path | None = None
    measure: str = "return"
    """What ``returns`` holds (:func:`load_evaluations`' ``measure``)."""

    def __post_init__(self) -> None:
        self.x = np.asarray(self.x, dtype=np.float64)
        self.returns = np.asarray(self.returns, dtype=np.float64)
        if self.x.shape != self.returns.shape or self.x.ndim != 1:
            raise ValueError(
                f"x and returns must be 1-d and of one length, got {self.x.shape} and {self.returns.shape}"
            )
        if np.any(np.diff(self.x) < 0):
            raise ValueError(f"x of the run {self.path or self.label} must not decrease")
        if not self.label:
            self.label = self.algo


def _seed_and_group(name: str, env_id: str) -> tuple[int | None, str | None]:
    match = re.fullmatch(rf"{re.escape(env_id)}(?:_(?P<group>.+?))?_s(?P<seed>\d+)", name)
    if match is None:
        return None, None
    return int(match["seed"]), match["group"] or ""


_ENV_IN_NAME = re.compile(r"(?P<env>[A-Za-z][A-Za-z0-9_]*?_v\d+)(?:_.*)?")


def _env_from_name(name: str) -> str | None:
    """The environment id a run name starts with (``simple_spread_v4_N3_s0`` -> ``simple_spread_v4``); ids of
    other mpe2 versions too, so that older runs still plot."""
    match = _ENV_IN_NAME.fullmatch(name)
    return match["env"] if match else None


def _k_label(k: Any) -> str:
    if isinstance(k, Mapping):
        return ",".join(f"{group}:{value}" for group, value in k.items())
    return str(k)


def _run_identity(path: Path, algo: str) -> tuple[str, str, int | None, str]:
    """The environment, group, seed and label of the run in ``path``, from its config.yml or its name."""
    config = load_run_config(path)
    env_id = config.get("env") or _env_from_name(path.name)
    if env_id is None:
        raise ValueError(
            f"cannot tell the environment of the run {path}: it has no config.yml and its name starts with no MPE id"
        )
    seed, group = _seed_and_group(path.name, env_id)
    if config.get("seed") is not None:
        seed = int(config["seed"])
    if "env_kwargs" in config:
        group = kwargs_label(config["env_kwargs"] or {})
    label = algo
    k = (config.get("hyperparams") or {}).get("k", "absent")
    if algo == "maddpgk" and k != "absent":
        label = f"{algo} (k={_k_label(k)})"
    return env_id, group or "", seed, label


def load_run(path: str | Path, algo: str, x: str = "steps") -> RunCurve:
    """The episodes of the run in ``path`` (a folder with ``monitor.csv``).

    :param x: ``"steps"`` (cumulative ``l``), ``"episodes"`` or ``"time"`` (``t``)
    :raises ValueError: the run's environment cannot be told
    """
    if x not in X_AXES:
        raise ValueError(f"x must be one of {list(X_AXES)}, got {x!r}")
    path = Path(path)
    data = load_monitor(path / MONITOR_NAME if (path / MONITOR_NAME).is_file() else path)
    env_id, group, seed, label = _run_identity(path, algo)
    returns = data["r"]
    if x == "steps":
        xs = np.cumsum(data["l"])
    elif x == "episodes":
        xs = np.arange(1, len(returns) + 1, dtype=np.float64)
    else:
        xs = data["t"]
    return RunCurve(algo, env_id, group, seed, xs, returns, label, path)


def evaluation_key(measure: str) -> str:
    """The ``evaluations.npz`` array of a measure: ``results`` for ``return`` (the team's), ``results_<group>``
    for ``return_<group>``, the metric's own name for a benchmark metric (``agent_success``)."""
    if measure == "return":
        return "results"
    if measure.startswith("return_"):
        return f"results_{measure[len('return_') :]}"
    return measure


def _measure_of(key: str) -> str | None:
    if key == "results":
        return "return"
    if key.startswith("results_"):
        return f"return_{key[len('results_') :]}"
    return None if key in ("timesteps", "ep_lengths") else key


def load_evaluations(path: str | Path, algo: str, measure: str = "return") -> RunCurve:
    """The deterministic evaluations of the run in ``path`` (a folder with ``evaluations.npz``): ``x`` the
    evaluation timesteps, ``returns`` the mean over each evaluation's episodes of ``measure`` (the team return,
    a group's ``return_<group>``, or a benchmark metric such as ``agent_success``; episodes where a metric is
    undefined, NaN, are left out of its mean).

    :raises ValueError: the run has no ``evaluations.npz`` or not that measure, its arrays are not of SB3's shapes
        or its timesteps do not increase
    """
    path = Path(path)
    file = path / EVALUATIONS_NAME
    if not file.is_file():
        raise ValueError(f"the run {path} has no {EVALUATIONS_NAME}: plot its training episodes (--source training)")
    with np.load(file) as data:
        if "timesteps" not in data or "results" not in data:
            raise ValueError(f"{file} must hold the arrays 'timesteps' and 'results', got {sorted(data.files)}")
        key = evaluation_key(measure)
        if key not in data:
            known = sorted(filter(None, (_measure_of(name) for name in data.files)))
            raise ValueError(f"{file} has no {measure!r} (no array {key!r}); its measures are {known}")
        timesteps, results = np.asarray(data["timesteps"], dtype=np.float64), np.asarray(data[key], dtype=np.float64)
    if timesteps.ndim != 1 or results.ndim != 2 or len(results) != len(timesteps):
        raise ValueError(
            f"{file}: results must be [n_evals, n_eval_episodes] with n_evals = len(timesteps), "
            f"got timesteps {timesteps.shape} and results {results.shape}"
        )
    if np.any(np.diff(timesteps) <= 0):
        raise ValueError(f"{file}: the evaluation timesteps must increase, got {timesteps.tolist()}")
    env_id, group, seed, label = _run_identity(path, algo)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # an evaluation where the metric is never defined
        means = np.nanmean(results, axis=1) if measure != "return" else results.mean(axis=1)
    return RunCurve(algo, env_id, group, seed, timesteps, means, label, path, measure)


def default_source(runs: Sequence[RunCurve], x: str = "steps") -> str:
    """``"evaluations"`` where the x axis counts steps and every run has an ``evaluations.npz``, else
    ``"training"``."""
    has_evaluations = all(run.path is not None and (run.path / EVALUATIONS_NAME).is_file() for run in runs)
    return "evaluations" if runs and x == "steps" and has_evaluations else "training"


def find_runs(
    log_folder: str | Path,
    algos: Sequence[str],
    envs: Sequence[str] | None = None,
    run_glob: str = "*",
    x: str = "steps",
) -> list[RunCurve]:
    """Every run under ``<log_folder>/<algo>/<run_glob>`` that has a monitor file, of the given envs."""
    runs = []
    for algo in algos:
        for path in sorted((Path(log_folder) / algo).glob(run_glob)):
            if path.is_dir() and any(path.glob(f"*{MONITOR_NAME}")):
                run = load_run(path, algo, x)
                if envs is None or run.env_id in envs:
                    runs.append(run)
    return runs
