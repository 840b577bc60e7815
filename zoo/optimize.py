"""Hyperparameter tuning with Optuna (``python -m zoo.train ... --optimize``), as rl-baselines3-zoo's
``--optimize-hyperparameters``.

    python -m zoo.train --algo maddpgk --env simple_spread_v4 --optimize --n-trials 20 --sampler tpe --pruner median
    python -m zoo.train --algo maddpg --env simple_tag_v4 -n 50000 --optimize --max-total-trials 100 \\
        --storage postgresql://user@host/optuna --study-name maddpg_tag
    python -m zoo.train --algo maddpgk --env simple_spread_v4 -n 25000 --optimize --trial-seeds 0 1 2

Each trial takes the run's hyperparameters (``zoo/hyperparams/<algo>.yml`` with ``--env-kwargs``,
``--hyperparams``, ``-n`` and ``--n-envs``, see :mod:`zoo.config`), replaces the keys a sampler draws
(:data:`SAMPLERS`; ``--hyperparams`` may not set these), trains ``n_timesteps`` steps and evaluates
``--n-evaluations`` times, evenly spaced, on a separate env seeded with ``seed + zoo.experiment.EVAL_SEED_OFFSET``
(``--eval-episodes`` episodes each). The mean team return of each evaluation is reported to the pruner,
which may stop the trial there; a trial's value is the mean team return of its last evaluation and the
study maximises it. Every trial uses ``--seed`` (or the same ``--trial-seeds``, below), so trials differ
by their hyperparameters only. A trial that fails (e.g. a sampled combination the algorithm rejects) is
recorded as failed and the study goes on.

With ``--trial-seeds S [S ...]`` a trial is scored on several seeds rather than on one it may over-fit:
it trains one model per seed on the same sample (each with its own training and evaluation envs, seeded as
above) in lockstep, each of the ``--n-evaluations`` periods training every model to the period's end (the
end of the rollout that reaches it), then evaluating it. The pruner sees the mean over seeds of each
evaluation and the trial's value is that mean at the last one; each seed's last evaluation is the user
attribute ``seed_<s>_return``. Each model keeps its own state of python's, NumPy's and torch's global
generators, so a seed's model does not depend on the other seeds. A trial costs the seeds times the steps,
and holds as many models and replay buffers at once; ``--seed`` still seeds the sampler.

The study lives in ``--storage`` (default: the SQLite file ``<log folder>/<algo>/optuna/<env id>[_<label>].db``,
``<label>`` being :func:`zoo.runs.kwargs_label` of ``--env-kwargs``) under ``--study-name`` (default
``<algo>_<env id>[_<label>]``). Running the same command again continues the study; any database URL
Optuna takes (PostgreSQL, MySQL, ...) lets several machines share one. A study remembers the settings
its trials were run with (hyperparameters, ``--n-evaluations``, ``--eval-episodes``, ``--trial-seeds`` in any
order when given) and refuses others.
``--n-trials`` trials run each time, and no more once the study holds ``--max-total-trials`` complete or
pruned trials, or once ``--optimization-timeout`` seconds have passed (Optuna's ``timeout``: the trials then
running finish, no other starts). ``--max-updates-per-step R`` prunes, before it trains, a sample that makes more
than R gradient steps per environment step (``gradient_steps / (train_freq * n_envs)``, :func:`updates_per_step`):
the sampler's space spans 0.01 to 4 of them (``train_freq`` 100 to 1), and a cap keeps a study's random phase to
the budget it was planned for. Such a trial's user attribute ``pruned`` says why.

With ``--objective cross-play`` (competitive environments: simple_tag_v4, simple_adversary_v3) each evaluation is
instead the cross-play score of :mod:`zoo.crossplay`: every group of the model, in turn, against the hand-coded
reference playing the other groups, ``--eval-episodes`` episodes per group reset with the same seeds at every
evaluation, each group's return per agent summed. The team return sums both sides of such a game and so favours
the side the sampled settings happen to help; the score rises only when each side does better against the same
opponent. The models train in lockstep as above (also with one seed); ``seed_<s>_score`` holds each seed's last
score, ``seed_<s>_return`` its team return and ``cross_play_<group>`` each group's mean over the seeds. A study
keeps its objective and refuses another.

``--enqueue-trial FILE[:ENTRY] ...`` queues, before the sampled trials, one trial per named entry of a
hyperparameter file (Optuna's ``Study.enqueue_trial``): the keys of the entry that the sampler draws
(:func:`entry_trial_params`) are fixed, the others it leaves out are sampled, and the study's own settings
(``env_kwargs``, ``n_timesteps``, ...) stand. It is how a study starts from settings known elsewhere (the
paper's ``default``, another size's tuned entry); the trial's user attribute ``enqueued_from`` names the
entry, and running the same command again does not queue it twice.

After the study, in ``<log folder>/<algo>/optuna/<study name>/`` (written atomically):

- ``trials.csv``: one row per trial, the columns of Optuna's ``Study.trials_dataframe`` (``number``,
  ``value``, ``datetime_start``, ``datetime_complete``, ``duration`` in seconds, ``params_<name>``,
  ``user_attrs_<name>``, ``state``);
- ``best.yml``: the best trial's hyperparameters as an entry of a hyperparameter file, named by the
  environment (or its variant ``<env id>_<label>``), ready to paste into ``zoo/hyperparams/<algo>.yml``;
  its first comment gives the trial's value (with the ``--trial-seeds`` it is the mean over).

Exit status: 0, 1 when no trial completed, 130 when stopped by Ctrl-C or SIGTERM (the files are still written).
"""

from __future__ import annotations

import argparse
import random
import re
import sys
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import optuna
import torch as th
from optuna.trial import TrialState

from sb3_maddpgk.common.checks import check_int, one_line
from sb3_maddpgk.common.save_util import atomic_write_text
from wrappers.mpe import make_mpe_env
from zoo.algos import create_model, env_position_fn
from zoo.callbacks import EvalCallback, TrialEvalCallback
from zoo.config import (
    MERGED_KEYS,
    entry_name,
    hyperparams_path,
    load_hyperparams,
    merge,
    parse_kv,
    read_hyperparams_file,
    split_hyperparams,
    validate_hyperparams,
)
from zoo.crossplay import SCORE, check_cross_play_env, cross_play
from zoo.experiment import EVAL_SEED_OFFSET, make_eval_env, n_timesteps_of
from zoo.runs import kwargs_label
from zoo.signals import EXIT_INTERRUPTED, sigterm_as_keyboard_interrupt
from zoo.tables import write_csv
from zoo.yaml_io import load_yaml, to_yaml

OPTUNA_DIR = "optuna"
"""Folder of the studies in ``<log folder>/<algo>/``."""
TRIALS_NAME = "trials.csv"
BEST_NAME = "best.yml"

STEPS_PER_EVALUATION = 25_000
"""Without ``--n-evaluations``, one evaluation per this many steps (at least one)."""

NET_ARCHS: dict[str, list[int]] = {
    "small": [64, 64],
    "medium": [128, 128],
    "big": [256, 256],
    "deep": [64, 64, 64],
}
"""Named choices of ``policy_kwargs.net_arch`` (actor and critic alike)."""

K_CHOICES = (1, 2, 3, 4, 6, 8)
"""Choices of MADDPG-K's ``k``, kept to those below the environment's number of agents."""

CAUGHT = (AssertionError, ValueError, TypeError, RuntimeError, EOFError)
"""Errors that fail a trial, not the study."""

COUNTED_STATES = (TrialState.COMPLETE, TrialState.PRUNED)
"""Trial states counted by ``--max-total-trials``."""

OBJECTIVES = ("team", "cross-play")
"""What a trial's value is (``--objective``): the mean team return, or the cross-play score (:mod:`zoo.crossplay`)."""
VALUE_NAMES = {"team": "mean team return", "cross-play": "mean cross-play score"}


def objective_of(args: argparse.Namespace) -> str:
    """``--objective`` (``"team"`` when not given)."""
    objective = getattr(args, "objective", None) or "team"
    if objective not in OBJECTIVES:
        raise ValueError(f"--objective {objective!r}: expected one of {list(OBJECTIVES)}")
    return objective


# ------------------------------------------------------------------------------------------------ samplers


def sample_shared_params(trial: optuna.Trial) -> dict[str, Any]:
    """Hyperparameters common to MADDPG-K, MADDPG and IDDPG, as a hyperparameter file writes them."""
    net_arch = trial.suggest_categorical("net_arch", list(NET_ARCHS))
    return {
        "learning_rate": trial.suggest_float("learning_rate", 1e-4, 5e-2, log=True),
        "batch_size": trial.suggest_categorical("batch_size", [64, 128, 256, 512, 1024]),
        "tau": trial.suggest_categorical("tau", [0.001, 0.005, 0.01, 0.02, 0.05]),
        "gamma": trial.suggest_categorical("gamma", [0.9, 0.95, 0.98, 0.99]),
        "train_freq": trial.suggest_categorical("train_freq", [1, 10, 25, 50, 100]),
        "gradient_steps": trial.suggest_categorical("gradient_steps", [1, 2, 4]),
        "max_grad_norm": trial.suggest_categorical("max_grad_norm", [0.3, 0.5, 1.0, 2.0, 5.0, 10.0]),
        "actor_regularization": trial.suggest_float("actor_regularization", 1e-5, 1e-1, log=True),
        "policy_kwargs": {"net_arch": list(NET_ARCHS[net_arch])},
    }


def k_choices(n_agents: int | None = None) -> list[int]:
    """The choices of ``k`` for ``n_agents`` agents: :data:`K_CHOICES` below ``n_agents`` (``[0]`` for one agent)."""
    if n_agents is None:
        return list(K_CHOICES)
    check_int("n_agents", n_agents)
    return [k for k in K_CHOICES if k < n_agents] or [0]


def sample_maddpgk_params(trial: optuna.Trial, n_agents: int | None = None) -> dict[str, Any]:
    """MADDPG-K's hyperparameters: the shared ones and ``k`` (one count for every group, see :func:`k_choices`)."""
    return {**sample_shared_params(trial), "k": trial.suggest_categorical("k", k_choices(n_agents))}


def sample_maddpg_params(trial: optuna.Trial, n_agents: int | None = None) -> dict[str, Any]:
    """MADDPG's hyperparameters (its critics see every agent: no ``k``)."""
    return sample_shared_params(trial)


def sample_iddpg_params(trial: optuna.Trial, n_agents: int | None = None) -> dict[str, Any]:
    """IDDPG's hyperparameters (its critics see their own agent only: no ``k``)."""
    return sample_shared_params(trial)


SAMPLERS: dict[str, Callable[[optuna.Trial, int | None], dict[str, Any]]] = {
    "maddpgk": sample_maddpgk_params,
    "maddpg": sample_maddpg_params,
    "iddpg": sample_iddpg_params,
}
"""``sampler(trial, n_agents) -> hyperparameters`` of each algorithm."""


class _FirstChoiceTrial:
    """Answers every suggestion with its first choice or lower bound, and records what it could have been
    (``space``): the keys a sampler sets, and its search space, without a study."""

    def __init__(self) -> None:
        self.space: dict[str, tuple[Any, ...]] = {}

    def suggest_float(self, name: str, low: float, high: float, *, step=None, log: bool = False) -> float:
        self.space[name] = ("float", low, high)
        return low

    def suggest_int(self, name: str, low: int, high: int, *, step: int = 1, log: bool = False) -> int:
        self.space[name] = ("int", low, high)
        return low

    def suggest_categorical(self, name: str, choices):
        self.space[name] = ("categorical", tuple(choices))
        return choices[0]


def search_space(algo: str, n_agents: int | None = None) -> dict[str, tuple[Any, ...]]:
    """What the sampler of ``algo`` draws, by Optuna parameter name: ``("float" | "int", low, high)`` or
    ``("categorical", choices)`` (``net_arch`` names one of :data:`NET_ARCHS`)."""
    trial = _FirstChoiceTrial()
    SAMPLERS[algo](trial, n_agents)
    return trial.space


_MISSING = object()


def _space_value(value: Any, spec: tuple[Any, ...]) -> Any:
    """``value`` as the search space ``spec`` holds it (the choice it equals: ``10`` as ``10.0``), or
    :data:`_MISSING` when it is outside."""
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if spec[0] == "categorical":
        for choice in spec[1]:
            if type(value) is type(choice) and value == choice:
                return choice
            if number and isinstance(choice, float) and float(value) == choice:
                return choice
        return _MISSING
    if not number or (spec[0] == "int" and not isinstance(value, int)):
        return _MISSING
    return value if spec[1] <= value <= spec[2] else _MISSING


def entry_trial_params(
    algo: str, entry: Mapping[str, Any], n_agents: int | None = None, where: str = "the entry"
) -> dict[str, Any]:
    """The Optuna parameters of a hyperparameter-file entry, to enqueue as a trial of a study: every key of
    the entry the sampler draws (``policy_kwargs.net_arch`` by its name in :data:`NET_ARCHS`); the keys the
    entry leaves out are sampled as usual, and the others (``env_kwargs``, ``n_timesteps``, ...) are the
    study's.

    :raises ValueError: a value outside the sampler's choices or range, or an entry that sets none of them,
        named with ``where``
    """
    space = search_space(algo, n_agents)
    params: dict[str, Any] = {}
    for name, spec in space.items():
        if name == "net_arch":
            policy_kwargs = entry.get("policy_kwargs")
            value = policy_kwargs.get("net_arch") if isinstance(policy_kwargs, Mapping) else None
            if value is None:
                continue
            names = [key for key, arch in NET_ARCHS.items() if isinstance(value, list) and list(arch) == value]
            if not names:
                choices = ", ".join(f"{key}: {list(arch)}" for key, arch in NET_ARCHS.items())
                raise ValueError(
                    f"{where}: policy_kwargs.net_arch {value!r} is none of the sampler's choices ({choices})"
                )
            params[name] = names[0]
            continue
        if name not in entry:
            continue
        value = _space_value(entry[name], spec)
        if value is _MISSING:
            value = entry[name]
            expected = f"one of {list(spec[1])}" if spec[0] == "categorical" else f"a number in [{spec[1]}, {spec[2]}]"
            raise ValueError(f"{where}: {name} {value!r} is outside what --optimize samples: expected {expected}")
        params[name] = value
    if not params:
        raise ValueError(f"{where} sets none of the hyperparameters --optimize samples ({', '.join(space)})")
    return params


def read_enqueued_trial(spec: str, algo: str, n_agents: int | None = None) -> dict[str, Any]:
    """The trial parameters named by ``--enqueue-trial FILE[:ENTRY]`` (see :func:`entry_trial_params`); without
    ``ENTRY`` the file must hold one entry besides ``default``.

    :raises ValueError: an unreadable file, a missing or ambiguous entry, or a value the sampler cannot draw
    """
    path, sep, name = spec.rpartition(":")
    if not sep or Path(spec).is_file():
        path, name = spec, ""
    try:
        entries = read_hyperparams_file(path)
    except ValueError as error:
        raise ValueError(f"--enqueue-trial {spec!r}: {error}") from error
    names = [key for key in entries if key != "default"]
    if not name:
        if len(names) != 1:
            raise ValueError(
                f"--enqueue-trial {spec!r}: {path} holds {len(names)} entries besides default ({names}); "
                "name one as FILE:ENTRY"
            )
        name = names[0]
    else:
        try:
            name = entry_name(Path(path), name)
        except ValueError as error:
            raise ValueError(f"--enqueue-trial {spec!r}: {error}") from error
        if name not in entries:
            raise ValueError(f"--enqueue-trial {spec!r}: {path} has no entry {name!r}; its entries are {list(entries)}")
    return entry_trial_params(algo, entries[name], n_agents, where=f"--enqueue-trial {spec!r}")


def trial_hyperparams(
    algo: str, env_id: str, hyperparams: Mapping[str, Any], trial: optuna.Trial, n_agents: int | None = None
) -> tuple[dict[str, Any], dict[str, Any]]:
    """A trial's sample and the checked hyperparameters of its run (``hyperparams`` updated by the sample).

    :raises ValueError: a sampled value that fails the checks of :func:`zoo.config.validate_hyperparams`
    """
    sample = SAMPLERS[algo](trial, n_agents)
    validate_hyperparams(algo, env_id, sample)
    return sample, validate_hyperparams(algo, env_id, merge(hyperparams, sample))


def updates_per_step(hyperparams: Mapping[str, Any]) -> float:
    """Gradient steps per environment step (per transition, all env copies counted) of checked hyperparameters:
    ``gradient_steps / (train_freq * n_envs)``, ``gradient_steps: -1`` being one per transition."""
    train_freq = hyperparams["train_freq"]
    steps = train_freq if isinstance(train_freq, int) else train_freq[0]
    if not isinstance(train_freq, int) and train_freq[1] != "step":
        raise ValueError(f"train_freq {train_freq!r} counts episodes; updates per step need it in steps")
    gradient_steps = hyperparams.get("gradient_steps", 1)
    n_envs = int(hyperparams.get("n_envs", 1))
    if gradient_steps == -1:
        return 1.0
    return gradient_steps / (steps * n_envs)


def check_cost(trial: optuna.Trial, hyperparams: Mapping[str, Any], most: float | None) -> None:
    """Prune ``trial`` before it trains when its sample makes more than ``most`` gradient steps per environment
    step (``--max-updates-per-step``), saying so in its user attribute ``pruned``."""
    if most is None:
        return
    ratio = updates_per_step(hyperparams)
    if ratio > most:
        why = f"{ratio:g} gradient steps per environment step, above --max-updates-per-step {most:g}"
        trial.set_user_attr("pruned", why)
        raise optuna.TrialPruned(why)


def make_sampler(name: str, n_startup_trials: int = 10, seed: int | None = None) -> optuna.samplers.BaseSampler:
    """``"tpe"``: multivariate TPE after ``n_startup_trials`` random trials; ``"random"``: uniform sampling
    (rl-baselines3-zoo's samplers).

    Multivariate TPE models the hyperparameters jointly (``learning_rate`` with ``batch_size``, ...), where
    the independent TPE models each alone.
    """
    if name == "tpe":
        with warnings.catch_warnings():
            # Older Optuna versions (the zoo takes 3.3 on) mark multivariate TPE as experimental.
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            return optuna.samplers.TPESampler(n_startup_trials=n_startup_trials, seed=seed, multivariate=True)
    if name == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    raise ValueError(f"Unknown sampler {name!r}; expected one of ['random', 'tpe']")


def make_pruner(name: str, n_startup_trials: int = 10, n_evaluations: int = 1) -> optuna.pruners.BasePruner:
    """``"median"``: prune below the median of earlier trials at the same evaluation, after
    ``n_startup_trials`` trials and the first third of the evaluations; ``"halving"``: successive
    halving; ``"none"``: never prune (rl-baselines3-zoo's pruners)."""
    if name == "median":
        # Evaluations are reported as steps 1, 2, ...; Optuna prunes from step n_warmup_steps on.
        return optuna.pruners.MedianPruner(n_startup_trials=n_startup_trials, n_warmup_steps=n_evaluations // 3 + 1)
    if name == "halving":
        return optuna.pruners.SuccessiveHalvingPruner(min_resource=1, reduction_factor=4, min_early_stopping_rate=0)
    if name == "none":
        return optuna.pruners.NopPruner()
    raise ValueError(f"Unknown pruner {name!r}; expected one of ['median', 'halving', 'none']")


# ------------------------------------------------------------------------------------------------ objective


def _global_rng_state() -> tuple[Any, ...]:
    """The state of the generators a model draws from besides its own: python's, NumPy's, torch's (CUDA's)."""
    cuda = th.cuda.get_rng_state_all() if th.cuda.is_available() and th.cuda.is_initialized() else None
    return random.getstate(), np.random.get_state(), th.get_rng_state(), cuda


def _set_global_rng_state(state: tuple[Any, ...]) -> None:
    python, numpy, torch, cuda = state
    random.setstate(python)
    np.random.set_state(numpy)
    th.set_rng_state(torch)
    if cuda is not None:
        th.cuda.set_rng_state_all(cuda)


@dataclass
class _SeedRun:
    """One seed's model in a trial of several seeds, its evaluator, and the state of the global generators as the
    model left them: a model seeds them and draws from them, so each model gets its own back before it trains,
    and trains as it would with no other seed beside it."""

    seed: int
    model: Any
    evaluator: EvalCallback
    rng: tuple[Any, ...]
    score: Callable[[Any], Mapping[str, float]] | None = None
    """With ``--objective cross-play``: the model's cross-play results (:func:`zoo.crossplay.cross_play`)."""
    value: float = float("nan")
    """The last evaluation's value: the team return, or the cross-play score."""
    groups: Mapping[str, float] | None = None
    """The last cross-play evaluation's return of each group."""

    def step(self, end: int, first: bool) -> None:
        """Train to step ``end`` (to the end of the rollout that reaches it), then evaluate."""
        _set_global_rng_state(self.rng)
        if self.model.num_timesteps < end:  # else a rollout of the previous period went past this one's end
            self.model.learn(end - self.model.num_timesteps, callback=self.evaluator, reset_num_timesteps=first)
        self.evaluator.evaluate()
        self.value = self.evaluator.last_mean_reward
        if self.score is not None:
            results = dict(self.score(self.model))
            self.value = results.pop(SCORE)
            self.groups = results
        self.rng = _global_rng_state()


class Objective:
    """Train and evaluate one trial's hyperparameters; the value is the last evaluation's mean team return, or
    with ``--objective cross-play`` its cross-play score (with several ``--trial-seeds``, its mean over the seeds).

    :param args: the arguments of :func:`zoo.train.prepare` (``algo``, ``env``, ``seed``, ``trial_seeds``,
        ``vec``, ``device``, ``verbose``, ``eval_episodes``)
    :param hyperparams: the run's checked hyperparameters, which the sample updates
    :param n_evaluations: evaluations per trial, evenly spaced over ``n_timesteps``
    """

    def __init__(self, args: argparse.Namespace, hyperparams: Mapping[str, Any], n_evaluations: int):
        self.args = args
        self.hyperparams = dict(hyperparams)
        self.n_evaluations = n_evaluations
        zoo_params, _ = split_hyperparams(self.hyperparams)
        self.n_timesteps = int(zoo_params["n_timesteps"])
        self.n_envs = int(zoo_params.get("n_envs", 1))
        self.env_kwargs = dict(zoo_params.get("env_kwargs") or {})
        self.eval_freq = self.n_timesteps // n_evaluations
        self.seeds: list[int] = sorted(args.trial_seeds) if args.trial_seeds is not None else [args.seed]
        """The seeds each trial trains a model with (``--trial-seeds``, else ``--seed``)."""
        self.objective: str = objective_of(args)
        """``"team"`` or ``"cross-play"`` (``--objective``)."""
        self.n_agents: int | None = None
        """Agents of the environment, once an env was made."""

    def make_env(self, seed: int | None = None):
        """The training env (``n_envs`` copies seeded from ``seed``, default ``--seed``)."""
        args = self.args
        seed = args.seed if seed is None else seed
        return make_mpe_env(
            args.env,
            n_envs=self.n_envs,
            vec=args.vec,
            seed=seed,
            position_fn=env_position_fn(self.hyperparams),
            **self.env_kwargs,
        )

    def make_model(self, env, hyperparams: Mapping[str, Any], seed: int | None = None):
        """The algorithm on ``env`` with checked ``hyperparams`` (seeded with ``seed``, default ``--seed``)."""
        args = self.args
        verbose = args.verbose if args.verbose >= 2 else 0
        seed = args.seed if seed is None else seed
        return create_model(args.algo, env, hyperparams, verbose=verbose, seed=seed, device=args.device)

    def __call__(self, trial: optuna.Trial) -> float:
        if len(self.seeds) == 1 and self.objective == "team":
            return self._one_seed(trial, self.seeds[0])
        return self._several_seeds(trial)

    def cross_play_fn(self, seed: int, envs: list) -> Callable[[Any], Mapping[str, float]] | None:
        """With ``--objective cross-play``, the score of a model of ``seed``: :func:`zoo.crossplay.cross_play` on an
        env of its own (appended to ``envs``), ``--eval-episodes`` episodes per group reset with the same seeds
        (``seed + EVAL_SEED_OFFSET + i``) at every evaluation."""
        if self.objective != "cross-play":
            return None
        args = self.args
        venv = make_eval_env(
            args.env, seed, self.env_kwargs, benchmark=False, position_fn=env_position_fn(self.hyperparams)
        )
        envs.append(venv)
        return partial(
            cross_play, venv=venv, env_id=args.env, episodes=args.eval_episodes, seed=seed + EVAL_SEED_OFFSET
        )

    def _one_seed(self, trial: optuna.Trial, seed: int) -> float:
        """One model, evaluated by a :class:`TrialEvalCallback` as it trains."""
        args = self.args
        env = eval_env = None
        try:
            env = self.make_env(seed)
            self.n_agents = env.agent_groups.n_agents
            _, hyperparams = trial_hyperparams(args.algo, args.env, self.hyperparams, trial, self.n_agents)
            check_cost(trial, hyperparams, getattr(args, "max_updates_per_step", None))
            eval_env = make_eval_env(
                args.env, seed, self.env_kwargs, benchmark=False, position_fn=env_position_fn(self.hyperparams)
            )
            model = self.make_model(env, hyperparams, seed)
            callback = TrialEvalCallback(
                eval_env, trial, args.eval_episodes, self.eval_freq, verbose=1 if args.verbose >= 2 else 0
            )
            model.learn(self.n_timesteps, callback=callback)
            if not callback.is_pruned and callback.eval_idx < self.n_evaluations:
                # With several env copies the last step may not cross an evaluation boundary.
                callback.evaluate()
            trial.set_user_attr("timesteps", int(model.num_timesteps))
            if args.trial_seeds is not None:
                trial.set_user_attr(f"seed_{seed}_return", callback.last_mean_reward)
        except CAUGHT as error:
            # Kept with the failed trial, so trials.csv tells why it failed.
            trial.set_user_attr("error", f"{type(error).__name__}: {error}")
            raise
        finally:
            if env is not None:
                env.close()
            if eval_env is not None:
                eval_env.close()
        if callback.is_pruned:
            raise optuna.TrialPruned(f"pruned at evaluation {callback.eval_idx} ({model.num_timesteps} steps)")
        return callback.last_mean_reward

    def _several_seeds(self, trial: optuna.Trial) -> float:
        """One model per seed, trained in lockstep: each period, every model trains to the period's end and is
        evaluated, and the mean over seeds is reported to the pruner (with ``--objective cross-play`` also with one
        seed: the cross-play score is measured here, not by a callback)."""
        args = self.args
        envs = []  # every env made, closed at the end
        runs: list[_SeedRun] = []
        current = None  # the seed whose model is being built, trained or evaluated, named by an error
        pruned = False
        try:
            hyperparams = None
            for seed in self.seeds:
                env = self.make_env(seed)
                envs.append(env)
                if hyperparams is None:
                    self.n_agents = env.agent_groups.n_agents
                    _, hyperparams = trial_hyperparams(args.algo, args.env, self.hyperparams, trial, self.n_agents)
                    check_cost(trial, hyperparams, getattr(args, "max_updates_per_step", None))
                current = seed
                eval_env = make_eval_env(
                    args.env, seed, self.env_kwargs, benchmark=False, position_fn=env_position_fn(self.hyperparams)
                )
                envs.append(eval_env)
                model = self.make_model(env, hyperparams, seed)  # seeds python's, NumPy's and torch's generators
                # Never due by itself (eval_freq 0): evaluated by _SeedRun.step at the end of each period.
                evaluator = EvalCallback(
                    eval_env, n_eval_episodes=args.eval_episodes, eval_freq=0, benchmark=None, verbose=0
                )
                runs.append(_SeedRun(seed, model, evaluator, _global_rng_state(), self.cross_play_fn(seed, envs)))
                current = None
            for index in range(1, self.n_evaluations + 1):
                end = self.n_timesteps if index == self.n_evaluations else index * self.eval_freq
                for run in runs:
                    current = run.seed
                    run.step(end, first=index == 1)
                current = None
                values = {run.seed: run.value for run in runs}
                mean = float(np.mean([values[s] for s in self.seeds]))
                steps = int(runs[0].model.num_timesteps)
                trial.report(mean, index)
                if args.verbose >= 2:
                    each = ", ".join(f"{s}: {value:.2f}" for s, value in values.items())
                    what = "team return" if self.objective == "team" else "cross-play score"
                    print(f"Trial {trial.number}: {steps} steps, {what} {mean:.2f} (seeds {each})")
                if trial.should_prune():
                    pruned = True
                    break
            for run in runs:
                trial.set_user_attr(f"seed_{run.seed}_return", run.evaluator.last_mean_reward)
                if run.score is not None:
                    trial.set_user_attr(f"seed_{run.seed}_score", run.value)
            if self.objective == "cross-play":
                # Each group's cross-play return, the mean over seeds: which side the settings help.
                for group in runs[0].groups or {}:
                    trial.set_user_attr(f"cross_play_{group}", float(np.mean([run.groups[group] for run in runs])))
            trial.set_user_attr("timesteps", steps)
        except CAUGHT as error:
            where = "" if current is None else f" (seed {current})"
            trial.set_user_attr("error", f"{type(error).__name__}: {error}{where}")
            raise
        finally:
            runs.clear()
            for env in envs:
                env.close()
        if pruned:
            raise optuna.TrialPruned(f"pruned at evaluation {index} ({steps} steps)")
        return mean


# ------------------------------------------------------------------------------------------------ study


def study_label(args: argparse.Namespace) -> str:
    """``<env id>[_<kwargs_label(--env-kwargs)>]``."""
    label = kwargs_label(args.env_kwargs_parsed)
    return f"{args.env}_{label}" if label else args.env


def optuna_dir(args: argparse.Namespace) -> Path:
    """``<log folder>/<algo>/optuna``."""
    return Path(args.log_folder) / args.algo / OPTUNA_DIR


def default_storage(args: argparse.Namespace) -> str:
    """``sqlite:///<log folder>/<algo>/optuna/<env id>[_<label>].db``."""
    return f"sqlite:///{optuna_dir(args) / study_label(args)}.db"


def default_study_name(args: argparse.Namespace) -> str:
    """``<algo>_<env id>[_<label>]``."""
    return f"{args.algo}_{study_label(args)}"


def study_settings(args: argparse.Namespace, hyperparams: Mapping[str, Any], n_evaluations: int) -> dict[str, Any]:
    """What a trial's value depends on besides its sample, as plain YAML values (stored with the study)."""
    settings = {
        "algo": args.algo,
        "env": args.env,
        "hyperparams": load_yaml(to_yaml(dict(hyperparams))),
        "n_evaluations": n_evaluations,
        "eval_episodes": args.eval_episodes,
    }
    if args.trial_seeds is not None:
        # Not recorded without --trial-seeds, so that the studies run before it continue as they were.
        settings["trial_seeds"] = sorted(args.trial_seeds)
    if objective_of(args) != "team":
        # Nor the team return, the objective of the studies run before --objective.
        settings["objective"] = objective_of(args)
    return settings


def shown_url(url: str) -> str:
    """``url`` with its password masked, for messages and files (``postgresql://user:***@host/db``)."""
    return re.sub(r"(://[^:/@]*:)[^@/]*@", r"\1***@", url)


def _open_storage(url: str) -> optuna.storages.RDBStorage:
    try:
        if url.startswith("sqlite:///") and url != "sqlite:///:memory:":
            Path(url[len("sqlite:///") :]).parent.mkdir(parents=True, exist_ok=True)
        # Heartbeats let a later run mark the trials of a killed one as failed rather than running forever.
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            return optuna.storages.RDBStorage(url, heartbeat_interval=60, grace_period=180)
    except Exception as error:  # sqlalchemy's errors for a bad URL, a missing driver, no server; a folder's
        # Not chained: sqlalchemy's own message may hold the password.
        shown = shown_url(url)
        message = one_line(str(error).replace(url, shown))
        raise ValueError(f"--storage {shown!r}: cannot open the database: {message}") from None


def write_trials_csv(path: Path, study: optuna.Study) -> Path:
    """The study's trials as CSV, with the columns of ``Study.trials_dataframe`` (no pandas needed)."""
    trials = study.get_trials(deepcopy=False)
    params = sorted({name for trial in trials for name in trial.params})
    attrs = sorted({name for trial in trials for name in trial.user_attrs})
    columns = ["number", "value", "datetime_start", "datetime_complete", "duration"]
    columns += [f"params_{name}" for name in params] + [f"user_attrs_{name}" for name in attrs] + ["state"]
    rows = []
    for trial in trials:
        start, end = trial.datetime_start, trial.datetime_complete
        row = {
            "number": trial.number,
            "value": None if trial.value is None else repr(float(trial.value)),
            "datetime_start": start.isoformat() if start else None,
            "datetime_complete": end.isoformat() if end else None,
            "duration": f"{(end - start).total_seconds():.3f}" if start and end else None,
            "state": trial.state.name,
        }
        row.update({f"params_{name}": value for name, value in trial.params.items()})
        row.update({f"user_attrs_{name}": value for name, value in trial.user_attrs.items()})
        rows.append(row)
    return write_csv(path, rows, columns)


def best_entry(
    args: argparse.Namespace, trial: optuna.trial.FrozenTrial, n_agents: int | None = None
) -> tuple[str, dict[str, Any]]:
    """The name and hyperparameters of the entry that ``best.yml`` holds for ``trial``, checked as a
    hyperparameter file's entry is (the name: the environment, or its variant when ``--env-kwargs`` is given).

    :raises ValueError: the entry fails the checks of :mod:`zoo.config`
    """
    sample = SAMPLERS[args.algo](optuna.trial.FixedTrial(trial.params), n_agents)
    entry = dict(sample)
    if args.env_kwargs_parsed:
        entry = {"env_kwargs": dict(args.env_kwargs_parsed), **entry}
    validate_hyperparams(args.algo, args.env, entry)
    load_hyperparams(args.algo, args.env, args.env_kwargs_parsed, entry, hyperparams_path(args.algo, args.conf_file))
    return study_label(args), entry


def best_yaml(args: argparse.Namespace, study: optuna.Study, storage: str, n_agents: int | None = None) -> str:
    """``best.yml``: a comment on where the entry comes from, then the entry."""
    trial = study.best_trial
    name, entry = best_entry(args, trial, n_agents)
    overrides = {key: value for key, value in parse_kv(args.hyperparams).items() if key not in entry}
    seeds = study.user_attrs["settings"].get("trial_seeds")
    over = f" (mean over --trial-seeds {' '.join(map(str, seeds))})" if seeds else ""
    what = VALUE_NAMES[study.user_attrs["settings"].get("objective", "team")]
    lines = [
        f"# Best trial {trial.number} of the study {study.study_name} ({storage}): {what} {trial.value:.6g}{over}.",
        f"# Tuned with n_timesteps {study.user_attrs['settings']['hyperparams'].get('n_timesteps')}"
        + (f" and --hyperparams {to_yaml(overrides, flow=True)}" if overrides else "")
        + f"; paste into zoo/hyperparams/{args.algo}.yml.",
    ]
    return "\n".join(lines) + "\n" + to_yaml({name: entry})


def _tuned_conflicts(algo: str, overrides: Mapping[str, Any]) -> list[str]:
    """The ``--hyperparams`` keys (``policy_kwargs.net_arch`` style for merged mappings) a sampler sets."""
    sample = SAMPLERS[algo](_FirstChoiceTrial(), None)
    conflicts = []
    for key, value in overrides.items():
        if key not in sample:
            continue
        if key in MERGED_KEYS and isinstance(value, Mapping) and isinstance(sample[key], Mapping):
            conflicts += [f"{key}.{sub}" for sub in value if sub in sample[key]]
        else:
            conflicts.append(key)
    return conflicts


@dataclass
class StudySetup:
    """A study ready to run: the study, the objective of its trials, its storage and the trials to run now."""

    study: optuna.Study
    objective: Objective
    storage_url: str
    n_trials: int


def run_study(args: argparse.Namespace, setup: StudySetup) -> int:
    """Run the study of ``--optimize`` (see the module's doc) and write ``trials.csv`` and ``best.yml``.

    :param args: the arguments of :func:`zoo.train.prepare`, with ``--optimize``
    :param setup: what :func:`prepare_study` checked and opened
    :return: 0, 1 when no trial completed, :data:`zoo.signals.EXIT_INTERRUPTED` when stopped
    """
    study, objective, n_trials = setup.study, setup.objective, setup.n_trials
    storage = shown_url(setup.storage_url)
    out = optuna_dir(args) / study.study_name
    if args.verbose >= 1:
        done = len(study.get_trials(deepcopy=False, states=COUNTED_STATES))
        print(f"Study {study.study_name} in {storage}: {done} trials done, running {n_trials}")

    callbacks = []
    if args.max_total_trials is not None:
        callbacks.append(optuna.study.MaxTrialsCallback(args.max_total_trials, states=COUNTED_STATES))
    status = 0
    try:
        # SIGTERM (a cluster's time limit, a sweep stopping its runs) stops the study as Ctrl-C does.
        with sigterm_as_keyboard_interrupt():
            if n_trials > 0:
                study.optimize(
                    objective,
                    n_trials=n_trials,
                    timeout=args.optimization_timeout,
                    n_jobs=args.n_jobs,
                    catch=CAUGHT,
                    callbacks=callbacks,
                    gc_after_trial=True,
                )
    except KeyboardInterrupt:
        print("Interrupted: the study keeps its finished trials; run the same command to go on", file=sys.stderr)
        status = EXIT_INTERRUPTED

    write_trials_csv(out / TRIALS_NAME, study)
    if not study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)):
        print(f"No trial of the study {study.study_name} completed; wrote {out / TRIALS_NAME}", file=sys.stderr)
        return status or 1
    text = best_yaml(args, study, storage, objective.n_agents)
    atomic_write_text(out / BEST_NAME, text)
    if args.verbose >= 1:
        best = study.best_trial
        print(f"Best trial: {best.number}, {VALUE_NAMES[objective.objective]} {best.value:.4g}")
        print(text, end="")
        print(f"Wrote {out / TRIALS_NAME} and {out / BEST_NAME}")
    return status


def prepare_study(args: argparse.Namespace, hyperparams: Mapping[str, Any]) -> StudySetup:
    """Check everything a study of ``--optimize`` needs, then open (or create) it, running no trial.

    :param args: the arguments of :func:`zoo.train.prepare`, with ``--optimize``
    :param hyperparams: the run's checked hyperparameters, which each trial's sample updates
    :raises ValueError: a bad value, named in the message (``zoo.train`` exits with status 2)
    """
    optuna.logging.set_verbosity(optuna.logging.INFO if args.verbose >= 1 else optuna.logging.WARNING)
    zoo_params, _ = split_hyperparams(hyperparams)
    n_timesteps = n_timesteps_of(args.algo, args.env, zoo_params)
    n_envs = zoo_params.get("n_envs", 1)
    n_evaluations = args.n_evaluations
    if n_evaluations is None:
        n_evaluations = max(1, n_timesteps // STEPS_PER_EVALUATION)
    if n_evaluations > n_timesteps // n_envs:
        raise ValueError(
            f"--n-evaluations {n_evaluations}: expected at most n_timesteps // n_envs = {n_timesteps // n_envs} "
            f"(n_timesteps {n_timesteps}, n_envs {n_envs})"
        )
    conflicts = _tuned_conflicts(args.algo, parse_kv(args.hyperparams))
    if conflicts:
        raise ValueError(
            f"--hyperparams sets {conflicts}, which --optimize samples for each trial; leave them out "
            "(zoo.optimize.SAMPLERS lists what each algorithm samples)"
        )
    storage_url = args.storage if args.storage is not None else default_storage(args)
    study_name = args.study_name if args.study_name is not None else default_study_name(args)

    # One env and model with the first choice of every sampled value: errors that would fail every trial
    # (an environment that rejects its arguments, a per-group setting naming no group) come out here.
    objective = Objective(args, hyperparams, n_evaluations)
    env = objective.make_env()
    objective.n_agents = env.agent_groups.n_agents
    try:
        if objective.objective == "cross-play":
            check_cross_play_env(args.env, env)
        _, probe = trial_hyperparams(args.algo, args.env, hyperparams, _FirstChoiceTrial(), objective.n_agents)
        probe["buffer_size"] = 1
        objective.make_model(env, probe)
    except (ValueError, TypeError) as error:
        raise ValueError(f"{args.algo} on {args.env}: {error}") from error
    finally:
        env.close()
    enqueued = [(spec, read_enqueued_trial(spec, args.algo, objective.n_agents)) for spec in args.enqueue_trial or ()]

    settings = study_settings(args, hyperparams, n_evaluations)
    storage = _open_storage(storage_url)
    try:
        n_existing = len(optuna.load_study(study_name=study_name, storage=storage).trials)
    except KeyError:
        n_existing = 0
    # A seeded sampler continuing a study must not draw the samples of the study's first trials again.
    study = optuna.create_study(
        storage=storage,
        study_name=study_name,
        direction="maximize",
        sampler=make_sampler(args.sampler, args.n_startup_trials, args.seed + n_existing),
        pruner=make_pruner(args.pruner, args.n_startup_trials, n_evaluations),
        load_if_exists=True,
    )
    if study.direction != optuna.study.StudyDirection.MAXIMIZE:
        raise ValueError(
            f"the study {study_name!r} in {shown_url(storage_url)} minimises; --optimize maximises the return"
        )
    saved = study.user_attrs.get("settings")
    if saved is None:
        study.set_user_attr("settings", settings)
    else:
        changed = sorted(key for key in {*settings, *saved} if settings.get(key) != saved.get(key))
        if "hyperparams" in changed:
            asked, had = settings["hyperparams"], saved.get("hyperparams") or {}
            changed.remove("hyperparams")
            changed += sorted(f"hyperparams.{k}" for k in {*asked, *had} if asked.get(k) != had.get(k))
        if changed:
            seeds = ""
            if "trial_seeds" in changed:
                had_seeds = saved.get("trial_seeds")
                seeds = (
                    f" (its trials were scored on --trial-seeds {' '.join(map(str, had_seeds))})"
                    if had_seeds
                    else " (its trials were scored on --seed alone, without --trial-seeds)"
                )
            raise ValueError(
                f"the study {study_name!r} in {shown_url(storage_url)} was run with other settings: {changed} differ"
                f"{seeds}; run it with its own, or pick another --study-name"
            )
    for spec, params in enqueued:
        # Once per study: running the same command again does not queue the trial a second time.
        study.enqueue_trial(params, user_attrs={"enqueued_from": spec}, skip_if_exists=True)
    n_trials = args.n_trials
    if args.max_total_trials is not None:
        done = len(study.get_trials(deepcopy=False, states=COUNTED_STATES))
        n_trials = max(0, min(n_trials, args.max_total_trials - done))
    return StudySetup(study, objective, storage_url, n_trials)
