"""Evaluate a trained run and record it as a GIF (``python -m zoo.enjoy``).

    python -m zoo.enjoy --algo maddpgk --env simple_spread_v4                  # the latest run, its final model
    python -m zoo.enjoy --algo maddpgk --env simple_spread_v4 --exp-id 2 --n-episodes 20 --no-render
    python -m zoo.enjoy --algo maddpg --env simple_tag_v4 --run-name tag_s0 --load-checkpoint 50000
    python -m zoo.enjoy --algo maddpgk --env simple_spread_v4 --run-name spread_s0 --load-last-checkpoint \\
        --gif spread.gif --gif-episodes 3 --fps 15

The flags follow rl-baselines3-zoo's ``enjoy.py``. The run is ``<log folder>/<algo>/<run name>/`` as
``python -m zoo.train`` writes it: ``--run-name``, or ``--exp-id N`` for ``<env id>_<N>`` (0, the default:
the largest ``N``). The model is the run's final ``<env id>.zip``, or with ``--load-checkpoint STEPS`` /
``--load-last-checkpoint`` one of ``checkpoints/``. The environment gets the arguments the run was trained
with (``config.yml``), updated by ``--env-kwargs``, and reports what the run's metric ranks neighbours by
(velocities too for ``metric: lookahead``).

The model plays ``--n-episodes`` complete episodes (or episodes until ``-n`` steps have been played) and the
mean and standard deviation of the team return (the sum over agents), of each group's return and of the
episode length are printed. Unless ``--no-render`` is given, it then plays ``--gif-episodes`` more from the
same seed, so the first of them is the first evaluation episode, drawn off screen (``render_mode="rgb_array"``,
no display needed) into a GIF: ``--gif PATH``, by default (also for ``--gif`` without a path and for
``--record``) ``<run folder>/videos/<env id>.gif``, for a checkpoint ``<env id>_<checkpoint name>.gif``.

Every argument is checked before anything is played or written; a bad one, a missing run, model or
checkpoint ends the command with status 2 and a message saying what exists.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch as th

from sb3_maddpgk.common.checks import check_int
from sb3_maddpgk.common.save_util import atomic_write_bytes
from wrappers.mpe import check_env_kwargs, make_mpe_env, make_mpe_parallel_env
from wrappers.task_metrics import EpisodeBenchmark, has_benchmark, make_benchmark
from zoo.algos import ALGO_CLASSES, env_position_fn
from zoo.callbacks import CHECKPOINT_DIR, INTERRUPTED, checkpoint_steps
from zoo.config import ALGOS, env_arg, parse_kv
from zoo.runs import check_run_name, get_latest_run_id, load_run_config, model_name

VIDEO_DIR = "videos"
"""Folder of a run's GIFs."""

DEFAULT_FPS = 10
"""Frames per second of a GIF when the environment names none (mpe2's ``render_fps`` is 10)."""
MAX_FPS = 50
"""GIF delays come in hundredths of a second and many viewers show delays under 0.02 s as 0.1 s."""

DEFAULT_N_EPISODES = 5
DEFAULT_MAX_FRAMES = 300
"""A 700 x 700 frame takes 1.5 MB until the GIF is written."""

_DEFAULT_GIF = object()
"""``--gif`` given without a path."""


class RunNotFoundError(ValueError):
    """A run folder, model or checkpoint that does not exist; the message says what does."""


@dataclass
class Episodes:
    """Complete episodes: team returns, each group's returns and lengths, one entry per episode."""

    returns: list[float] = field(default_factory=list)
    group_returns: dict[str, list[float]] = field(default_factory=dict)
    lengths: list[int] = field(default_factory=list)
    metrics: dict[str, list[float]] = field(default_factory=dict)
    """The MADDPG paper's benchmark metrics of each episode (:mod:`wrappers.task_metrics`), when measured."""

    def add(
        self,
        team_return: float,
        group_returns: Mapping[str, float],
        length: int,
        metrics: Mapping[str, float] | None = None,
    ) -> None:
        self.returns.append(float(team_return))
        for name, value in group_returns.items():
            self.group_returns.setdefault(name, []).append(float(value))
        self.lengths.append(int(length))
        for name, value in (metrics or {}).items():
            self.metrics.setdefault(name, []).append(float(value))

    def __len__(self) -> int:
        return len(self.returns)

    def summary(self) -> str:
        """Mean +/- standard deviation of the team return, of each group's (if there are several groups)
        and of the episode length, one a line."""
        lines = [f"Team return: {_mean_std(self.returns)}"]
        if len(self.group_returns) > 1:
            lines += [f"  {name}: {_mean_std(values)}" for name, values in self.group_returns.items()]
        lines.append(f"Episode length: {_mean_std(self.lengths)}")
        lines += [f"{name}: {_mean_std(values)}" for name, values in self.metrics.items()]
        return "\n".join(lines)


@dataclass
class GifRecording:
    """What :func:`record_gif` wrote: the GIF, its frame count and rate, and the complete episodes in it."""

    path: Path
    n_frames: int
    fps: float
    episodes: Episodes


def _mean_std(values: Sequence[float]) -> str:
    return f"{np.mean(values):.2f} +/- {np.std(values):.2f}"


def _count(n: int, what: str) -> str:
    return f"{n} {what}" if n == 1 else f"{n} {what}s"


def _check_fps(fps: Any) -> float:
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not 0 < fps <= MAX_FPS:
        raise ValueError(
            f"fps must be a number in (0, {MAX_FPS}], got {fps!r} "
            "(many GIF viewers slow faster GIFs down to 10 frames per second)"
        )
    return float(fps)


def _check_gif_path(path: str | Path) -> Path:
    path = Path(path)
    if path.suffix.lower() != ".gif":
        raise ValueError(f"the GIF path must end in .gif, got {str(path)!r}")
    if path.is_dir():
        raise ValueError(f"the GIF path {str(path)!r} is a folder")
    return path


# ------------------------------------------------------------------------------------------------ finding


def _names(folder: Path, pattern: str = "*") -> list[str]:
    return sorted(p.name for p in folder.glob(pattern) if not p.name.startswith("."))


def find_run(log_folder: str | Path, algo: str, env_id: str, run_name: str | None = None, exp_id: int = 0) -> Path:
    """The run folder ``<log_folder>/<algo>/<run_name>``, or ``<env_id>_<exp_id>`` (``exp_id`` 0: the latest).

    :raises RunNotFoundError: naming the folder looked for and the runs there are
    """
    check_int("exp_id", exp_id, 0)
    algo_path = Path(log_folder) / algo
    if not algo_path.is_dir():
        where = Path(log_folder)
        there = f"{where} holds {_names(where)}" if where.is_dir() else f"{where} does not exist"
        raise RunNotFoundError(f"no runs of {algo} in {where}: {algo_path} is not a folder ({there})")
    folders = [name for name in _names(algo_path) if (algo_path / name).is_dir()]
    runs = f"the runs in {algo_path} are {folders}" if folders else f"there are no runs in {algo_path}"
    if run_name is not None:
        path = algo_path / check_run_name(run_name)
    elif exp_id == 0:
        latest = get_latest_run_id(algo_path, env_id)
        if latest == 0:
            raise RunNotFoundError(f"no run {env_id}_<N> in {algo_path}; {runs}")
        path = algo_path / f"{env_id}_{latest}"
    else:
        path = algo_path / f"{env_id}_{exp_id}"
    if not path.is_dir():
        raise RunNotFoundError(f"no run folder {path}; {runs}")
    return path


def list_checkpoints(run_path: str | Path) -> dict[Path, int]:
    """The run's checkpoints (``rl_model_<steps>_steps.zip``, ``interrupted.zip``) and their steps, fewest first."""
    folder = Path(run_path) / CHECKPOINT_DIR
    if not folder.is_dir():
        return {}
    paths = [folder / name for name in _names(folder, "rl_model_*_steps.zip")]
    if (folder / f"{INTERRUPTED}.zip").is_file():
        paths.append(folder / f"{INTERRUPTED}.zip")
    found = {path: checkpoint_steps(path) for path in paths}
    return dict(sorted(found.items(), key=lambda item: (item[1], item[0].stat().st_mtime_ns)))


def _describe_checkpoints(checkpoints: Mapping[Path, int]) -> str:
    if not checkpoints:
        return "it has no checkpoints"
    return "its checkpoints are " + ", ".join(f"{path.name} ({steps} steps)" for path, steps in checkpoints.items())


def find_model(
    log_folder: str | Path,
    algo: str,
    env_id: str,
    run_name: str | None = None,
    exp_id: int = 0,
    checkpoint: int | None = None,
    last_checkpoint: bool = False,
) -> Path:
    """The model file of a run (see :func:`find_run` and :func:`model_in_run`).

    :raises RunNotFoundError: naming what is missing and what exists
    """
    _check_checkpoint(checkpoint, last_checkpoint)
    return model_in_run(find_run(log_folder, algo, env_id, run_name, exp_id), env_id, checkpoint, last_checkpoint)


def _check_checkpoint(checkpoint: int | None, last_checkpoint: bool) -> None:
    if checkpoint is not None and last_checkpoint:
        raise ValueError("give a checkpoint's steps or last_checkpoint, not both")
    check_int("checkpoint", checkpoint, 0, allow_none=True)


def model_in_run(
    run_path: str | Path, env_id: str, checkpoint: int | None = None, last_checkpoint: bool = False
) -> Path:
    """The run's final ``<env_id>.zip``, its checkpoint of ``checkpoint`` steps, or with ``last_checkpoint``
    the checkpoint with the most steps.

    :raises RunNotFoundError: naming the missing file and the checkpoints the run has
    """
    _check_checkpoint(checkpoint, last_checkpoint)
    path = Path(run_path)
    if checkpoint is None and not last_checkpoint:
        final = path / model_name(env_id)
        if not final.is_file():
            raise RunNotFoundError(
                f"no model {final}: the run has not finished; {_describe_checkpoints(list_checkpoints(path))} "
                "(load one with --load-checkpoint STEPS or --load-last-checkpoint)"
            )
        return final
    checkpoints = list_checkpoints(path)
    if not checkpoints:
        raise RunNotFoundError(f"no checkpoint in {path / CHECKPOINT_DIR}: the run has none")
    if last_checkpoint:
        return list(checkpoints)[-1]
    periodic = path / CHECKPOINT_DIR / f"rl_model_{checkpoint}_steps.zip"
    if periodic in checkpoints:
        return periodic
    matching = [candidate for candidate, steps in checkpoints.items() if steps == checkpoint]
    if matching:
        return matching[-1]
    raise RunNotFoundError(f"no checkpoint of {checkpoint} steps in {path}: {_describe_checkpoints(checkpoints)}")


def default_gif_path(model_path: str | Path, env_id: str) -> Path:
    """``<run folder>/videos/<env_id>.gif`` for a run's final model, ``<env_id>_<checkpoint name>.gif``
    for a checkpoint (``<run folder>/checkpoints/<name>.zip``)."""
    model_path = Path(model_path)
    if model_path.parent.name == CHECKPOINT_DIR:
        return model_path.parent.parent / VIDEO_DIR / f"{env_id}_{model_path.stem}.gif"
    return model_path.parent / VIDEO_DIR / f"{env_id}.gif"


def run_env_kwargs(config: Mapping[str, Any], overrides: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The environment arguments a run was trained with (its merged hyperparameters' ``env_kwargs``, else
    those asked for on its command line), updated by ``overrides``."""
    trained = (config.get("hyperparams") or {}).get("env_kwargs")
    if trained is None:
        trained = config.get("env_kwargs") or {}
    return {**trained, **(overrides or {})}


# ------------------------------------------------------------------------------------------------ playing


def evaluate(
    model,
    env,
    n_episodes: int | None = None,
    n_timesteps: int | None = None,
    deterministic: bool = True,
    benchmark: EpisodeBenchmark | None = None,
) -> Episodes:
    """Play complete episodes on the first copy of the multi-agent vec env ``env`` (reset first).

    :param n_episodes: stop after this many episodes
    :param n_timesteps: or stop at the end of the episode during which this many steps have been played
    :param benchmark: the environment's benchmark metrics to measure each episode (``env`` made with
        ``benchmark_data=True``)
    """
    if (n_episodes is None) == (n_timesteps is None):
        raise ValueError(f"give n_episodes or n_timesteps, got {n_episodes!r} and {n_timesteps!r}")
    if n_episodes is not None:
        check_int("n_episodes", n_episodes)
    else:
        check_int("n_timesteps", n_timesteps)
    episodes = Episodes()
    steps = 0
    obs = env.reset()
    while True:
        actions, _ = model.predict(obs, deterministic=deterministic)
        obs, _, dones, infos = env.step(actions)
        steps += 1
        if benchmark is not None:
            benchmark.step(infos[0]["agent_infos"])
        if dones[0]:
            episode = infos[0]["episode"]
            metrics = benchmark.end_episode() if benchmark is not None else None
            episodes.add(episode["r"], episode.get("group_returns", {}), episode["l"], metrics)
            if len(episodes) == n_episodes or (n_timesteps is not None and steps >= n_timesteps):
                return episodes


def record_gif(
    model,
    env_id: str,
    env_kwargs: Mapping[str, Any] | None,
    path: str | Path,
    n_episodes: int = 1,
    max_frames: int = DEFAULT_MAX_FRAMES,
    fps: float | None = None,
    seed: int | None = None,
    deterministic: bool = True,
) -> GifRecording:
    """Play ``n_episodes`` episodes of one mpe2 environment drawn off screen and write them as a GIF.

    One frame is drawn after each step, ``max_cycles`` an episode, at most ``max_frames`` in all (the last
    episode is then cut short). None is drawn at a reset: MPE moves entities by their velocity before
    updating it, so the first step's frame shows the positions of the reset (and the messages sent).
    The GIF loops forever and is written atomically; a frame identical to the one before it is merged
    into that one, shown for both frames' time.

    :param model: a model of the environment's agents (``predict`` of a dict agent -> observation)
    :param env_kwargs: the environment's arguments (``render_mode`` is set here)
    :param fps: frames per second; default the environment's ``render_fps``
    :param seed: seed of the first reset
    :return: the path, the number of frames recorded, the frame rate and the complete episodes
    """
    path = _check_gif_path(path)
    n_episodes = check_int("n_episodes", n_episodes)
    max_frames = check_int("max_frames", max_frames)
    if fps is not None:
        fps = _check_fps(fps)
    env_kwargs = dict(env_kwargs or {})
    if "render_mode" in env_kwargs:
        raise ValueError(f"env_kwargs must not set render_mode (got {env_kwargs['render_mode']!r}): it is rgb_array")
    check_env_kwargs(env_id, env_kwargs)
    # No window is opened for rgb_array; a dummy video driver keeps SDL from looking for a display anyway.
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    import imageio.v3 as iio

    env = make_mpe_parallel_env(env_id, render_mode="rgb_array", **env_kwargs)
    try:
        if fps is None:
            fps = float((getattr(env, "metadata", None) or {}).get("render_fps") or DEFAULT_FPS)
            fps = min(fps, MAX_FPS)
        groups = [(group.name, list(group.agents)) for group in model.agent_groups]
        episodes = Episodes()
        frames: list[np.ndarray] = []
        obs, _ = env.reset(seed=seed)
        rewards_sum = dict.fromkeys(env.possible_agents, 0.0)
        length = 0
        while True:
            actions, _ = model.predict(obs, deterministic=deterministic)
            obs, rewards, terminations, truncations, _ = env.step(actions)
            frames.append(env.render())
            length += 1
            for agent, reward in rewards.items():
                rewards_sum[agent] += float(reward)
            if not env.agents or all(terminations.get(a) or truncations.get(a) for a in env.agents):
                per_group = {name: sum(rewards_sum[a] for a in agents) for name, agents in groups}
                episodes.add(sum(rewards_sum.values()), per_group, length)
                if len(episodes) == n_episodes:
                    break
                obs, _ = env.reset()
                rewards_sum = dict.fromkeys(rewards_sum, 0.0)
                length = 0
            if len(frames) >= max_frames:
                break
    finally:
        env.close()
    data = iio.imwrite("<bytes>", np.stack(frames), extension=".gif", duration=round(1000 / fps), loop=0)
    atomic_write_bytes(path, data)
    return GifRecording(path=path, n_frames=len(frames), fps=fps, episodes=episodes)


# ------------------------------------------------------------------------------------------------ main


def make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m zoo.enjoy", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--algo", required=True, choices=ALGOS, help="algorithm")
    parser.add_argument(
        "--env", required=True, type=env_arg, help="mpe2 environment id: simple_spread_v4 or mpe/simple_spread-v4"
    )
    parser.add_argument("--folder", "-f", default="logs", help="log folder")
    which = parser.add_mutually_exclusive_group()
    which.add_argument("--exp-id", type=int, default=0, help="run <env>_<N> (0: the latest)")
    which.add_argument("--run-name", default=None, help="run folder name")
    model = parser.add_mutually_exclusive_group()
    model.add_argument("--load-checkpoint", type=int, default=None, metavar="STEPS", help="the checkpoint of STEPS")
    model.add_argument("--load-last-checkpoint", action="store_true", help="the checkpoint with the most steps")
    length = parser.add_mutually_exclusive_group()
    length.add_argument(
        "--n-episodes", type=int, default=None, help=f"evaluation episodes (default {DEFAULT_N_EPISODES})"
    )
    length.add_argument(
        "--n-timesteps", "-n", type=int, default=None, help="play episodes until this many steps are played"
    )
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--deterministic", action="store_true", help="greedy actions (the default)")
    mode.add_argument("--stochastic", action="store_true", help="sampled actions")
    parser.add_argument("--seed", type=int, default=0, help="seed of the environment and the policy")
    parser.add_argument(
        "--env-kwargs",
        nargs="+",
        action="extend",
        default=[],
        metavar="K:V",
        help="environment arguments (update the run's)",
    )
    parser.add_argument("--device", default="auto", help="torch device: auto, cpu, cuda")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest on small networks)")
    parser.add_argument("--no-render", action="store_true", help="evaluate only, write no GIF")
    parser.add_argument(
        "--gif",
        nargs="?",
        const=_DEFAULT_GIF,
        default=None,
        metavar="PATH",
        help="GIF file (default, and without PATH: <run folder>/videos/<env id>.gif)",
    )
    parser.add_argument("--record", action="store_true", help="write the GIF to its default path")
    parser.add_argument("--gif-episodes", type=int, default=1, help="episodes in the GIF")
    parser.add_argument("--fps", type=float, default=None, help="GIF frames per second (default: the env's, 10)")
    parser.add_argument("--max-frames", type=int, default=DEFAULT_MAX_FRAMES, help="most frames in the GIF")
    return parser


def _check_args(args: argparse.Namespace) -> None:
    """Checks argparse cannot make; raise ValueError naming the offending value."""
    for name in ("n_episodes", "n_timesteps", "threads", "gif_episodes", "max_frames"):
        value = getattr(args, name)
        if value is not None and value < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {value}")
    if args.exp_id < 0:
        raise ValueError(f"--exp-id must be >= 0, got {args.exp_id}")
    if args.load_checkpoint is not None and args.load_checkpoint < 0:
        raise ValueError(f"--load-checkpoint must be a number of steps >= 0, got {args.load_checkpoint}")
    if args.seed < 0:
        raise ValueError(f"--seed must be >= 0, got {args.seed}")
    if args.fps is not None:
        _check_fps(args.fps)
    if args.run_name is not None:
        check_run_name(args.run_name)
    if args.record and isinstance(args.gif, str):
        raise ValueError(f"--record writes to the default path; --gif {args.gif!r} names another: give one of them")
    if args.no_render and (args.gif is not None or args.record):
        raise ValueError("--no-render writes no GIF: drop --gif/--record or --no-render")
    if isinstance(args.gif, str):
        _check_gif_path(args.gif)


def main(argv: Sequence[str] | None = None) -> int:
    """Evaluate a run's model, print the returns and, unless ``--no-render``, write a GIF; return 0."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = make_parser()
    args = parser.parse_args(argv)
    try:
        _check_args(args)
        overrides = parse_kv(args.env_kwargs)
        if "render_mode" in overrides:
            raise ValueError(f"--env-kwargs render_mode:{overrides['render_mode']} is not taken: GIFs use rgb_array")
        run_path = find_run(args.folder, args.algo, args.env, args.run_name, args.exp_id)
        config = load_run_config(run_path)
        if config and (config.get("algo"), config.get("env")) != (args.algo, args.env):
            raise ValueError(
                f"{run_path} holds a run of {config.get('algo')} on {config.get('env')}, not {args.algo} on {args.env}"
            )
        model_path = model_in_run(run_path, args.env, args.load_checkpoint, args.load_last_checkpoint)
        env_kwargs = run_env_kwargs(config, overrides)
        check_env_kwargs(args.env, env_kwargs)
    except (ValueError, TypeError) as error:
        parser.error(str(error))
    gif_path = None
    if not args.no_render:
        gif_path = Path(args.gif) if isinstance(args.gif, str) else default_gif_path(model_path, args.env)
    deterministic = not args.stochastic
    n_episodes = args.n_episodes if args.n_timesteps is None else None
    if n_episodes is None and args.n_timesteps is None:
        n_episodes = DEFAULT_N_EPISODES
    th.set_num_threads(args.threads)

    try:
        # The MADDPG paper's metrics need mpe2's benchmark data, which changes nothing else.
        measured = has_benchmark(args.env) and "benchmark_data" not in env_kwargs
        eval_kwargs = {**env_kwargs, "benchmark_data": True} if measured else env_kwargs
        position_fn = env_position_fn(config.get("hyperparams") or {})
        env = make_mpe_env(args.env, n_envs=1, seed=args.seed, position_fn=position_fn, **eval_kwargs)
    except (ValueError, TypeError) as error:
        parser.error(str(error))
    try:
        try:
            # The replay buffer is not needed to play: a one-transition one instead of the trained size.
            model = ALGO_CLASSES[args.algo].load(str(model_path), env=env, device=args.device, buffer_size=1)
        except ValueError as error:
            parser.error(str(error))
        print(f"Loaded {model_path} ({model.num_timesteps} steps); env {args.env} {env_kwargs}")
        model.set_random_seed(args.seed)
        benchmark = make_benchmark(args.env) if measured else None
        episodes = evaluate(model, env, n_episodes, args.n_timesteps, deterministic=deterministic, benchmark=benchmark)
    finally:
        env.close()
    kind = "deterministic" if deterministic else "stochastic"
    print(f"{_count(len(episodes), 'episode')}, {kind} actions, seed {args.seed}")
    print(episodes.summary())

    if gif_path is not None:
        model.set_random_seed(args.seed)
        recording = record_gif(
            model,
            args.env,
            env_kwargs,
            gif_path,
            n_episodes=args.gif_episodes,
            max_frames=args.max_frames,
            fps=args.fps,
            seed=args.seed,
            deterministic=deterministic,
        )
        print(
            f"Saved {recording.path}: {recording.n_frames} frames at {recording.fps:g} fps, "
            f"{_count(len(recording.episodes), 'complete episode')}"
        )
        if recording.episodes.returns:
            print(f"Team return in the GIF: {_mean_std(recording.episodes.returns)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
