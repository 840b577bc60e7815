"""Learning curves and final returns of zoo runs (``python -m zoo.plot``).

``--source`` picks what a curve follows: ``evaluations``, the deterministic evaluations on a held-out env
that each run's ``evaluations.npz`` holds (SB3's ``EvalCallback`` format, ``timesteps [n_evals]`` and
``results [n_evals, n_eval_episodes]``), or ``training``, the training episodes of its ``monitor.csv``. The
default is ``evaluations`` where every selected run has an ``evaluations.npz`` (and the x axis counts
steps), else ``training``; the y label says which. ``--panels both`` draws the evaluation curves in the top
row and the training curves beneath, the references in both.

With evaluations, a run's curve is the mean over its evaluation episodes at each evaluation timestep; the
seeds of a line are aggregated on the timesteps they all share (the mean and the bootstrap interval below),
the final return is the last shared evaluation and the steps to the threshold are read off that curve.

With training episodes, every run's ``monitor.csv`` gives the team return ``r`` of each episode and its
length ``l``; the x axis is the cumulative number of environment steps (or episodes, or seconds). Each run's episodes
are averaged in bins of a common grid, and each grid point gets the mean over seeds with a bootstrap
confidence interval (scipy.stats.bootstrap, percentile method, fixed seed). One subplot per
environment and environment arguments, one line per algorithm (and ``k``).

Example::

    python -m zoo.plot --log-folder logs --algos maddpgk maddpg --envs simple_spread_v4 \\
        --out docs/results/spread.png --csv docs/results/spread.csv --threshold -60 \\
        --references docs/results/references.csv --panels both

With ``--references`` (the CSV of ``python -m zoo.references``) each subplot whose environment and arguments
have references gets their returns as horizontal lines (no-op, random, the hand-coded reference), and the
final-return table the fraction of the gap from no-op to the reference each final return closes. The
references are deterministic returns on held-out evaluation seeds; a curve of training episodes carries the
exploration noise besides.

A run is ``<log folder>/<algo>/<run name>/`` with a ``monitor.csv`` (and, for evaluations, an
``evaluations.npz``). Its environment, seed and group (the label of the environment arguments it was
asked for, ``N5``) come from its ``config.yml``, else from a sweep's run name ``<env id>_<label>_s<seed>``.
"""

from __future__ import annotations

import argparse
import inspect
import io
import math
import re
import sys
import textwrap
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from scipy import stats

from sb3_maddpgk.common.checks import check_int
from wrappers.registry import RetiredEnvError, module_style_id
from zoo.config import zoo_env_id
from zoo.references import gap_closed, load_references
from zoo.tables import markdown_table, write_csv
from zoo.utils import EVALUATIONS_NAME, MONITOR_NAME, atomic_write_bytes, kwargs_label, load_monitor, load_run_config

X_AXES = {"steps": "environment steps", "episodes": "episodes", "time": "seconds"}
"""What the x axis may count, with its axis label."""

SOURCES = {"evaluations": "evaluation return", "training": "training episode return"}
"""What a curve may follow, with its y label: the deterministic evaluations or the training episodes."""


REFERENCE_STYLES = {"no-op": ":", "random": "-.", "reference": "--"}
"""Line style of each reference policy's return."""

References = Mapping[tuple[str, str], Mapping[str, Mapping[str, Any]]]
"""What :func:`zoo.references.load_references` returns: ``(env id, group) -> policy -> row``."""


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


@dataclass
class Curve:
    """One line of a plot: a group of runs (seeds) on a common grid.

    ``per_seed[s, j]`` is the mean return of seed ``s`` over the episodes that ended in bin ``j``
    (the last bin with episodes carried forward over empty ones); ``mean``, ``low``, ``high`` are
    the mean over seeds and its confidence interval at ``steps[j]``, the bin's right edge.
    ``finals[s]`` is the mean return of seed ``s`` over the last ``last`` fraction of the grid.
    A curve of evaluations (``source="evaluations"``, :func:`evaluation_curves`) has the shared evaluation
    timesteps as ``steps``, each seed's mean evaluation return there as ``per_seed`` and its last as ``finals``.
    """

    algo: str
    label: str
    env_id: str
    group: str
    steps: np.ndarray
    mean: np.ndarray
    low: np.ndarray
    high: np.ndarray
    per_seed: np.ndarray
    finals: np.ndarray
    seeds: list[int | None] = field(default_factory=list)
    source: str = "training"
    measure: str = "return"
    """What the curve follows: the team return, a group's (``return_<group>``) or a benchmark metric."""

    @property
    def n_seeds(self) -> int:
        return int(self.per_seed.shape[0])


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


def env_filter(value: str) -> str:
    """``type=`` of ``--envs``: the canonical id, or an id of another mpe2 version as written (older runs)."""
    try:
        return zoo_env_id(value)
    except RetiredEnvError:
        return module_style_id(value)
    except (TypeError, ValueError) as error:
        raise argparse.ArgumentTypeError(str(error)) from error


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
        return f"results_{measure[len('return_'):]}"
    return measure


def _measure_of(key: str) -> str | None:
    if key == "results":
        return "return"
    if key.startswith("results_"):
        return f"return_{key[len('results_'):]}"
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


def _bootstrap_rng(seed: int) -> dict[str, np.random.Generator]:
    """``stats.bootstrap``'s generator argument (scipy renamed ``random_state`` to ``rng`` in 1.15)."""
    key = "rng" if "rng" in inspect.signature(stats.bootstrap).parameters else "random_state"
    return {key: np.random.default_rng(seed)}


def _bootstrap(data: np.ndarray, confidence: float, n_resamples: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Percentile bootstrap interval of the mean over axis 0, column by column."""
    if data.shape[0] < 2:
        return data.mean(axis=0), data.mean(axis=0)
    result = stats.bootstrap(
        (data,),
        np.mean,
        axis=0,
        vectorized=True,
        confidence_level=confidence,
        n_resamples=n_resamples,
        method="percentile",
        **_bootstrap_rng(seed),
    )
    return result.confidence_interval.low, result.confidence_interval.high


def _binned(run: RunCurve, edges: np.ndarray) -> np.ndarray:
    inside = run.x <= edges[-1]
    index = np.clip(np.searchsorted(edges, run.x[inside], side="left") - 1, 0, len(edges) - 2)
    sums = np.bincount(index, weights=run.returns[inside], minlength=len(edges) - 1)
    counts = np.bincount(index, minlength=len(edges) - 1)
    means = np.full(len(edges) - 1, np.nan)
    np.divide(sums, counts, out=means, where=counts > 0)
    # An empty bin keeps the last episodes' mean: the policy has not been scored since.
    filled = np.where(counts > 0, np.arange(len(means)), -1)
    np.maximum.accumulate(filled, out=filled)
    return np.where(filled >= 0, means[np.maximum(filled, 0)], np.nan)


def _window_mean(run: RunCurve, start: float, end: float) -> float:
    inside = (run.x > start) & (run.x <= end)
    return float(run.returns[inside].mean()) if inside.any() else math.nan


def _lines(runs: Sequence[RunCurve]) -> list[tuple[tuple[str, str, str], list[RunCurve]]]:
    """Runs with points, grouped by (environment, group, label) in sorted order, each group's seeds ascending."""
    lines: dict[tuple[str, str, str], list[RunCurve]] = {}
    for run in runs:
        if len(run.x):
            lines.setdefault((run.env_id, run.group, run.label), []).append(run)
    return [
        (key, sorted(members, key=lambda run: (run.seed is None, run.seed or 0)))
        for key, members in sorted(lines.items())
    ]


def learning_curves(
    runs: Sequence[RunCurve],
    bins: int = 100,
    last: float = 0.1,
    confidence: float = 0.95,
    n_resamples: int = 2000,
    seed: int = 0,
) -> list[Curve]:
    """Group runs by (environment, group, label) and put each group's seeds on one grid.

    The grid has ``bins`` bins from 0 to the shortest seed's last episode, so every point has
    every seed.

    :param last: fraction of the grid whose episodes make a seed's final return
    :param confidence: of the bootstrap interval
    :param n_resamples: of the bootstrap
    :param seed: of the bootstrap's generator, so that a plot is reproducible
    """
    check_int("bins", bins)
    if not 0 < last <= 1:
        raise ValueError(f"last must be a fraction in (0, 1], got {last!r}")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence!r}")
    curves = []
    for (env_id, group, label), members in _lines(runs):
        end = min(run.x[-1] for run in members)
        edges = np.linspace(0.0, end, bins + 1)
        per_seed = np.stack([_binned(run, edges) for run in members])
        mean = per_seed.mean(axis=0)
        low, high = np.full_like(mean, np.nan), np.full_like(mean, np.nan)
        complete = ~np.isnan(per_seed).any(axis=0)
        if complete.any():
            low[complete], high[complete] = _bootstrap(per_seed[:, complete], confidence, n_resamples, seed)
        finals = np.array([_window_mean(run, end * (1 - last), end) for run in members])
        curves.append(
            Curve(
                members[0].algo,
                label,
                env_id,
                group,
                edges[1:],
                mean,
                low,
                high,
                per_seed,
                finals,
                [run.seed for run in members],
            )
        )
    return curves


def evaluation_curves(
    runs: Sequence[RunCurve],
    confidence: float = 0.95,
    n_resamples: int = 2000,
    seed: int = 0,
) -> list[Curve]:
    """Group runs of :func:`load_evaluations` by (environment, group, label) and put each group's seeds on the
    evaluation timesteps they all share (those of one schedule, or the common ones of runs that differ).

    A seed's final return is its evaluation at the last shared timestep.

    :param confidence: of the bootstrap interval
    :param n_resamples: of the bootstrap
    :param seed: of the bootstrap's generator, so that a plot is reproducible
    :raises ValueError: the seeds of a line share no evaluation timestep (naming the run that leaves none)
    """
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence!r}")
    curves = []
    for (env_id, group, label), members in _lines(runs):
        common = members[0].x
        for run in members[1:]:
            shared = np.intersect1d(common, run.x)
            if not len(shared):
                raise ValueError(
                    f"the run {run.path or run.seed} of {label} on {f'{env_id} {group}'.strip()} shares no evaluation "
                    f"timestep with the seeds before it: it has {run.x.tolist()}, they share {common.tolist()}"
                )
            common = shared
        per_seed = np.stack([run.returns[np.isin(run.x, common)] for run in members])
        low, high = _bootstrap(per_seed, confidence, n_resamples, seed)
        curves.append(
            Curve(
                members[0].algo,
                label,
                env_id,
                group,
                common,
                per_seed.mean(axis=0),
                np.asarray(low, dtype=np.float64),
                np.asarray(high, dtype=np.float64),
                per_seed,
                per_seed[:, -1].copy(),
                [run.seed for run in members],
                "evaluations",
                members[0].measure,
            )
        )
    return curves


def _median_difference_interval(
    a: np.ndarray, b: np.ndarray, confidence: float, n_resamples: int, seed: int
) -> tuple[float, float]:
    """Percentile bootstrap interval of ``median(a) - median(b)``, each side's seeds resampled apart; NaN unless
    every seed of both sides has a finite value (a seed that never reached the threshold has none) and each side
    has two."""
    if len(a) < 2 or len(b) < 2 or not (np.isfinite(a).all() and np.isfinite(b).all()):
        return math.nan, math.nan
    rng = np.random.default_rng(seed)
    ra = np.median(rng.choice(a, size=(n_resamples, len(a))), axis=1)
    rb = np.median(rng.choice(b, size=(n_resamples, len(b))), axis=1)
    tail = (1 - confidence) / 2 * 100
    low, high = np.percentile(ra - rb, [tail, 100 - tail])
    return float(low), float(high)


Thresholds = float | Mapping[tuple[str, str], float] | None
"""One threshold for every panel, one per ``(env id, group)``, or none."""


def _threshold_of(thresholds: Thresholds, env_id: str, group: str) -> float | None:
    if thresholds is None or isinstance(thresholds, (int, float)):
        return thresholds
    return thresholds.get((env_id, group))


def steps_to_threshold(curve: Curve, threshold: float) -> float | None:
    """The first grid step where the mean over seeds reaches ``threshold``, or None."""
    reached = np.flatnonzero(curve.mean >= threshold)
    return float(curve.steps[reached[0]]) if len(reached) else None


SLOPE_STEPS = 100_000
"""The unit of :func:`late_slope`: return per this many steps."""


def late_slope(
    curve: Curve, tail: float = 0.4, confidence: float = 0.95, n_resamples: int = 2000, seed: int = 0
) -> tuple[float, float, float]:
    """How much a curve still rises at its end: each seed's least-squares slope over the last ``tail`` of the steps
    (at least 3 points), in return per :data:`SLOPE_STEPS` steps; the mean over seeds and its bootstrap interval.
    NaN where fewer than 3 points lie in the tail."""
    if not 0 < tail <= 1:
        raise ValueError(f"tail must be a fraction in (0, 1], got {tail!r}")
    start = curve.steps[-1] - tail * (curve.steps[-1] - curve.steps[0])
    inside = curve.steps >= start
    if inside.sum() < 3:
        inside = np.zeros_like(inside)
        inside[-3:] = True
    if inside.sum() < 3:
        return math.nan, math.nan, math.nan
    x = curve.steps[inside] / SLOPE_STEPS
    y = curve.per_seed[:, inside]
    slopes = np.array([np.polyfit(x, row, 1)[0] for row in y if not np.isnan(row).any()])
    if not len(slopes):
        return math.nan, math.nan, math.nan
    low, high = _bootstrap(slopes[:, None], confidence, n_resamples, seed)
    return float(slopes.mean()), float(low[0]), float(high[0])


def final_table(
    curves: Sequence[Curve],
    threshold: Thresholds = None,
    confidence: float = 0.95,
    n_resamples: int = 2000,
    seed: int = 0,
    references: References | None = None,
) -> list[dict[str, Any]]:
    """One row per curve: final return (mean over seeds of each seed's final return, and its
    bootstrap interval) and, with a ``threshold`` (one for all, or one per ``(env id, group)``), the steps
    the mean curve takes to reach it (None: not reached).

    :param references: with the no-op and reference returns of a curve's environment and group, its row gets
        them as ``noop_return`` and ``reference_return`` and :func:`zoo.references.gap_closed` of its final
        return as ``gap_closed``
    """
    rows = []
    for curve in curves:
        finals = curve.finals[~np.isnan(curve.finals)]
        if len(finals):
            low, high = _bootstrap(finals[:, None], confidence, n_resamples, seed)
            final_mean, final_low, final_high = float(finals.mean()), float(low[0]), float(high[0])
        else:
            final_mean = final_low = final_high = math.nan
        row = {
            "env": curve.env_id,
            "group": curve.group,
            "algo": curve.algo,
            "label": curve.label,
            "n_seeds": curve.n_seeds,
            "final_mean": final_mean,
            "final_low": final_low,
            "final_high": final_high,
        }
        if curve.source == "evaluations":
            row["late_slope"], row["late_slope_low"], row["late_slope_high"] = late_slope(
                curve, confidence=confidence, n_resamples=n_resamples, seed=seed
            )
        own = _threshold_of(threshold, curve.env_id, curve.group)
        if own is not None:
            row["threshold"] = own
            row["steps_to_threshold"] = steps_to_threshold(curve, own)
        by_policy = (references or {}).get((curve.env_id, curve.group), {})
        if "no-op" in by_policy and "reference" in by_policy:
            noop, reference = by_policy["no-op"]["return_mean"], by_policy["reference"]["return_mean"]
            row["noop_return"], row["reference_return"] = noop, reference
            row["gap_closed"] = gap_closed(final_mean, noop, reference)
        rows.append(row)
    return rows


def final_markdown(
    rows: Sequence[Mapping[str, Any]], confidence: float = 0.95, x: str = "steps", source: str = "training"
) -> str:
    """The rows of :func:`final_table` as a Markdown table.

    :param source: what the curves follow (:data:`SOURCES`): the final return of evaluations is the last one
    """
    if source not in SOURCES:
        raise ValueError(f"source must be one of {list(SOURCES)}, got {source!r}")
    final = "final return" if source == "training" else "last evaluation"
    columns = ["env", "group", "algo", "seeds", f"{final} ({confidence:.0%} CI)"]
    thresholds = {row["threshold"] for row in rows if "threshold" in row}
    has_threshold = bool(thresholds)
    one_threshold = len(thresholds) == 1 and all("threshold" in row for row in rows)
    if has_threshold:
        columns.append(f"{x} to {next(iter(thresholds)):g}" if one_threshold else f"{x} to the threshold")
    has_gap = any("gap_closed" in row for row in rows)
    if has_gap:
        columns += ["no-op / reference", "gap closed"]
    has_slope = any(not math.isnan(row.get("late_slope", math.nan)) for row in rows)
    if has_slope:
        columns.append(f"slope, last 40% (per {SLOPE_STEPS // 1000}k steps)")
    cells = []
    for row in rows:
        line = [
            row["env"],
            row["group"] or "-",
            row["label"],
            str(row["n_seeds"]),
            f"{row['final_mean']:.2f} [{row['final_low']:.2f}, {row['final_high']:.2f}]",
        ]
        if has_threshold and "threshold" in row:
            reached = row.get("steps_to_threshold")
            cell = "not reached" if reached is None else f"{reached:g}"
            line.append(cell if one_threshold else f"{cell} (to {row['threshold']:.2f})")
        elif has_threshold:
            line.append("-")
        if has_gap and "gap_closed" in row:
            line += [f"{row['noop_return']:.2f} / {row['reference_return']:.2f}", f"{row['gap_closed']:.2f}"]
        elif has_gap:
            line += ["-", "-"]
        if has_slope:
            slope, low, high = (row.get(f"late_slope{end}", math.nan) for end in ("", "_low", "_high"))
            line.append("-" if math.isnan(slope) else f"{slope:+.2f} [{low:+.2f}, {high:+.2f}]")
        cells.append(dict(zip(columns, line)))
    return markdown_table(cells, columns)


def references_for(references: References, measure: str) -> dict[tuple[str, str], dict[str, dict[str, Any]]]:
    """``references`` with each policy's ``return_mean`` replaced by its ``<measure>_mean`` (policies without
    that measure dropped), so that the lines, the gap closed and the thresholds follow ``measure``."""
    if measure == "return":
        return {key: {policy: dict(row) for policy, row in by_policy.items()} for key, by_policy in references.items()}
    picked: dict[tuple[str, str], dict[str, dict[str, Any]]] = {}
    for key, by_policy in references.items():
        for policy, row in by_policy.items():
            value = row.get(f"{measure}_mean")
            if isinstance(value, (int, float)) and not math.isnan(value):
                picked.setdefault(key, {})[policy] = {**row, "return_mean": float(value)}
    return picked


def seed_steps_to_threshold(curve: Curve, threshold: float) -> np.ndarray:
    """Each seed's first grid step where its own curve reaches ``threshold`` (inf where it never does)."""
    reached = curve.per_seed >= threshold
    first = np.argmax(reached, axis=1)
    return np.where(reached.any(axis=1), curve.steps[first], np.inf)


def difference_interval(
    a: np.ndarray, b: np.ndarray, confidence: float, n_resamples: int, seed: int
) -> tuple[float, float]:
    """Percentile bootstrap interval of ``mean(a) - mean(b)``, the seeds of each side resampled apart."""
    if len(a) < 2 or len(b) < 2:
        return math.nan, math.nan
    result = stats.bootstrap(
        (a, b),
        lambda x, y, axis=-1: np.mean(x, axis=axis) - np.mean(y, axis=axis),
        vectorized=True,
        paired=False,
        confidence_level=confidence,
        n_resamples=n_resamples,
        method="percentile",
        **_bootstrap_rng(seed),
    )
    return float(result.confidence_interval.low), float(result.confidence_interval.high)


def difference_verdict(label_a: str, label_b: str, low: float, high: float) -> str:
    """What the interval ``[low, high]`` of ``a - b`` says: ``"<a> higher"``, ``"<b> higher"``, ``"not told
    apart"`` (it holds 0) or ``"too few seeds"`` (no interval)."""
    if math.isnan(low):
        return "too few seeds"
    if low > 0:
        return f"{label_a} higher"
    if high < 0:
        return f"{label_b} higher"
    return "not told apart"


def comparisons(
    curves: Sequence[Curve],
    pairs: Sequence[tuple[str, str]] | None = None,
    thresholds: Thresholds = None,
    confidence: float = 0.95,
    n_resamples: int = 2000,
    seed: int = 0,
) -> list[dict[str, Any]]:
    """Pairs of lines of one panel (environment and group): the difference of their final returns, ``a``
    minus ``b``, with a bootstrap interval (each side's seeds resampled apart), and, with a threshold, how
    many seeds of each reach it and their median steps to it (a seed that never does counts as infinitely
    late, so the median is infinite when half of them never do).

    :param pairs: ``(label a, label b)`` to compare (:attr:`Curve.label`, e.g. ``"MADDPG-K (k=2)"``); default:
        every pair of a panel's lines, in their order
    :param thresholds: one return for every panel or one per ``(env id, group)``
    """
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence!r}")
    panels: dict[tuple[str, str], dict[str, Curve]] = {}
    for curve in curves:
        panels.setdefault((curve.env_id, curve.group), {})[curve.label] = curve
    rows = []
    for (env_id, group), lines in panels.items():
        wanted = pairs if pairs is not None else [
            (a, b) for i, a in enumerate(lines) for b in list(lines)[i + 1 :]
        ]
        for label_a, label_b in wanted:
            if label_a not in lines or label_b not in lines:
                continue
            a, b = lines[label_a], lines[label_b]
            finals_a, finals_b = a.finals[~np.isnan(a.finals)], b.finals[~np.isnan(b.finals)]
            difference = float(finals_a.mean() - finals_b.mean()) if len(finals_a) and len(finals_b) else math.nan
            low, high = difference_interval(finals_a, finals_b, confidence, n_resamples, seed)
            verdict = difference_verdict(label_a, label_b, low, high)
            row: dict[str, Any] = {
                "env": env_id,
                "group": group,
                "a": label_a,
                "b": label_b,
                "n_seeds_a": len(finals_a),
                "n_seeds_b": len(finals_b),
                "final_a": float(finals_a.mean()) if len(finals_a) else math.nan,
                "final_b": float(finals_b.mean()) if len(finals_b) else math.nan,
                "difference": difference,
                "difference_low": low,
                "difference_high": high,
                "verdict": verdict,
            }
            threshold = _threshold_of(thresholds, env_id, group)
            if threshold is not None:
                steps_a, steps_b = seed_steps_to_threshold(a, threshold), seed_steps_to_threshold(b, threshold)
                steps_low, steps_high = _median_difference_interval(steps_a, steps_b, confidence, n_resamples, seed)
                row.update(
                    threshold=threshold,
                    reached_a=int(np.isfinite(steps_a).sum()),
                    reached_b=int(np.isfinite(steps_b).sum()),
                    median_steps_a=float(np.median(steps_a)),
                    median_steps_b=float(np.median(steps_b)),
                    median_steps_difference=float(np.median(steps_a) - np.median(steps_b))
                    if np.isfinite(steps_a).all() and np.isfinite(steps_b).all()
                    else math.nan,
                    median_steps_difference_low=steps_low,
                    median_steps_difference_high=steps_high,
                    mean_curve_steps_a=steps_to_threshold(a, threshold),
                    mean_curve_steps_b=steps_to_threshold(b, threshold),
                )
            rows.append(row)
    return rows


def _steps_cell(value: float | None) -> str:
    return "not reached" if value is None or not math.isfinite(value) else f"{value:g}"


def comparisons_markdown(rows: Sequence[Mapping[str, Any]], confidence: float = 0.95) -> str:
    """The rows of :func:`comparisons` as a Markdown table."""
    columns = ["env", "group", "a − b", "seeds", "final a / b", f"difference ({confidence:.0%} CI)", "verdict"]
    has_threshold = any("threshold" in row for row in rows)
    if has_threshold:
        columns += ["threshold", "seeds reaching it, a / b", "median steps to it, a / b", "a − b (95% CI)"]
    cells = []
    for row in rows:
        line = [
            row["env"],
            row["group"] or "-",
            f"{row['a']} − {row['b']}",
            f"{row['n_seeds_a']} / {row['n_seeds_b']}",
            f"{row['final_a']:.2f} / {row['final_b']:.2f}",
            f"{row['difference']:+.2f} [{row['difference_low']:+.2f}, {row['difference_high']:+.2f}]"
            if not math.isnan(row["difference_low"])
            else f"{row['difference']:+.2f} (no CI)",
            row["verdict"],
        ]
        if has_threshold and "threshold" in row:
            line += [
                f"{row['threshold']:.2f}",
                f"{row['reached_a']}/{row['n_seeds_a']} / {row['reached_b']}/{row['n_seeds_b']}",
                f"{_steps_cell(row['median_steps_a'])} / {_steps_cell(row['median_steps_b'])}",
                "-"
                if math.isnan(row["median_steps_difference_low"])
                else f"{row['median_steps_difference']:+g} [{row['median_steps_difference_low']:+g}, "
                f"{row['median_steps_difference_high']:+g}]",
            ]
        elif has_threshold:
            line += ["-", "-", "-", "-"]
        cells.append(dict(zip(columns, line)))
    return markdown_table(cells, columns)


def gap_thresholds(references: References, fraction: float) -> dict[tuple[str, str], float]:
    """Per ``(env id, group)`` with no-op and reference returns: the return ``fraction`` of the way from no-op
    to the reference (:func:`zoo.references.gap_closed` equal to ``fraction``)."""
    if not 0 < fraction <= 1:
        raise ValueError(f"the gap fraction must be in (0, 1], got {fraction!r}")
    thresholds = {}
    for key, by_policy in references.items():
        if "no-op" in by_policy and "reference" in by_policy:
            noop, reference = by_policy["no-op"]["return_mean"], by_policy["reference"]["return_mean"]
            thresholds[key] = noop + fraction * (reference - noop)
    return thresholds


CURVE_COLUMNS = ("algo", "label", "env", "group", "step", "mean", "low", "high", "n_seeds")


def curve_rows(curves: Sequence[Curve]) -> list[dict[str, Any]]:
    """The curves' points, one row each, with :data:`CURVE_COLUMNS`."""
    return [
        {
            "algo": curve.algo,
            "label": curve.label,
            "env": curve.env_id,
            "group": curve.group,
            "step": float(step),
            "mean": float(mean),
            "low": float(low),
            "high": float(high),
            "n_seeds": curve.n_seeds,
        }
        for curve in curves
        for step, mean, low, high in zip(curve.steps, curve.mean, curve.low, curve.high)
    ]


def plot_curves(
    curves: Sequence[Curve],
    out_png: str | Path,
    threshold: float | None = None,
    x: str = "steps",
    title: str | None = None,
    dpi: int = 120,
    panels: Sequence[tuple[str, str]] | None = None,
    ncols: int | None = None,
    references: References | None = None,
    below: Sequence[Curve] | None = None,
) -> Path:
    """Draw :func:`curves_figure` and write it as a PNG atomically."""
    figure = curves_figure(curves, threshold, x, title, panels, ncols, references, below)
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=dpi)
    return atomic_write_bytes(out_png, buffer.getvalue())


def curves_figure(
    curves: Sequence[Curve],
    threshold: float | None = None,
    x: str = "steps",
    title: str | None = None,
    panels: Sequence[tuple[str, str]] | None = None,
    ncols: int | None = None,
    references: References | None = None,
    below: Sequence[Curve] | None = None,
) -> Figure:
    """One subplot per (environment, group), one line and band per label; the y label says what the curves
    follow (:data:`SOURCES`).

    :param panels: the ``(env id, group)`` of the first subplots, in order (the others follow, sorted;
        default: every one, sorted)
    :param ncols: subplots per row (default: up to 3)
    :param references: the reference returns (:func:`zoo.references.load_references`), drawn as horizontal
        lines in the subplots of their environment and group
    :param below: more curves (the training episodes beneath the evaluations), drawn in rows of their own under
        those of ``curves``, subplot for subplot
    """
    if not curves:
        raise ValueError("no curves to plot: no run with episodes matched")
    blocks = [curves] if below is None else [curves, below]
    present = {(curve.env_id, curve.group) for block in blocks for curve in block}
    if panels is None:
        panels = sorted(present)
    else:
        panels = [panel for panel in panels if panel in present] + sorted(present - set(panels))
    labels = sorted({curve.label for block in blocks for curve in block})
    colors = {label: f"C{i % 10}" for i, label in enumerate(labels)}
    check_int("ncols", ncols, allow_none=True)
    ncols = min(ncols or 3, len(panels))
    nrows = math.ceil(len(panels) / ncols)
    # A Figure without pyplot draws headless (Agg) and leaves matplotlib's global state alone.
    figure = Figure(figsize=(5 * ncols, 3.6 * nrows * len(blocks)), layout="constrained")
    grid = figure.subplots(nrows * len(blocks), ncols, squeeze=False)
    for b, block in enumerate(blocks):
        axes = grid[b * nrows : (b + 1) * nrows].ravel()
        for ax, panel in zip(axes, panels):
            _draw_panel(ax, block, panel, colors, threshold, x, references)
        for ax in axes[len(panels) :]:
            ax.set_visible(False)
    if title:
        # About 10 characters an inch at the default size: a one-panel figure wraps a long title.
        figure.suptitle(textwrap.fill(title, width=max(40, 10 * 5 * ncols)))
    return figure


def _thousands(value: float, _position: int) -> str:
    """A steps axis' tick label: 150k, not 150000 (six-digit labels run into each other on a narrow panel)."""
    return f"{value / 1000:g}k" if value else "0"


def _draw_panel(
    ax: Any,
    curves: Sequence[Curve],
    panel: tuple[str, str],
    colors: Mapping[str, str],
    threshold: float | None,
    x: str,
    references: References | None,
) -> None:
    env_id, group = panel
    sources = set()
    for curve in curves:
        if (curve.env_id, curve.group) != panel:
            continue
        sources.add(curve.source)
        color = colors[curve.label]
        ax.plot(curve.steps, curve.mean, color=color, label=f"{curve.label} ({curve.n_seeds} seeds)")
        ax.fill_between(curve.steps, curve.low, curve.high, color=color, alpha=0.25, linewidth=0)
    if threshold is not None:
        ax.axhline(threshold, color="0.4", linestyle="--", linewidth=1)
    for policy, row in (references or {}).get(panel, {}).items():
        style = REFERENCE_STYLES.get(policy, "-")
        ax.axhline(row["return_mean"], color="0.2", linestyle=style, linewidth=1, label=f"{policy} (eval)")
    ax.set_title(f"{env_id} {group}".strip())
    ax.set_xlabel(X_AXES.get(x, x))
    if x == "steps":
        ax.xaxis.set_major_formatter(_thousands)
    measures = {curve.measure for curve in curves if (curve.env_id, curve.group) == panel} - {"return"}
    if measures:
        ax.set_ylabel(f"evaluation {' / '.join(sorted(measures))}")
    else:
        ax.set_ylabel(" / ".join(SOURCES.get(source, source) for source in sorted(sources)) or "team return")
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")


def plot_runs(
    runs: Sequence[RunCurve],
    out_png: str | Path,
    threshold: float | None = None,
    x: str = "steps",
    bins: int = 100,
    last: float = 0.1,
    confidence: float = 0.95,
    n_resamples: int = 2000,
    seed: int = 0,
    title: str | None = None,
    panels: Sequence[tuple[str, str]] | None = None,
    ncols: int | None = None,
    references: References | None = None,
) -> list[Curve]:
    """:func:`learning_curves` of ``runs`` drawn by :func:`plot_curves`; returns the curves."""
    curves = learning_curves(runs, bins=bins, last=last, confidence=confidence, n_resamples=n_resamples, seed=seed)
    plot_curves(
        curves, out_png, threshold=threshold, x=x, title=title, panels=panels, ncols=ncols, references=references
    )
    return curves


def make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m zoo.plot", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("-f", "--log-folder", default="logs")
    parser.add_argument("--algos", nargs="+", default=["maddpgk", "maddpg", "iddpg"])
    parser.add_argument("--envs", nargs="+", default=None, type=env_filter, help="environment ids (default: all found)")
    parser.add_argument("--run-glob", default="*", help="run folders to take, e.g. 'simple_spread_v4_N5_*'")
    parser.add_argument("--x", choices=list(X_AXES), default="steps")
    parser.add_argument(
        "--source",
        choices=list(SOURCES),
        default=None,
        help="what the curves and the final-return table follow (default: evaluations where every run has an "
        f"{EVALUATIONS_NAME} and --x is steps, else training)",
    )
    parser.add_argument(
        "--measure",
        default="return",
        help="with evaluations: what the curves follow: the team 'return' (default), a group's 'return_<group>' "
        "(return_agent, return_adversary) or a benchmark metric of evaluations.npz (agent_success, touches, ...)",
    )
    parser.add_argument(
        "--panels",
        choices=["one", "both"],
        default="one",
        help="both: the evaluation curves in the top row, the training curves beneath",
    )
    parser.add_argument("--bins", type=int, default=100, help="points of the common grid")
    parser.add_argument(
        "--last", type=float, default=0.1, help="fraction of the grid that makes the final return of training episodes"
    )
    parser.add_argument("--threshold", type=float, default=None, help="return whose first crossing is reported")
    parser.add_argument(
        "--threshold-gap",
        type=float,
        default=None,
        help="instead of --threshold: per panel, the return this fraction of the way from no-op to the reference "
        "(needs --references)",
    )
    parser.add_argument(
        "--compare",
        action="store_true",
        help="also compare every pair of lines of a panel: the difference of final returns with its bootstrap CI "
        "and the seeds' steps to the threshold (written to <--csv stem>_compare.csv)",
    )
    parser.add_argument("--confidence", type=float, default=0.95)
    parser.add_argument("--n-resamples", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=0, help="of the bootstrap")
    parser.add_argument("--title", default=None)
    parser.add_argument(
        "--references",
        default=None,
        help="reference returns to draw and to measure the gap closed against (python -m zoo.references's CSV)",
    )
    parser.add_argument("--out", required=True, help="the PNG to write")
    parser.add_argument("--csv", default=None, help="the curves' points as CSV")
    parser.add_argument(
        "--table-csv", default=None, help="the final-return table as CSV (default: <--csv stem>_final.csv)"
    )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = make_parser()
    args = parser.parse_args(argv)
    try:
        references = references_for(load_references(args.references), args.measure) if args.references else None
    except (OSError, ValueError) as error:
        parser.error(f"--references: {error}")
    if args.threshold_gap is not None:
        if args.threshold is not None:
            parser.error("give --threshold or --threshold-gap, not both")
        if references is None:
            parser.error("--threshold-gap needs --references (the no-op and reference returns)")
        try:
            thresholds: Thresholds = gap_thresholds(references, args.threshold_gap)
        except ValueError as error:
            parser.error(f"--threshold-gap: {error}")
    else:
        thresholds = args.threshold
    runs = find_runs(args.log_folder, args.algos, args.envs, args.run_glob, args.x)
    if not runs:
        print(f"no runs with a {MONITOR_NAME} under {args.log_folder}/{{{','.join(args.algos)}}}/{args.run_glob}")
        return 1
    source = args.source or default_source(runs, args.x)
    if args.measure != "return" and (source != "evaluations" or args.panels == "both"):
        parser.error(
            f"--measure {args.measure}: only the evaluations record it; use --source evaluations and --panels one"
        )
    if (source == "evaluations" or args.panels == "both") and args.x != "steps":
        parser.error(
            f"--x {args.x}: evaluations are at timesteps, so --source evaluations and --panels both need --x steps"
        )
    try:
        evaluations = (
            [load_evaluations(run.path, run.algo, args.measure) for run in runs]
            if source == "evaluations" or args.panels == "both"
            else []
        )
        evaluated = evaluation_curves(evaluations, args.confidence, args.n_resamples, args.seed)
    except ValueError as error:
        parser.error(str(error))
    trained = []
    if source == "training" or args.panels == "both":
        trained = learning_curves(runs, args.bins, args.last, args.confidence, args.n_resamples, args.seed)
    curves = evaluated if source == "evaluations" else trained
    drawn, below = (evaluated, trained) if args.panels == "both" else (curves, None)
    plot_curves(drawn, args.out, args.threshold, args.x, args.title, references=references, below=below)
    rows = final_table(curves, thresholds, args.confidence, args.n_resamples, args.seed, references)
    print(final_markdown(rows, args.confidence, args.x, source))
    compared = []
    if args.compare:
        compared = comparisons(curves, None, thresholds, args.confidence, args.n_resamples, args.seed)
    if compared:
        print("\n" + comparisons_markdown(compared, args.confidence))
    print(f"plot: {args.out}")
    if args.csv:
        write_csv(args.csv, curve_rows(curves), CURVE_COLUMNS)
        table_csv = args.table_csv or str(Path(args.csv).with_name(f"{Path(args.csv).stem}_final.csv"))
        print(f"curves: {args.csv}")
        if compared:
            compare_csv = Path(args.csv).with_name(f"{Path(args.csv).stem}_compare.csv")
            write_csv(compare_csv, compared)
            print(f"comparisons: {compare_csv}")
    else:
        table_csv = args.table_csv
    if table_csv:
        write_csv(table_csv, rows)
        print(f"table: {table_csv}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
