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
  :mod:`wrappers.benchmark`), also one ``[n_evals, n_eval_episodes]`` array per metric, named after it
  (e.g. ``avg_distance``, ``collisions``, ``occupied_landmarks``), from an evaluation env made with
  ``benchmark_data=True``; with several agent groups, also each group's returns as ``results_<group>`` (an
  array a resumed run's earlier part lacked is NaN for its evaluations; see :class:`zoo.callbacks.EvalCallback`);
- ``checkpoints/rl_model_<steps>_steps.zip`` every ``--save-freq`` steps, with
  ``checkpoints/rl_model_replay_buffer_<steps>_steps.pkl`` for the newest only (a buffer is large);
  ``checkpoints/interrupted.zip`` and ``checkpoints/interrupted_replay_buffer.pkl`` when the run is
  stopped by Ctrl-C or SIGTERM (it then exits with status 130);
- ``<env id>.zip``: the trained model, written last, so the run is finished exactly when it exists.

``--resume`` (with the same ``--run-name``) loads the checkpoint with the most steps and its replay buffer
and trains the remaining steps, the step count going on from the checkpoint's.

``--optimize`` tunes the hyperparameters with Optuna instead of training one run (see :mod:`zoo.optimize`):
its trials are kept in a study in ``<log folder>/<algo>/optuna/``, which running the same command again
continues.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback, CallbackList

from wrappers.benchmark import has_benchmark
from wrappers.mpe import VEC_ENV_CLASSES, make_mpe_env
from zoo.algos import ALGO_CLASSES, create_model
from zoo.callbacks import (
    CHECKPOINT_DIR,
    INTERRUPTED,
    CheckpointCallback,
    EvalCallback,
    MonitorCallback,
    atomic_save_model,
    checkpoint_steps,
    newest_checkpoint,
    replay_buffer_path,
    save_checkpoint,
)
from zoo.config import ALGOS, env_arg, hyperparams_path, load_hyperparams, parse_kv, split_hyperparams
from zoo.utils import (
    MONITOR_NAME,
    atomic_save_yaml,
    atomic_write_text,
    check_run_name,
    is_finished,
    load_run_config,
    load_yaml,
    model_name,
    run_dir,
    save_run_config,
    sigterm_as_keyboard_interrupt,
    to_yaml,
)

ARGS_NAME = "args.yml"
COMMAND_NAME = "command.txt"
EXIT_INTERRUPTED = 130
"""Exit status of a stopped run (128 + SIGINT, as shells report Ctrl-C)."""

EVAL_SEED_OFFSET = 10_000
"""The evaluation env is seeded with ``seed + EVAL_SEED_OFFSET`` so it never replays a training episode."""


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
        "--storage",
        default=None,
        help="database URL of the study, e.g. postgresql://user@host/db for several machines "
        "(default: sqlite:///<log folder>/<algo>/optuna/<env id>[_<env kwargs>].db)",
    )
    tuning.add_argument("--study-name", default=None, help="study name (default: <algo>_<env id>[_<env kwargs>])")
    return parser


def _check_args(args: argparse.Namespace) -> None:
    """Checks argparse cannot make; raise ValueError naming the offending value."""
    for name in ("n_timesteps", "n_envs"):
        value = getattr(args, name)
        if value is not None and value < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {value}")
    if args.seed is not None and args.seed < 0:
        raise ValueError(f"--seed must be >= 0, got {args.seed}")
    if args.eval_episodes < 1:
        raise ValueError(f"--eval-episodes must be >= 1, got {args.eval_episodes}")
    if args.threads < 1:
        raise ValueError(f"--threads must be >= 1, got {args.threads}")
    if args.run_name is not None:
        check_run_name(args.run_name)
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
        "n_jobs": 1,
        "sampler": "tpe",
        "pruner": "median",
        "n_startup_trials": 10,
        "n_evaluations": None,
        "storage": None,
        "study_name": None,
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


# ------------------------------------------------------------------------------------------------ main


def prepare(argv: Sequence[str]) -> tuple[argparse.Namespace, dict[str, Any]]:
    """Parse and check everything a run needs, writing nothing.

    :return: the arguments (``seed`` filled in) and the checked hyperparameters
    :raises ValueError: a bad algorithm, environment, argument or hyperparameter, named in the message
    """
    args = make_parser().parse_args(argv)
    _check_args(args)
    env_kwargs = parse_kv(args.env_kwargs)
    overrides = parse_kv(args.hyperparams)
    if args.n_timesteps is not None:
        overrides["n_timesteps"] = args.n_timesteps
    if args.n_envs is not None:
        overrides["n_envs"] = args.n_envs
    hyperparams = load_hyperparams(
        args.algo, args.env, env_kwargs, overrides, hyperparams_path(args.algo, args.conf_file)
    )
    if args.seed is None:
        args.seed = int(np.random.randint(2**31 - 1))
    args.env_kwargs_parsed = env_kwargs
    return args, hyperparams


def main(argv: Sequence[str] | None = None) -> int:
    """Train one run; return 0 when finished, :data:`EXIT_INTERRUPTED` when stopped (a checkpoint is saved)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = make_parser()
    try:
        args, hyperparams = prepare(argv)
    except (ValueError, TypeError) as error:
        parser.error(str(error))
    if args.optimize:
        from zoo.optimize import optimize

        return optimize(args, hyperparams)
    zoo_params, _ = split_hyperparams(hyperparams)
    n_timesteps = zoo_params.get("n_timesteps")
    if n_timesteps is None:
        parser.error(f"no n_timesteps for {args.algo} on {args.env}: pass -n or set it in the hyperparameter file")
    n_envs = zoo_params.get("n_envs", 1)
    env_kwargs = zoo_params.get("env_kwargs") or {}
    th.set_num_threads(args.threads)

    # The run's folder, and on --resume the checkpoint to go on from, before any env or file is made.
    path = run_dir(args.log_folder, args.algo, args.env, args.run_name)
    checkpoint_dir = path / CHECKPOINT_DIR
    checkpoint = None
    if args.run_name is not None and is_finished(path, args.env):
        parser.error(f"the run {path} is finished ({model_name(args.env)} exists): pick another --run-name")
    if args.resume:
        config = load_run_config(path)
        if config and (config.get("algo"), config.get("env")) != (args.algo, args.env):
            parser.error(
                f"--resume: {path} holds a run of {config.get('algo')} on {config.get('env')}, "
                f"not {args.algo} on {args.env}"
            )
        checkpoint = newest_checkpoint(checkpoint_dir) if checkpoint_dir.is_dir() else None
        if checkpoint is None:
            parser.error(f"--resume: no checkpoint with its replay buffer in {checkpoint_dir}")
        if config.get("seed") is not None:
            args.seed = int(config["seed"])
        # The checkpoint holds the hyperparameters it was trained with; others on the command line would
        # be recorded in config.yml without taking effect. Only the step budget may change.
        asked = load_yaml(to_yaml({k: v for k, v in hyperparams.items() if k != "n_timesteps"}))
        saved = {k: v for k, v in (config.get("hyperparams") or {}).items() if k != "n_timesteps"}
        changed = sorted(key for key in {*asked, *saved} if asked.get(key) != saved.get(key))
        if config and changed:
            parser.error(f"--resume: the hyperparameters {changed} differ from those of the run in {path}")
    start_steps = checkpoint_steps(checkpoint) if checkpoint is not None else 0

    # Environments. A resumed run's env gets a fresh seed so it does not replay the first episodes.
    try:
        env = make_mpe_env(args.env, n_envs=n_envs, vec=args.vec, seed=args.seed + start_steps, **env_kwargs)
    except (ValueError, TypeError) as error:
        parser.error(str(error))
    eval_env = None
    if args.eval_freq > 0:
        # Benchmark data only for evaluation: the training env is left as configured.
        eval_kwargs = {**env_kwargs, "benchmark_data": True} if has_benchmark(args.env) else env_kwargs
        eval_env = make_mpe_env(args.env, n_envs=1, seed=args.seed + EVAL_SEED_OFFSET, **eval_kwargs)

    # Model.
    if checkpoint is not None:
        model = ALGO_CLASSES[args.algo].load(
            checkpoint, env=env, device=args.device, tensorboard_log=args.tensorboard_log
        )
        model.load_replay_buffer(replay_buffer_path(checkpoint))
        if args.verbose >= 1:
            print(f"Resuming from {checkpoint} at {model.num_timesteps} steps")
    else:
        try:
            model = create_model(
                args.algo,
                env,
                hyperparams,
                tensorboard_log=args.tensorboard_log,
                verbose=args.verbose,
                seed=args.seed,
                device=args.device,
            )
        except (ValueError, TypeError) as error:
            # E.g. a k the environment's groups do not have: still before any file is written.
            env.close()
            parser.error(f"{args.algo} on {args.env}: {error}")
        if checkpoint_dir.is_dir():
            # Checkpoints of an earlier attempt at this run would be taken for this one's by --resume.
            for stale in [*checkpoint_dir.glob("*.zip"), *checkpoint_dir.glob("*.pkl")]:
                stale.unlink()

    # Files describing the run, then the callbacks that write during training.
    # Without --run-name the id is claimed only now, so a run that failed its checks takes none.
    path = run_dir(args.log_folder, args.algo, args.env, args.run_name, create=True)
    checkpoint_dir = path / CHECKPOINT_DIR
    save_run_config(
        path,
        args.algo,
        args.env,
        args.seed,
        args.env_kwargs_parsed,
        hyperparams,
        critic_input_dims=dict(model.policy.critic_input_dims),
        n_agents=env.agent_groups.n_agents,
    )
    recorded = {key: value for key, value in vars(args).items() if key != "env_kwargs_parsed"}
    atomic_save_yaml(path / ARGS_NAME, recorded)
    command = shlex.join([sys.executable, "-m", "zoo.train", *argv]) + "\n"
    if checkpoint is not None and (path / COMMAND_NAME).is_file():
        # A resumed run keeps the command lines of its earlier parts, one a line.
        command = (path / COMMAND_NAME).read_text() + command
    atomic_write_text(path / COMMAND_NAME, command)
    if args.verbose >= 1:
        print(f"Run folder: {path}")

    monitor = MonitorCallback(path / MONITOR_NAME, args.env, env.agent_groups.names, resume=checkpoint is not None)
    callbacks: list[BaseCallback] = [monitor]
    if args.save_freq > 0:
        callbacks.append(CheckpointCallback(args.save_freq, checkpoint_dir, verbose=args.verbose))
    if eval_env is not None:
        evaluations = EvalCallback(
            eval_env,
            n_eval_episodes=args.eval_episodes,
            eval_freq=args.eval_freq,
            log_path=path,
            verbose=args.verbose,
            resume=checkpoint is not None,
        )
        callbacks.append(evaluations)

    # Learn; a stop saves a checkpoint that --resume continues from.
    remaining = n_timesteps - model.num_timesteps
    try:
        with sigterm_as_keyboard_interrupt():
            if remaining > 0:
                model.learn(
                    remaining,
                    callback=CallbackList(callbacks),
                    reset_num_timesteps=checkpoint is None,
                    tb_log_name=path.name,
                    progress_bar=args.progress,
                )
    except KeyboardInterrupt:
        monitor.close()
        saved = save_checkpoint(model, checkpoint_dir / f"{INTERRUPTED}.zip")
        print(f"Interrupted at {model.num_timesteps} steps; saved {saved}; continue with --resume", file=sys.stderr)
        env.close()
        if eval_env is not None:
            eval_env.close()
        return EXIT_INTERRUPTED
    finally:
        monitor.close()

    env.close()
    if eval_env is not None:
        eval_env.close()
    # The model last: its existence marks the run as finished.
    atomic_save_model(model, path / model_name(args.env))
    if args.verbose >= 1:
        print(f"Saved {path / model_name(args.env)} after {model.num_timesteps} steps")
    return 0


if __name__ == "__main__":
    sys.exit(main())
