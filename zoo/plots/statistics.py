"""The statistics of the curves: each line's seeds on one grid with a bootstrap interval of their mean
(:func:`learning_curves`, :func:`evaluation_curves`), final returns, steps to a threshold and late slopes
(:func:`final_table`), and the difference of two lines with its interval and verdict (:func:`comparisons`).

The bootstrap is scipy.stats.bootstrap's percentile method with a fixed seed, so that a table is reproducible.
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import stats

from sb3_maddpgk.common.checks import check_int
from zoo.plots.load import SOURCES, RunCurve
from zoo.references import gap_closed
from zoo.tables import markdown_table

References = Mapping[tuple[str, str], Mapping[str, Mapping[str, Any]]]
"""What :func:`zoo.references.load_references` returns: ``(env id, group) -> policy -> row``."""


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
        wanted = pairs if pairs is not None else [(a, b) for i, a in enumerate(lines) for b in list(lines)[i + 1 :]]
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
