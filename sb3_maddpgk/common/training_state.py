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

from sb3_maddpgk.common.save_util import atomic_write
from sb3_maddpgk.version import __version__

FORMAT = 1
"""Version of a training state's layout; another is refused."""
ATTRIBUTES = (
    "_last_obs",
    "_last_original_obs",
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
        if state["env"] is None and name in ("_last_obs", "_last_original_obs", "_last_neighbors"):
            continue  # the env starts anew: learn resets it
        setattr(model, name, value)
    if state["env"] is None:
        model._last_obs = None


def save(path: Any, state: Mapping[str, Any]) -> None:
    """A :func:`capture`, pickled to ``path`` atomically."""
    atomic_write(path, lambda file: pickle.dump(state, file, protocol=pickle.HIGHEST_PROTOCOL))


def load(path: Any) -> dict[str, Any]:
    """The training state a file of :func:`save` holds.

    :raises ValueError: if the file holds no training state
    """
    try:
        with open(path, "rb") as file:
            return pickle.load(file)
    except (pickle.UnpicklingError, EOFError, AttributeError, ImportError) as error:
        raise ValueError(f"{path!r} holds no training state: {error}") from error
