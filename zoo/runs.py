"""The layout of a run's folder, and reading its files.

A run lives in ``<log folder>/<algo>/<run name>/`` (rl-baselines3-zoo's layout; without a run name,
``<env id>_<n>`` with the next free ``n``) and holds:

- ``monitor.csv``: one row per episode, Stable-Baselines3's monitor format (:data:`MONITOR_NAME`);
- ``config.yml``: algorithm, environment, seed, env_kwargs and the merged hyperparameters
  (:data:`CONFIG_NAME`, :func:`save_run_config`);
- ``<env id>.zip``: the trained model (:func:`model_name`), written atomically as the very last step,
  so a run is finished exactly when this file exists (:func:`is_finished`).
"""

from __future__ import annotations

import csv
import json
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from zoo.yaml_io import atomic_save_yaml, load_yaml

MONITOR_NAME = "monitor.csv"
"""Episode statistics of a run, in Stable-Baselines3's monitor format."""
EVALUATIONS_NAME = "evaluations.npz"
"""A run's deterministic evaluations (:class:`zoo.callbacks.EvalCallback`, SB3's format and more)."""
CONFIG_NAME = "config.yml"
"""The run's algorithm, environment, seed, env_kwargs and merged hyperparameters."""

_RUN_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+=-]*$")


def model_name(env_id: str) -> str:
    """File name of a run's trained model: ``<env id>.zip``."""
    return f"{env_id}.zip"


def is_finished(run_path: str | Path, env_id: str) -> bool:
    """Whether the run in ``run_path`` has written its model, i.e. trained to the end."""
    return (Path(run_path) / model_name(env_id)).is_file()


def kwargs_label(env_kwargs: Mapping[str, Any]) -> str:
    """A short name for environment arguments, by sorted key: ``{"N": 5}`` -> ``"N5"``,
    ``{"num_good": 2, "num_adversaries": 4}`` -> ``"num_adversaries4_num_good2"``, ``{}`` -> ``""``.

    Run names (``simple_spread_v4_N5_s0``) and hyperparameter variants (``simple_spread_v4_N5``) use it.
    """
    if not isinstance(env_kwargs, Mapping):
        raise TypeError(f"env_kwargs must be a mapping, got {env_kwargs!r}")
    parts = []
    for key in sorted(env_kwargs):
        value = env_kwargs[key]
        if isinstance(value, (Mapping, list, tuple)):
            raise ValueError(f"env_kwargs[{key!r}] = {value!r} has no short name: expected a scalar")
        parts.append(f"{key}{value}")
    return "_".join(parts)


def check_run_name(run_name: str) -> str:
    """Return ``run_name`` if it names one folder (letters, digits, ``_.+=-``), else raise ValueError."""
    if not isinstance(run_name, str) or not _RUN_NAME.match(run_name):
        raise ValueError(
            f"run name {run_name!r} must be one folder name: letters, digits and '_.+=-', "
            "starting with a letter or digit"
        )
    return run_name


def get_latest_run_id(log_path: str | Path, env_id: str) -> int:
    """The largest ``n`` of the folders ``<log_path>/<env_id>_<n>``, 0 if there are none (rl-zoo's rule)."""
    log_path = Path(log_path)
    if not log_path.is_dir():
        return 0
    ids = [0]
    for child in log_path.iterdir():
        head, sep, tail = child.name.rpartition("_")
        if sep and head == env_id and tail.isdigit() and child.is_dir():
            ids.append(int(tail))
    return max(ids)


def run_dir(log_folder: str | Path, algo: str, env_id: str, run_name: str | None = None, create: bool = False) -> Path:
    """Folder of a run: ``<log_folder>/<algo>/<run_name>``, or ``<log_folder>/<algo>/<env_id>_<n>``
    with the next free ``n`` (from 1) when ``run_name`` is None.

    :param create: create the folder; with ``run_name=None`` the id is then claimed atomically,
        so concurrent runs never share a folder
    """
    algo_path = Path(log_folder) / algo
    if run_name is not None:
        path = algo_path / check_run_name(run_name)
        if create:
            path.mkdir(parents=True, exist_ok=True)
        return path
    while True:
        path = algo_path / f"{env_id}_{get_latest_run_id(algo_path, env_id) + 1}"
        if not create:
            return path
        algo_path.mkdir(parents=True, exist_ok=True)
        try:
            path.mkdir()
        except FileExistsError:
            continue
        return path


def save_run_config(
    run_path: str | Path,
    algo: str,
    env_id: str,
    seed: int | None,
    env_kwargs: Mapping[str, Any] | None,
    hyperparams: Mapping[str, Any],
    **facts: Any,
) -> Path:
    """Write the run's ``config.yml``: ``algo``, ``env``, ``seed``, ``env_kwargs`` as asked for on the
    command line (what names the run's group in plots), the merged ``hyperparams`` and any further
    ``facts`` of the run (``zoo.train`` records ``critic_input_dims``, the critic input width of each group)."""
    config = {
        "algo": algo,
        "env": env_id,
        "seed": seed,
        "env_kwargs": dict(env_kwargs or {}),
        "hyperparams": dict(hyperparams),
        **facts,
    }
    return atomic_save_yaml(Path(run_path) / CONFIG_NAME, config)


def load_run_config(run_path: str | Path) -> dict[str, Any]:
    """What :func:`save_run_config` wrote, or ``{}`` when the run has no ``config.yml``."""
    path = Path(run_path) / CONFIG_NAME
    if not path.is_file():
        return {}
    data = load_yaml(path.read_text())
    if not isinstance(data, dict):
        raise ValueError(f"{path} must hold a mapping, got {data!r}")
    return data


def _read_monitor_file(path: Path) -> tuple[dict[str, Any], dict[str, list[str]]]:
    from stable_baselines3.common.monitor import LoadMonitorResultsError

    with open(path, newline="") as f:
        first = f.readline()
        if not first.startswith("#"):
            raise LoadMonitorResultsError(f"{path} is not a monitor file: its first line must be '#{{json header}}'")
        try:
            header = json.loads(first[1:])
        except json.JSONDecodeError as error:
            raise LoadMonitorResultsError(f"{path}: bad JSON header {first.strip()!r}: {error}") from error
        rows = list(csv.reader(f))
    if not rows:
        raise LoadMonitorResultsError(f"{path} has no column line (expected 'r,l,t,...')")
    names, body = rows[0], rows[1:]
    missing = {"r", "l", "t"} - set(names)
    if missing:
        raise LoadMonitorResultsError(f"{path} lacks the columns {sorted(missing)}; it has {names}")
    # A run still writing may have left its last line half-written.
    if body and len(body[-1]) != len(names):
        body = body[:-1]
    for number, row in enumerate(body, start=3):
        if len(row) != len(names):
            raise LoadMonitorResultsError(f"{path}:{number}: {len(row)} fields, expected {len(names)} ({names})")
    columns = {name: [row[i] for row in body] for i, name in enumerate(names)}
    return header, columns


def _column_array(values: list[str]) -> np.ndarray:
    try:
        return np.asarray(values, dtype=np.float64)
    except ValueError:
        return np.asarray(values, dtype=object)


def load_monitor(path: str | Path) -> dict[str, np.ndarray]:
    """Episodes of a Stable-Baselines3 monitor file, or of every ``*monitor.csv`` in a folder.

    The format is SB3's: a first line ``#{"t_start": ..., ...}``, then CSV with the columns ``r``
    (episode return), ``l`` (length), ``t`` (seconds since ``t_start``) and possibly more. As in
    :func:`stable_baselines3.common.monitor.load_results` (which needs pandas), episodes of several
    files are ordered by time and ``t`` counts from the earliest file's ``t_start``.

    :return: one array per column, ``r``, ``l``, ``t`` as float64 (other columns float64 where they parse)
    :raises LoadMonitorResultsError: no monitor file, or one not in the format
    """
    # Imported here: Stable-Baselines3 brings torch, which the sweep driver does not need.
    from stable_baselines3.common.monitor import LoadMonitorResultsError, get_monitor_files

    path = Path(path)
    files = [Path(p) for p in sorted(get_monitor_files(str(path)))] if path.is_dir() else [path]
    if not files or not files[0].is_file():
        raise LoadMonitorResultsError(
            f"No monitor file at {path} (expected a *{MONITOR_NAME} file or a folder of them)"
        )
    parts, starts = [], []
    for file in files:
        header, columns = _read_monitor_file(file)
        arrays = {name: _column_array(values) for name, values in columns.items()}
        starts.append(float(header.get("t_start", 0.0)))
        arrays["t"] = arrays["t"] + starts[-1]
        parts.append(arrays)
    names = [name for name in parts[0] if all(name in part for part in parts)]
    merged = {name: np.concatenate([part[name] for part in parts]) for name in names}
    merged["t"] = merged["t"] - min(starts)
    if len(parts) > 1:
        order = np.argsort(merged["t"], kind="stable")
        merged = {name: values[order] for name, values in merged.items()}
    return merged
