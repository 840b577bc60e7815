"""What the zoo's scripts share: atomic file writes, the layout of a run's folder, monitor files.

A run lives in ``<log folder>/<algo>/<run name>/`` (rl-baselines3-zoo's layout; without a run name,
``<env id>_<n>`` with the next free ``n``) and holds:

- ``monitor.csv``: one row per episode, Stable-Baselines3's monitor format (:data:`MONITOR_NAME`);
- ``config.yml``: algorithm, environment, seed, env_kwargs and the merged hyperparameters
  (:data:`CONFIG_NAME`, :func:`save_run_config`);
- ``<env id>.zip``: the trained model (:func:`model_name`), written atomically as the very last step,
  so a run is finished exactly when this file exists (:func:`is_finished`).
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import re
import signal
import sys
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from sb3_maddpgk.common.checks import check_int
from sb3_maddpgk.common.save_util import atomic_write

MONITOR_NAME = "monitor.csv"
"""Episode statistics of a run, in Stable-Baselines3's monitor format."""
EVALUATIONS_NAME = "evaluations.npz"
"""A run's deterministic evaluations (:class:`zoo.callbacks.EvalCallback`, SB3's format and more)."""
CONFIG_NAME = "config.yml"
"""The run's algorithm, environment, seed, env_kwargs and merged hyperparameters."""

EXIT_INTERRUPTED = 130
"""Exit status of a run or a study stopped by Ctrl-C or SIGTERM (128 + SIGINT, as shells report Ctrl-C)."""
EXIT_FAILED = 1
"""Exit status of a run that stopped on an error (a non-finite loss, an env worker that died)."""

_RUN_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+=-]*$")


def check_ints(name: str, values: Any, minimum: int = 0) -> list[int]:
    """``values`` as a list if it is a non-empty list of distinct integers ``>= minimum`` (seeds, sizes).

    :raises ValueError: naming ``name``, the offending value and what was expected
    """
    if isinstance(values, (str, bytes)) or not isinstance(values, Sequence) or not values:
        raise ValueError(f"{name} must be a non-empty list of integers, got {values!r}")
    for value in values:
        try:
            check_int(name, value, minimum)
        except ValueError:
            raise ValueError(f"{name} must be integers >= {minimum}, got {value!r} in {list(values)}") from None
    if len(set(values)) != len(values):
        raise ValueError(f"{name} repeats a value: {list(values)}")
    return [int(value) for value in values]


def model_name(env_id: str) -> str:
    """File name of a run's trained model: ``<env id>.zip``."""
    return f"{env_id}.zip"


def is_finished(run_path: str | Path, env_id: str) -> bool:
    """Whether the run in ``run_path`` has written its model, i.e. trained to the end."""
    return (Path(run_path) / model_name(env_id)).is_file()


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically, flushed to disk first (:func:`sb3_maddpgk.common.save_util.atomic_write`:
    readers see the old file or the whole new one; missing folders are created)."""
    return atomic_write(path, lambda file: file.write(data))


def atomic_write_text(path: str | Path, text: str, encoding: str = "utf-8") -> Path:
    """:func:`atomic_write_bytes` for text."""
    return atomic_write_bytes(path, text.encode(encoding))


_YAML12_FLOAT = re.compile(
    r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
    |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
    |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
    |[-+]?\.(?:inf|Inf|INF)
    |\.(?:nan|NaN|NAN))$""",
    re.X,
)


class _Loader(yaml.SafeLoader):
    """Safe YAML that reads ``1e-3`` as a float, as YAML 1.2 does (PyYAML alone reads a string), refuses a
    key given twice in one mapping (PyYAML alone keeps the last) and reports a tag that cannot build its
    value (``!!int x``, the date ``2020-13-45``) as a YAML error at its place."""

    def construct_object(self, node: yaml.Node, deep: bool = False) -> Any:
        try:
            return super().construct_object(node, deep)
        except (ValueError, TypeError, OverflowError) as error:
            raise yaml.constructor.ConstructorError(
                None, None, f"cannot build {node.tag.rpartition(':')[2]} {node.value!r}: {error}", node.start_mark
            ) from error

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        seen: set[Any] = set()
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue  # '<<' merges another mapping in, whose keys these may override
            key = self.construct_object(key_node, deep=True)
            try:
                duplicate = key in seen
            except TypeError:  # an unhashable key: SafeLoader's error to report
                continue
            if duplicate:
                raise yaml.constructor.ConstructorError(
                    "while constructing a mapping", node.start_mark, f"found the key {key!r} twice", key_node.start_mark
                )
            seen.add(key)
        return super().construct_mapping(node, deep)


class _Dumper(yaml.SafeDumper):
    """Safe YAML that quotes the strings :class:`_Loader` reads as floats, writes tuples as lists and
    classes as the zoo's files name them (see :func:`_class_name`)."""


def _class_name(cls: type) -> str:
    """torch classes by name (``ReLU``, ``Adam``: the zoo's names), others by import path."""
    if cls.__module__.split(".")[0] == "torch":
        return cls.__name__
    return f"{cls.__module__}.{cls.__qualname__}"


_Loader.add_implicit_resolver("tag:yaml.org,2002:float", _YAML12_FLOAT, list("-+0123456789."))
_Dumper.add_implicit_resolver("tag:yaml.org,2002:float", _YAML12_FLOAT, list("-+0123456789."))
_Dumper.add_representer(tuple, lambda dumper, data: dumper.represent_list(list(data)))
_Dumper.add_multi_representer(type, lambda dumper, data: dumper.represent_str(_class_name(data)))
_Dumper.add_multi_representer(np.generic, lambda dumper, data: dumper.represent_data(data.item()))


def load_yaml(text: str) -> Any:
    """Parse YAML text safely (it can build no Python objects), reading ``1e-3`` as a number.

    :raises yaml.YAMLError: text that is not YAML, a key given twice in one mapping, a value its tag cannot
        build, nesting deeper than Python's recursion limit (see :func:`yaml_error_line` for a message)
    """
    try:
        return yaml.load(text, Loader=_Loader)
    except RecursionError:
        raise yaml.YAMLError("nested too deeply to read") from None


def yaml_error_line(error: yaml.YAMLError) -> str:
    """A YAML error in one line, with its place: ``while parsing a flow sequence: expected ',' or ']', but got
    '<stream end>' (line 1, column 6)``; PyYAML's own spans several, with the offending text drawn."""
    if isinstance(error, yaml.MarkedYAMLError):
        parts = [part for part in (error.context, error.problem) if part]
        mark = error.problem_mark or error.context_mark
        place = f" (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else ""
        return ": ".join(parts) + place
    return " ".join(str(error).split())


def to_yaml(data: Any, flow: bool = False) -> str:
    """``data`` as YAML that :func:`load_yaml` reads back, keys in their order, classes by name.

    Checked hyperparameters written so load again as they were (``activation_fn: ReLU``).

    :param flow: one line (``{net_arch: [64, 64]}``, ``0.001``) instead of block style
    """
    if not flow:
        return yaml.dump(data, Dumper=_Dumper, sort_keys=False, default_flow_style=False)
    text = yaml.dump(data, Dumper=_Dumper, sort_keys=False, default_flow_style=True, width=math.inf).strip()
    # A lone scalar is written as a document, "0.001\n...".
    return text[: -len("\n...")] if text.endswith("\n...") else text


def atomic_save_yaml(path: str | Path, data: Any) -> Path:
    """Write ``data`` as YAML (see :func:`to_yaml`) atomically."""
    return atomic_write_text(path, to_yaml(data))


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


def _raise_keyboard_interrupt(signum, frame):
    raise KeyboardInterrupt(f"signal {signum}")


@contextlib.contextmanager
def stop_on_signal(request_stop: Callable[[], None]) -> Iterator[None]:
    """Within the block, the first Ctrl-C or SIGTERM (a sweep stopping its runs, a cluster's time limit) calls
    ``request_stop`` (``MADDPGK.request_stop``: training stops where it can be continued exactly, once the
    current rollout's updates are done); a second one raises ``KeyboardInterrupt`` at once.

    Outside the main thread signals cannot be handled: there Ctrl-C raises ``KeyboardInterrupt`` as usual.
    """
    signals = (signal.SIGINT, signal.SIGTERM)
    asked = []

    def handler(signum, frame):
        if asked:
            raise KeyboardInterrupt(f"signal {signum}")
        asked.append(signum)
        request_stop()
        print(
            f"{signal.Signals(signum).name}: stopping after the current rollout's updates "
            "(again to stop at once, without an exact resume)",
            file=sys.stderr,
            flush=True,
        )

    previous = {}
    try:
        for signum in signals:
            previous[signum] = signal.signal(signum, handler)
    except ValueError:  # not the main thread
        pass
    try:
        yield
    finally:
        for signum, old in previous.items():
            signal.signal(signum, old)


@contextlib.contextmanager
def sigterm_as_keyboard_interrupt() -> Iterator[None]:
    """Within the block SIGTERM (a sweep stopping its runs, a cluster's time limit) raises
    ``KeyboardInterrupt`` as Ctrl-C does, so one ``except`` saves what a stop must not lose.

    Outside the main thread signals cannot be handled: there only Ctrl-C stops the block.
    """
    previous = None
    with contextlib.suppress(ValueError):
        previous = signal.signal(signal.SIGTERM, _raise_keyboard_interrupt)
    try:
        yield
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
