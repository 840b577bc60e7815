"""Learning curves and final returns of zoo runs (``python -m zoo.plots``).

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

    python -m zoo.plots --log-folder logs --algos maddpgk maddpg --envs simple_spread_v4 \\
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
import sys
from collections.abc import Sequence
from pathlib import Path

from wrappers.registry import RetiredEnvError, module_style_id
from zoo.config import zoo_env_id
from zoo.plots.drawing import plot_curves
from zoo.plots.load import SOURCES, X_AXES, default_source, find_runs, load_evaluations
from zoo.plots.statistics import (
    CURVE_COLUMNS,
    Thresholds,
    comparisons,
    comparisons_markdown,
    curve_rows,
    evaluation_curves,
    final_markdown,
    final_table,
    gap_thresholds,
    learning_curves,
    references_for,
)
from zoo.references import load_references
from zoo.runs import EVALUATIONS_NAME, MONITOR_NAME
from zoo.tables import write_csv


def env_filter(value: str) -> str:
    """``type=`` of ``--envs``: the canonical id, or an id of another mpe2 version as written (older runs)."""
    try:
        return zoo_env_id(value)
    except RetiredEnvError:
        return module_style_id(value)
    except (TypeError, ValueError) as error:
        raise argparse.ArgumentTypeError(str(error)) from error


def make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m zoo.plots", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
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
