"""Hyperparameters of the zoo: one YAML file per algorithm, merged, overridden and checked.

``zoo/hyperparams/<algo>.yml`` maps entry names to hyperparameters, as in rl-baselines3-zoo but with
real YAML maps (no Python strings to evaluate):

.. code-block:: yaml

    default:                     # every environment starts from this
      n_timesteps: 250000
      learning_rate: 0.01
      policy_kwargs: {net_arch: [64, 64], activation_fn: ReLU}
    simple_spread_v4:            # an environment id (wrappers.registry; or mpe/simple_spread-v4)
      k: 2
      env_kwargs: {N: 3}
    simple_spread_v4_N5:         # a variant: <env id>_<kwargs_label(env_kwargs)>
      env_kwargs: {N: 5}
      n_timesteps: 500000

A **variant** applies when the run's environment arguments contain all of its ``env_kwargs``; its name
must be the environment id, ``_`` and :func:`zoo.runs.kwargs_label` of its ``env_kwargs`` (sorted
keys, e.g. ``simple_tag_v4_num_adversaries4_num_good2``), the same label run names use. When several
variants apply, the one with the most ``env_kwargs`` wins.

Precedence, lowest first: ``default`` <- environment entry <- variant <- the ``env_kwargs`` argument
(``--env-kwargs``) <- overrides (``--hyperparams``). ``env_kwargs``, ``policy_kwargs`` and
``replay_buffer_kwargs`` merge key by key; every other value (``k`` and ``action_noise`` included)
is replaced whole.

Keys are the algorithm's constructor arguments (:data:`ALGO_KEYS`) and the zoo's own (:data:`ZOO_KEYS`):

- ``n_timesteps``: environment steps of training (all copies together);
- ``n_envs``: copies of the environment stepped together;
- ``env_kwargs``: the environment's arguments, checked by :func:`wrappers.mpe.check_env_kwargs`;
- ``policy``: the policy name, ``MlpPolicy``;
- ``backend``: the simulator of the training env, ``mpe2`` (the default) or ``jaxmarl`` (mpe2's tasks on
  JaxMARL's MPE, all copies in one jitted step: :func:`wrappers.make_jaxmarl_env`); evaluation runs on mpe2
  either way.

MADDPG-K's ``metric`` ranks neighbours: ``euclidean`` (the default) by where the agents stand, ``lookahead``
by where they will be in ``lookahead_horizon`` seconds (a number > 0, default 1.0; only with ``metric:
lookahead``) if they keep their velocities. With ``lookahead`` the zoo makes the training and evaluation envs
with ``position_fn=wrappers.mpe_positions_and_velocities`` and the model with
``metric=Embedding(Lookahead(lookahead_horizon))`` (:mod:`sb3_maddpgk.common.neighbors`); ``zoo.enjoy`` makes
a saved run's env the same way. ``neighbor_search`` picks the search strategy (``auto``, ``brute``,
``kdtree``, ``grid``). maddpg and iddpg take none of the three: their critics' agents are fixed.

Values the algorithm takes as Python objects are written as names: ``policy_kwargs.activation_fn``
(``ReLU``, ``Tanh``, ... see :data:`ACTIVATIONS`), ``policy_kwargs.optimizer_class`` (``Adam``, ...)
and ``replay_buffer_class`` (the dotted import path of a ``NeighborReplayBuffer`` subclass, whose arguments
``replay_buffer_kwargs`` may give, save those the algorithm passes). ``action_noise`` stays a mapping for the
train script to build: ``{type: normal, sigma: 0.1}`` or ``{type: ornstein-uhlenbeck, sigma: 0.2, theta: 0.15}``.
``train_freq`` is an int or ``[n, step | episode]``. ``policy_kwargs.optimizer_kwargs`` are tried on the
optimiser (built and stepped once on a CPU weight) before a run starts.

YAML here reads ``1e-3`` and ``2.5e5`` as numbers (YAML 1.2), where PyYAML alone reads strings.
"""

from __future__ import annotations

import argparse
import importlib
import inspect
import math
import re
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
import yaml

from sb3_maddpgk.common.action_heads import ACTION_MODES
from sb3_maddpgk.common.buffers import NeighborReplayBuffer
from sb3_maddpgk.common.checks import check_int, one_line
from sb3_maddpgk.common.neighbors import STRATEGIES
from wrappers.mpe import check_env_kwargs
from wrappers.registry import MPE_ENVS, RetiredEnvError, UnknownEnvError, resolve_env
from zoo.runs import kwargs_label
from zoo.yaml_io import load_yaml, to_yaml, yaml_error_line

HYPERPARAMS_DIR = Path(__file__).resolve().parent / "hyperparams"
"""Where ``<algo>.yml`` files live."""

ALGOS = ("maddpgk", "maddpg", "iddpg")
"""Algorithms of the zoo: ``maddpg`` is ``maddpgk`` with ``k=None``, ``iddpg`` with ``k=0``."""

_SHARED_ALGO_KEYS = (
    "learning_rate",
    "buffer_size",
    "learning_starts",
    "batch_size",
    "tau",
    "gamma",
    "train_freq",
    "gradient_steps",
    "action_noise",
    "replay_buffer_class",
    "replay_buffer_kwargs",
    "policy_kwargs",
    "max_grad_norm",
    "actor_regularization",
    "stats_window_size",
    "check_finite",
    "compile",
)
ALGO_KEYS: dict[str, tuple[str, ...]] = {
    "maddpgk": (*_SHARED_ALGO_KEYS, "k", "neighbor_search", "metric", "lookahead_horizon"),
    "maddpg": _SHARED_ALGO_KEYS,
    "iddpg": _SHARED_ALGO_KEYS,
}
"""Constructor arguments each algorithm takes from a hyperparameter file (maddpg and iddpg fix ``k`` and so
search no neighbours: no ``neighbor_search``, ``metric``), and ``lookahead_horizon``, which
:func:`zoo.algos.create_model` puts into the metric."""

METRICS = ("euclidean", "lookahead")
"""Values of ``metric``: neighbours by where agents stand, or by where they will be in ``lookahead_horizon``
seconds if they keep their velocities (:class:`~sb3_maddpgk.common.neighbors.Lookahead`)."""

DEFAULT_LOOKAHEAD_HORIZON = 1.0
"""``lookahead_horizon`` of ``metric: lookahead`` when none is given, in seconds (10 mpe2 steps)."""

ZOO_KEYS = ("n_timesteps", "n_envs", "env_kwargs", "policy", "backend")
"""Keys the train script reads itself; it passes the others to the algorithm."""

MERGED_KEYS = ("env_kwargs", "policy_kwargs", "replay_buffer_kwargs")
"""Mappings merged key by key across entries and overrides."""

POLICIES = ("MlpPolicy",)

BACKENDS = ("mpe2", "jaxmarl")
"""Values of ``backend``: the simulator the training env runs on (:func:`zoo.experiment.make_train_env`);
evaluation is on mpe2 either way."""


def check_backend_name(backend: str) -> None:
    """Raise ValueError unless ``backend`` is one of :data:`BACKENDS`, naming the value and the choices."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; expected one of {list(BACKENDS)}")


ACTIVATIONS: dict[str, type[th.nn.Module]] = {
    "ReLU": th.nn.ReLU,
    "Tanh": th.nn.Tanh,
    "ELU": th.nn.ELU,
    "LeakyReLU": th.nn.LeakyReLU,
    "GELU": th.nn.GELU,
    "SiLU": th.nn.SiLU,
    "Sigmoid": th.nn.Sigmoid,
    "Softplus": th.nn.Softplus,
}
"""Names allowed for ``policy_kwargs.activation_fn`` (any case)."""

OPTIMIZERS: dict[str, type[th.optim.Optimizer]] = {
    "Adam": th.optim.Adam,
    "AdamW": th.optim.AdamW,
    "SGD": th.optim.SGD,
    "RMSprop": th.optim.RMSprop,
}
"""Names allowed for ``policy_kwargs.optimizer_class`` (any case)."""

NOISE_TYPES = {"normal": ("sigma",), "ornstein-uhlenbeck": ("sigma", "theta", "dt")}
"""``action_noise.type`` and the keys each type takes besides ``type`` (``sigma`` is required)."""


def parse_kv(items: Sequence[str], flag: str | None = None, example: str = "learning_rate:0.001") -> dict[str, Any]:
    """Parse ``KEY:VALUE`` strings, each value as YAML: ``["N:5", "policy_kwargs:{net_arch: [32, 32]}"]``
    -> ``{"N": 5, "policy_kwargs": {"net_arch": [32, 32]}}``. A later key replaces an earlier one.

    Used by ``--env-kwargs`` and ``--hyperparams``.

    :param flag: the flag the strings come from, named by the error for one that is not ``KEY:VALUE``
    :param example: a ``KEY:VALUE`` that error shows
    """
    if isinstance(items, str):
        raise TypeError(f"expected a list of 'KEY:VALUE' strings, got the string {items!r}")
    prefix = f"{flag}: " if flag else ""
    result: dict[str, Any] = {}
    for item in items:
        if not isinstance(item, str):
            raise TypeError(f"expected a 'KEY:VALUE' string, got {item!r}")
        key, sep, text = item.partition(":")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"{prefix}expected KEY:VALUE (e.g. {example!r}), got {item!r}")
        if not key.isidentifier():  # every key is an argument's name
            name = example.partition(":")[0]
            raise ValueError(f"{prefix}the key {key!r} of {item!r} is not a name such as {name!r}")
        try:
            result[key] = load_yaml(text)
        except yaml.YAMLError as error:
            raise ValueError(f"{key}: cannot read {text!r} as a YAML value: {yaml_error_line(error)}") from error
    return result


def format_kv(key: str, value: Any) -> str:
    """The ``KEY:VALUE`` string that :func:`parse_kv` reads back as ``{key: value}``."""
    return f"{key}:{to_yaml(value, flow=True)}"


# Validators take (name, value) and return the value as the algorithm wants it, or raise ValueError.
Validator = Callable[[str, Any], Any]


def _bad(name: str, value: Any, expected: str) -> ValueError:
    return ValueError(f"{name}: expected {expected}, got {value!r}")


_INT_MAX = 2**63 - 1
"""The largest integer a value may be: int64's, the width of the arrays and deques that counts size."""
_FLOAT32 = np.finfo(np.float32)
"""Values reach the networks' float32 arithmetic, where larger numbers become inf and tinier ones 0."""


def _int(least: int) -> Validator:
    def check(name: str, value: Any) -> int:
        # 1e5 in YAML is a float; take it as the integer it names.
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        try:
            value = check_int(name, value, least)
        except ValueError:
            raise _bad(name, value, f"an integer >= {least}") from None
        if value > _INT_MAX:
            raise _bad(name, value, f"an integer >= {least} and at most 2**63 - 1")
        return value

    return check


def _float(low: float = -math.inf, high: float = math.inf, low_open: bool = False) -> Validator:
    if high == math.inf:
        expected = f"a number {'>' if low_open else '>='} {low:g}"
    else:
        expected = f"a number in {'(' if low_open else '['}{low:g}, {high:g}]"
    largest, tiniest = float(_FLOAT32.max), float(_FLOAT32.tiny)

    def check(name: str, value: Any) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or math.isnan(value):
            raise _bad(name, value, expected)
        if value < low or value > high or (low_open and value == low):
            raise _bad(name, value, expected)
        if not math.isfinite(value) or abs(value) > largest:
            raise _bad(name, value, f"{expected}, finite and at most {largest:.2g} (float32's largest)")
        if low_open and low == 0 and value < tiniest:
            raise _bad(name, value, f"{expected}, at least {tiniest:.2g} (float32 rounds smaller ones to 0)")
        return float(value)

    return check


def _bool(name: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise _bad(name, value, "true or false")
    return value


def _choice(options: Sequence[Any]) -> Validator:
    def check(name: str, value: Any) -> Any:
        if not isinstance(value, (str, type(None))) or value not in options:
            raise _bad(name, value, f"one of {list(options)}")
        return value

    return check


def _optional(validator: Validator) -> Validator:
    def check(name: str, value: Any) -> Any:
        return None if value is None else validator(name, value)

    return check


def _mapping(name: str, value: Any) -> dict[str, Any]:
    if not isinstance(value, Mapping) or not all(isinstance(key, str) for key in value):
        raise _bad(name, value, "a mapping with string keys")
    return dict(value)


def _one_or_per_group(validator: Validator, what: str) -> Validator:
    """A value for every group alike, or a mapping group -> value, each checked by ``validator``.

    Only the values are checked here: the groups are known once the env is made, and the algorithm then
    resolves such a value for each group and refuses a mapping naming one the env lacks.
    """

    def check(name: str, value: Any) -> Any:
        if isinstance(value, Mapping):
            if not value:
                raise _bad(name, value, f"{what}, or a non-empty mapping group -> {what}")
            return {group: validator(f"{name}[{group!r}]", v) for group, v in _mapping(name, value).items()}
        return validator(name, value)

    return check


def _by_name(table: Mapping[str, type]) -> Validator:
    by_lower = {key.lower(): cls for key, cls in table.items()}

    def check(name: str, value: Any) -> type:
        if isinstance(value, type) and value in table.values():
            return value
        if not isinstance(value, str) or value.lower() not in by_lower:
            raise _bad(name, value, f"one of {list(table)}")
        return by_lower[value.lower()]

    return check


def _layers(name: str, value: Any) -> list[int]:
    if not isinstance(value, (list, tuple)) or not all(
        isinstance(v, int) and not isinstance(v, bool) and v >= 1 for v in value
    ):
        raise _bad(name, value, "a list of positive layer widths such as [64, 64]")
    return list(value)


def _net_arch(name: str, value: Any) -> list[int] | dict[str, list[int]]:
    if isinstance(value, Mapping):
        if set(value) != {"pi", "qf"}:
            raise _bad(name, value, "a list of widths, or {pi: [...], qf: [...]} (actor, critic)")
        return {key: _layers(f"{name}.{key}", value[key]) for key in ("pi", "qf")}
    return _layers(name, value)


def _train_freq(name: str, value: Any) -> int | tuple[int, str]:
    if isinstance(value, (list, tuple)):
        if len(value) != 2 or value[1] not in ("step", "episode"):
            raise _bad(name, value, "an integer >= 1 or [n, step | episode]")
        return (_int(1)(name, value[0]), value[1])
    return _int(1)(name, value)


def _k(name: str, value: Any) -> int | dict[str, int] | None:
    if value is None:
        return None
    return _one_or_per_group(_int(0), "an integer >= 0 (neighbours besides the agent)")(name, value)


def _action_noise(name: str, value: Any) -> dict[str, Any] | None:
    if value is None:
        return None
    noise = _mapping(name, value)
    kind = noise.get("type")
    if not isinstance(kind, str) or kind not in NOISE_TYPES:
        raise _bad(f"{name}.type", kind, f"one of {list(NOISE_TYPES)}")
    allowed = NOISE_TYPES[kind]
    for key in noise:
        if key != "type" and key not in allowed:
            raise ValueError(f"{name}: {kind} noise takes no {key!r}; it takes {['type', *allowed]}")
    if "sigma" not in noise:
        raise ValueError(f"{name}: {kind} noise needs sigma, got {value!r}")
    checks = {"sigma": _float(0.0), "theta": _float(0.0, low_open=True), "dt": _float(0.0, low_open=True)}
    return {"type": kind, **{key: checks[key](f"{name}.{key}", v) for key, v in noise.items() if key != "type"}}


def _import_class(name: str, value: Any) -> type | None:
    if value is None or isinstance(value, type):
        return value
    if not isinstance(value, str) or "." not in value:
        raise _bad(name, value, "a dotted import path such as 'package.module.ClassName'")
    module_name, _, class_name = value.rpartition(".")
    try:
        cls = getattr(importlib.import_module(module_name), class_name)
    except (ImportError, AttributeError, TypeError, ValueError) as error:  # the last two: a relative path
        raise ValueError(f"{name}: cannot import {value!r}: {one_line(error)}") from error
    if not isinstance(cls, type):
        raise _bad(name, value, "the import path of a class")
    return cls


POLICY_KWARGS: dict[str, Validator] = {
    "net_arch": _net_arch,
    "activation_fn": _by_name(ACTIVATIONS),
    "share_parameters": _one_or_per_group(_bool, "true or false"),
    "agent_id": _bool,
    "action_mode": _optional(_one_or_per_group(_optional(_choice(ACTION_MODES)), f"one of {list(ACTION_MODES)}")),
    "gumbel_hard": _bool,
    "gumbel_temperature": _float(0.0, low_open=True),
    "optimizer_class": _by_name(OPTIMIZERS),
    "optimizer_kwargs": _mapping,
}
"""Keys of ``policy_kwargs`` and their checks."""


def _policy_kwargs(name: str, value: Any) -> dict[str, Any]:
    kwargs = _mapping(name, value)
    for key in kwargs:
        if key not in POLICY_KWARGS:
            raise ValueError(f"Unknown key {name}.{key!r}; valid keys are {sorted(POLICY_KWARGS)}")
    checked = {key: POLICY_KWARGS[key](f"{name}.{key}", v) for key, v in kwargs.items()}
    if checked.get("optimizer_kwargs"):
        # The policy's default optimiser is Adam.
        _try_optimizer(
            f"{name}.optimizer_kwargs", checked.get("optimizer_class", th.optim.Adam), checked["optimizer_kwargs"]
        )
    return checked


def _try_optimizer(name: str, optimizer_class: type[th.optim.Optimizer], options: Mapping[str, Any]) -> None:
    """Refuse ``optimizer_kwargs`` the optimiser rejects when built or at its first step (torch checks some
    only there), tried on one CPU weight; options for GPUs alone (``capturable``) are refused too, which the
    algorithm does not need (it captures no CUDA graph)."""
    for key, meaning in (("params", "the networks' weights"), ("lr", "learning_rate")):
        if key in options:
            raise ValueError(f"{name}: {key!r} is set by the algorithm ({meaning}); leave it out")
    weight = th.ones(1, requires_grad=True)
    try:
        optimizer = optimizer_class([weight], lr=1e-3, **options)
        weight.grad = th.ones(1)
        optimizer.step()
    except Exception as error:  # whatever the optimiser raises, these options cannot train
        raise ValueError(f"{name}: {optimizer_class.__name__} rejects {dict(options)}: {one_line(error)}") from error


_SET_BY_ALGORITHM = (
    "buffer_size",
    "observation_space",
    "action_space",
    "device",
    "n_envs",
    "agent_groups",
    "neighbor_width",
)
"""Arguments of the replay buffer the algorithm passes itself."""


def _replay_buffer_class(name: str, value: Any) -> type[NeighborReplayBuffer] | None:
    cls = _import_class(name, value)
    # SB3's ReplayBuffer stores one reward per env and no neighbour sets.
    if cls is not None and not issubclass(cls, NeighborReplayBuffer):
        raise _bad(name, value, "NeighborReplayBuffer or a subclass")
    return cls


def _check_replay_buffer_kwargs(hyperparams: Mapping[str, Any]) -> None:
    """The keys of ``replay_buffer_kwargs`` must be arguments the buffer class takes and the algorithm leaves
    to it; the two of SB3's ``ReplayBuffer`` are true or false."""
    kwargs = hyperparams.get("replay_buffer_kwargs") or {}
    cls = hyperparams.get("replay_buffer_class") or NeighborReplayBuffer
    parameters = inspect.signature(cls).parameters
    takes_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters.values())
    for key, value in kwargs.items():
        if key in _SET_BY_ALGORITHM:
            raise ValueError(f"replay_buffer_kwargs.{key}: set by the algorithm; leave it out")
        if not takes_any and key not in parameters:
            valid = sorted(set(parameters) - set(_SET_BY_ALGORITHM))
            raise ValueError(f"Unknown key replay_buffer_kwargs.{key!r}; {cls.__name__} takes {valid}")
        if key in ("optimize_memory_usage", "handle_timeout_termination"):
            _bool(f"replay_buffer_kwargs.{key}", value)


VALIDATORS: dict[str, Validator] = {
    "n_timesteps": _int(1),
    "n_envs": _int(1),
    "env_kwargs": _mapping,
    "policy": _choice(POLICIES),
    "backend": _choice(BACKENDS),
    "learning_rate": _float(0.0, low_open=True),
    "buffer_size": _int(1),
    "learning_starts": _int(0),
    "batch_size": _int(1),
    "tau": _float(0.0, 1.0, low_open=True),
    "gamma": _float(0.0, 1.0),
    "train_freq": _train_freq,
    "gradient_steps": _int(-1),
    "action_noise": _action_noise,
    "replay_buffer_class": _replay_buffer_class,
    "replay_buffer_kwargs": _optional(_mapping),
    "policy_kwargs": _optional(_policy_kwargs),
    "k": _k,
    "neighbor_search": _choice(STRATEGIES),
    "metric": _choice(METRICS),
    "lookahead_horizon": _float(0.0, low_open=True),
    "max_grad_norm": _float(0.0, low_open=True),
    "actor_regularization": _float(0.0),
    "stats_window_size": _int(1),
    "check_finite": _bool,
    "compile": _bool,
}
"""Every key a hyperparameter file may hold, with its check."""


def _check_algo(algo: str) -> tuple[str, ...]:
    if algo not in ALGO_KEYS:
        raise ValueError(f"Unknown algorithm {algo!r}; expected one of {list(ALGOS)}")
    return (*ZOO_KEYS, *ALGO_KEYS[algo])


def zoo_env_id(name: str) -> str:
    """The canonical id of an mpe2 environment, as the zoo's entries, run names and logs spell it: a module
    name (``simple_spread_v4``) or a registry id (``mpe/simple_spread-v4``) both give ``simple_spread_v4``.

    :raises UnknownEnvError: an unknown id, or one the installed mpe2 has only at another version
    :raises ValueError: an environment outside mpe2 (the zoo cannot give it a ``position_fn``)
    """
    env_id = resolve_env(name)
    if not env_id.is_mpe:
        raise ValueError(
            f"the zoo runs mpe2 environments, not {name!r}: build it with "
            "wrappers.make_mpe_env(name, position_fn=...) and train it from Python"
        )
    return env_id.id


def _check_keys(entry: Any, valid: Sequence[str], algo: str, source: str) -> dict[str, Any]:
    if entry is None:
        return {}
    if not isinstance(entry, Mapping):
        raise ValueError(f"{source} must be a mapping of hyperparameters, got {entry!r}")
    for key in entry:
        if key not in valid:
            raise ValueError(f"Unknown hyperparameter {key!r} for {algo} in {source}; valid keys are {sorted(valid)}")
    return dict(entry)


def merge(base: Mapping[str, Any], update: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` updated by ``update``, the mappings of :data:`MERGED_KEYS` (``policy_kwargs``, ...) key by key
    and every other value replaced whole, as a hyperparameter file's entries are merged."""
    merged = dict(base)
    for key, value in update.items():
        if key in MERGED_KEYS and isinstance(merged.get(key), Mapping) and isinstance(value, Mapping):
            merged[key] = {**merged[key], **value}
        else:
            merged[key] = value
    return merged


def hyperparams_path(algo: str, path: str | Path | None = None) -> Path:
    """``path`` if given, else the shipped ``zoo/hyperparams/<algo>.yml``."""
    _check_algo(algo)
    return Path(path) if path is not None else HYPERPARAMS_DIR / f"{algo}.yml"


def read_hyperparams_file(path: str | Path) -> dict[str, dict[str, Any]]:
    """The entries of a hyperparameter file, with their names checked (``default``, env ids, variants)."""
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as error:
        raise ValueError(f"cannot read {path}: {error}") from error
    try:
        data = load_yaml(text)
    except yaml.YAMLError as error:
        raise ValueError(f"{path} is not valid YAML: {yaml_error_line(error)}") from error
    if data is None:
        return {}
    if not isinstance(data, Mapping):
        raise ValueError(f"{path} must map entry names to hyperparameters, got {data!r}")
    entries: dict[str, dict[str, Any]] = {}
    for name, entry in data.items():
        if entry is not None and not isinstance(entry, Mapping):
            raise ValueError(f"{path}: entry {name!r} must be a mapping of hyperparameters, got {entry!r}")
        entry = dict(entry or {})
        if not isinstance(name, str):
            raise ValueError(f"{path}: entry names must be strings, got {name!r}")
        written, name = name, entry_name(path, name)
        if name in entries:
            raise ValueError(f"{path}: entries {written!r} and another one both name {name!r}")
        if name != "default" and name not in MPE_ENVS:
            env_id = variant_env(name)
            env_kwargs = entry.get("env_kwargs")
            if not isinstance(env_kwargs, Mapping) or not env_kwargs:
                raise ValueError(f"{path}: variant {name!r} needs a non-empty env_kwargs mapping to match runs by")
            _mapping(f"{path}: variant {name!r} env_kwargs", env_kwargs)
            try:
                expected = f"{env_id}_{kwargs_label(env_kwargs)}"
            except ValueError as error:
                raise ValueError(f"{path}: variant {name!r}: {error}") from error
            if name != expected:
                raise ValueError(f"{path}: a variant with env_kwargs {dict(env_kwargs)} must be named {expected!r}")
        entries[name] = entry
    return entries


def env_arg(value: str) -> str:
    """``type=`` of the CLIs' ``--env``: the canonical id (:func:`zoo_env_id`), or its error as a usage error."""
    try:
        return zoo_env_id(value)
    except (TypeError, ValueError) as error:
        raise argparse.ArgumentTypeError(str(error)) from error


_VERSIONED = re.compile(r"[-_]v\d+$")


def entry_name(path: Path, name: str) -> str:
    """An entry's name with its environment id made canonical (``mpe/simple_spread-v4_N5`` ->
    ``simple_spread_v4_N5``); a retired or unknown id raises an error naming the file and the entry."""
    if name == "default":
        return name
    try:
        return zoo_env_id(name)
    except UnknownEnvError as error:
        if isinstance(error, RetiredEnvError) or "_" not in name:
            raise UnknownEnvError(f"{path}: entry {name!r}: {error}") from error
    # a variant: the longest prefix that is an environment id, then '_<env_kwargs label>'
    for cut in sorted((i for i, c in enumerate(name) if c == "_"), reverse=True):
        if cut == len(name) - 1 or not _VERSIONED.search(name[:cut]):
            continue
        try:
            env_id = zoo_env_id(name[:cut])
        except RetiredEnvError as error:
            raise UnknownEnvError(f"{path}: entry {name!r}: {error}") from error
        except UnknownEnvError:
            continue
        return f"{env_id}{name[cut:]}"
    raise ValueError(
        f"{path}: entry {name!r} is neither 'default', an environment id ({sorted(MPE_ENVS)}, or a registry "
        "id such as 'mpe/simple_spread-v4') nor a variant '<env id>_<env_kwargs label>'"
    )


def variant_env(name: str) -> str | None:
    """The environment id a variant name starts with (``simple_spread_v4_N5`` -> ``simple_spread_v4``)."""
    matches = [env_id for env_id in MPE_ENVS if name.startswith(f"{env_id}_") and len(name) > len(env_id) + 1]
    return max(matches, key=len) if matches else None


def _matching_variant(
    entries: Mapping[str, Mapping[str, Any]], env_id: str, env_kwargs: Mapping[str, Any]
) -> str | None:
    matches = [
        name
        for name, entry in entries.items()
        if variant_env(name) == env_id
        and all(key in env_kwargs and env_kwargs[key] == value for key, value in entry["env_kwargs"].items())
    ]
    if not matches:
        return None
    most = max(len(entries[name]["env_kwargs"]) for name in matches)
    best = [name for name in matches if len(entries[name]["env_kwargs"]) == most]
    if len(best) > 1:
        raise ValueError(f"env_kwargs {dict(env_kwargs)} match the variants {best} equally; make one more specific")
    return best[0]


def validate_hyperparams(algo: str, env_id: str, hyperparams: Mapping[str, Any]) -> dict[str, Any]:
    """Check every key and value of merged hyperparameters and return them as the algorithm takes them
    (``activation_fn`` as a ``torch.nn`` class, ``train_freq`` pairs as tuples, ``1e5`` as ``100000``).

    :raises ValueError: naming an unknown key (and the valid ones), or a key, its value and what was expected
    """
    env_id = zoo_env_id(env_id)
    checked = _check_values(algo, hyperparams)
    if "env_kwargs" in checked:
        check_env_kwargs(env_id, checked["env_kwargs"])
    _check_first_rollout(checked)
    return checked


def _check_first_rollout(hyperparams: Mapping[str, Any]) -> None:
    """Refuse a ``train_freq`` whose first rollout is longer than ``n_timesteps``: Stable-Baselines3 collects a
    whole rollout before it looks at the budget, so such a run would go past its end without one update."""
    n_timesteps, train_freq = hyperparams.get("n_timesteps"), hyperparams.get("train_freq")
    if n_timesteps is None or train_freq is None:
        return
    n_envs = hyperparams.get("n_envs", 1)
    frequency, unit = train_freq if isinstance(train_freq, tuple) else (train_freq, "step")
    if unit == "step" and frequency * n_envs > n_timesteps:
        steps = f"{frequency * n_envs} steps (train_freq {frequency} x n_envs {n_envs})"
    elif unit == "episode" and frequency > n_timesteps:
        steps = f"at least {frequency} steps ({frequency} episodes)"
    else:
        return
    raise ValueError(
        f"train_freq: the first rollout takes {steps}, more than n_timesteps {n_timesteps}; "
        "lower train_freq or raise n_timesteps"
    )


def _check_values(algo: str, hyperparams: Mapping[str, Any]) -> dict[str, Any]:
    hyperparams = _check_keys(hyperparams, _check_algo(algo), algo, "hyperparams")
    checked = {key: VALIDATORS[key](key, value) for key, value in hyperparams.items()}
    _check_replay_buffer_kwargs(checked)
    _check_lookahead_horizon(checked)
    return checked


def _check_lookahead_horizon(hyperparams: Mapping[str, Any]) -> None:
    """``lookahead_horizon`` only with ``metric: lookahead``: with another metric it would be silently unused."""
    metric = hyperparams.get("metric", "euclidean")
    if "lookahead_horizon" in hyperparams and metric != "lookahead":
        raise ValueError(
            f"lookahead_horizon: only used with metric: lookahead, but metric is {metric!r}; "
            "set metric: lookahead or leave lookahead_horizon out"
        )


def merge_hyperparams(
    algo: str,
    env_id: str,
    env_kwargs: Mapping[str, Any] | None = None,
    overrides: Mapping[str, Any] | Sequence[str] | None = None,
    path: str | Path | None = None,
) -> tuple[dict[str, Any], list[str]]:
    """Merge the entries of a hyperparameter file for one run, unchecked values as written.

    :return: the merged hyperparameters and the names of the entries used, lowest precedence first
    """
    valid = _check_algo(algo)
    env_id = zoo_env_id(env_id)
    if env_kwargs is not None and not isinstance(env_kwargs, Mapping):
        raise TypeError(f"env_kwargs must be a mapping such as {{'N': 5}}, got {env_kwargs!r}")
    if overrides is None:
        overrides = {}
    elif not isinstance(overrides, Mapping):
        overrides = parse_kv(overrides)
    file = hyperparams_path(algo, path)
    entries = read_hyperparams_file(file)
    used = [name for name in ("default", env_id) if name in entries]
    merged: dict[str, Any] = {}
    for name in used:
        merged = merge(merged, _check_keys(entries[name], valid, algo, f"{file.name}[{name}]"))
    overrides = _check_keys(overrides, valid, algo, "the overrides")
    sources = (
        (f"env_kwargs in {file.name}", merged.get("env_kwargs")),
        ("env_kwargs", env_kwargs),
        ("the overrides' env_kwargs", overrides.get("env_kwargs")),
    )
    for source, value in sources:
        if value is not None and not isinstance(value, Mapping):
            raise _bad(source, value, "a mapping")
    target_kwargs = {**(merged.get("env_kwargs") or {}), **(env_kwargs or {}), **(overrides.get("env_kwargs") or {})}
    variant = _matching_variant(entries, env_id, target_kwargs)
    if variant is not None:
        merged = merge(merged, _check_keys(entries[variant], valid, algo, f"{file.name}[{variant}]"))
        used.append(variant)
    if env_kwargs:
        merged = merge(merged, {"env_kwargs": dict(env_kwargs)})
    return merge(merged, overrides), used


def load_hyperparams(
    algo: str,
    env_id: str,
    env_kwargs: Mapping[str, Any] | None = None,
    overrides: Mapping[str, Any] | Sequence[str] | None = None,
    path: str | Path | None = None,
) -> dict[str, Any]:
    """Hyperparameters of one run: ``default`` <- ``env_id``'s entry <- the matching variant <-
    ``env_kwargs`` <- ``overrides``, checked and ready for the algorithm (see the module's doc).

    Example: ``load_hyperparams("maddpgk", "simple_spread_v4", {"N": 5}, ["learning_rate:0.001"])``.

    :param algo: ``"maddpgk"``, ``"maddpg"`` or ``"iddpg"``
    :param env_id: an mpe2 environment id (``simple_spread_v4`` or ``mpe/simple_spread-v4``); one without an
        entry uses ``default``
    :param env_kwargs: the environment's arguments for this run (``--env-kwargs``); they pick the variant
    :param overrides: a mapping, or ``KEY:VALUE`` strings as for :func:`parse_kv` (``--hyperparams``)
    :param path: a hyperparameter file to use instead of ``zoo/hyperparams/<algo>.yml``
    :raises ValueError: unknown algorithm, environment or key, or a value of the wrong type or range
    """
    merged, _ = merge_hyperparams(algo, env_id, env_kwargs, overrides, path)
    return validate_hyperparams(algo, env_id, merged)


def split_hyperparams(hyperparams: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """``(zoo keys, algorithm keyword arguments)`` of checked hyperparameters."""
    zoo = {key: value for key, value in hyperparams.items() if key in ZOO_KEYS}
    algo_kwargs = {key: value for key, value in hyperparams.items() if key not in ZOO_KEYS}
    return zoo, algo_kwargs


def check_hyperparams_file(algo: str, path: str | Path | None = None) -> dict[str, dict[str, Any]]:
    """Load every entry of a hyperparameter file as a run would (variants with their own env_kwargs).

    :return: the checked hyperparameters by entry name (``default`` alone, environment entries merged
        over it, variants over their environment's entry)
    """
    file = hyperparams_path(algo, path)
    entries = read_hyperparams_file(file)
    checked: dict[str, dict[str, Any]] = {}
    for name, entry in entries.items():
        if name == "default":
            checked[name] = _check_values(algo, entry)
        elif name in MPE_ENVS:
            checked[name] = load_hyperparams(algo, name, path=file)
        else:
            checked[name] = load_hyperparams(algo, variant_env(name), entry["env_kwargs"], path=file)
    return checked
