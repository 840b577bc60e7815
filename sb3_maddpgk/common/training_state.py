"""The training state: what a model, its zip and its replay buffer do not hold, and an exact continuation of
``learn`` needs (random generators, last observations and neighbour sets, episode counters, the env mid-episode)."""

from __future__ import annotations

import pickle
import random
import warnings
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch as th

from sb3_maddpgk.common import plain_data
from sb3_maddpgk.common.save_util import atomic_write
from sb3_maddpgk.version import __version__

FORMAT = 1
"""Version of a training state's layout; another is refused."""
ATTRIBUTES = (
    "_last_obs",
    "_last_episode_starts",
    "_last_neighbors",
    "_episode_num",
    "_n_updates",
    "ep_info_buffer",
    "ep_success_buffer",
    "action_noise",
)
"""The model's attributes a training state holds."""


def capture(model: Any) -> dict[str, Any]:
    """What the model, its zip and its replay buffer do not hold, and an exact continuation of :meth:`learn`
    needs: the random generators (python, numpy, torch, the action space's), the last observations and
    neighbour sets, the episode counters and statistics, the action noise, and the env copies mid-episode
    (:meth:`MultiAgentVecEnv.get_env_state`; ``None`` for an env that cannot give its state, whose resume
    then starts new episodes).

    Taken when :meth:`learn` has returned after :meth:`request_stop` (or finished), it continues exactly;
    taken from inside a rollout (a callback), the rollout's own counters are lost.
    """
    env_state = None
    if model.env is not None:
        try:
            env_state = model.env.get_env_state()
        except (NotImplementedError, TypeError) as error:
            warnings.warn(f"The env's state is not saved ({error}); a resume starts new episodes", stacklevel=3)
    return {
        "format": FORMAT,
        "sb3_maddpgk_version": __version__,
        "num_timesteps": model.num_timesteps,
        "rng": {
            "python": random.getstate(),
            "numpy": np.random.get_state(),
            "torch": th.get_rng_state(),
            "cuda": th.cuda.get_rng_state_all() if th.cuda.is_available() and th.cuda.is_initialized() else None,
            "action_space": model.action_space.np_random.bit_generator.state,
            "observation_space": model.observation_space.np_random.bit_generator.state,
        },
        "attributes": {name: getattr(model, name, None) for name in ATTRIBUTES},
        "env": env_state,
    }


def restore(model: Any, state: Mapping[str, Any]) -> None:
    """Put back a :func:`capture`, after loading the model and its replay buffer, so that
    ``learn(..., reset_num_timesteps=False)`` goes on as the run would have.

    :raises ValueError: if it is not a training state, or one of another step count, or of another env
        (checked before anything is changed)
    """
    if not isinstance(state, Mapping) or state.get("format") != FORMAT:
        found = state.get("format") if isinstance(state, Mapping) else type(state).__name__
        raise ValueError(
            f"Not a training state of format {FORMAT} (found {found!r}): save it with MADDPGK.save_training_state"
        )
    if state["num_timesteps"] != model.num_timesteps:
        raise ValueError(
            f"The training state is of step {state['num_timesteps']}, the model is at step {model.num_timesteps}: "
            "load the model saved together with it"
        )
    if state["env"] is not None:
        if model.env is None:
            raise ValueError("The training state holds an env's state: load the model with env=...")
        model.env.set_env_state(state["env"])
    rng = state["rng"]
    random.setstate(rng["python"])
    np.random.set_state(rng["numpy"])
    th.set_rng_state(rng["torch"])
    if rng["cuda"] is not None and th.cuda.is_available():
        th.cuda.set_rng_state_all(rng["cuda"])
    model.action_space.np_random.bit_generator.state = rng["action_space"]
    model.observation_space.np_random.bit_generator.state = rng["observation_space"]
    for name, value in state["attributes"].items():
        if state["env"] is None and name in ("_last_obs", "_last_neighbors"):
            continue  # the env starts anew: learn resets it
        setattr(model, name, value)
    if state["env"] is None:
        model._last_obs = None


def save(path: Any, state: Mapping[str, Any]) -> None:
    """A :func:`capture` written to ``path`` atomically, as plain data: a NumPy ``.npz`` archive of its arrays and
    a JSON member for the rest (:mod:`~sb3_maddpgk.common.plain_data`), whatever the file's name.

    :raises TypeError: naming what of the state is not plain data (an action noise of a class outside the
        trusted modules, say)
    """
    arrays: dict[str, np.ndarray] = {}
    try:
        tree = plain_data.encode(dict(state), arrays)
    except plain_data.PlainDataError as error:
        raise TypeError(f"The training state cannot be saved to {path!r} as plain data: {error}") from error
    atomic_write(path, lambda file: plain_data.save_npz(file, tree, arrays))


def load(path: Any, allow_pickle: bool = False) -> dict[str, Any]:
    """The training state a file of :func:`save` holds, read without unpickling anything.

    :param allow_pickle: also read a file of the older pickled format, with a warning: unpickling can run code,
        so only for files you trust
    :raises ValueError: if the file holds no training state, or is a pickle and ``allow_pickle`` is False
    """
    if plain_data.is_npz(path):
        try:
            return plain_data.decode(*plain_data.load_npz(path))
        except (ValueError, plain_data.PlainDataError) as error:
            raise ValueError(f"{path!r} holds no training state: {error}") from error
    plain_data.check_pickle_allowed(path, "training state", allow_pickle, "load_training_state")
    try:
        with open(path, "rb") as file:
            return pickle.load(file)
    except (pickle.UnpicklingError, EOFError, AttributeError, ImportError) as error:
        raise ValueError(f"{path!r} holds no training state: {error}") from error
