"""What a reproduction's figure is and what it runs, as data: a figure's spec (:class:`FigureSpec`, its
:class:`Variant` lines), a :class:`Budget`, and the :class:`Plan` of runs :func:`zoo.reproduce.plan` makes of
them; with what every writer of the figure's files reads the plan by: how a table names a run's folder
(:func:`shown_run_dir`) and the pairs of lines the figure compares (:func:`line_pairs`)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from zoo import sweep
from zoo.checks import check_ints

if TYPE_CHECKING:
    # Only an annotation: importing the statistics would load scipy wherever a plan is read (zoo.crossplay's
    # study objective among them).
    from zoo.plots.statistics import Curve

MAX_CYCLES = 25
"""Steps of an MPE episode (the paper's, and mpe2's default)."""


@dataclass(frozen=True)
class Variant:
    """One line of an ablation: an algorithm with hyperparameters of its own on top of the budget's."""

    name: str
    """Its folder under the log folder (``<log folder>/<name>/<algo>/<run name>``)."""
    label: str
    """Its line's label in the figure and tables."""
    algo: str
    hyperparams: tuple[str, ...] = ()
    """``KEY:VALUE`` overrides (``zoo.train --hyperparams``)."""
    conf_file: Path | None = None
    """A hyperparameter file instead of ``zoo/hyperparams/<algo>.yml`` (``zoo.train --conf-file``); it must have an
    entry for the environment (or its variant), not only ``default``."""


@dataclass(frozen=True)
class FigureSpec:
    """One learning figure of the paper: an environment, the algorithms, and the sizes it scales; or an
    ablation: the lines of ``variants`` at the sizes of ``sizes`` (not the budget's) with ``n_seeds`` seeds."""

    name: str
    env_id: str
    algos: tuple[str, ...]
    title: str
    sizes: tuple[int, ...] = ()
    """Values of ``N`` (none: one size, the YAML's)."""
    bounded: Mapping[str, int] | None = None
    """Environment arguments of the bounded-observation runs (None: none)."""
    variants: tuple[Variant, ...] = ()
    """An ablation's lines (none: one line per algorithm of ``algos``)."""
    pairs: tuple[tuple[str, str], ...] = ()
    """The lines to compare, by label (none: the first line against each other one)."""
    n_seeds: int | None = None
    """An ablation's seeds: the first ``n_seeds`` of the budget's (None: all)."""
    measures: tuple[str, ...] = ()
    """Evaluation measures drawn and tabled besides the team return (:func:`zoo.plots.load.load_evaluations`)."""
    episodes: int | None = None
    """Episodes per run instead of the budget's (``--episodes`` still chooses)."""
    seeds: tuple[int, ...] | None = None
    """Seeds instead of the budget's (``--seeds`` still chooses): a tuning check's held-out seeds."""
    own_settings: bool = False
    """Whether the lines train with their own settings alone, without the budget's overrides."""
    goal: Mapping[int | None, float] | None = None
    """A return to reach by the end, by N (None: the YAML's size): the threshold of its steps-to-threshold column."""

    def points(self, sizes: Sequence[int] | None, observations: Sequence[str]) -> list[dict[str, Any]]:
        """The environment arguments of each panel: ``sizes x observations`` (sizes None: the YAML's N)."""
        points = []
        for n in sizes or [None]:
            for kind in observations:
                if kind == "bounded" and self.bounded is None:
                    continue
                point: dict[str, Any] = {} if n is None else {"N": n}
                if kind == "bounded":
                    point.update(self.bounded)
                points.append(point)
        return points


@dataclass(frozen=True)
class Budget:
    """How long, how many seeds, which sizes."""

    name: str
    episodes: int
    seeds: tuple[int, ...]
    sizes: tuple[int, ...] | None
    """Values of ``N`` (None: every size of the figure)."""
    hyperparams: tuple[str, ...] = ()
    """``KEY:VALUE`` overrides of every run."""
    eval_episodes: int = 50
    """Deterministic episodes of each evaluation, on the separately seeded evaluation env."""
    eval_freq: int = 10_000
    """Steps between evaluations (a run shorter than this is evaluated at its end)."""
    runtime_sizes: tuple[int, ...] = ()
    runtime_episodes: int = 8
    runtime_repeats: int = 3

    @property
    def n_timesteps(self) -> int:
        return self.episodes * MAX_CYCLES


@dataclass
class Plan:
    """The runs of one learning figure."""

    figure: FigureSpec
    budget: Budget
    n_timesteps: int = 0
    runs: list[sweep.Run] = field(default_factory=list)
    observations: dict[Path, str] = field(default_factory=dict)
    """Run folder -> ``full`` or ``bounded``."""
    hyperparams: dict[Path, tuple[str, ...]] = field(default_factory=dict)
    """Run folder -> its ``KEY:VALUE`` overrides (the budget's, then its variant's)."""
    labels: dict[Path, str] = field(default_factory=dict)
    """Run folder -> its line's label (an ablation's variant; none: the algorithm's)."""
    conf_files: dict[Path, Path] = field(default_factory=dict)
    """Run folder -> its hyperparameter file, where it is not ``zoo/hyperparams/<algo>.yml``."""
    folder: Path | None = None
    """The log folder the runs are under."""
    backend: str = "mpe2"
    """The simulator the runs train on (``mpe2`` or ``jaxmarl``, the zoo's ``backend`` key); evaluation is on mpe2."""
    n_envs: int = 1
    """Env copies each run trains on (``jaxmarl``: :data:`zoo.reproduce.JAXMARL_N_ENVS` unless chosen)."""


def check_sizes(sizes: Sequence[int] | None) -> None:
    if sizes is not None and min(check_ints("sizes", sizes)) < 2:
        raise ValueError(f"sizes must be >= 2 agents, got {list(sizes)}")


def shown_run_dir(path: Path, folder: Path | None, cwd: Path | None = None) -> str:
    """A run's folder as a committed table names it, never by a local path: relative to ``cwd`` (where the
    reproduction was started) when inside it, else as ``<log folder>/...``, also through a line's folder
    that is a link in the log folder to runs kept elsewhere (a sweep resolves its log folder)."""
    cwd = Path.cwd() if cwd is None else cwd
    if path.is_relative_to(cwd):
        return str(path.relative_to(cwd))
    if folder is not None:
        if path.is_relative_to(folder):
            return str(Path("<log folder>") / path.relative_to(folder))
        if folder.is_dir():
            for child in sorted(folder.iterdir()):
                if child.is_symlink() and path.is_relative_to(child.resolve()):
                    return str(Path("<log folder>") / child.name / path.relative_to(child.resolve()))
    return str(path)


def line_pairs(planned: Plan, curves: Sequence[Curve]) -> list[tuple[str, str]]:
    """The lines a figure compares: its :attr:`FigureSpec.pairs`, else its first line against each other one."""
    variant_labels = [variant.label for variant in planned.figure.variants]
    in_order = sorted(
        curves,
        key=lambda curve: (
            variant_labels.index(curve.label)
            if curve.label in variant_labels
            else planned.figure.algos.index(curve.algo)
        ),
    )
    labels = list(dict.fromkeys(curve.label for curve in in_order))
    return list(planned.figure.pairs) or [(labels[0], other) for other in labels[1:]]
