"""The callbacks of a zoo run: Stable-Baselines3's, with what the zoo adds, and the checkpoint files they write.

- :class:`EvalCallback`: SB3's ``EvalCallback`` on ``TeamReward(eval_env)``, its ``evaluations.npz`` also holding
  the MADDPG paper's benchmark metrics (:mod:`wrappers.task_metrics`) and each group's returns;
- :class:`CheckpointCallback`: SB3's ``CheckpointCallback(save_replay_buffer=True)``, written atomically;
- :class:`TrialEvalCallback`: rl-baselines3-zoo's, reporting to an Optuna trial for :mod:`zoo.optimize`;
- :class:`MonitorCallback`: ``monitor.csv``, one row per training episode.

SB3 schedules its callbacks by calls (``n_calls % eval_freq``), rl-baselines3-zoo divides the frequency by
``n_envs``. The zoo's frequencies count steps of all env copies together, the unit of ``-n``: an evaluation is
due each time the step count passes a multiple of ``eval_freq`` (:class:`StepSchedule`), so the schedule does not
change with ``--n-envs`` and a resumed run keeps the schedule of its first part, from whatever step it resumed.
"""

from __future__ import annotations

import io
import json
import os
import time
import warnings
import zipfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common import callbacks
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_maddpgk import MADDPGK, TeamReward
from sb3_maddpgk.common import training_state as training_state_file
from sb3_maddpgk.common.save_util import atomic_write_bytes, atomic_write_text
from wrappers.task_metrics import BenchmarkRecorder, benchmark_metrics, reported_benchmark

CHECKPOINT_DIR = "checkpoints"
"""A run's checkpoints, in its folder."""
INTERRUPTED = "interrupted"
"""Stem of the checkpoint written when a run is stopped."""


# ------------------------------------------------------------------------------------------------ files


def replay_buffer_path(checkpoint: Path) -> Path:
    """``rl_model_<n>_steps.zip`` -> ``rl_model_replay_buffer_<n>_steps.pkl`` (SB3's names);
    ``interrupted.zip`` -> ``interrupted_replay_buffer.pkl``."""
    stem = checkpoint.stem
    if stem.startswith("rl_model_"):
        return checkpoint.with_name(f"rl_model_replay_buffer_{stem[len('rl_model_') :]}.pkl")
    return checkpoint.with_name(f"{stem}_replay_buffer.pkl")


def training_state_path(checkpoint: Path) -> Path:
    """``interrupted.zip`` -> ``interrupted_training_state.npz``: what an exact resume needs beyond the model and
    its buffer (``MADDPGK.get_training_state``, the evaluation env's state)."""
    return checkpoint.with_name(f"{checkpoint.stem}_training_state.npz")


def save_checkpoint(model: MADDPGK, path: Path, training_state: Mapping[str, Any] | None = None) -> Path:
    """The model at ``path`` (a ``.zip``), its replay buffer at :func:`replay_buffer_path` and, when given, the
    training state at :func:`training_state_path`, each atomically; the zip goes last so that a zip always has
    its buffer (and its state, or none: a stale one is removed first).

    :raises FloatingPointError: if a parameter of the model is not finite (the previous checkpoints are kept)
    """
    check_finite_parameters(model)
    state_path = training_state_path(path)
    state_path.unlink(missing_ok=True)
    model.save_replay_buffer(replay_buffer_path(path))
    if training_state is not None:
        training_state_file.save(state_path, training_state)
    model.save(path)
    return path


def load_training_state(checkpoint: Path, allow_pickle: bool = False) -> dict[str, Any] | None:
    """The training state saved with ``checkpoint``, or None (a periodic checkpoint, saved mid-rollout).

    :param allow_pickle: also read the ``.pkl`` an older version pickled there (with a warning)
    """
    path = training_state_path(checkpoint)
    if not path.is_file() and allow_pickle and path.with_suffix(".pkl").is_file():
        path = path.with_suffix(".pkl")
    if not path.is_file():
        return None
    return training_state_file.load(path, allow_pickle=allow_pickle)


def check_finite_parameters(model: MADDPGK) -> None:
    """:raises FloatingPointError: naming the first parameter of ``model.policy`` that holds a NaN or an inf"""
    for name, parameter in model.policy.named_parameters():
        if not parameter.detach().isfinite().all():
            raise FloatingPointError(
                f"The model's parameter {name} is not finite at step {model.num_timesteps}: not saved"
            )


def checkpoint_steps(path: Path) -> int:
    """``num_timesteps`` of a saved model, read from the zip's JSON without loading the networks."""
    with zipfile.ZipFile(path) as archive:
        return int(json.loads(archive.read("data"))["num_timesteps"])


def newest_checkpoint(folder: Path) -> Path | None:
    """The checkpoint (periodic or interrupted) with the most steps that has its replay buffer."""
    candidates = [
        path for path in folder.glob("*.zip") if not path.name.startswith(".") and replay_buffer_path(path).is_file()
    ]
    if not candidates:
        return None
    return max(candidates, key=lambda path: (checkpoint_steps(path), path.stat().st_mtime_ns))


# ------------------------------------------------------------------------------------------------ callbacks


class StepSchedule:
    """Due each time the step count passes a multiple of ``freq`` (``freq <= 0``: never), counting from
    :meth:`start`."""

    def __init__(self, freq: int):
        self.freq = freq
        self.last = 0

    def start(self, steps: int) -> None:
        self.last = steps

    def due(self, steps: int) -> bool:
        if self.freq <= 0 or steps // self.freq == self.last // self.freq:
            return False
        self.last = steps
        return True


class EvalCallback(callbacks.EvalCallback):
    """SB3's ``EvalCallback`` on ``TeamReward(eval_env)``: every ``eval_freq`` steps, ``n_eval_episodes`` episodes
    scored by their team return, SB3's ``evaluations.npz`` in ``log_path`` (written atomically), the best model in
    ``best_model_save_path``, ``callback_on_new_best`` and ``callback_after_eval`` as in SB3.

    Besides SB3's arrays (``timesteps``, ``results``, ``ep_lengths``), ``evaluations.npz`` holds, as
    ``[n_evals, n_eval_episodes]`` float64 arrays, each benchmark metric's value per episode under the metric's
    name, and with several agent groups each group's return per episode as ``results_<group>``. Their means are
    logged as ``eval/<metric>`` and ``eval/mean_reward_<group>`` and printed with the evaluation line.

    :param eval_env: the multi-agent vec env to evaluate on (or one already wrapped in ``TeamReward``)
    :param eval_freq: evaluate each time the step count of all env copies passes a multiple of this (<= 0: never)
    :param resume: keep the evaluations that ``log_path``'s ``evaluations.npz`` holds (of as many episodes): a
        resumed run's; an evaluation at or after the step training resumes from is made again and replaces it,
        and an array an earlier part lacks is NaN for its evaluations
    :param benchmark: ``"auto"``: the metrics of the eval env's environment when it has them and reports
        benchmark data (an mpe2 env made with ``benchmark_data=True``); None: no metrics; an env id: that
        environment's metrics (the eval env must report benchmark data)
    :raises ValueError: if ``benchmark`` names an environment without metrics

    The other parameters are SB3's. The eval env is not synchronised with a ``VecNormalize`` training env: a
    multi-agent vec env is never normalised that way.
    """

    def __init__(
        self,
        eval_env,
        callback_on_new_best: callbacks.BaseCallback | None = None,
        callback_after_eval: callbacks.BaseCallback | None = None,
        n_eval_episodes: int = 5,
        eval_freq: int = 10000,
        log_path: str | os.PathLike | None = None,
        best_model_save_path: str | os.PathLike | None = None,
        deterministic: bool = True,
        render: bool = False,
        verbose: int = 1,
        *,
        resume: bool = False,
        benchmark: str | None = "auto",
    ):
        team = eval_env if isinstance(eval_env, TeamReward) else TeamReward(eval_env)
        super().__init__(
            team,
            callback_on_new_best=callback_on_new_best,
            callback_after_eval=callback_after_eval,
            n_eval_episodes=n_eval_episodes,
            eval_freq=eval_freq,
            log_path=None if log_path is None else os.fspath(log_path),
            best_model_save_path=None if best_model_save_path is None else os.fspath(best_model_save_path),
            deterministic=deterministic,
            render=render,
            verbose=verbose,
            warn=False,
        )
        self.schedule = StepSchedule(eval_freq)
        self.benchmark = reported_benchmark(team) if benchmark == "auto" else benchmark
        self.metric_names = benchmark_metrics(self.benchmark) if self.benchmark is not None else ()
        # With one group its return is the team return.
        groups = team.agent_groups.names
        self.group_names: tuple[str, ...] = tuple(groups) if len(groups) > 1 else ()
        self.evaluations_metrics: dict[str, list[list[float]]] = {name: [] for name in self.metric_names}
        self.evaluations_group_results: dict[str, list[list[float]]] = {name: [] for name in self.group_names}
        if resume and self.log_path is not None:
            self._load_evaluations(Path(f"{self.log_path}.npz"))

    def _extra_arrays(self) -> dict[str, list[list[float]]]:
        """The arrays beyond SB3's, by their name in ``evaluations.npz``."""
        groups = {f"results_{name}": values for name, values in self.evaluations_group_results.items()}
        return {**self.evaluations_metrics, **groups}

    def _load_evaluations(self, path: Path) -> None:
        if not path.is_file():
            return
        with np.load(path) as data:
            results = data["results"]
            if results.ndim != 2 or results.shape[1] != self.n_eval_episodes:
                return
            self.evaluations_timesteps = data["timesteps"].tolist()
            self.evaluations_results = results.tolist()
            self.evaluations_length = data["ep_lengths"].tolist()
            for name, values in self._extra_arrays().items():
                saved = data[name] if name in data.files else None
                kept = saved if saved is not None and saved.shape == results.shape else np.full(results.shape, np.nan)
                values[:] = kept.astype(np.float64).tolist()
        if self.evaluations_results:
            self.best_mean_reward = float(np.max(np.mean(self.evaluations_results, axis=1)))

    def _init_callback(self) -> None:
        # SB3 warns when the training env is not of the eval env's type, which TeamReward never is.
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", "Training and eval env are not of the same type")
            super()._init_callback()

    def _on_training_start(self) -> None:
        self.schedule.start(self.num_timesteps)

    def _on_step(self) -> bool:
        return self.evaluate() if self.schedule.due(self.num_timesteps) else True

    def evaluate(self) -> bool:
        """Evaluate now, as SB3's ``EvalCallback`` does when it is due; return whether training goes on."""
        recorder = BenchmarkRecorder(self.benchmark) if self.benchmark is not None else None
        group_returns: list[Mapping[str, float]] = []

        def on_step(locals_: dict[str, Any], globals_: dict[str, Any]) -> None:
            if recorder is not None:
                recorder(locals_, globals_)
            if locals_["done"]:
                group_returns.append(locals_["info"]["episode"]["group_returns"])

        returns, lengths = evaluate_policy(
            self.model,
            self.eval_env,
            n_eval_episodes=self.n_eval_episodes,
            deterministic=self.deterministic,
            render=self.render,
            return_episode_rewards=True,
            warn=self.warn,
            callback=on_step,
        )
        metrics = recorder.arrays() if recorder is not None else {}
        groups = {name: [float(episode[name]) for episode in group_returns] for name in self.group_names}
        if self.log_path is not None:
            self._record_evaluation(returns, lengths, metrics, groups)

        mean_reward = self.last_mean_reward = float(np.mean(returns))
        means = {name: float(np.mean(values)) for name, values in metrics.items()}
        group_means = {name: float(np.mean(values)) for name, values in groups.items()}
        self.logger.record("eval/mean_reward", mean_reward)
        self.logger.record("eval/std_reward", float(np.std(returns)))
        self.logger.record("eval/mean_ep_length", float(np.mean(lengths)))
        for name, mean in means.items():
            self.logger.record(f"eval/{name}", mean)
        for name, mean in group_means.items():
            self.logger.record(f"eval/mean_reward_{name}", mean)
        if self.verbose >= 1:
            extra = "".join(f", {name} return {mean:.2f}" for name, mean in group_means.items())
            extra += "".join(f", {name} {mean:.3f}" for name, mean in means.items())
            print(
                f"Eval num_timesteps={self.num_timesteps}, team return {mean_reward:.2f} +/- {np.std(returns):.2f}"
                f"{extra}"
            )
        # Dump so that the evaluation is logged at its own step.
        self.logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
        self.logger.dump(self.num_timesteps)

        continue_training = True
        if mean_reward > self.best_mean_reward:
            if self.verbose >= 1:
                print("New best mean reward!")
            if self.best_model_save_path is not None:
                self.model.save(Path(self.best_model_save_path) / "best_model.zip")
            self.best_mean_reward = mean_reward
            if self.callback_on_new_best is not None:
                continue_training = self.callback_on_new_best.on_step()
        if self.callback is not None:
            continue_training = continue_training and self._on_event()
        return continue_training

    def _record_evaluation(
        self,
        returns: list[float],
        lengths: list[int],
        metrics: Mapping[str, np.ndarray],
        groups: Mapping[str, list[float]],
    ) -> None:
        """Append an evaluation to the lists and write ``evaluations.npz`` atomically."""
        # A resumed run evaluates again where its first part had evaluated after the checkpoint.
        while self.evaluations_timesteps and self.evaluations_timesteps[-1] >= self.num_timesteps:
            for values in (self.evaluations_timesteps, self.evaluations_results, self.evaluations_length):
                values.pop()
            for values in self._extra_arrays().values():
                values.pop()
        self.evaluations_timesteps.append(self.num_timesteps)
        self.evaluations_results.append(list(returns))
        self.evaluations_length.append(list(lengths))
        for name, values in metrics.items():
            self.evaluations_metrics[name].append(values.tolist())
        for name, values in groups.items():
            self.evaluations_group_results[name].append(values)
        buffer = io.BytesIO()
        np.savez(
            buffer,
            timesteps=np.asarray(self.evaluations_timesteps, dtype=np.int64),
            results=np.asarray(self.evaluations_results, dtype=np.float64),
            ep_lengths=np.asarray(self.evaluations_length, dtype=np.int64),
            **{name: np.asarray(values, dtype=np.float64) for name, values in self._extra_arrays().items()},
        )
        atomic_write_bytes(f"{self.log_path}.npz", buffer.getvalue())


class TrialEvalCallback(EvalCallback):
    """rl-baselines3-zoo's ``TrialEvalCallback``: the zoo's :class:`EvalCallback` (no files, no benchmark metrics)
    reporting each evaluation's mean team return to an Optuna ``trial`` as its next intermediate value, and
    stopping training when the trial's pruner says so (:attr:`is_pruned`).

    :param kwargs: the other arguments of :class:`EvalCallback` (``deterministic``, ``verbose``: default 0, ...)
    """

    def __init__(self, eval_env, trial, n_eval_episodes: int = 5, eval_freq: int = 10000, **kwargs: Any):
        kwargs.setdefault("verbose", 0)
        super().__init__(eval_env, n_eval_episodes=n_eval_episodes, eval_freq=eval_freq, benchmark=None, **kwargs)
        self.trial = trial
        self.eval_idx = 0
        """Evaluations reported so far."""
        self.is_pruned = False

    def _on_step(self) -> bool:
        reported = self.eval_idx
        continue_training = super()._on_step()
        if self.eval_idx > reported and self.trial.should_prune():
            self.is_pruned = True
            return False
        return continue_training

    def evaluate(self) -> bool:
        """Evaluate now and report the mean team return as the trial's next intermediate value."""
        continue_training = super().evaluate()
        self.eval_idx += 1
        self.trial.report(self.last_mean_reward, self.eval_idx)
        if self.verbose >= 1:
            print(f"Trial {self.trial.number}: {self.num_timesteps} steps, team return {self.last_mean_reward:.2f}")
        return continue_training


class CheckpointCallback(callbacks.CheckpointCallback):
    """SB3's ``CheckpointCallback`` with ``save_replay_buffer=True``: every ``save_freq`` steps (each time the step
    count of all env copies passes a multiple of it), ``<name_prefix>_<steps>_steps.zip`` and
    ``<name_prefix>_replay_buffer_<steps>_steps.pkl`` in ``save_path``.

    Unlike SB3's, which writes in place, each file is written atomically, the buffer first, so that a run killed
    while saving never leaves a truncated zip, or a zip without its buffer, for ``--resume`` to pick. A buffer is as
    large as ``buffer_size`` allows and only the newest is needed to resume: the older ones are removed.
    """

    def __init__(self, save_freq: int, save_path: str | os.PathLike, name_prefix: str = "rl_model", verbose: int = 0):
        super().__init__(save_freq, os.fspath(save_path), name_prefix, save_replay_buffer=True, verbose=verbose)
        self.schedule = StepSchedule(save_freq)

    def _on_training_start(self) -> None:
        self.schedule.start(self.num_timesteps)

    def _on_step(self) -> bool:
        if not self.schedule.due(self.num_timesteps):
            return True
        path = save_checkpoint(self.model, Path(self._checkpoint_path(extension="zip")))
        keep = Path(self._checkpoint_path("replay_buffer_", extension="pkl"))
        for old in Path(self.save_path).glob(f"{self.name_prefix}_replay_buffer_*_steps.pkl"):
            if old != keep:
                old.unlink(missing_ok=True)
        if self.verbose >= 2:
            print(f"Saving model checkpoint to {path}")
        return True


class MonitorCallback(callbacks.BaseCallback):
    """Append one row per finished episode to ``monitor.csv`` (SB3's monitor format, per-group returns too).

    Rows are appended and flushed rather than the file rewritten: rewriting it every episode would cost
    time quadratic in the run's length, and readers drop a half-written last line.
    """

    def __init__(self, path: Path, env_id: str, groups: Sequence[str], resume: bool = False):
        super().__init__()
        self.path = path
        self.groups = list(groups)
        columns = ["r", "l", "t", *(f"r_{group}" for group in self.groups)]
        header = None
        if resume and path.is_file():
            with open(path) as f:
                first, names = f.readline(), f.readline().strip()
            if first.startswith("#") and names == ",".join(columns):
                header = json.loads(first[1:])
        if header is None:
            header = {"t_start": time.time(), "env_id": env_id}
            atomic_write_text(path, f"#{json.dumps(header)}\n{','.join(columns)}\n")
        self.t_start = float(header["t_start"])
        self.file = None

    def _on_training_start(self) -> None:
        # Open for the whole of training (closed at its end or on a stop), not once per row.
        self.file = open(self.path, "a", newline="")  # noqa: SIM115
        # A run killed mid-line leaves a partial row; start on a fresh line so the next row stays whole.
        if self.file.tell() > 0:
            with open(self.path, "rb") as f:
                f.seek(-1, os.SEEK_END)
                if f.read(1) != b"\n":
                    self.file.write("\n")

    def _on_step(self) -> bool:
        for info in self.locals["infos"]:
            episode = info.get("episode")
            if episode is None:
                continue
            returns = episode.get("group_returns", {})
            row = [f"{episode['r']:.6g}", str(int(episode["l"])), f"{time.time() - self.t_start:.6f}"]
            row += [f"{returns.get(group, float('nan')):.6g}" for group in self.groups]
            self.file.write(",".join(row) + "\n")
            self.file.flush()
        return True

    def _on_training_end(self) -> None:
        self.close()

    def close(self) -> None:
        if self.file is not None:
            self.file.close()
            self.file = None
