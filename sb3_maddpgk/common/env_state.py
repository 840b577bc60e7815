"""The state of a running environment, as plain data: what an exact resume puts back.

PettingZoo's environments pickle as their constructor arguments (``EzPickle``): unpickled, they are new,
unreset environments, and ``copy.deepcopy`` does the same. :func:`capture` instead records the attributes
of every layer of a wrapper chain (the adapter, each wrapper, the raw environment: its world, step count,
``np_random``, ...) as :mod:`~sb3_maddpgk.common.plain_data`, each reference to a layer of the chain kept as a
reference, and :func:`restore` writes them back into the same live objects. After
``restore(chain, capture(chain))`` on another copy of the same environment, that copy steps as the original would
have from the captured moment on. Reading a state runs no code: it holds JSON-able values and arrays, and names
classes only from the trusted modules of :mod:`~sb3_maddpgk.common.plain_data`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from sb3_maddpgk.common.plain_data import PlainDataError, decode_attributes, encode_attributes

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


def _type_name(layer: Any) -> str:
    return f"{type(layer).__module__}.{type(layer).__qualname__}"


def capture(layers: Sequence[Any]) -> list[dict[str, Any]]:
    """The attributes of each object of ``layers`` (e.g. :func:`wrapper_chain`), as plain data.

    An attribute that is not plain data (mpe2's pygame surface and font, a render window, a lambda) is not part of
    the state: :func:`write` leaves the restored layer's own value in its place.
    """
    refs = {id(layer): i for i, layer in enumerate(layers)}
    state = [
        {"type": _type_name(layer), "attributes": attributes, "kept": kept}
        for layer, (attributes, kept) in zip(layers, encode_attributes(layers, refs))
    ]
    return state


def load(
    layers: Sequence[Any], state: Sequence[Any], what: str = "the environment"
) -> list[tuple[dict[str, Any], list[str]]]:
    """The attributes a :func:`capture` holds for ``layers``, read without writing them (see :func:`write`).

    :raises ValueError: if the state was captured from another chain of environments, or is not such a state
    """
    try:
        theirs = [layer["type"] for layer in state]
    except (TypeError, KeyError) as error:
        raise ValueError(f"The saved state of {what} cannot be read: it is not a captured state ({error!r})") from error
    ours = [_type_name(layer) for layer in layers]
    if theirs != ours:
        raise ValueError(f"The saved state of {what} is of the wrappers {theirs}, {what} has {ours}")
    try:
        attributes = decode_attributes([layer["attributes"] for layer in state], refs=layers)
        return [(values, list(layer["kept"])) for values, layer in zip(attributes, state)]
    except (PlainDataError, KeyError, TypeError, ValueError) as error:
        raise ValueError(f"The saved state of {what} cannot be read: {error}") from error


def write(layers: Sequence[Any], loaded: Sequence[tuple[dict[str, Any], list[str]]]) -> None:
    """Replace the attributes of each layer with those :func:`load` read; those the state left out stay."""
    for layer, (values, kept) in zip(layers, loaded):
        own = vars(layer)
        for name in [name for name in own if name not in values and name not in kept]:
            del own[name]
        own.update(values)


def restore(layers: Sequence[Any], state: Sequence[Any], what: str = "the environment") -> None:
    """Write a :func:`capture` of a chain of the same types back into ``layers``: :func:`load`, then :func:`write`.

    :raises ValueError: if the state was captured from another chain (before any attribute is written)
    """
    write(layers, load(layers, state, what))
