"""The state of a running environment, as bytes: what an exact resume puts back.

PettingZoo's environments pickle as their constructor arguments (``EzPickle``): unpickled, they are new,
unreset environments, and ``copy.deepcopy`` does the same. :func:`capture` instead pickles the attributes
of every layer of a wrapper chain (the adapter, each wrapper, the raw environment: its world, step count,
``np_random``, ...), each reference to a layer of the chain kept as a reference, and :func:`restore` writes them
back into the same live objects. After ``restore(chain, capture(chain))`` on another copy of the same
environment, that copy steps as the original would have from the captured moment on.

The bytes are a pickle: restore only states this process or a trusted one captured.
"""

from __future__ import annotations

import io
import pickle
from collections.abc import Sequence
from typing import Any

import cloudpickle

_NEXT_LAYER = ("env", "aec_env", "par_env", "_env")
"""Attributes through which a wrapper holds the environment it wraps (PettingZoo, SuperSuit, Gymnasium)."""


def wrapper_chain(top: Any) -> list[Any]:
    """``top`` and every environment it wraps, outermost first (each object once)."""
    chain: list[Any] = []
    seen: set[int] = set()
    layer = top
    while layer is not None and id(layer) not in seen:
        chain.append(layer)
        seen.add(id(layer))
        inner = None
        for name in _NEXT_LAYER:
            candidate = vars(layer).get(name) if hasattr(layer, "__dict__") else None
            if candidate is not None and hasattr(candidate, "__dict__"):
                inner = candidate
                break
        layer = inner
    return chain


class _Pickler(cloudpickle.CloudPickler):
    def __init__(self, file, layers: Sequence[Any]):
        super().__init__(file, protocol=pickle.HIGHEST_PROTOCOL)
        self._layer_ids = {id(layer): i for i, layer in enumerate(layers)}

    def persistent_id(self, obj: Any) -> int | None:
        return self._layer_ids.get(id(obj))


class _Unpickler(pickle.Unpickler):
    def __init__(self, file, layers: Sequence[Any]):
        super().__init__(file)
        self._layers = list(layers)

    def persistent_load(self, pid: Any) -> Any:
        if not isinstance(pid, int) or not 0 <= pid < len(self._layers):
            raise pickle.UnpicklingError(f"the state refers to layer {pid!r}, the chain has {len(self._layers)}")
        return self._layers[pid]


def _type_name(layer: Any) -> str:
    return f"{type(layer).__module__}.{type(layer).__qualname__}"


def _picklable(value: Any, layers: Sequence[Any]) -> bool:
    try:
        _Pickler(io.BytesIO(), layers).dump(value)
    except (pickle.PicklingError, TypeError, AttributeError):
        return False
    return True


def capture(layers: Sequence[Any]) -> bytes:
    """The attributes of each object of ``layers`` (e.g. :func:`wrapper_chain`), pickled together.

    An attribute that does not pickle (mpe2's pygame surface and font, a render window) is not part of the
    state: :func:`write` leaves the restored layer's own value in its place.
    """
    state = []
    for layer in layers:
        attributes = dict(vars(layer))
        kept = [name for name, value in attributes.items() if not _picklable(value, layers)]
        for name in kept:
            del attributes[name]
        state.append((_type_name(layer), attributes, kept))
    buffer = io.BytesIO()
    _Pickler(buffer, layers).dump(state)
    return buffer.getvalue()


def load(layers: Sequence[Any], state: bytes, what: str = "the environment") -> list[tuple[dict[str, Any], list[str]]]:
    """The attributes a :func:`capture` holds for ``layers``, read without writing them (see :func:`write`).

    :raises ValueError: if the state was captured from another chain of environments
    """
    try:
        saved = _Unpickler(io.BytesIO(state), layers).load()
    except (pickle.UnpicklingError, EOFError, AttributeError, ImportError, TypeError) as error:
        raise ValueError(f"The saved state of {what} cannot be read: {error}") from error
    theirs = [name for name, _, _ in saved]
    ours = [_type_name(layer) for layer in layers]
    if theirs != ours:
        raise ValueError(f"The saved state of {what} is of the wrappers {theirs}, {what} has {ours}")
    return [(attributes, kept) for _, attributes, kept in saved]


def write(layers: Sequence[Any], loaded: Sequence[tuple[dict[str, Any], list[str]]]) -> None:
    """Replace the attributes of each layer with those :func:`load` read; those the state left out stay."""
    for layer, (values, kept) in zip(layers, loaded):
        own = vars(layer)
        for name in [name for name in own if name not in values and name not in kept]:
            del own[name]
        own.update(values)


def restore(layers: Sequence[Any], state: bytes, what: str = "the environment") -> None:
    """Write a :func:`capture` of a chain of the same types back into ``layers``: :func:`load`, then :func:`write`.

    :raises ValueError: if the state was captured from another chain (before any attribute is written)
    """
    write(layers, load(layers, state, what))
