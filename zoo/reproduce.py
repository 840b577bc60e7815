"""The paper's figures, reproduced with one command each (``python -m zoo.reproduce <figure>``).

    python -m zoo.reproduce spread --budget quick --out docs/results/quick
    python -m zoo.reproduce tag --budget paper --jobs 16
    python -m zoo.reproduce runtime --budget quick --out docs/results/quick
    python -m zoo.reproduce spread --budget quick --dry-run      # the runs and their CPU-hours, running none
    python -m zoo.reproduce all --budget paper --backend ray --cpus 64 --dry-run
    python -m zoo.reproduce spread --budget quick --backend jaxmarl   # trained on JaxMARL, evaluated on mpe2

Figures (:data:`FIGURES`):

- ``tag``: simple_tag_v4 (3 adversaries, 1 good agent, 2 obstacles), DDPG (``iddpg``), MADDPG and MADDPG-K;
- ``spread``: simple_spread_v4, N in {3, 5, 7, 9}, MADDPG-K (k=2) against MADDPG;
- ``adversary``: simple_adversary_v3, N in {3, 5, 7, 9} good agents (and one adversary), k=2 against MADDPG;
- ``runtime``: training time per 100 episodes against the number of agents (simple_spread), MADDPG-K
  against MADDPG with the same networks, and mpe2 stepping alone.

Ablations (figures with :attr:`FigureSpec.variants`, 5 seeds each, simple_spread N=5 unless ``--sizes``; each
line trains into ``<log folder>/<variant>/<algo>/<run name>`` with its own overrides on top of the budget's):

- ``ablation-k``: MADDPG-K with k in {2, 0, 1, 4} (k=4 is every other agent at N=5), each against k=2;
- ``ablation-width``: the critic's hidden widths {32, 64, 128} (the actors stay 64x64), MADDPG-K (k=2)
  against MADDPG at each width, and MADDPG-K at 32 against MADDPG at the paper's 64 (whether a smaller
  critic suffices under k);
- ``ablation-metric``: MADDPG-K (k=2) with Euclidean neighbours against the hand-made ``Embedding`` metric
  ``Lookahead(1.0)`` (neighbours by where each agent will be in 1 s at its velocity).

Tuning checks (``tuned-spread-n3``, ``tuned-spread-n5``, ``tuned-tag``, ``tuned-adversary``): MADDPG-K with the
paper's settings against the tuned entries of ``zoo/hyperparams/tuned/maddpgk.yml`` (:data:`TUNED_DIR`), each as it
is (no budget overrides), on the held-out seeds :data:`TUNING_SEEDS`, for 150k steps at N=3 and 300k at N=5 (the
goals' horizons; 100k for tag and adversary, four times their studies' 25k). Their steps-to-threshold column reads
the goal (-40 at N=3, -120 at N=5). A check whose tuned file has no entry for its environment refuses to start.

``all`` names the paper's figures, ``ablations`` the ablations and ``tuning`` the tuning checks, for ``--dry-run``.

MPE observations grow with n, so under MADDPG-K the critic input still grows with n through each
agent's observation. ``spread`` and ``adversary`` therefore also run with bounded observations (mpe2's
``num_agent_neighbors`` and ``num_landmark_neighbors``, :data:`BOUNDED`), where the critic input of
MADDPG-K is the same for every n; ``--observations full`` or ``bounded`` runs one of the two.
Every run's ``config.yml`` records its critic input width (``critic_input_dims``), and the runs table
lists it.

Budgets (:data:`BUDGETS`): ``paper`` is the paper's, 50 000 episodes of 25 steps and 10 seeds, with the
settings of ``zoo/hyperparams``; ``long`` is 10 000 episodes (250 000 steps) and 10 seeds at N in {3, 5}
with the same settings; ``quick`` is what two CPU cores train in about an hour per figure:
2000 episodes, 3 seeds, N in {3, 5}, and learning after 1024 steps instead of the paper's 25 600 random
ones (which would be half of so short a run). Quick curves show early learning, not the paper's end.
Every run is evaluated deterministically on 50 episodes of a separately seeded env every 10 000 steps
(25 000 under ``paper``).

Runs are ``zoo.train`` runs started by :mod:`zoo.sweep` (``--jobs`` at a time, or on a Ray cluster with
``--backend ray``) into ``<log folder>/<algo>/<run name>`` with ``<log folder>`` = ``logs/reproduce/<budget>``
by default; a finished run is skipped, so an interrupted reproduction continues where it stopped.

``--backend`` also chooses the simulator the runs train on: ``mpe2`` (the default, one env copy per run, as the
paper's) or ``jaxmarl`` (mpe2's tasks on JaxMARL's MPE, :func:`wrappers.make_jaxmarl_env`: ``--n-envs`` copies,
default :data:`JAXMARL_N_ENVS`, in one jitted step), e.g. ``--backend jaxmarl ray``. A jaxmarl run gets the
overrides ``backend:jaxmarl n_envs:<n> train_freq:<t> gradient_steps:<g>`` (:func:`backend_overrides`: the
``update_schedule`` that keeps its transitions per gradient step, ``train_freq:25 gradient_steps:16`` at 64
copies for the paper's 100) and goes into ``logs/reproduce/<budget>-jaxmarl`` (``-jaxmarl-<n>envs`` at other
copy counts), so the two simulators' runs never mix. Evaluation is on mpe2 either way, so the figures of both
compare on the same evaluations and references. ``runtime`` times mpe2 alone, and the ``lookahead`` line of
``ablation-metric`` needs mpe2's velocities: both refuse jaxmarl.
Then, in ``--out`` (default ``<log folder>/figures``):

- ``<figure>.png``: learning curves, one panel per N and observation kind: the evaluations' team return
  (mean and 95% bootstrap CI over seeds) above, the training episodes' below, with the no-op, random and
  hand-coded returns of ``--references`` (``python -m zoo.references``) as lines; where some run has no
  evaluations, the training episodes alone;
- ``<figure>.csv``: the curves' points; ``<figure>_final.csv``: per curve, the last evaluation (mean over
  seeds, CI), the share of the no-op-to-reference gap it closes and the steps to a threshold
  ``--threshold-gap`` of the way along that gap;
- ``<figure>_compare.csv``: the first algorithm minus each other one, per panel: the difference of last
  evaluations with its bootstrap CI and each side's seeds' steps to the threshold
  (:func:`zoo.plots.statistics.comparisons`);
- for ``tag`` and ``adversary``, whose team return adds up groups of opposite interests, the same for each
  group's return and the benchmark metrics (:attr:`FigureSpec.measures`): ``<figure>_<measure>.png``,
  ``<figure>_measures.csv`` and ``<figure>_measures_compare.csv``;
- ``<figure>_runs.csv``: one row per run: critic input width, training seconds, final training return, and the last
  evaluation's return, each group's and the benchmark metrics (``evaluations.npz``);
- ``<figure>.md``: the command, the budget, the machine and the tables, ready for ``docs/``.

``runtime`` writes ``runtime.png``, ``runtime.csv`` and ``runtime.md``: per n and algorithm, the median
(min-max) over ``repeats`` interleaved measurements of ``learn()`` over ``episodes`` episodes after a
warm-up past ``learning_starts``, scaled to 100 episodes.

Exit status: 0 when every run finished (now or before), 1 when some failed (the figure is drawn from the others),
2 for bad arguments (nothing run), 130 when Ctrl-C or SIGTERM stopped it: the running runs stop after their
rollout and save a checkpoint, the figure is drawn from the runs there are, and the same command continues.

``--dry-run`` checks the plan and prints every run (algorithm, environment arguments, seed, steps) with
its CPU-hours on one core, from the step rates of ``--rates`` (default ``docs/results/step_rates.csv``,
which says when and where each was measured; see :mod:`zoo.estimate`), then the CPU-hours of the figure
and its wall-clock hours with ``--jobs`` runs at a time (default: ``--cpus`` / ``--threads``, ``--cpus``
the CPUs of this machine or of the cluster); ``all`` does every figure and the total. A run whose rate
the file lacks has no estimate, and says so; ``--calibrate`` measures those rates (a few thousand steps
of each distinct algorithm and environment, with the run's hyperparameters) and adds them to the file.
With ``--out``, ``<figure>_estimate.csv`` holds the rows and each run's command. Last, a table of the CPU-hours
of the same figures on each simulator (mpe2 and jaxmarl, every run counted, finished or not), from the rates of
each (a jaxmarl rate's key has ``backend: jaxmarl`` and its copies in its settings; ``--calibrate`` measures the
chosen ``--backend``'s).
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
from collections.abc import Mapping, Sequence
from fractions import Fraction
from pathlib import Path
from typing import Any

from sb3_maddpgk.common.checks import check_int
from sb3_maddpgk.common.schedule import update_schedule
from zoo import estimate, sweep
from zoo.checks import check_ints
from zoo.config import BACKENDS as SIMULATORS
from zoo.config import check_backend_name
from zoo.figure_plan import MAX_CYCLES, Budget, FigureSpec, Plan, Variant, check_sizes
from zoo.references import load_references
from zoo.report import REFERENCES_CSV, THRESHOLD_GAP, write_figure
from zoo.runs import kwargs_label
from zoo.signals import EXIT_INTERRUPTED, sigterm_as_keyboard_interrupt
from zoo.yaml_io import to_yaml

BOUNDED: dict[str, dict[str, int]] = {
    # Each agent observes its 2 nearest other agents (what a k=2 critic sees of the others) and the
    # 3 nearest landmarks (as many as N=3 has).
    "simple_spread_v4": {"num_agent_neighbors": 2, "num_landmark_neighbors": 3},
    # The goal's relative position stays in good agents' observations whatever the bound.
    "simple_adversary_v3": {"num_agent_neighbors": 2, "num_landmark_neighbors": 2},
}
"""The bounded-observation arguments of each environment's figure."""

OBSERVATIONS = ("full", "bounded")

JAXMARL_N_ENVS = 64
"""Env copies of each run on ``--backend jaxmarl`` unless ``--n-envs`` says otherwise (one jitted step for all)."""


def default_log_folder(budget: str, backend: str = "mpe2", n_envs: int | None = None) -> Path:
    """Where a reproduction's runs go without ``--log-folder``: ``logs/reproduce/<budget>`` on mpe2,
    ``logs/reproduce/<budget>-jaxmarl`` on jaxmarl at :data:`JAXMARL_N_ENVS` copies and
    ``logs/reproduce/<budget>-jaxmarl-<n>envs`` at ``n`` others, so that runs of two simulators (or copy counts)
    never share a folder, where a finished run of one would be skipped as the other's."""
    name = budget
    if backend == "jaxmarl":
        copies = JAXMARL_N_ENVS if n_envs is None else n_envs
        name += "-jaxmarl" if copies == JAXMARL_N_ENVS else f"-jaxmarl-{copies}envs"
    return Path("logs") / "reproduce" / name


def backend_overrides(
    algo: str,
    env_id: str,
    env_kwargs: Mapping[str, Any],
    overrides: Sequence[str],
    conf_file: Path | None,
    n_envs: int,
) -> tuple[str, ...]:
    """The ``KEY:VALUE`` overrides that train a run on jaxmarl at ``n_envs`` copies: ``backend:jaxmarl``,
    ``n_envs`` and the ``train_freq`` and ``gradient_steps`` of :func:`sb3_maddpgk.update_schedule` that keep the
    run's own transitions per gradient step (the paper's 100: ``train_freq:25 gradient_steps:16`` at 64 copies).

    :raises ValueError: a run whose ``train_freq`` or ``gradient_steps`` is not a count of steps, naming it
    """
    from zoo.config import load_hyperparams

    if conf_file is not None and not conf_file.is_file():
        raise ValueError(f"{conf_file} does not exist: tune {algo} first")
    loaded = load_hyperparams(algo, env_id, env_kwargs, overrides, conf_file)
    train_freq, gradient_steps = loaded["train_freq"], loaded["gradient_steps"]
    if not isinstance(train_freq, int) or isinstance(gradient_steps, bool) or not gradient_steps >= 1:
        raise ValueError(
            f"{algo} on {env_id} {kwargs_label(env_kwargs)}: train_freq={train_freq!r}, "
            f"gradient_steps={gradient_steps!r}: the jaxmarl backend needs a train_freq of steps and "
            "gradient_steps >= 1 to keep their transitions per gradient step at more copies"
        )
    per_step = Fraction(train_freq * int(loaded.get("n_envs", 1)), gradient_steps)
    # update_schedule(n, T) collects n * train_freq transitions per gradient_steps, T per step: here
    # n_envs * denominator copies of numerator transitions keep the ratio, whole or not (a tuned 10 / 4).
    schedule = update_schedule(n_envs * per_step.denominator, per_step.numerator)
    return (
        "backend:jaxmarl",
        f"n_envs:{n_envs}",
        f"train_freq:{schedule['train_freq']}",
        f"gradient_steps:{schedule['gradient_steps']}",
    )


TUNED_DIR = Path(__file__).resolve().parent / "hyperparams" / "tuned"
"""The tuned entries, one file per algorithm (``zoo.train --conf-file zoo/hyperparams/tuned/<algo>.yml``)."""

TUNING_SEEDS = (100, 101, 102, 103, 104)
"""Held-out seeds of the tuning checks: no study trains on them."""


def _tuning_check(name: str, env_id: str, title: str, sizes: tuple[int, ...], episodes: int, goal=None):
    return FigureSpec(
        name,
        env_id,
        ("maddpgk",),
        title,
        sizes,
        variants=(
            Variant("paper", "MADDPG-K paper settings", "maddpgk"),
            Variant("tuned", "MADDPG-K tuned", "maddpgk", conf_file=TUNED_DIR / "maddpgk.yml"),
        ),
        pairs=(("MADDPG-K tuned", "MADDPG-K paper settings"),),
        episodes=episodes,
        seeds=TUNING_SEEDS,
        own_settings=True,
        goal=goal,
        measures=FIGURE_MEASURES.get(env_id, ()),
    )


FIGURE_MEASURES = {
    "simple_tag_v4": ("return_adversary", "return_agent", "touches"),
    # The team return adds the agents' reward to the adversary's, of opposite signs: each group's return and
    # the benchmark's success rates say who wins.
    "simple_adversary_v3": ("return_agent", "return_adversary", "agent_success", "adversary_success"),
}
"""The measures of each environment's figures besides the team return."""


def _critic_width(width: int) -> str:
    return f"policy_kwargs:{{net_arch:{{pi:[64,64],qf:[{width},{width}]}}}}"


ABLATION_SEEDS = 5
"""Seeds of each ablation line."""

FIGURES: dict[str, FigureSpec] = {
    "tag": FigureSpec(
        "tag",
        "simple_tag_v4",
        ("iddpg", "maddpg", "maddpgk"),
        "Simple Tag: DDPG, MADDPG and MADDPG-K",
        measures=FIGURE_MEASURES["simple_tag_v4"],
    ),
    "spread": FigureSpec(
        "spread",
        "simple_spread_v4",
        ("maddpgk", "maddpg"),
        "Simple Spread: MADDPG-K (k=2) and MADDPG",
        (3, 5, 7, 9),
        BOUNDED["simple_spread_v4"],
    ),
    "adversary": FigureSpec(
        "adversary",
        "simple_adversary_v3",
        ("maddpgk", "maddpg"),
        "Simple Adversary: MADDPG-K (k=2) and MADDPG",
        (3, 5, 7, 9),
        BOUNDED["simple_adversary_v3"],
        measures=FIGURE_MEASURES["simple_adversary_v3"],
    ),
    "ablation-k": FigureSpec(
        "ablation-k",
        "simple_spread_v4",
        ("maddpgk",),
        "Ablation: the critic's neighbours k, simple_spread N=5",
        (5,),
        variants=tuple(Variant(f"k{k}", f"MADDPG-K k={k}", "maddpgk", (f"k:{k}",)) for k in (2, 0, 1, 4)),
        n_seeds=ABLATION_SEEDS,
    ),
    "ablation-width": FigureSpec(
        "ablation-width",
        "simple_spread_v4",
        ("maddpgk", "maddpg"),
        "Ablation: critic width, MADDPG-K (k=2) and MADDPG, simple_spread N=5",
        (5,),
        variants=tuple(
            Variant(f"{algo}_qf{width}", f"{label} critic {width}x{width}", algo, (_critic_width(width),))
            for width in (32, 64, 128)
            for algo, label in (("maddpgk", "MADDPG-K"), ("maddpg", "MADDPG"))
        ),
        pairs=tuple((f"MADDPG-K critic {width}x{width}", f"MADDPG critic {width}x{width}") for width in (32, 64, 128))
        + (("MADDPG-K critic 32x32", "MADDPG critic 64x64"),),
        n_seeds=ABLATION_SEEDS,
    ),
    "ablation-metric": FigureSpec(
        "ablation-metric",
        "simple_spread_v4",
        ("maddpgk",),
        "Ablation: the neighbour metric, MADDPG-K (k=2), simple_spread N=5",
        (5,),
        variants=(
            Variant("euclidean", "MADDPG-K Euclidean", "maddpgk"),
            # Neighbours by where the agents will be in 1 s (10 steps) at their velocity: Embedding(Lookahead(1.0)).
            Variant("lookahead", "MADDPG-K lookahead 1 s", "maddpgk", ("metric:lookahead", "lookahead_horizon:1.0")),
        ),
        n_seeds=ABLATION_SEEDS,
    ),
    # The goals: a mean over the held-out seeds of -40 within 150k steps at N=3, of -120 within 300k at N=5.
    "tuned-spread-n3": _tuning_check(
        "tuned-spread-n3", "simple_spread_v4", "Tuned against paper settings, simple_spread N=3", (3,), 6000, {3: -40.0}
    ),
    "tuned-spread-n5": _tuning_check(
        "tuned-spread-n5",
        "simple_spread_v4",
        "Tuned against paper settings, simple_spread N=5",
        (5,),
        12_000,
        {5: -120.0},
    ),
    # Tag and adversary at 100k steps, four times the 25k their studies scored trials at (their entries' n_timesteps).
    "tuned-tag": _tuning_check("tuned-tag", "simple_tag_v4", "Tuned against paper settings, simple_tag", (), 4000),
    "tuned-adversary": _tuning_check(
        "tuned-adversary", "simple_adversary_v3", "Tuned against paper settings, simple_adversary N=3", (3,), 4000
    ),
}
"""The learning figures, ablations and tuning checks; ``runtime`` is measured by
:func:`zoo.benchmark.runtime.runtime`."""

FIGURE_NAMES = (*FIGURES, "runtime")

PAPER_FIGURES = (*(name for name, spec in FIGURES.items() if not spec.variants), "runtime")
"""The paper's figures (``all``); the ablations (``ablations``) are the others."""

ABLATIONS = tuple(name for name, spec in FIGURES.items() if spec.variants and not spec.own_settings)

TUNING_CHECKS = tuple(name for name, spec in FIGURES.items() if spec.own_settings)
"""The tuned settings against the paper's on held-out seeds (``tuning``)."""

BUDGETS: dict[str, Budget] = {
    "paper": Budget(
        "paper",
        episodes=50_000,
        seeds=tuple(range(10)),
        sizes=None,
        eval_freq=25_000,
        runtime_sizes=(10, 20, 30, 40, 50, 60),
        runtime_episodes=100,
        runtime_repeats=3,
    ),
    "long": Budget(
        "long",
        episodes=10_000,
        seeds=tuple(range(10)),
        sizes=(3, 5),
    ),
    "quick": Budget(
        "quick",
        episodes=2000,
        seeds=(0, 1, 2),
        sizes=(3, 5),
        hyperparams=("learning_starts:1024",),
        runtime_sizes=(3, 6, 12, 24),
        runtime_episodes=8,
        runtime_repeats=3,
    ),
}


def plan(
    figure: str,
    budget: str = "quick",
    log_folder: str | Path | None = None,
    sizes: Sequence[int] | None = None,
    seeds: Sequence[int] | None = None,
    observations: Sequence[str] = OBSERVATIONS,
    episodes: int | None = None,
    threads: int = 1,
    prefix: Sequence[str] = sweep.TRAIN_COMMAND,
    backend: str = "mpe2",
    n_envs: int | None = None,
) -> Plan:
    """The runs a learning figure needs under a budget, checked (nothing is written).

    :param sizes: values of N instead of the budget's (figures that scale N only)
    :param seeds: seeds instead of the budget's
    :param observations: ``full`` and/or ``bounded``
    :param episodes: episodes per run instead of the budget's
    :param backend: the simulator the runs train on: ``mpe2`` (one copy, the paper's) or ``jaxmarl``
        (:func:`backend_overrides` on top of each run's overrides); evaluation is on mpe2 either way
    :param n_envs: jaxmarl's copies per run (None: :data:`JAXMARL_N_ENVS`)
    :raises ValueError: an unknown figure, budget, size, observation kind or backend, or ``n_envs`` with mpe2,
        naming it
    """
    if figure not in FIGURES:
        raise ValueError(f"unknown figure {figure!r}; expected one of {list(FIGURES)} (or 'runtime', run by runtime())")
    if budget not in BUDGETS:
        raise ValueError(f"unknown budget {budget!r}; expected one of {list(BUDGETS)}")
    spec, chosen = FIGURES[figure], BUDGETS[budget]
    check_sizes(sizes)
    if seeds is not None:
        check_ints("seeds", seeds)
    if sizes is not None and not spec.sizes:
        raise ValueError(
            f"the {figure} figure has one size; --sizes applies to {[f for f in FIGURES if FIGURES[f].sizes]}"
        )
    if isinstance(observations, str) or not observations or any(kind not in OBSERVATIONS for kind in observations):
        raise ValueError(f"observations must be a non-empty list from {list(OBSERVATIONS)}, got {observations!r}")
    if episodes is not None:
        check_int("episodes", episodes)
    check_backend_name(backend)
    if n_envs is not None:
        check_int("n_envs", n_envs)
        if backend != "jaxmarl":
            raise ValueError(
                f"n_envs={n_envs} is for backend 'jaxmarl'; the mpe2 runs train on one copy, as the paper's"
            )
    copies = (n_envs or JAXMARL_N_ENVS) if backend == "jaxmarl" else 1
    if sizes is None and spec.sizes:
        sizes = spec.sizes if spec.variants else chosen.sizes or spec.sizes
    if seeds is None:
        seeds = spec.seeds or (chosen.seeds[: spec.n_seeds] if spec.n_seeds else chosen.seeds)
    n_episodes = episodes or spec.episodes or chosen.episodes
    n_timesteps = n_episodes * MAX_CYCLES
    eval_freq = min(chosen.eval_freq, n_timesteps)
    train_args = ["--eval-freq", str(eval_freq), "--eval-episodes", str(chosen.eval_episodes)]
    folder = Path(log_folder) if log_folder is not None else default_log_folder(budget, backend, n_envs)
    points = spec.points(sizes, list(dict.fromkeys(observations)))
    lines = spec.variants or tuple(Variant("", "", algo) for algo in spec.algos)
    runs, overrides, labels, conf_files = [], {}, {}, {}
    for line in lines:
        hyperparams = (*(() if spec.own_settings else chosen.hyperparams), *line.hyperparams)
        conf = ["--conf-file", str(line.conf_file)] if line.conf_file is not None else []
        # On jaxmarl each point's schedule follows its own settings (a tuned file's may differ by N).
        for mine_points in [[point] for point in points] if backend == "jaxmarl" else [points]:
            mine_hyperparams = hyperparams
            if backend == "jaxmarl":
                extra = backend_overrides(line.algo, spec.env_id, mine_points[0], hyperparams, line.conf_file, copies)
                mine_hyperparams = (*hyperparams, *extra)
            mine = sweep.expand(
                [line.algo],
                [spec.env_id],
                list(seeds),
                folder / line.name if line.name else folder,
                mine_points,
                None,
                n_timesteps,
                mine_hyperparams,
                threads,
                prefix,
                [*train_args, *conf],
            )
            for run in mine:
                overrides[run.path] = mine_hyperparams
                if line.conf_file is not None:
                    conf_files[run.path] = line.conf_file
                if line.label:
                    labels[run.path] = line.label
            runs += mine
    bounded_keys = set(spec.bounded or ())
    kinds = {run.path: "bounded" if bounded_keys & set(run.env_kwargs) else "full" for run in runs}
    return Plan(
        spec, chosen, n_timesteps, runs, kinds, overrides, labels, conf_files, folder.resolve(), backend, copies
    )


def check_plan(planned: Plan) -> None:
    """Load every distinct run's hyperparameters, its overrides on top, so that a bad one fails before any run
    starts."""
    from zoo.algos import env_position_fn
    from zoo.config import load_hyperparams, merge_hyperparams

    seen = set()
    for run in planned.runs:
        overrides = planned.hyperparams.get(run.path, planned.budget.hyperparams)
        conf = planned.conf_files.get(run.path)
        key = (run.algo, kwargs_label(run.env_kwargs), overrides, conf)
        if key in seen:
            continue
        seen.add(key)
        if conf is not None:
            if not conf.is_file():
                raise ValueError(f"{planned.figure.name} needs {conf}, which does not exist: tune {run.algo} first")
            # The tuned file stands alone, so it repeats the paper's entries: what it must hold for this run is
            # settings of its own, wherever they come from.
            tuned, used = merge_hyperparams(run.algo, run.env_id, run.env_kwargs, overrides, conf)
            paper, _ = merge_hyperparams(run.algo, run.env_id, run.env_kwargs, overrides)
            if used == ["default"] or not used or tuned == paper:
                raise ValueError(
                    f"{conf} has no entry for {run.env_id} {to_yaml(run.env_kwargs, flow=True)} (or it holds the "
                    "paper's settings): tune it first (docs/reproducing.md, Tuning) and add its best.yml there"
                )
        hyperparams = load_hyperparams(run.algo, run.env_id, run.env_kwargs, overrides, conf)
        if planned.backend == "jaxmarl" and env_position_fn(hyperparams) is not None:
            line = planned.labels.get(run.path, run.algo)
            raise ValueError(
                f"{planned.figure.name}: the line {line!r} ranks neighbours by metric: lookahead, which needs the "
                "velocities only mpe2 reports: use --backend mpe2 for it"
            )


# ------------------------------------------------------------------------------------------------ command line


def make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m zoo.reproduce", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "figure",
        choices=(*FIGURE_NAMES, "all", "ablations", "tuning"),
        help="the paper's figure, an ablation or a tuning check ('all': the paper's figures, 'ablations': the "
        "ablations, 'tuning': the tuning checks, with --dry-run)",
    )
    parser.add_argument("--budget", choices=list(BUDGETS), default="quick")
    parser.add_argument("--sizes", type=int, nargs="+", default=None, help="values of N instead of the budget's")
    parser.add_argument("--seeds", type=int, nargs="+", default=None, help="seeds instead of the budget's")
    parser.add_argument(
        "--episodes", type=int, default=None, help="episodes per run (or timed, runtime) instead of the budget's"
    )
    parser.add_argument(
        "--observations", nargs="+", choices=OBSERVATIONS, default=list(OBSERVATIONS), help="full and/or bounded"
    )
    parser.add_argument("-f", "--log-folder", default=None, help="runs' folder (default: logs/reproduce/<budget>)")
    parser.add_argument("--out", default=None, help="figure files' folder (default: <log folder>/figures)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of each run")
    parser.add_argument("--jobs", type=int, default=None, help="runs at a time (default: CPUs / threads)")
    parser.add_argument(
        "--backend",
        nargs="+",
        action="extend",
        choices=(*SIMULATORS, *sweep.BACKENDS),
        default=None,
        metavar="BACKEND",
        help="the simulator the runs train on, mpe2 (the default) or jaxmarl (evaluation stays on mpe2), and/or "
        "where they run, local (the default) or ray: e.g. --backend jaxmarl ray",
    )
    parser.add_argument(
        "--n-envs",
        type=int,
        default=None,
        help=f"--backend jaxmarl: env copies of each run (default {JAXMARL_N_ENVS}), with the paper's gradient "
        "steps per transition",
    )
    parser.add_argument("--address", default=None, help="Ray cluster to join (with --backend ray)")
    parser.add_argument("--timeout", type=float, default=None, help="seconds after which a run is stopped as failed")
    parser.add_argument(
        "--repeats", type=int, default=None, help="runtime: interleaved repeats instead of the budget's"
    )
    parser.add_argument(
        "--dry-run",
        action="store_true",
        help="print the runs and their CPU-hours from measured step rates, and run nothing (with --out, "
        "<out>/<figure>_estimate.csv has each run's command too)",
    )
    parser.add_argument(
        "--rates", default=str(estimate.RATES_CSV), help="the step rates of --dry-run (default: %(default)s)"
    )
    parser.add_argument(
        "--calibrate",
        action="store_true",
        help="measure the step rates --rates lacks for these runs, add them to it, and dry-run",
    )
    parser.add_argument(
        "--cpus", type=int, default=None, help="--dry-run: the CPUs the runs share, for the wall clock (default: here)"
    )
    parser.add_argument(
        "--plot-only", action="store_true", help="draw the figure from the runs there are, training none"
    )
    parser.add_argument(
        "--references",
        default=str(REFERENCES_CSV),
        help="no-op, random and hand-coded returns (python -m zoo.references's CSV) for the figure's lines, its "
        "gap-closed column and threshold; 'none': without (default: %(default)s, where it exists)",
    )
    parser.add_argument(
        "--threshold-gap",
        type=float,
        default=THRESHOLD_GAP,
        help="steps-to-threshold: the return this fraction of the way from no-op to the reference (default: "
        "%(default)s)",
    )
    return parser


def split_backends(values: Sequence[str] | None) -> tuple[str, str]:
    """``--backend``'s values as ``(simulator, executor)``: one of :data:`SIMULATORS` (default ``mpe2``) and one
    of ``zoo.sweep.BACKENDS`` (default ``local``).

    :raises ValueError: two simulators or two executors, naming them
    """
    values = list(values or ())
    simulators = list(dict.fromkeys(value for value in values if value in SIMULATORS))
    executors = list(dict.fromkeys(value for value in values if value in sweep.BACKENDS))
    unknown = [value for value in values if value not in SIMULATORS and value not in sweep.BACKENDS]
    if unknown:
        raise ValueError(
            f"--backend {unknown[0]!r}: expected a simulator {list(SIMULATORS)} and/or where the runs run "
            f"{list(sweep.BACKENDS)}"
        )
    for kind, chosen, choices in (("simulators", simulators, SIMULATORS), ("executors", executors, sweep.BACKENDS)):
        if len(chosen) > 1:
            raise ValueError(f"--backend {' '.join(values)} names two {kind}, {chosen}: give one of {list(choices)}")
    return (simulators or ["mpe2"])[0], (executors or ["local"])[0]


def _dry_run_main(parser: argparse.ArgumentParser, args: argparse.Namespace, log_folder: Path, out: Path | None) -> int:
    """``--dry-run``: the plans of the figure (or of every one), checked, and their estimate."""
    from zoo.benchmark.runtime import RUNTIME_ALGOS, check_runtime

    budget = BUDGETS[args.budget]
    groups = {"all": list(PAPER_FIGURES), "ablations": list(ABLATIONS), "tuning": list(TUNING_CHECKS)}
    figures = groups.get(args.figure, [args.figure])
    learning = [figure for figure in figures if figure in FIGURES]

    def plans_on(backend: str, folder: Path | None) -> list[Plan]:
        plans = []
        for name in learning:
            sizes = args.sizes if FIGURES[name].sizes or args.figure not in groups else None
            n_envs = args.n_envs if backend == "jaxmarl" else None
            planned = plan(
                name,
                args.budget,
                folder,
                sizes,
                args.seeds,
                args.observations,
                args.episodes,
                args.threads,
                backend=backend,
                n_envs=n_envs,
            )
            check_plan(planned)
            plans.append(planned)
        return plans

    try:
        plans = plans_on(args.simulator, log_folder)
        # The same figures on the other simulator, for the CPU-hours of each (every run counted, finished or not).
        compare: dict[str, list[Plan] | str] = {args.simulator: plans}
        for other in SIMULATORS:
            if other != args.simulator:
                try:
                    compare[other] = plans_on(other, None)
                except ValueError as error:
                    compare[other] = str(error)
        compare = {backend: compare[backend] for backend in SIMULATORS}
        if "runtime" in figures:
            sizes = args.sizes or budget.runtime_sizes
            episodes, repeats = args.episodes or budget.runtime_episodes, args.repeats or budget.runtime_repeats
            check_runtime(sizes, episodes, repeats)
        cpus = args.cpus or os.cpu_count() or 1
        slots = args.jobs or max(1, cpus // args.threads)
        estimate.dry_run(plans, args.rates, args.calibrate, cpus, slots, args.executor, out, compare if plans else None)
    except (ValueError, TypeError) as error:
        parser.error(str(error))
    if "runtime" in figures:
        print(
            f"\nruntime: n in {list(sizes)}, {episodes} episodes timed, {repeats} repeats, algos "
            f"{list(RUNTIME_ALGOS)} and mpe2 alone, in this process; not estimated (no step rate is measured "
            "for its sizes), and not in the total"
        )
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """The command line; 0 when every run finished, 1 when some failed or were busy (another process writes their
    folders; the figure is drawn from the rest)."""
    from zoo.benchmark.common import machine_line, set_single_thread
    from zoo.benchmark.runtime import check_runtime, runtime, write_runtime

    argv = list(sys.argv[1:] if argv is None else argv)
    parser = make_parser()
    args = parser.parse_args(argv)
    if args.threads < 1:
        parser.error(f"--threads must be >= 1, got {args.threads}")
    if args.jobs is not None and args.jobs < 1:
        parser.error(f"--jobs must be >= 1, got {args.jobs}")
    if args.cpus is not None and args.cpus < 1:
        parser.error(f"--cpus must be >= 1, got {args.cpus}")
    if args.n_envs is not None and args.n_envs < 1:
        parser.error(f"--n-envs must be >= 1, got {args.n_envs}")
    try:
        args.simulator, args.executor = split_backends(args.backend)
    except ValueError as error:
        parser.error(str(error))
    if args.n_envs is not None and args.simulator != "jaxmarl":
        parser.error(
            f"--n-envs {args.n_envs} is for --backend jaxmarl; the mpe2 runs train on one copy, as the paper's"
        )
    args.dry_run = args.dry_run or args.calibrate
    if args.figure == "runtime" and args.simulator == "jaxmarl" and not args.dry_run:
        parser.error("runtime times training on mpe2 in this process; --backend jaxmarl is for the learning figures")
    if args.figure in ("all", "ablations", "tuning") and not args.dry_run:
        parser.error(f"{args.figure!r} is for --dry-run or --calibrate; reproduce one figure at a time")
    budget = BUDGETS[args.budget]
    log_folder = (
        Path(args.log_folder) if args.log_folder else default_log_folder(args.budget, args.simulator, args.n_envs)
    )
    out = Path(args.out) if args.out else log_folder / "figures"
    command = shlex.join(["python", "-m", "zoo.reproduce", *argv])
    # The runtime is measured here, the runs train in their own processes: the machine line shows their threads.
    set_single_thread(args.threads)

    if args.dry_run:
        return _dry_run_main(parser, args, log_folder, out if args.out else None)

    if args.figure == "runtime":
        sizes = args.sizes or budget.runtime_sizes
        episodes = args.episodes or budget.runtime_episodes
        repeats = args.repeats or budget.runtime_repeats
        try:
            check_runtime(sizes, episodes, repeats)
        except ValueError as error:
            parser.error(str(error))
        machine = machine_line()
        print(machine)
        rows = runtime(sizes, episodes, repeats)
        files = write_runtime(rows, out, args.budget, command, machine)
        print("\n".join(f"{kind}: {path}" for kind, path in files.items()))
        return 0

    try:
        planned = plan(
            args.figure,
            args.budget,
            log_folder,
            args.sizes,
            args.seeds,
            args.observations,
            args.episodes,
            args.threads,
            backend=args.simulator,
            n_envs=args.n_envs,
        )
        check_plan(planned)
    except (ValueError, TypeError) as error:
        parser.error(str(error))
    if not 0 < args.threshold_gap <= 1:
        parser.error(f"--threshold-gap must be a fraction in (0, 1], got {args.threshold_gap}")
    references = None if args.references.lower() == "none" else Path(args.references)
    if references is not None and args.references != str(REFERENCES_CSV):
        try:
            load_references(references)
        except (OSError, ValueError) as error:
            parser.error(f"--references: {error}")
    results: list[sweep.RunResult] = []
    interrupted = False
    if not args.plot_only:
        done = iter(range(1, len(planned.runs) + 1))

        def report(result: sweep.RunResult) -> None:
            results.append(result)
            where = f"  log: {result.log}" if result.status in ("failed", "stopped") else ""
            print(
                f"[{next(done)}/{len(planned.runs)}] {result.status:8} {result.run.algo}/{result.run.name} "
                f"{result.seconds:.1f} s{where}",
                flush=True,
            )

        try:
            # The sweep stops its runs on Ctrl-C or SIGTERM (each saves a checkpoint) and raises the interrupt.
            with sigterm_as_keyboard_interrupt():
                if args.executor == "ray":
                    init_kwargs = {"num_cpus": args.jobs} if args.address is None and args.jobs is not None else {}
                    sweep.run_ray(planned.runs, args.address, args.timeout, report, args.threads, **init_kwargs)
                else:
                    jobs = args.jobs or max(1, (os.cpu_count() or 1) // args.threads)
                    sweep.run_local(planned.runs, jobs, args.timeout, report)
        except KeyboardInterrupt:
            interrupted = True
        sweep.write_csv(log_folder / f"{args.figure}_{sweep.CSV_NAME}", results)
        if interrupted:
            unfinished = len(planned.runs) - sum(result.status in ("finished", "skipped") for result in results)
            print(
                f"interrupted: {unfinished} runs not finished; the same command runs them again and skips the "
                "finished ones. The figure below is drawn from the runs there are.",
                file=sys.stderr,
            )
    try:
        files = write_figure(planned, out, command, machine_line(), references, args.threshold_gap)
    except ValueError as error:
        print(error, file=sys.stderr)
        return EXIT_INTERRUPTED if interrupted else 1
    print(Path(files["md"]).read_text())
    print("\n".join(f"{kind}: {path}" for kind, path in files.items()))
    # a busy run is not in the figure either: another process writes its folder
    missing = [result for result in results if result.status in ("failed", "busy")]
    for result in missing:
        where = f"; log: {result.log}" if result.status == "failed" else ""
        print(f"{result.status}: {result.run.algo}/{result.run.name}: {result.error}{where}", file=sys.stderr)
    if interrupted:
        return EXIT_INTERRUPTED
    return 1 if missing else 0


if __name__ == "__main__":
    sys.exit(main())
