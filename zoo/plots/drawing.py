"""The curves drawn: one subplot per environment and group, one line and band per label, the references
as horizontal lines (matplotlib's ``Figure``, headless), written as PNG."""

from __future__ import annotations

import io
import math
import textwrap
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from matplotlib.figure import Figure

from sb3_maddpgk.common.checks import check_int
from sb3_maddpgk.common.save_util import atomic_write_bytes
from zoo.plots.load import SOURCES, X_AXES, RunCurve
from zoo.plots.statistics import Curve, References, learning_curves

REFERENCE_STYLES = {"no-op": ":", "random": "-.", "reference": "--"}
"""Line style of each reference policy's return."""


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
