"""Saving and loading a multi-agent off-policy algorithm: SB3's zip and buffer formats, written atomically and
read all or nothing, and the stop and the training state that let a later process continue :meth:`learn` exactly."""

from __future__ import annotations

import json
import os
import pickle
import warnings
import zipfile
from collections.abc import Iterable, Mapping
from operator import attrgetter
from typing import Any, ClassVar, TypeVar

import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.save_util import load_from_zip_file, open_path
from stable_baselines3.common.type_aliases import RolloutReturn, TrainFreq

from sb3_maddpgk.common import plain_data, training_state
from sb3_maddpgk.common.buffers import NeighborReplayBuffer
from sb3_maddpgk.common.save_util import atomic_sb3_save
from sb3_maddpgk.common.vec_env import as_multi_agent_vec_env
from sb3_maddpgk.version import __version__

SelfPersistence = TypeVar("SelfPersistence", bound="PersistenceMixin")


class PersistenceMixin:
    """Saving and loading for an SB3 ``OffPolicyAlgorithm`` of many agents (listed before it among the bases):
    SB3's ``save``, ``load``, ``set_parameters`` and replay buffer methods, atomic and all or nothing, and what
    lets a later process continue a run exactly: :meth:`request_stop` and the training state. The algorithm has
    ``agent_groups``, a :class:`NeighborReplayBuffer` and ``_stop_requested``.
    """

    def save(self, path, exclude: Iterable[str] | None = None, include: Iterable[str] | None = None) -> None:
        """SB3's ``save`` (its zip format, ``.zip`` added to a name without a suffix), written atomically.

        The zip goes to a temporary file beside ``path`` that is synced to disk and then renamed over it
        (:func:`~sb3_maddpgk.common.save_util.atomic_write`): a reader, or a run resumed after ``kill -9``, finds
        the old file or the whole new one. A file object is written as it is.

        Beside each entry of SB3's ``data`` that SB3 cloudpickles (the policy class, the spaces, the schedule), the
        zip holds a plain-data copy (:func:`plain_copies`), from which ``load(..., allow_pickle=False)`` reads it.

        :param path: the zip file, or a binary file object
        :param exclude: attributes to leave out, besides SB3's
        :param include: attributes to save that SB3 would leave out
        """
        save = super().save
        setattr(self, PLAIN_COPIES, plain_copies(self, exclude, include))
        try:
            atomic_sb3_save(path, lambda file: save(file, exclude, include), "zip")
        finally:
            delattr(self, PLAIN_COPIES)

    def save_replay_buffer(self, path) -> None:
        """Save the replay buffer as plain data (:meth:`NeighborReplayBuffer.save`: an ``.npz`` archive, whatever
        the file's name; ``.npz`` added to a name without a suffix), written atomically as :meth:`save` writes the
        model.

        :param path: the file, or a binary file object
        :raises ValueError: if the model has no replay buffer
        """
        if self.replay_buffer is None:
            raise ValueError(f"The model has no replay buffer to save to {path!r}")
        atomic_sb3_save(path, self.replay_buffer.save, "npz")

    SAVE_FORMAT: ClassVar[int] = 1
    """Version of what a saved zip holds; a zip of another format is refused (the package version may differ)."""

    @staticmethod
    def _saved_data(path) -> dict[str, Any]:
        """A zip's ``data`` as JSON, nothing in it deserialized."""
        file = open_path(path, "r", suffix="zip") if isinstance(path, (str, os.PathLike)) else path
        position = file.tell() if not isinstance(path, (str, os.PathLike)) else None
        try:
            with zipfile.ZipFile(file) as archive:
                data = json.loads(archive.read("data")) if "data" in archive.namelist() else {}
        except (zipfile.BadZipFile, json.JSONDecodeError, UnicodeDecodeError) as error:
            raise ValueError(f"{path!r} is not a model zip: {error}") from error
        finally:
            if position is None:
                file.close()
            else:
                file.seek(position)
        return data

    @classmethod
    def load(
        cls: type[SelfPersistence],
        path,
        env: Any = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        allow_pickle: bool = True,
        **kwargs,
    ) -> SelfPersistence:
        """Load a model saved with :meth:`save` (SB3's zip format), all or nothing.

        The networks and optimisers are read with ``torch.load(weights_only=True)``: tensors only. The zip's
        ``data`` (SB3's class parameters: the policy class, spaces, schedules) is partly cloudpickled, as in any
        SB3 zip, and SB3 unpickles it: with ``allow_pickle=False`` nothing is unpickled, each such entry is read from
        its plain-data copy instead (:func:`plain_copies`; classes named only from trusted modules), and an entry
        without one is refused, by name, before anything is loaded.

        :param path: the zip file
        :param env: env to continue training on (same agents and spaces), or ``None`` to only predict
        :param custom_objects: SB3's: entries of ``data`` to take from here instead of the file
        :param allow_pickle: unpickle the cloudpickled entries of ``data``, as SB3 does (only for files you trust);
            False reads plain data only
        :raises ValueError: if the file is not a model saved by sb3-maddpgk, of this save format, with exactly
            the tensors of its networks and optimisers (none missing, none extra, of the right shapes), or the
            env does not match; with ``allow_pickle=False``, if an entry is cloudpickled without a plain-data copy
        """
        data = cls._saved_data(path)
        version, save_format = data.get("sb3_maddpgk_version"), data.get("sb3_maddpgk_save_format")
        if version is None:
            raise ValueError(
                f"{path!r} was not saved by sb3-maddpgk (its data has no sb3_maddpgk_version): "
                "load an SB3 model with its own class (e.g. stable_baselines3.DDPG.load)"
            )
        if save_format is None:
            save_format = 1  # the first format did not record itself
        if save_format != cls.SAVE_FORMAT:
            raise ValueError(
                f"{path!r} was saved by sb3-maddpgk {version} in save format {save_format}; this is sb3-maddpgk "
                f"{__version__}, which reads format {cls.SAVE_FORMAT}: load it with sb3-maddpgk {version} "
                f"(pip install sb3-maddpgk=={version})"
            )
        if not allow_pickle:
            custom_objects = {**plain_objects(path, data, custom_objects), **(custom_objects or {})}
        if env is not None:
            env = as_multi_agent_vec_env(env)
        try:
            model = super().load(
                path,
                env=env,
                device=device,
                custom_objects=custom_objects,
                print_system_info=print_system_info,
                force_reset=force_reset,
                **kwargs,
            )
        except pickle.UnpicklingError as error:
            lines = [line.strip() for line in str(error).splitlines() if "Unsupported global" in line]
            raise ValueError(
                f"Could not load an sb3-maddpgk model from {path!r}: a .pth file holds objects other than tensors, "
                f"which torch.load(weights_only=True) does not run ({lines[0] if lines else type(error).__name__})"
            ) from error
        except (ValueError, KeyError, EOFError, RuntimeError) as error:
            raise ValueError(f"Could not load an sb3-maddpgk model from {path!r}: {error}") from error
        if env is not None and not model.agent_groups.same_layout(env.agent_groups):
            raise ValueError(
                f"The env's agents or spaces differ from those of the model saved in {path!r}: "
                f"{list(env.agent_groups.agents)} vs {list(model.agent_groups.agents)}"
            )
        if version != __version__:
            warnings.warn(f"{path!r} was saved by sb3-maddpgk {version}, this is {__version__}", stacklevel=2)
        vars(model).pop(PLAIN_COPIES, None)
        return model

    def set_parameters(
        self,
        load_path_or_dict,
        exact_match: bool = True,
        device: th.device | str = "auto",
    ) -> None:
        """SB3's ``set_parameters``, all or nothing: every state dict is checked against the model's (its
        objects, keys and shapes, and each optimiser's parameter groups and moments) before any is loaded.

        :raises RuntimeError: naming what is missing, extra or of another shape (the model is left unchanged)
        """
        if isinstance(load_path_or_dict, dict):
            params = load_path_or_dict
        else:
            _, params, _ = load_from_zip_file(load_path_or_dict, device=device, load_data=False)
        objects = self._get_torch_save_params()[0]
        unknown = sorted(set(params) - set(objects))
        missing = sorted(set(objects) - set(params))
        if unknown or (exact_match and missing):
            raise RuntimeError(
                f"The saved parameters hold the objects {sorted(params)}, this model has {sorted(objects)}: "
                f"{'missing ' + str(missing) if missing else ''}{', ' if missing and unknown else ''}"
                f"{'unknown ' + str(unknown) if unknown else ''}"
            )
        for name, state in params.items():
            check_state_dict(name, attrgetter(name)(self), state, exact_match)
        super().set_parameters(params, exact_match=exact_match, device=device)

    def load_replay_buffer(self, path, truncate_last_traj: bool = True, allow_pickle: bool = False) -> None:
        """SB3's ``load_replay_buffer`` for a file of :meth:`save_replay_buffer` (plain data, read without
        unpickling), which also checks that the buffer holds this model's agents.

        :param path: the file (``.npz``, then ``.pkl``, tried after a name without a suffix), or a binary file
        :param truncate_last_traj: SB3's (for ``HerReplayBuffer``; unused here)
        :param allow_pickle: also read a buffer pickled by an older version or by SB3's own saver (with a
            warning: unpickling can run code, so only for files you trust)
        :raises ValueError: if it is not a :class:`NeighborReplayBuffer` of the model's agents, or is a pickle and
            ``allow_pickle`` is False (the model's own buffer is kept)
        """
        path = replay_buffer_file(path)
        previous = self.replay_buffer
        if plain_data.is_npz(path):
            try:
                self.replay_buffer = NeighborReplayBuffer.load(path, device=self.device)
            except ValueError as error:
                raise ValueError(f"{path!r} holds no replay buffer: {error}") from error
        else:
            plain_data.check_pickle_allowed(path, "replay buffer", allow_pickle, "load_replay_buffer")
            try:
                super().load_replay_buffer(path, truncate_last_traj)
            except AssertionError as error:
                self.replay_buffer = previous
                raise ValueError(f"{path!r} holds no NeighborReplayBuffer: {error}") from error
        buffer = self.replay_buffer
        if not isinstance(buffer, NeighborReplayBuffer):
            self.replay_buffer = previous
            raise ValueError(f"{path!r} holds a {type(buffer).__name__}, not a NeighborReplayBuffer")
        if not buffer.agent_groups.same_layout(self.agent_groups):
            self.replay_buffer = previous
            raise ValueError(f"The replay buffer in {path!r} was made for other agents or spaces")

    # the state of a run between two calls of learn -----------------------------------------------------

    TRAINING_STATE_FORMAT: ClassVar[int] = training_state.FORMAT

    def request_stop(self) -> None:
        """Make :meth:`learn` return at the next point it can continue from exactly: once the current rollout's
        gradient steps are done (within ``train_freq`` steps and their updates).

        ``learn(..., reset_num_timesteps=False)`` then goes on as if never stopped; with
        :meth:`save_training_state` (and the model and its replay buffer) a later process does too. Safe to call
        from a signal handler or another thread; a stop asked for before ``learn`` starts stops it at once.
        """
        self._stop_requested = True

    def collect_rollouts(
        self,
        env,
        callback: BaseCallback,
        train_freq: TrainFreq,
        replay_buffer: ReplayBuffer,
        action_noise: ActionNoise | None = None,
        learning_starts: int = 0,
        log_interval: int | None = None,
    ) -> RolloutReturn:
        """SB3's, stopping before the rollout when :meth:`request_stop` was called."""
        if self._stop_requested:
            self._stop_requested = False
            return RolloutReturn(0, 0, continue_training=False)
        return super().collect_rollouts(
            env, callback, train_freq, replay_buffer, action_noise, learning_starts, log_interval
        )

    def get_training_state(self) -> dict[str, Any]:
        """See :func:`~sb3_maddpgk.common.training_state.capture`."""
        return training_state.capture(self)

    def set_training_state(self, state: Mapping[str, Any]) -> None:
        """See :func:`~sb3_maddpgk.common.training_state.restore`."""
        training_state.restore(self, state)

    def save_training_state(self, path) -> None:
        """:meth:`get_training_state`, written to ``path`` atomically as plain data (an ``.npz`` archive with a
        JSON member; see :func:`~sb3_maddpgk.common.training_state.save`)."""
        training_state.save(path, self.get_training_state())

    def load_training_state(self, path, allow_pickle: bool = False) -> None:
        """:meth:`set_training_state` from a file of :meth:`save_training_state`, read without unpickling.

        :param allow_pickle: also read a training state pickled by an older version (with a warning: only for
            files you trust)
        :raises ValueError: see :meth:`set_training_state`; also if the file holds no training state, or is a
            pickle and ``allow_pickle`` is False
        """
        self.set_training_state(training_state.load(path, allow_pickle=allow_pickle))


PLAIN_COPIES = "sb3_maddpgk_plain_data"
"""The entry of a zip's ``data`` that holds the plain-data copies of the entries SB3 cloudpickles."""


def _json_able(value: Any) -> bool:
    try:
        json.dumps(value)
    except (TypeError, ValueError):
        return False
    return True


def plain_copies(model: Any, exclude: Iterable[str] | None = None, include: Iterable[str] | None = None) -> dict:
    """Plain-data copies (:func:`~sb3_maddpgk.common.plain_data.encode`, arrays inline) of the attributes that
    SB3's ``save`` writes to ``data`` and cloudpickles there, as it does (every attribute but the excluded ones and
    the networks). An attribute that is not plain data (a lambda schedule, a class of the user's own) has none."""
    excluded = set(exclude or ()) | set(model._excluded_save_params())
    excluded -= set(include or ())
    state_dicts, variables = model._get_torch_save_params()
    excluded |= {name.split(".")[0] for name in [*state_dicts, *variables]}
    copies = {}
    for name, value in vars(model).items():
        if name in excluded or name == PLAIN_COPIES or _json_able(value):
            continue
        try:
            copies[name] = plain_data.encode(value)
        except plain_data.PlainDataError:
            continue
    return copies


def plain_objects(path: Any, data: Mapping[str, Any], custom_objects: Mapping[str, Any] | None) -> dict[str, Any]:
    """The entries of a zip's ``data`` that SB3 would unpickle, read from their plain-data copies instead.

    :raises ValueError: naming each such entry without a readable copy (and not in ``custom_objects``)
    """
    copies = data.get(PLAIN_COPIES) or {}
    objects, refused = {}, []
    for name, entry in data.items():
        if not (isinstance(entry, dict) and ":serialized:" in entry) or name in (custom_objects or {}):
            continue
        if name not in copies:
            refused.append(f"{name} (no plain-data copy)")
            continue
        try:
            objects[name] = plain_data.decode(copies[name])
        except plain_data.PlainDataError as error:
            refused.append(f"{name} ({error})")
    if refused:
        raise ValueError(
            f"{path!r}: with allow_pickle=False nothing is unpickled, and these entries of its data are cloudpickled "
            f"without a plain-data copy to read instead: {', '.join(refused)}. Pass them in custom_objects, or, if "
            "you trust the file, load it with allow_pickle=True"
        )
    return objects


def replay_buffer_file(path: Any) -> Any:
    """The file a replay buffer is read from: ``path`` itself if it exists (or is a file object), else ``path``
    with ``.npz`` (what :meth:`PersistenceMixin.save_replay_buffer` writes) or ``.pkl`` (the older pickles)."""
    if not isinstance(path, (str, os.PathLike)) or os.path.exists(path):
        return path
    for suffix in (".npz", ".pkl"):
        if os.path.exists(f"{os.fspath(path)}{suffix}"):
            return type(path)(f"{os.fspath(path)}{suffix}") if isinstance(path, os.PathLike) else f"{path}{suffix}"
    return path


def check_state_dict(name: str, target: Any, state: Any, exact_match: bool) -> None:
    """:raises RuntimeError: if ``state`` cannot be loaded into ``target`` (a module or an optimiser) whole"""
    if not isinstance(state, Mapping):
        raise RuntimeError(f"The saved {name} is a {type(state).__name__}, not a state dict")
    if isinstance(target, th.optim.Optimizer):
        ours = [len(group["params"]) for group in target.param_groups]
        theirs = [len(group.get("params", ())) for group in state.get("param_groups", ())]
        if ours != theirs:
            raise RuntimeError(f"The saved {name} optimises parameter groups of sizes {theirs}, this model's {ours}")
        parameters = [p for group in target.param_groups for p in group["params"]]
        for index, moments in (state.get("state") or {}).items():
            if not isinstance(index, int) or not 0 <= index < len(parameters):
                raise RuntimeError(f"The saved {name} holds the state of parameter {index!r}, it has {len(parameters)}")
            for key, value in moments.items():
                if th.is_tensor(value) and value.dim() > 0 and value.shape != parameters[index].shape:
                    raise RuntimeError(
                        f"The saved {name} holds {key} of shape {tuple(value.shape)} for a parameter of shape "
                        f"{tuple(parameters[index].shape)}"
                    )
        return
    own = target.state_dict()
    missing = sorted(set(own) - set(state)) if exact_match else []
    unknown = sorted(set(state) - set(own)) if exact_match else []
    shapes = [
        f"{key} {tuple(state[key].shape)} (the model's {tuple(value.shape)})"
        for key, value in own.items()
        if key in state and th.is_tensor(state[key]) and state[key].shape != value.shape
    ]
    if missing or unknown or shapes:
        parts = [f"missing {missing}" if missing else "", f"unknown {unknown}" if unknown else ""]
        parts.append(f"other shapes: {', '.join(shapes)}" if shapes else "")
        raise RuntimeError(f"The saved {name} does not fit the model: {'; '.join(p for p in parts if p)}")
