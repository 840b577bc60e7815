"""A reproduction's figure files, from the runs of its plan: :func:`figure_results` computes the curves and
tables (the learning curves, the last evaluations and the comparisons of the lines, each measure's of a
competitive figure, the runs table of :func:`run_rows`), and :func:`write_figure` draws and writes them, with the
figure's cross-play and the Markdown page that holds them all (the files :mod:`zoo.reproduce` lists)."""

from __future__ import annotations

import io
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sb3_maddpgk.common.save_util import atomic_write_text
from zoo import crossplay, sweep
from zoo.figure_plan import MAX_CYCLES, Plan, Variant, line_pairs, shown_run_dir
from zoo.plots import drawing, load, statistics
from zoo.references import load_references
from zoo.runs import MONITOR_NAME, load_run_config
from zoo.tables import columns_of, dims_label, markdown_table, write_csv
from zoo.yaml_io import to_yaml

REFERENCES_CSV = Path(__file__).resolve().parents[1] / "docs" / "results" / "references.csv"
"""The no-op, random and hand-coded returns of ``python -m zoo.references`` (where this is a source checkout)."""


THRESHOLD_GAP = 0.25
"""The steps-to-threshold comparison's threshold: this fraction of the way from no-op to the reference."""


def _settings_file(variant: Variant) -> str:
    """Where a line's hyperparameters come from (:func:`zoo.config.hyperparams_path`), from the repository
    root where it lies there."""
    from zoo.config import hyperparams_path

    path = hyperparams_path(variant.algo, variant.conf_file).resolve()
    return str(path.relative_to(sweep.REPO_ROOT)) if path.is_relative_to(sweep.REPO_ROOT) else str(path)


def _evaluation_summary(path: Path) -> dict[str, float]:
    """The last evaluation of a run: mean return and the mean of each benchmark metric."""
    file = path / "evaluations.npz"
    if not file.is_file():
        return {}
    with np.load(file) as data:
        if "results" not in data or len(data["timesteps"]) == 0:
            return {}
        summary = {"eval_steps": int(data["timesteps"][-1]), "eval_return": float(np.mean(data["results"][-1]))}
        for key in data.files:
            if key not in ("timesteps", "results", "ep_lengths") and data[key].ndim == 2 and len(data[key]):
                # A group's returns are results_<group>; the other arrays are benchmark metrics.
                name = f"return_{key[len('results_') :]}" if key.startswith("results_") else key
                summary[f"eval_{name}"] = float(np.nanmean(data[key][-1]))
    return summary


def run_rows(planned: Plan, last: float = 0.1) -> list[dict[str, Any]]:
    """One row per run of the plan: what it was, its critic input width, its training time (``t`` of its
    monitor's last episode), its final training return (mean of the last ``last`` of its steps) and its
    last evaluation."""
    rows = []
    for run in planned.runs:
        config = load_run_config(run.path)
        row: dict[str, Any] = {
            "algo": run.algo,
            **({"line": planned.labels[run.path]} if run.path in planned.labels else {}),
            "env": run.env_id,
            "N": run.env_kwargs.get("N", (config.get("env_kwargs") or {}).get("N", "")),
            "observations": planned.observations[run.path],
            "env_kwargs": to_yaml(run.env_kwargs, flow=True),
            "seed": run.seed,
            "n_agents": config.get("n_agents", ""),
            "critic_input_dims": dims_label(config.get("critic_input_dims")),
            "finished": run.finished,
        }
        final = seconds = math.nan
        if (run.path / MONITOR_NAME).is_file():
            curve = load.load_run(run.path, run.algo)
            if len(curve.x):
                inside = curve.x > curve.x[-1] * (1 - last)
                final = float(curve.returns[inside].mean())
                seconds = float(load.load_run(run.path, run.algo, x="time").x[-1])
        row["train_seconds"] = seconds
        row["final_train_return"] = final
        row.update(_evaluation_summary(run.path))
        row["run_dir"] = shown_run_dir(run.path, planned.folder)
        rows.append(row)
    return rows


def critic_size_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """Critic input width per algorithm, N and observation kind (one line each, from the runs' configs)."""
    seen: dict[tuple, dict[str, Any]] = {}
    for row in rows:
        if row["critic_input_dims"]:
            key = (row["observations"], row["N"], row["algo"])
            seen.setdefault(key, {k: row[k] for k in ("observations", "N", "algo", "n_agents", "critic_input_dims")})
    return markdown_table(
        [seen[key] for key in sorted(seen, key=str)], ("observations", "N", "algo", "n_agents", "critic_input_dims")
    )


def _panel_order(curve: load.RunCurve) -> tuple[bool, int]:
    bounded = curve.group.endswith("bounded obs")
    n = curve.group.split(" ")[0]
    return bounded, int(n[1:]) if n.startswith("N") and n[1:].isdigit() else 0


def panel_references(planned: Plan, references: statistics.References) -> dict[tuple[str, str], Mapping[str, Any]]:
    """The references of each panel of the plan (``"N5"`` and ``"N5 bounded obs"``: the same world, so the same
    returns; a figure of one size: the YAML's)."""
    panels = {}
    env_id = planned.figure.env_id
    for run in planned.runs:
        group = _panel_group(run, planned)
        n = run.env_kwargs.get("N")
        found = references.get((env_id, "" if n is None else f"N{n}"))
        if found:
            panels[(env_id, group)] = found
    return panels


def _panel_group(run: sweep.Run, planned: Plan) -> str:
    n = run.env_kwargs.get("N")
    bounded = planned.observations[run.path] == "bounded"
    return " ".join(part for part in ("" if n is None else f"N{n}", "bounded obs" if bounded else "") if part)


@dataclass
class MeasureResults:
    """One measure of :attr:`FigureSpec.measures` from the evaluations: its curves, the references' values of it,
    and its final and comparison rows."""

    curves: list[statistics.Curve]
    references: dict[tuple[str, str], dict[str, dict[str, Any]]]
    table: list[dict[str, Any]]
    comparison: list[dict[str, Any]]


@dataclass
class FigureResults:
    """A figure's curves and tables as data, computed from its plan's runs (:func:`figure_results`), for
    :func:`write_figure` to draw and write."""

    planned: Plan
    source: str
    """What the curves follow: ``"evaluations"`` where every run has them, else ``"training"``."""
    groups_of: dict[Path, str]
    """Run folder -> its panel (``"N5"``, ``"N5 bounded obs"``)."""
    labels_of: dict[Path, str]
    """Run folder (of a run with episodes) -> its line's label."""
    references: dict[tuple[str, str], Mapping[str, Any]]
    """The references of each panel (:func:`panel_references`; empty: none)."""
    thresholds: statistics.Thresholds
    panels: list[tuple[str, str]]
    """The panels in order: one row per observation kind, one column per N."""
    ncols: int
    curves: list[statistics.Curve]
    below: list[statistics.Curve] | None
    """The training curves beneath evaluation curves (None: the curves are the training episodes')."""
    table: list[dict[str, Any]]
    """The final rows (:func:`zoo.plots.statistics.final_table`)."""
    pairs: list[tuple[str, str]]
    compared: list[dict[str, Any]]
    """The comparison rows of ``pairs`` (:func:`zoo.plots.statistics.comparisons`)."""
    measures: dict[str, MeasureResults]
    rows: list[dict[str, Any]]
    """The runs table (:func:`run_rows`)."""
    columns: list[str]

    @property
    def evaluated(self) -> bool:
        return self.source == "evaluations"


def figure_results(
    planned: Plan, references: str | Path | None = REFERENCES_CSV, threshold_gap: float = THRESHOLD_GAP
) -> FigureResults:
    """The curves and tables of the plan's runs that have episodes; nothing is written.

    :param references: the CSV of ``python -m zoo.references`` (None, or a path that does not exist: no reference
        lines, gap closed or threshold)
    :param threshold_gap: the steps-to-threshold comparison's threshold, as a fraction of the gap from no-op to the
        reference
    :raises ValueError: no run has episodes yet
    """
    name = planned.figure.name
    with_monitor = [run for run in planned.runs if (run.path / MONITOR_NAME).is_file()]
    if not with_monitor:
        raise ValueError(f"no run of the {name} figure has episodes yet under {planned.runs[0].path.parents[1]}")
    groups_of = {run.path: _panel_group(run, planned) for run in planned.runs}
    trained = [load.load_run(run.path, run.algo) for run in with_monitor]
    source = load.default_source(trained)
    evaluated = [load.load_evaluations(run.path, run.algo) for run in with_monitor] if source == "evaluations" else []
    _name_lines(planned, groups_of, (*trained, *evaluated))
    known = load_references(references) if references is not None and Path(references).is_file() else {}
    by_panel = panel_references(planned, known)
    thresholds = statistics.gap_thresholds(by_panel, threshold_gap) if by_panel else None
    if planned.figure.goal:
        goals = {run.env_kwargs.get("N"): run for run in planned.runs}
        thresholds = {
            (planned.figure.env_id, groups_of[run.path]): planned.figure.goal[n]
            for n, run in goals.items()
            if n in planned.figure.goal
        }
    # One row per observation kind, one column per N.
    groups = list(dict.fromkeys(curve.group for curve in sorted(trained, key=_panel_order)))
    sizes = {group.split(" ")[0] for group in groups}
    training_curves = statistics.learning_curves(trained)
    curves = statistics.evaluation_curves(evaluated) if evaluated else training_curves
    pairs = line_pairs(planned, curves)
    rows = run_rows(planned)
    return FigureResults(
        planned,
        source,
        groups_of,
        {curve.path: curve.label for curve in trained},
        by_panel,
        thresholds,
        [(planned.figure.env_id, group) for group in groups],
        max(2, len(sizes)),
        curves,
        training_curves if evaluated else None,
        statistics.final_table(curves, thresholds, references=by_panel or None),
        pairs,
        statistics.comparisons(curves, pairs, thresholds),
        _measure_results(planned, with_monitor, groups_of, by_panel, threshold_gap) if evaluated else {},
        rows,
        columns_of(rows),
    )


def _name_lines(planned: Plan, groups_of: Mapping[Path, str], curves: Sequence[load.RunCurve]) -> None:
    """Title each run's panel ``"N5"`` or ``"N5 bounded obs"`` rather than by every environment argument, and
    label its line by its variant where it has one."""
    for curve in curves:
        curve.group = groups_of[curve.path]
        curve.label = planned.labels.get(curve.path, curve.label)


def _measure_results(
    planned: Plan,
    runs: Sequence[sweep.Run],
    groups_of: Mapping[Path, str],
    references: statistics.References,
    threshold_gap: float,
) -> dict[str, MeasureResults]:
    """The figure's :attr:`FigureSpec.measures` from the evaluations, those the runs were evaluated with."""
    measures = {}
    for measure in planned.figure.measures:
        try:
            loaded = [load.load_evaluations(run.path, run.algo, measure) for run in runs]
        except ValueError:
            continue  # runs evaluated without this measure (an env without benchmark data)
        _name_lines(planned, groups_of, loaded)
        curves = statistics.evaluation_curves(loaded)
        mine = statistics.references_for(references, measure)
        thresholds = statistics.gap_thresholds(mine, threshold_gap) if mine else None
        table = statistics.final_table(curves, thresholds, references=mine or None)
        comparison = statistics.comparisons(curves, line_pairs(planned, curves), thresholds)
        measures[measure] = MeasureResults(curves, mine, table, comparison)
    return measures


def write_figure(
    planned: Plan,
    out: str | Path,
    command: str = "",
    machine: str = "",
    references: str | Path | None = REFERENCES_CSV,
    threshold_gap: float = THRESHOLD_GAP,
) -> dict[str, Path]:
    """Plot the plan's finished runs and write the figure's files (those :mod:`zoo.reproduce` lists): the
    :func:`figure_results`, drawn and written.

    :param references: the CSV of ``python -m zoo.references`` (None, or a path that does not exist: no reference
        lines, gap closed or threshold)
    :param threshold_gap: the steps-to-threshold comparison's threshold, as a fraction of the gap from no-op to the
        reference
    """
    out = Path(out)
    results = figure_results(planned, references, threshold_gap)
    name = planned.figure.name
    files = {
        "png": out / f"{name}.png",
        "csv": out / f"{name}.csv",
        "final": out / f"{name}_final.csv",
        "compare": out / f"{name}_compare.csv",
        "runs": out / f"{name}_runs.csv",
        "md": out / f"{name}.md",
    }
    drawing.plot_curves(
        results.curves,
        files["png"],
        title=f"{planned.figure.title} ({planned.budget.name} budget)",
        panels=results.panels,
        ncols=results.ncols,
        references=results.references or None,
        below=results.below,
    )
    write_csv(files["csv"], statistics.curve_rows(results.curves), statistics.CURVE_COLUMNS)
    write_csv(files["final"], results.table)
    write_csv(files["compare"], results.compared)
    measured = _write_measures(planned, results.measures, results.panels, results.ncols, out)
    if measured:
        files.update(measured["files"])
    crossed = {}
    if planned.figure.env_id in crossplay.COMPETITIVE:
        crossed = crossplay.write_cross_play(
            planned, results.labels_of, results.groups_of, out, crossplay.CROSS_PLAY_EPISODES, crossplay.CROSS_PLAY_SEED
        )
        files.update(crossed.get("files", {}))
    write_csv(files["runs"], results.rows, results.columns)
    text = _markdown_intro(results, files["png"].name, command, machine)
    text += _markdown_finals(results, threshold_gap) + _markdown_measures(planned, measured)
    text += _markdown_cross_play(name, crossed) + _markdown_runs(results)
    atomic_write_text(files["md"], text)
    return files


def _write_measures(
    planned: Plan,
    measures: Mapping[str, MeasureResults],
    panels: Sequence[tuple[str, str]],
    ncols: int,
    out: Path,
) -> dict[str, Any]:
    """The measures' figures, one each, and their final and comparison rows (a ``measure`` column first) in
    ``<figure>_measures.csv`` and ``<figure>_measures_compare.csv``; with their Markdown tables."""
    name = planned.figure.name
    finals: list[dict[str, Any]] = []
    compared: list[dict[str, Any]] = []
    files: dict[str, Path] = {}
    markdown: dict[str, tuple[str, str]] = {}
    for measure, result in measures.items():
        png = out / f"{name}_{measure}.png"
        drawing.plot_curves(
            result.curves,
            png,
            title=f"{planned.figure.title}: {measure}",
            panels=panels,
            ncols=ncols,
            references=result.references or None,
        )
        files[f"measure {measure}"] = png
        finals += [{"measure": measure, **row} for row in result.table]
        compared += [{"measure": measure, **row} for row in result.comparison]
        markdown[measure] = (
            statistics.final_markdown(result.table, source="evaluations"),
            statistics.comparisons_markdown(result.comparison) if result.comparison else "",
        )
    if not markdown:
        return {}
    files["measures"] = out / f"{name}_measures.csv"
    write_csv(files["measures"], finals, columns_of(finals))
    files["measures_compare"] = out / f"{name}_measures_compare.csv"
    write_csv(files["measures_compare"], compared, columns_of(compared))
    return {"files": files, "markdown": markdown}


def _markdown_intro(results: FigureResults, png: str, command: str, machine: str) -> str:
    """The page's title, command, runs, lines and machine, and the figure with what it shows."""
    planned, budget = results.planned, results.planned.budget
    seeds = sorted({run.seed for run in planned.runs})
    text = io.StringIO()
    text.write(f"# {planned.figure.title}: {budget.name} budget\n\n")
    if command:
        text.write(f"Command: `{command}`\n\n")
    text.write(
        f"{len(planned.runs)} runs ({sum(r.finished for r in planned.runs)} finished): "
        f"{planned.n_timesteps} steps ({planned.n_timesteps // MAX_CYCLES} episodes) each, seeds {seeds}, "
        + (
            "each line's settings as they are (no budget overrides).\n"
            if planned.figure.own_settings
            else f"hyperparameters of zoo/hyperparams with {list(budget.hyperparams) or 'no overrides'}.\n"
        )
    )
    if planned.backend != "mpe2":
        text.write(
            f"\nTrained on {planned.backend} ({planned.n_envs} env copies per run at each run's own "
            "transitions per gradient step: the overrides in its command), evaluated on mpe2.\n"
        )
    if planned.figure.variants:
        text.write("\nThe lines, each with its settings and the overrides on top:\n\n")
        text.write(
            markdown_table(
                [
                    {
                        "line": v.label,
                        "algo": v.algo,
                        "settings": _settings_file(v),
                        "overrides": " ".join(v.hyperparams) or "none",
                        "folder": v.name,
                    }
                    for v in planned.figure.variants
                ],
                ("line", "algo", "settings", "overrides", "folder"),
            )
            + "\n"
        )
    if machine:
        text.write(f"\n{machine}\n")
    text.write(f"\n![{planned.figure.name}]({png})\n\n")
    if results.evaluated:
        text.write(
            f"Top row: the deterministic evaluations ({budget.eval_episodes} episodes on a separately seeded env "
            f"every {min(budget.eval_freq, planned.n_timesteps)} steps), mean and 95% bootstrap CI over seeds; bottom "
            "row: the training episodes."
        )
    else:
        text.write("The training episodes (some run has no evaluations), mean and 95% bootstrap CI over seeds.")
    if results.references:
        text.write(
            " The horizontal lines are no-op (every agent idle), random play and the hand-coded reference, from "
            "`python -m zoo.references` on held-out seeds."
        )
    return text.getvalue()


def _markdown_finals(results: FigureResults, threshold_gap: float) -> str:
    """The last evaluations (or final training returns) and the comparisons of the lines."""
    final = "Last evaluation" if results.evaluated else "Final training return"
    text = io.StringIO()
    text.write(f"\n\n## {final}\n\n")
    if results.evaluated:
        text.write("Mean over seeds of each seed's last evaluation")
    else:
        text.write("Mean over seeds of each seed's mean team return over its last 10% of training episodes")
    if results.thresholds:
        text.write(
            f"; the threshold of each panel is {threshold_gap:g} of the way from no-op to the reference, and its "
            "steps are read on the mean curve"
        )
    text.write(".\n\n" + statistics.final_markdown(results.table, source=results.source) + "\n\n")
    if results.compared:
        labels = [pair[0] for pair in results.pairs] or [results.curves[0].label]
        against = f"{labels[0]} against the others" if not results.planned.figure.pairs else "The pairs compared"
        text.write(
            f"## {against}\n\nThe difference of the {final.lower()}s with a 95% bootstrap CI "
            "(each side's seeds resampled apart): a CI that holds 0 cannot tell the two apart. Steps to the "
            "threshold: per seed, its first evaluation at or above it (median over seeds, not reached if half of "
            "them never reach it).\n\n" + statistics.comparisons_markdown(results.compared) + "\n\n"
        )
    return text.getvalue()


def _markdown_measures(planned: Plan, measured: Mapping[str, Any]) -> str:
    """Each measure's figure, final table and comparisons (none: ``""``)."""
    if not measured:
        return ""
    name = planned.figure.name
    text = io.StringIO()
    text.write(
        "## Each group's return and the benchmark metrics\n\nThe same evaluations, measure by measure "
        f"({', '.join(planned.figure.measures)}; figures `{name}_<measure>.png`), with the references' values of "
        "each measure where they have it.\n\n"
    )
    for measure, (table_md, compare_md) in measured["markdown"].items():
        text.write(f"### {measure}\n\n![{measure}]({name}_{measure}.png)\n\n{table_md}\n\n")
        if compare_md:
            text.write(compare_md + "\n\n")
    return text.getvalue()


def _markdown_cross_play(name: str, crossed: Mapping[str, Any]) -> str:
    """A competitive figure's cross-play tables (none: ``""``)."""
    if not crossed:
        return ""
    text = (
        "## Cross-play: each side against the hand-coded reference\n\n"
        f"Each finished run's final model, one group at a time, against `zoo.references`' hand-coded policy "
        f"playing the other groups ({crossplay.CROSS_PLAY_EPISODES} episodes per group, episode i reset with seed "
        f"{crossplay.CROSS_PLAY_SEED} + i, as `python -m zoo.crossplay` scores it): each group's return per agent, "
        "and the score, their sum. No-op, random and the reference itself are scored the same way. Mean over "
        f"seeds; `{name}_crossplay.csv` has each run.\n\n" + crossed["markdown"] + "\n\n"
    )
    if crossed["compare_markdown"]:
        text += crossed["compare_markdown"] + "\n\n"
    return text


def _markdown_runs(results: FigureResults) -> str:
    """The critic input widths and the runs table."""
    text = "## Critic input width\n\n" + critic_size_table(results.rows) + "\n\n## Runs\n\n"
    text += (
        "`train_seconds` is a run's wall time as its monitor recorded it, with other runs sharing the machine: "
        "the runtime figure, not this column, compares speeds. `eval_*`: the last evaluation "
        f"({results.planned.budget.eval_episodes} deterministic episodes on a separately seeded env), the MADDPG "
        "paper's benchmark metrics included (see wrappers/task_metrics.py).\n\n"
    )
    columns = results.columns
    shown = [
        c
        for c in ("algo", "line", "N", "observations", "seed", "train_seconds", "final_train_return", "eval_return")
        if c in columns
    ]
    shown += [c for c in columns if c.startswith("eval_") and c not in shown and c != "eval_steps"]
    return text + markdown_table(results.rows, shown) + "\n"
