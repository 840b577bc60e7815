"""What a zoo run is: its envs and model, the files that describe it, its callbacks, resuming and stopping.

As rl-baselines3-zoo's ``ExperimentManager``, which ``python -m zoo.train`` drives (the layout of a run's
folder is described there)::

    with ExperimentManager(args, hyperparams, command) as experiment:  # the run's folder is locked till the end
        model = experiment.setup_experiment()     # checks, envs, model (or the newest checkpoint), files, callbacks
        if experiment.learn(model):               # False: stopped by Ctrl-C or SIGTERM, a checkpoint saved
            experiment.save_trained_model(model)  # last: a run is finished exactly when its model exists
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from stable_baselines3.common.callbacks import BaseCallback, CallbackList

from sb3_maddpgk import MADDPGK
from sb3_maddpgk.common import plain_data
from sb3_maddpgk.common.save_util import atomic_write_text
from sb3_maddpgk.common.vec_env import EnvWorkerError
from wrappers.mpe import make_mpe_env
from wrappers.positions import PositionFn
from wrappers.task_metrics import has_benchmark
from zoo.algos import ALGO_CLASSES, create_model, env_position_fn
from zoo.callbacks import (
    CHECKPOINT_DIR,
    INTERRUPTED,
    CheckpointCallback,
    EvalCallback,
    MonitorCallback,
    checkpoint_steps,
    load_training_state,
    newest_checkpoint,
    replay_buffer_path,
    save_checkpoint,
)
from zoo.config import split_hyperparams
from zoo.run_lock import RunLock, lock_run_folder
from zoo.runs import EVALUATIONS_NAME, MONITOR_NAME, is_finished, load_run_config, model_name, run_dir, save_run_config
from zoo.signals import stop_on_signal
from zoo.yaml_io import atomic_save_yaml, load_yaml, to_yaml

ARGS_NAME = "args.yml"
COMMAND_NAME = "command.txt"

EVAL_SEED_OFFSET = 10_000
"""The evaluation env is seeded with ``seed + EVAL_SEED_OFFSET`` so it never replays a training episode."""


def n_timesteps_of(algo: str, env_id: str, hyperparams: Mapping[str, Any]) -> int:
    """The ``n_timesteps`` of checked hyperparameters.

    :raises ValueError: if neither ``-n`` nor the hyperparameter file gives one
    """
    n_timesteps = hyperparams.get("n_timesteps")
    if n_timesteps is None:
        raise ValueError(f"no n_timesteps for {algo} on {env_id}: pass -n or set it in the hyperparameter file")
    return int(n_timesteps)


def make_train_env(
    env_id: str,
    backend: str,
    n_envs: int,
    seed: int,
    env_kwargs: Mapping[str, Any],
    vec: str = "dummy",
    position_fn: PositionFn | None = None,
):
    """The training env of a run: ``n_envs`` copies on mpe2 (``make_mpe_env``) or on JaxMARL
    (``make_jaxmarl_env``, one jitted step for every copy).

    :raises ValueError: a backend the run cannot use (JaxMARL with ``--vec subproc`` or ``metric: lookahead``)
    """
    if backend == "jaxmarl":
        if vec != "dummy":
            raise ValueError(f"--vec {vec}: the jaxmarl backend steps every copy in one call; leave --vec out")
        if position_fn is not None:
            raise ValueError("metric: lookahead needs velocities the jaxmarl backend does not report; use backend mpe2")
        from wrappers.jaxmarl import make_jaxmarl_env

        return make_jaxmarl_env(env_id, n_envs=n_envs, seed=seed, **env_kwargs)
    return make_mpe_env(env_id, n_envs=n_envs, vec=vec, seed=seed, position_fn=position_fn, **env_kwargs)


def make_eval_env(
    env_id: str,
    seed: int,
    env_kwargs: Mapping[str, Any],
    benchmark: bool = True,
    position_fn: PositionFn | None = None,
    backend: str = "mpe2",
):
    """The evaluation env: one copy, seeded with ``seed + EVAL_SEED_OFFSET``.

    :param benchmark: made with mpe2's ``benchmark_data=True`` where the environment has the MADDPG paper's
        benchmark metrics (:mod:`wrappers.task_metrics`); only the evaluation env is, the training env is left as
        configured
    :param position_fn: the training env's (:func:`zoo.algos.env_position_fn`)
    :param backend: ``mpe2`` (the default: returns are compared on mpe2 itself), or ``jaxmarl`` for evaluations
        along the way where mpe2 is too slow (at N=48 it steps a few times a second; with ``benchmark_data``,
        under once); the same observations, without the benchmark metrics
    """
    if backend == "jaxmarl":
        from wrappers.jaxmarl import make_jaxmarl_env

        return make_jaxmarl_env(env_id, n_envs=1, seed=seed + EVAL_SEED_OFFSET, **env_kwargs)
    kwargs = {**env_kwargs, "benchmark_data": True} if benchmark and has_benchmark(env_id) else dict(env_kwargs)
    return make_mpe_env(env_id, n_envs=1, seed=seed + EVAL_SEED_OFFSET, position_fn=position_fn, **kwargs)


class ExperimentManager:
    """One training run of ``python -m zoo.train``.

    :param args: the arguments of :func:`zoo.train.prepare` (``algo``, ``env``, ``seed``, ``log_folder``,
        ``run_name``, ``resume``, ``vec``, ``device``, ``tensorboard_log``, ``eval_freq``, ``eval_episodes``,
        ``save_freq``, ``progress``, ``verbose``, ...), all recorded in ``args.yml``; on ``--resume`` the seed
        becomes the run's
    :param hyperparams: the run's checked hyperparameters (:func:`zoo.config.load_hyperparams`)
    :param command: the command line, recorded in ``command.txt``
    """

    def __init__(self, args: argparse.Namespace, hyperparams: Mapping[str, Any], command: str):
        self.args = args
        self.hyperparams = dict(hyperparams)
        self.command = command
        zoo_params, _ = split_hyperparams(self.hyperparams)
        self.n_timesteps: int | None = zoo_params.get("n_timesteps")
        self.n_envs = int(zoo_params.get("n_envs", 1))
        self.env_kwargs = dict(zoo_params.get("env_kwargs") or {})
        self.backend = str(zoo_params.get("backend") or "mpe2")
        self.path = run_dir(args.log_folder, args.algo, args.env, args.run_name)
        """The run's folder; without ``--run-name`` the next free id, claimed by :meth:`setup_experiment`."""
        self.checkpoint: Path | None = None
        """On ``--resume``, the checkpoint the run goes on from."""
        self.env = self.eval_env = None
        self.monitor: MonitorCallback | None = None
        self.callbacks: list[BaseCallback] = []
        self.lock: RunLock | None = None
        """The run folder's lock (:mod:`zoo.run_lock`), held from :meth:`setup_experiment` to :meth:`unlock`."""
        self._made_folders: list[Path] = []

    @property
    def checkpoint_dir(self) -> Path:
        return self.path / CHECKPOINT_DIR

    def setup_experiment(self) -> MADDPGK:
        """Check the run, make its envs and its model (on ``--resume``, the newest checkpoint with its replay buffer),
        write ``config.yml``, ``args.yml`` and ``command.txt``, and wire the callbacks.

        Every check comes before any file is written. The run's folder is locked first (a named run's, made where
        missing, before its earlier attempt is read; an unnamed run's once its id is claimed), and stays locked until
        :meth:`unlock`; a run that fails its checks is unlocked and leaves none of the folders it made.

        :raises RunFolderBusy: another process writes the run's folder (nothing is written)
        :raises ValueError: a finished run, a ``--resume`` without a checkpoint or with other hyperparameters, an
            environment or a model its arguments do not fit, named in the message
        """
        args = self.args
        self.n_timesteps = n_timesteps_of(args.algo, args.env, self.hyperparams)
        if args.run_name is not None:
            self._lock_named_run()
        try:
            self.checkpoint = self._checkpoint_to_resume()
            start_steps = checkpoint_steps(self.checkpoint) if self.checkpoint is not None else 0
            # A resumed run's env gets a fresh seed so it does not replay the first episodes.
            position_fn = env_position_fn(self.hyperparams)
            self.env = make_train_env(
                args.env,
                self.backend,
                n_envs=self.n_envs,
                seed=args.seed + start_steps,
                env_kwargs=self.env_kwargs,
                vec=args.vec,
                position_fn=position_fn,
            )
            if args.eval_freq > 0:
                self.eval_env = make_eval_env(
                    args.env,
                    args.seed,
                    self.env_kwargs,
                    position_fn=position_fn,
                    backend=getattr(args, "eval_backend", None) or "mpe2",
                )
            model = self._load_checkpoint() if self.checkpoint is not None else self._create_model()
            self._save_run_files(model)
        except BaseException:
            self.close()
            self.unlock()
            self._remove_made_folders()
            raise
        self.callbacks = self._create_callbacks()
        return model

    def _lock_named_run(self) -> None:
        """Lock the folder of a named run, making it (and the folders above it) where missing: it may hold an
        earlier attempt, which the checks read and a new start removes."""
        self._made_folders = [folder for folder in (self.path, *self.path.parents) if not folder.exists()]
        self.path.mkdir(parents=True, exist_ok=True)
        self.lock = lock_run_folder(self.path, self.command)

    def _remove_made_folders(self) -> None:
        """Remove the folders :meth:`_lock_named_run` made, deepest first, as long as they are empty."""
        for folder in self._made_folders:
            try:
                folder.rmdir()
            except OSError:
                break
        self._made_folders = []

    def unlock(self) -> None:
        """Unlock the run's folder (its lock file removed), once the run has ended, however it ended."""
        if self.lock is not None:
            self.lock.release()
            self.lock = None

    def __enter__(self) -> ExperimentManager:
        return self

    def __exit__(self, *exc_info: Any) -> None:
        self.unlock()

    def _checkpoint_to_resume(self) -> Path | None:
        """On ``--resume``, the newest checkpoint of the run, after checking that the run is the one asked for."""
        args, path = self.args, self.path
        if args.run_name is not None and is_finished(path, args.env):
            raise ValueError(f"the run {path} is finished ({model_name(args.env)} exists): pick another --run-name")
        if not args.resume:
            return None
        config = load_run_config(path)
        if config and (config.get("algo"), config.get("env")) != (args.algo, args.env):
            raise ValueError(
                f"--resume: {path} holds a run of {config.get('algo')} on {config.get('env')}, "
                f"not {args.algo} on {args.env}"
            )
        checkpoint = newest_checkpoint(self.checkpoint_dir) if self.checkpoint_dir.is_dir() else None
        if checkpoint is None:
            raise ValueError(f"--resume: no checkpoint with its replay buffer in {self.checkpoint_dir}")
        buffer = replay_buffer_path(checkpoint)
        if not args.allow_pickle and not plain_data.is_npz(buffer):
            raise ValueError(
                f"--resume: {buffer} is not plain data: a replay buffer pickled by an older version, and unpickling "
                "can run code, so it is not read. If you trust the run, add --allow-pickle"
            )
        if config.get("seed") is not None:
            args.seed = int(config["seed"])
        # The checkpoint holds the hyperparameters it was trained with; others on the command line would
        # be recorded in config.yml without taking effect. Only the step budget may change.
        asked = load_yaml(to_yaml({k: v for k, v in self.hyperparams.items() if k != "n_timesteps"}))
        saved = {k: v for k, v in (config.get("hyperparams") or {}).items() if k != "n_timesteps"}
        changed = sorted(key for key in {*asked, *saved} if asked.get(key) != saved.get(key))
        if config and changed:
            raise ValueError(f"--resume: the hyperparameters {changed} differ from those of the run in {path}")
        return checkpoint

    def _load_checkpoint(self) -> MADDPGK:
        args = self.args
        model = ALGO_CLASSES[args.algo].load(
            self.checkpoint, env=self.env, device=args.device, tensorboard_log=args.tensorboard_log
        )
        model.load_replay_buffer(replay_buffer_path(self.checkpoint), allow_pickle=self.args.allow_pickle)
        state = load_training_state(self.checkpoint, allow_pickle=self.args.allow_pickle)
        if state is not None and state["model"].get("num_timesteps") != model.num_timesteps:
            # A stop killed between the state's save and the zip's: the zip is the older one.
            print(f"The training state beside {self.checkpoint} is of another step: not used", file=sys.stderr)
            state = None
        if state is not None:
            # Stopped between two rollouts: the run goes on exactly (envs mid-episode, random generators).
            model.set_training_state(state["model"])
            if self.eval_env is not None and state.get("eval_env") is not None:
                self.eval_env.set_env_state(state["eval_env"])
        if args.verbose >= 1:
            how = "exactly where it stopped" if state is not None else "with new episodes"
            print(f"Resuming from {self.checkpoint} at {model.num_timesteps} steps, {how}")
        return model

    def training_state(self, model: MADDPGK) -> dict[str, Any]:
        """What an exact resume needs beyond the model and its buffer: the model's training state and the
        evaluation env's state (its episodes go on as they would have)."""
        eval_state = None
        if self.eval_env is not None:
            try:
                eval_state = self.eval_env.get_env_state()
            except (NotImplementedError, TypeError):
                eval_state = None
        return {"model": model.get_training_state(), "eval_env": eval_state}

    def _create_model(self) -> MADDPGK:
        args = self.args
        try:
            model = create_model(
                args.algo,
                self.env,
                self.hyperparams,
                tensorboard_log=args.tensorboard_log,
                verbose=args.verbose,
                seed=args.seed,
                device=args.device,
            )
        except (ValueError, TypeError, MemoryError) as error:
            # E.g. a k the environment's groups do not have, or a buffer larger than the RAM (refused before it
            # is allocated): still before any file is written.
            raise ValueError(f"{args.algo} on {args.env}: {error}") from error
        if self.checkpoint_dir.is_dir():
            # Checkpoints of an earlier attempt at this run would be taken for this one's by --resume.
            for pattern in ("*.zip", "*.pkl", "*.npz"):
                for stale in list(self.checkpoint_dir.glob(pattern)):
                    stale.unlink()
        return model

    def _save_run_files(self, model: MADDPGK) -> None:
        """``config.yml``, ``args.yml`` and ``command.txt``."""
        args = self.args
        # Without --run-name the id is claimed only now, so a run that failed its checks takes none.
        self.path = run_dir(args.log_folder, args.algo, args.env, args.run_name, create=True)
        if self.lock is None:
            self.lock = lock_run_folder(self.path, self.command)
        if self.checkpoint is None:
            # An earlier attempt's evaluations would stand for this run's until its first evaluation, or for good.
            (self.path / EVALUATIONS_NAME).unlink(missing_ok=True)
        save_run_config(
            self.path,
            args.algo,
            args.env,
            args.seed,
            args.env_kwargs_parsed,
            self.hyperparams,
            critic_input_dims=dict(model.policy.critic_input_dims),
            n_agents=self.env.agent_groups.n_agents,
        )
        atomic_save_yaml(self.path / ARGS_NAME, {k: v for k, v in vars(args).items() if k != "env_kwargs_parsed"})
        command = self.command + "\n"
        if self.checkpoint is not None and (self.path / COMMAND_NAME).is_file():
            # A resumed run keeps the command lines of its earlier parts, one a line.
            command = (self.path / COMMAND_NAME).read_text() + command
        atomic_write_text(self.path / COMMAND_NAME, command)
        if args.verbose >= 1:
            print(f"Run folder: {self.path}")

    def _create_callbacks(self) -> list[BaseCallback]:
        """``monitor.csv`` always; checkpoints every ``--save-freq`` steps and evaluations every ``--eval-freq``."""
        args, resumed = self.args, self.checkpoint is not None
        self.monitor = MonitorCallback(self.path / MONITOR_NAME, args.env, self.env.agent_groups.names, resume=resumed)
        callbacks: list[BaseCallback] = [self.monitor]
        if args.save_freq > 0:
            callbacks.append(CheckpointCallback(args.save_freq, self.checkpoint_dir, verbose=args.verbose))
        if self.eval_env is not None:
            callbacks.append(
                EvalCallback(
                    self.eval_env,
                    n_eval_episodes=args.eval_episodes,
                    eval_freq=args.eval_freq,
                    log_path=self.path,
                    verbose=args.verbose,
                    resume=resumed,
                )
            )
        return callbacks

    def learn(self, model: MADDPGK) -> bool:
        """Train the steps left to ``n_timesteps``, the step count going on from a resumed checkpoint's.

        The first Ctrl-C or SIGTERM (a sweep, a cluster's time limit) stops training once the current rollout's
        updates are done, and saves ``checkpoints/interrupted.zip`` with its replay buffer and training state:
        ``--resume`` goes on from there exactly as if never stopped. A second one stops at once, and the
        checkpoint then has no training state (the resume starts new episodes). A subprocess env worker that
        fails (:class:`~sb3_maddpgk.common.vec_env.EnvWorkerError`) also saves that checkpoint, then raises. Any
        other error in training (a non-finite loss first) saves nothing: the previous checkpoints stay as they
        were. The envs are closed either way.

        :return: True when trained to the end, False when stopped
        """
        remaining = self.n_timesteps - model.num_timesteps
        interrupted = self.checkpoint_dir / f"{INTERRUPTED}.zip"
        try:
            # The handler stays on while the checkpoint is written: a second signal then stops the save at
            # once (the files are written atomically, so the previous ones stay) and saves again without state.
            with stop_on_signal(model.request_stop):
                if remaining > 0:
                    model.learn(
                        remaining,
                        callback=CallbackList(self.callbacks),
                        reset_num_timesteps=self.checkpoint is None,
                        tb_log_name=self.path.name,
                        progress_bar=self.args.progress,
                    )
                if model.num_timesteps >= self.n_timesteps:
                    return True
                self.monitor.close()
                saved = save_checkpoint(model, interrupted, self.training_state(model))
        except KeyboardInterrupt:
            self.monitor.close()
            saved = save_checkpoint(model, interrupted)
        except EnvWorkerError:
            # The env failed between two updates: the model and its buffer are whole, so keep them for a
            # --resume once the env is fixed (it starts new episodes: the env's state is lost).
            self.monitor.close()
            saved = save_checkpoint(model, interrupted)
            print(f"An env worker failed at {model.num_timesteps} steps; saved {saved}", file=sys.stderr)
            raise
        finally:
            self.monitor.close()
            self.close()
        print(f"Interrupted at {model.num_timesteps} steps; saved {saved}; continue with --resume", file=sys.stderr)
        return False

    def last_good_checkpoint(self) -> Path | None:
        """The newest checkpoint a ``--resume`` would continue from (None if there is none)."""
        return newest_checkpoint(self.checkpoint_dir) if self.checkpoint_dir.is_dir() else None

    def save_trained_model(self, model: MADDPGK) -> Path:
        """Save the trained model as ``<env id>.zip`` atomically; its existence marks the run as finished."""
        path = self.path / model_name(self.args.env)
        model.save(path)
        if self.args.verbose >= 1:
            print(f"Saved {path} after {model.num_timesteps} steps")
        return path

    def close(self) -> None:
        """Close the envs."""
        for env in (self.env, self.eval_env):
            if env is not None:
                env.close()
