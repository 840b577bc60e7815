"""Train one MADDPG-K / MADDPG / IDDPG agent team on a PettingZoo MPE environment (``python -m zoo.train``).

    python -m zoo.train --algo maddpgk --env simple_spread_v4 --env-kwargs N:5 --seed 0 -n 100000
    python -m zoo.train --algo maddpg --env simple_tag_v4 --hyperparams learning_rate:0.001 batch_size:256
    python -m zoo.train --algo maddpgk --env simple_spread_v4 --run-name spread_s0 --save-freq 10000
    python -m zoo.train --algo maddpgk --env simple_spread_v4 --run-name spread_s0 --resume
    python -m zoo.train --algo maddpgk --env simple_spread_v4 --optimize --n-trials 20 --pruner median

The flags follow rl-baselines3-zoo's ``train.py``. Hyperparameters come from ``zoo/hyperparams/<algo>.yml``
(see :mod:`zoo.config`), overridden by ``--env-kwargs``, ``--hyperparams``, ``-n`` and ``--n-envs``;
everything is checked before anything is written or trained.

A run lives in ``<log folder>/<algo>/<run name>/`` (``<env id>_<n>`` without ``--run-name``):

- ``config.yml``: algorithm, environment, seed, env_kwargs, the merged hyperparameters, the number of
  agents and ``critic_input_dims`` (each group's critic input width, constant in n under MADDPG-K
  when observations are bounded);
- ``args.yml``: the parsed command-line arguments; ``command.txt``: the command line (one a line
  for each part of a resumed run);
- ``monitor.csv``: one row per finished training episode, Stable-Baselines3's monitor format, with the
  columns ``r`` (team return), ``l``, ``t`` and ``r_<group>`` (each group's return);
- ``evaluations.npz``: ``timesteps [n_evals]``, ``results`` and ``ep_lengths [n_evals, n_eval_episodes]``
  of the evaluations every ``--eval-freq`` steps, as SB3's ``EvalCallback`` writes them; for an environment
  with the MADDPG paper's benchmark metrics (simple_spread_v4, simple_tag_v4, simple_adversary_v3, see
  :mod:`wrappers.task_metrics`), also one ``[n_evals, n_eval_episodes]`` array per metric, named after it
  (e.g. ``avg_distance``, ``collisions``, ``occupied_landmarks``), from an evaluation env made with
  ``benchmark_data=True``; with several agent groups, also each group's returns as ``results_<group>`` (an
  array a resumed run's earlier part lacked is NaN for its evaluations; see :class:`zoo.callbacks.EvalCallback`);
- ``checkpoints/rl_model_<steps>_steps.zip`` every ``--save-freq`` steps, with
  ``checkpoints/rl_model_replay_buffer_<steps>_steps.pkl`` for the newest only (a buffer is large);
  ``checkpoints/interrupted.zip`` and ``checkpoints/interrupted_replay_buffer.pkl`` when the run is
  stopped by Ctrl-C or SIGTERM (it then exits with status 130);
- ``<env id>.zip``: the trained model, written last, so the run is finished exactly when it exists.

One process writes a run's folder at a time: a run locks it before it writes anything, until it ends
(``.run.lock``, removed then; see :mod:`zoo.run_lock`). Another ``zoo.train`` of the same folder is refused,
naming the process that writes it, and exits with status 75. A killed run's lock holds nothing: ``--resume``
goes on.

``--resume`` (with the same ``--run-name``) loads the checkpoint with the most steps and its replay buffer
and trains the remaining steps, the step count going on from the checkpoint's.

``--optimize`` tunes the hyperparameters with Optuna instead of training one run (see :mod:`zoo.optimize`):
its trials are kept in a study in ``<log folder>/<algo>/optuna/``, which running the same command again
continues.
"""

from __future__ import annotations

import argparse
import math
import os
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.utils import get_device

from sb3_maddpgk.common.checks import one_line
from wrappers.mpe import VEC_ENV_CLASSES
from zoo.checks import check_ints
from zoo.config import ALGOS, BACKENDS, env_arg, hyperparams_path, load_hyperparams, parse_kv
from zoo.experiment import ExperimentManager
from zoo.run_lock import RunFolderBusy
from zoo.runs import check_run_name
from zoo.signals import EXIT_BUSY, EXIT_FAILED, EXIT_INTERRUPTED

# ------------------------------------------------------------------------------------------------ arguments


def make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m zoo.train", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--algo", required=True, choices=ALGOS, help="algorithm")
    parser.add_argument(
        "--env", required=True, type=env_arg, help="mpe2 environment id: simple_spread_v4 or mpe/simple_spread-v4"
    )
    # "extend": a repeated flag adds to the earlier ones rather than silently replacing them.
    parser.add_argument(
        "--env-kwargs", nargs="+", action="extend", default=[], metavar="K:V", help="environment arguments, e.g. N:5"
    )
    parser.add_argument(
        "--hyperparams",
        "-params",
        nargs="+",
        action="extend",
        default=[],
        metavar="K:V",
        help="hyperparameter overrides (YAML values)",
    )
    parser.add_argument(
        "--conf-file", "-conf", default=None, help="hyperparameter file instead of zoo/hyperparams/<algo>.yml"
    )
    parser.add_argument("--seed", type=int, default=None, help="random seed (default: drawn at random and recorded)")
    parser.add_argument("--n-timesteps", "-n", type=int, default=None, help="training steps (overrides n_timesteps)")
    parser.add_argument("--n-envs", type=int, default=None, help="env copies stepped together (overrides n_envs)")
    parser.add_argument(
        "--backend",
        default=None,
        choices=BACKENDS,
        help="simulator of the training env (overrides backend; default mpe2); evaluation is on mpe2",
    )
    parser.add_argument(
        "--eval-backend",
        default="mpe2",
        choices=BACKENDS,
        help="simulator of the evaluations along the way (default mpe2; jaxmarl where mpe2 is too slow, e.g. N=48)",
    )
    parser.add_argument("--vec", default="dummy", choices=sorted(VEC_ENV_CLASSES), help="vec env of the copies")
    parser.add_argument("--tensorboard-log", "-tb", default=None, help="TensorBoard log folder")
    parser.add_argument("--eval-freq", type=int, default=25_000, help="evaluate every this many steps (<= 0: never)")
    parser.add_argument("--eval-episodes", type=int, default=5, help="episodes per evaluation")
    parser.add_argument("--save-freq", type=int, default=-1, help="checkpoint every this many steps (<= 0: never)")
    parser.add_argument("--log-folder", "-f", default="logs", help="log folder")
    parser.add_argument("--run-name", default=None, help="run folder name (default: <env>_<next id>)")
    parser.add_argument("--device", default="auto", help="torch device: auto, cpu, cuda")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest on small networks)")
    parser.add_argument("--progress", action="store_true", help="show a progress bar")
    parser.add_argument("--verbose", type=int, default=1, choices=(0, 1, 2), help="0 quiet, 1 info, 2 debug")
    parser.add_argument("--resume", action="store_true", help="continue the run --run-name from its newest checkpoint")
    parser.add_argument(
        "--allow-pickle",
        action="store_true",
        help="with --resume: also read a checkpoint's replay buffer and training state pickled by an older version "
        "(unpickling can run code: only for runs you trust)",
    )
    tuning = parser.add_argument_group(
        "hyperparameter tuning", "with --optimize: an Optuna study instead of one run (see zoo.optimize)"
    )
    tuning.add_argument(
        "--optimize",
        "--optimize-hyperparameters",
        dest="optimize",
        action="store_true",
        help="tune the hyperparameters (--eval-freq, --save-freq, --run-name, --tensorboard-log, --progress unused)",
    )
    tuning.add_argument("--n-trials", type=int, default=None, help="trials to run this time (default: 500)")
    tuning.add_argument(
        "--max-total-trials",
        type=int,
        default=None,
        help="stop once the study holds this many complete or pruned trials, earlier runs' included",
    )
    tuning.add_argument(
        "--optimization-timeout",
        type=float,
        default=None,
        help="start no trial after this many seconds (Optuna's timeout; running trials finish)",
    )
    tuning.add_argument(
        "--max-updates-per-step",
        type=float,
        default=None,
        help="prune, before it trains, a sample making more gradient steps per environment step than this",
    )
    tuning.add_argument("--n-jobs", type=int, default=None, help="trials run in parallel threads (default: 1)")
    tuning.add_argument("--sampler", default=None, choices=("random", "tpe"), help="Optuna sampler (default: tpe)")
    tuning.add_argument(
        "--pruner", default=None, choices=("median", "halving", "none"), help="Optuna pruner (default: median)"
    )
    tuning.add_argument(
        "--n-startup-trials",
        type=int,
        default=None,
        help="trials sampled at random, and run without pruning, before TPE and the median pruner act (default: 10)",
    )
    tuning.add_argument(
        "--n-evaluations",
        type=int,
        default=None,
        help="evaluations of each trial, evenly spaced (default: one per 25000 steps, at least 1)",
    )
    tuning.add_argument(
        "--trial-seeds",
        nargs="+",
        type=int,
        default=None,
        metavar="S",
        help="score each trial on these seeds: one model per seed, trained in lockstep, the value and each "
        "evaluation the mean over seeds (default: --seed alone)",
    )
    tuning.add_argument(
        "--objective",
        default=None,
        choices=("team", "cross-play"),
        help="what a trial maximises: the team return, or (competitive envs) the cross-play score, each group "
        "against the hand-coded reference playing the others (zoo.crossplay; default: team)",
    )
    tuning.add_argument(
        "--storage",
        default=None,
        help="database URL of the study, e.g. postgresql://user@host/db for several machines "
        "(default: sqlite:///<log folder>/<algo>/optuna/<env id>[_<env kwargs>].db)",
    )
    tuning.add_argument("--study-name", default=None, help="study name (default: <algo>_<env id>[_<env kwargs>])")
    tuning.add_argument(
        "--enqueue-trial",
        nargs="+",
        default=None,
        metavar="FILE[:ENTRY]",
        help="run first a trial with the sampled hyperparameters of these hyperparameter-file entries (e.g. "
        "zoo/hyperparams/tuned/maddpgk.yml:simple_spread_v4_N3), each once per study; the keys an entry leaves "
        "out are sampled",
    )
    return parser


_INT_MAX = 2**63 - 1
"""The largest integer a flag may be: int64's, the width of the arrays that counts size."""


def _check_args(args: argparse.Namespace) -> None:
    """Checks argparse cannot make; raise ValueError naming the offending value."""
    for name in ("n_timesteps", "n_envs"):
        value = getattr(args, name)
        if value is not None and value < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {value}")
        if value is not None and value > _INT_MAX:
            raise ValueError(f"--{name.replace('_', '-')} must be at most 2**63 - 1, got {value}")
    if args.seed is not None and not 0 <= args.seed < 2**32:
        # NumPy's global generator, which SB3 seeds with it, takes no other
        raise ValueError(f"--seed must be in [0, 2**32 - 1], got {args.seed}")
    if args.eval_episodes < 1:
        raise ValueError(f"--eval-episodes must be >= 1, got {args.eval_episodes}")
    for name in ("eval_episodes", "eval_freq", "save_freq"):
        value = getattr(args, name)
        if value > _INT_MAX:
            raise ValueError(f"--{name.replace('_', '-')} must be at most 2**63 - 1, got {value}")
        if value < -_INT_MAX - 1:
            raise ValueError(f"--{name.replace('_', '-')} must be at least -2**63, got {value}")
    cpus = os.cpu_count() or 1
    if not 1 <= args.threads <= cpus:
        raise ValueError(f"--threads must be between 1 and {cpus} (the CPUs of this machine), got {args.threads}")
    _check_device(args.device)
    if args.run_name is not None:
        try:
            check_run_name(args.run_name)
        except ValueError:
            raise ValueError(
                f"--run-name {args.run_name!r} names the run's folder: use letters, digits and '_.+=-', "
                "starting with a letter or digit"
            ) from None
    for flag, folder in (("--log-folder", args.log_folder), ("--tensorboard-log", args.tensorboard_log)):
        if folder is not None:
            _check_folder(flag, folder)
    if args.optimize and args.resume:
        raise ValueError(
            "--optimize cannot be combined with --resume: a study continues when the same --optimize command "
            "runs again (its trials are kept in --storage)"
        )
    if args.resume and args.run_name is None:
        raise ValueError("--resume needs the --run-name of the run to continue")
    if args.conf_file is not None and not Path(args.conf_file).is_file():
        raise ValueError(f"--conf-file {args.conf_file!r} is not a file")
    # Defaults of the tuning flags; None on the command line tells a flag given from one left out.
    tuning = {
        "n_trials": 500,
        "max_total_trials": None,
        "optimization_timeout": None,
        "max_updates_per_step": None,
        "n_jobs": 1,
        "sampler": "tpe",
        "pruner": "median",
        "n_startup_trials": 10,
        "n_evaluations": None,
        "trial_seeds": None,
        "objective": "team",
        "storage": None,
        "study_name": None,
        "enqueue_trial": None,
    }
    if not args.optimize:
        given = [name for name in tuning if getattr(args, name) is not None]
        if given:
            flag = f"--{given[0].replace('_', '-')}"
            raise ValueError(f"{flag} {getattr(args, given[0])!r} is for hyperparameter tuning: add --optimize")
    else:
        for name, default in tuning.items():
            if getattr(args, name) is None:
                setattr(args, name, default)
        for name, least in (
            ("n_trials", 1),
            ("max_total_trials", 1),
            ("n_jobs", 1),
            ("n_startup_trials", 0),
            ("n_evaluations", 1),
        ):
            value = getattr(args, name)
            if value is not None and value < least:
                raise ValueError(f"--{name.replace('_', '-')} must be >= {least}, got {value}")
        timeout = args.optimization_timeout
        if timeout is not None and not (math.isfinite(timeout) and timeout > 0):
            raise ValueError(f"--optimization-timeout must be a positive number of seconds, got {timeout}")
        most = args.max_updates_per_step
        if most is not None and not (math.isfinite(most) and most > 0):
            raise ValueError(f"--max-updates-per-step must be a positive number, got {most}")
        if args.trial_seeds is not None:
            check_ints("--trial-seeds", args.trial_seeds)
            too_large = [seed for seed in args.trial_seeds if seed >= 2**32]
            if too_large:
                raise ValueError(f"--trial-seeds must be in [0, 2**32 - 1] as --seed, got {too_large[0]}")
        if args.storage is not None and "://" not in args.storage:
            raise ValueError(
                "--storage must be a database URL such as sqlite:///study.db or postgresql://user@host/db, "
                f"got {args.storage!r}"
            )
        if args.study_name is not None:
            try:
                check_run_name(args.study_name)
            except ValueError:
                raise ValueError(
                    f"--study-name {args.study_name!r} names the study's output folder: use letters, digits "
                    "and '_.+=-', starting with a letter or digit"
                ) from None


def _check_device(device: str) -> None:
    """A device torch can hold a tensor on, after SB3's fallback from ``auto`` and ``cuda`` to the CPU."""
    try:
        resolved = get_device(device)
    except RuntimeError as error:
        raise ValueError(f"--device {device!r} is not a torch device: {one_line(error)}") from None
    if resolved.type == "meta":
        raise ValueError(f"--device {device!r} holds no data: expected cpu, cuda or another device with memory")
    try:
        th.empty(0, device=resolved)
    except RuntimeError as error:
        raise ValueError(f"--device {device!r} cannot be used here: {one_line(error)}") from None


def _check_folder(flag: str, folder: str) -> None:
    """A folder the run can create: none of the path's existing parts may be a file."""
    for part in (Path(folder), *Path(folder).parents):
        if part.exists():
            if not part.is_dir():
                raise ValueError(f"{flag} {str(folder)!r}: {str(part)!r} is a file, not a folder")
            return


# ------------------------------------------------------------------------------------------------ main


def prepare(argv: Sequence[str]) -> tuple[argparse.Namespace, dict[str, Any]]:
    """Parse and check everything a run needs, writing nothing.

    :return: the arguments (``seed`` filled in) and the checked hyperparameters
    :raises ValueError: a bad algorithm, environment, argument or hyperparameter, named in the message
    """
    args = make_parser().parse_args(argv)
    _check_args(args)
    env_kwargs = parse_kv(args.env_kwargs, "--env-kwargs", example="N:5")
    overrides = parse_kv(args.hyperparams, "--hyperparams")
    if args.n_timesteps is not None:
        overrides["n_timesteps"] = args.n_timesteps
    if args.n_envs is not None:
        overrides["n_envs"] = args.n_envs
    if args.backend is not None:
        overrides["backend"] = args.backend
    hyperparams = load_hyperparams(
        args.algo, args.env, env_kwargs, overrides, hyperparams_path(args.algo, args.conf_file)
    )
    if (hyperparams.get("backend") or "mpe2") == "jaxmarl" and args.vec != "dummy":
        raise ValueError(
            f"--vec {args.vec} with backend jaxmarl: JaxMARL steps every copy in one jitted call in this process, "
            "with no vec env of its own to choose; leave --vec out, or train on backend mpe2"
        )
    if args.seed is None:
        args.seed = int(np.random.randint(2**31 - 1))
    args.env_kwargs_parsed = env_kwargs
    return args, hyperparams


def main(argv: Sequence[str] | None = None) -> int:
    """Train one run, or tune with ``--optimize``; return 0 when finished, :data:`EXIT_INTERRUPTED` when stopped
    (a run saves a checkpoint that ``--resume`` continues from), :data:`EXIT_FAILED` on a non-finite loss
    (nothing saved after it: the previous checkpoints are the good ones), :data:`EXIT_BUSY` when another process
    writes the run's folder (nothing written)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = make_parser()
    try:
        args, hyperparams = prepare(argv)
    except (ValueError, TypeError) as error:
        parser.error(str(error))
    th.set_num_threads(args.threads)
    if args.optimize:
        # Optuna is imported only to tune.
        from zoo import optimize

        try:
            study = optimize.prepare_study(args, hyperparams)
        except (ValueError, TypeError) as error:
            parser.error(str(error))
        return optimize.run_study(args, study)

    command = shlex.join([sys.executable, "-m", "zoo.train", *argv])
    # The run's folder stays locked until the run has ended, however it ends.
    with ExperimentManager(args, hyperparams, command) as experiment:
        try:
            model = experiment.setup_experiment()
        except RunFolderBusy as error:
            print(f"{parser.prog}: error: {error}", file=sys.stderr)
            return EXIT_BUSY
        except (ValueError, TypeError) as error:
            parser.error(str(error))
        try:
            finished = experiment.learn(model)
        except Exception as error:
            # Nothing was saved after the error: the newest checkpoint is the last good one.
            good = experiment.last_good_checkpoint()
            where = (
                f"the last good checkpoint is {good} (continue with --resume)" if good else "no checkpoint was saved"
            )
            if isinstance(error, FloatingPointError):  # its message names the loss, the step and the likely cause
                # The error last, as a traceback ends, where a sweep's summary reads it.
                print(f"Training stopped on a non-finite value; {where}\nFloatingPointError: {error}", file=sys.stderr)
                return EXIT_FAILED
            print(f"Training stopped on an error; {where}", file=sys.stderr)
            raise
        if not finished:
            return EXIT_INTERRUPTED
        experiment.save_trained_model(model)
        return 0


if __name__ == "__main__":
    sys.exit(main())
