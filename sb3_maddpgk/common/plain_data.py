"""Plain data: Python values as JSON and NumPy arrays, read back without unpickling anything.

:func:`encode` turns a value into a JSON-able tree: numbers, strings, lists and dicts stay as they are; arrays and
tensors become ``{"__array__": key}`` entries of a separate ``{key: ndarray}`` mapping (an ``.npz`` archive's
members), or inline lists when no mapping is given; tuples, deques, sets, NumPy dtypes and random generators,
enums, named tuples and objects become small tagged objects (``{"__tuple__": [...]}``, ...). :func:`decode` reads
the tree back.

Reading runs no code from the file: a class, function or object is only ever looked up by name in the modules of
:data:`TRUSTED_MODULES` (the libraries an sb3-maddpgk model is made of), a name elsewhere is refused, and an
object is made with ``cls.__new__`` and given its saved attributes, without calling its constructor.
"""

from __future__ import annotations

import base64
import enum
import importlib
import json
import warnings
import zipfile
from collections import deque
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch as th

TRUSTED_MODULES = (
    "sb3_maddpgk",
    "wrappers",
    "stable_baselines3",
    "gymnasium",
    "pettingzoo",
    "supersuit",
    "mpe2",
    "numpy",
    "torch",
    "collections",
)
"""Top-level packages whose classes a file may name (and whose objects it may hold)."""
TRUSTED_FUNCTION_MODULES = ("sb3_maddpgk", "wrappers", "stable_baselines3", "mpe2")
"""Top-level packages whose functions a file may name (a learning-rate schedule, a position function)."""

METADATA_KEY = "__metadata__"
"""The ``.npz`` member that holds the JSON tree (a 0-d unicode array, which loads with ``allow_pickle=False``)."""


class PlainDataError(TypeError):
    """A value that plain data cannot hold, or a file that names something it may not."""


def _path_of(obj: Any) -> str:
    return f"{obj.__module__}:{obj.__qualname__}"


def _trusted(module: str, allowed: Sequence[str]) -> bool:
    return module.split(".")[0] in allowed


def find_global(path: str, what: str = "name") -> Any:
    """The class or function ``"module:qualname"`` names, from a trusted module only.

    :raises PlainDataError: if the module is not trusted, or the name is not there
    """
    if not isinstance(path, str) or ":" not in path:
        raise PlainDataError(f"{what} {path!r} is not of the form 'module:qualname'")
    module_name, qualname = path.split(":", 1)
    if not _trusted(module_name, TRUSTED_MODULES):
        raise PlainDataError(f"{what} {path!r} is from module {module_name!r}, not one of {list(TRUSTED_MODULES)}")
    try:
        value: Any = importlib.import_module(module_name)
        for part in qualname.split("."):
            value = getattr(value, part)
    except (ImportError, AttributeError) as error:
        raise PlainDataError(f"{what} {path!r} is not there: {error}") from error
    if not isinstance(value, type) and not _trusted(module_name, TRUSTED_FUNCTION_MODULES):
        raise PlainDataError(f"{what} {path!r} is a function of {module_name!r}, whose functions a file may not name")
    return value


def _global_path(obj: Any) -> str | None:
    """``"module:qualname"`` of a class or function that can be looked up again, else None."""
    module, qualname = getattr(obj, "__module__", None), getattr(obj, "__qualname__", None)
    if not isinstance(module, str) or not isinstance(qualname, str) or "<" in qualname:
        return None
    allowed = TRUSTED_MODULES if isinstance(obj, type) else TRUSTED_FUNCTION_MODULES
    if not _trusted(module, allowed):
        return None
    try:
        return _path_of(obj) if find_global(_path_of(obj)) is obj else None
    except PlainDataError:
        return None


def _custom(obj: Any, name: str) -> bool:
    """Whether ``obj``'s class defines ``name`` other than as ``object`` does."""
    return getattr(type(obj), name, None) is not getattr(object, name, None)


def _members(value: Any) -> list[Any]:
    """What a list, dict, deque, set or object holds, for counting references (see :class:`_Encoder`)."""
    if isinstance(value, dict):
        return [*value.keys(), *value.values()]
    if isinstance(value, (list, tuple, deque, set, frozenset)):
        return list(value)
    if hasattr(value, "__dict__") and not isinstance(value, type) and not callable(value):
        return list(vars(value).values())
    return []


class _Encoder:
    """Objects, lists, dicts, deques and sets reached more than once (``world.agents`` and a wrapper's list of the
    same agents) are written once, with ``"__id__": n``, and then as ``{"__same__": n}``, so that reading keeps
    them one object, as pickle does. Only objects that the value itself holds are counted, never temporaries."""

    def __init__(self, arrays: dict[str, np.ndarray] | None, refs: Mapping[int, int] | None):
        self.arrays = arrays
        self.refs = dict(refs or {})
        self.stack: set[int] = set()
        self.shared: set[int] = set()
        self.emitted: dict[int, int] = {}
        self.seen: set[int] = set()

    def count(self, value: Any) -> None:
        """Mark the containers and objects under ``value`` that it reaches more than once."""
        seen = self.seen
        pending = [value]
        while pending:
            item = pending.pop()
            if item is None or isinstance(item, (bool, int, float, str, bytes, np.ndarray, np.generic, th.Tensor)):
                continue
            if id(item) in self.refs:
                continue
            if id(item) in seen:
                if not isinstance(item, tuple):
                    self.shared.add(id(item))
                continue
            seen.add(id(item))
            pending.extend(_members(item))

    def array(self, value: np.ndarray) -> Any:
        if value.dtype.hasobject:
            raise PlainDataError(f"an array of Python objects ({value.dtype}) is not plain data")
        if self.arrays is None:
            return {"__array__": None, "dtype": value.dtype.str, "shape": list(value.shape), "data": value.tolist()}
        key = f"a{len(self.arrays)}"
        self.arrays[key] = np.ascontiguousarray(value)
        return {"__array__": key}

    def __call__(self, value: Any) -> Any:
        if value is None or isinstance(value, (bool, str)):
            return value
        if isinstance(value, (int, float)) and type(value) in (int, float):
            return value
        if id(value) in self.refs:
            return {"__ref__": self.refs[id(value)]}
        if isinstance(value, np.ndarray):
            return self.array(value)
        if isinstance(value, th.Tensor):
            return {"__tensor__": self.array(value.detach().cpu().numpy())}
        if isinstance(value, np.generic):
            return {"__scalar__": self.array(np.asarray(value))}
        if isinstance(value, np.dtype):
            return {"__dtype__": value.str}
        if isinstance(value, th.device):
            return {"__device__": str(value)}
        if isinstance(value, bytes):
            return {"__bytes__": base64.b64encode(value).decode()}
        if isinstance(value, enum.Enum):
            return {"__enum__": self.global_path(type(value)), "name": value.name}
        if (
            isinstance(value, type)
            or callable(value)
            and hasattr(value, "__qualname__")
            and not hasattr(value, "__self__")
        ):
            return {"__global__": self.global_path(value)}
        if hasattr(value, "__self__") and hasattr(value, "__func__") and id(value.__self__) in self.refs:
            return {"__method__": self.refs[id(value.__self__)], "name": value.__func__.__name__}
        if isinstance(value, np.random.Generator):
            return {"__generator__": self.fresh(value.bit_generator.state)}
        if isinstance(value, np.random.RandomState):
            return {"__random_state__": self.fresh(value.get_state(legacy=False))}
        key = id(value)
        if key in self.emitted:
            return {"__same__": self.emitted[key]}
        if key in self.stack:
            raise PlainDataError(f"a {type(value).__name__} that holds itself is not plain data")
        node_id = None
        if key in self.shared and not isinstance(value, tuple):
            node_id = self.emitted[key] = len(self.emitted)
        self.stack.add(key)
        try:
            node = self.container(value)
        finally:
            self.stack.discard(key)
        if node_id is None:
            return node
        if isinstance(node, list):
            return {"__list__": node, "__id__": node_id}
        return {**node, "__id__": node_id}

    def fresh(self, value: Any) -> Any:
        """A value made for this call (a generator's state): encoded apart, so that its id, which a later
        temporary may take again, never enters the shared-object memo."""
        encoder = _Encoder(self.arrays, self.refs)
        encoder.count(value)
        return encoder(value)

    def attributes(self, value: Mapping[str, Any]) -> Any:
        """An object's ``__dict__`` itself, not a copy: its members are the object's own."""
        if all(isinstance(k, str) and not k.startswith("__") for k in value):
            return {k: self(v) for k, v in value.items()}
        return {"__dict__": [[self(k), self(v)] for k, v in value.items()]}

    def global_path(self, value: Any) -> str:
        path = _global_path(value)
        if path is None:
            raise PlainDataError(f"{value!r} cannot be named again from a trusted module: it is not plain data")
        return path

    def container(self, value: Any) -> Any:
        if isinstance(value, tuple) and hasattr(value, "_fields"):
            return {"__namedtuple__": self.global_path(type(value)), "items": [self(v) for v in value]}
        if type(value) is tuple:
            return {"__tuple__": [self(v) for v in value]}
        if type(value) is list:
            return [self(v) for v in value]
        if type(value) is deque:
            return {"__deque__": [self(v) for v in value], "maxlen": value.maxlen}
        if type(value) in (set, frozenset):
            return {f"__{type(value).__name__}__": [self(v) for v in value]}
        if type(value) is dict:
            if all(isinstance(k, str) and not k.startswith("__") for k in value):
                return {k: self(v) for k, v in value.items()}
            return {"__dict__": [[self(k), self(v)] for k, v in value.items()]}
        return self.object(value)

    def object(self, value: Any) -> Any:
        path = self.global_path(type(value))
        if _custom(value, "__getstate__") and _custom(value, "__setstate__"):
            return {"__object__": path, "setstate": self.fresh(value.__getstate__())}
        if not hasattr(value, "__dict__") or _custom(value, "__slots__") and not vars(value):
            raise PlainDataError(f"a {type(value).__name__} keeps its state outside __dict__: it is not plain data")
        return {"__object__": path, "attributes": self.attributes(vars(value))}


def encode_attributes(
    layers: Sequence[Any], refs: Mapping[int, int] | None = None
) -> list[tuple[dict[str, Any], list[str]]]:
    """The attributes of each object of ``layers``, encoded together (an object two layers share stays one), each
    attribute that is not plain data left out and named instead.

    :return: per object, its encoded attributes and the names of those left out
    """
    encoder = _Encoder(None, refs)
    for layer in layers:
        encoder.count(vars(layer))
    out = []
    for layer in layers:
        attributes, kept = {}, []
        for name, value in vars(layer).items():
            emitted = dict(encoder.emitted)
            try:
                attributes[name] = encoder(value)
            except PlainDataError:
                encoder.emitted = emitted  # nothing written inside it may be referred to later
                kept.append(name)
        out.append((attributes, kept))
    return out


def decode_attributes(encoded: Sequence[Mapping[str, Any]], refs: Sequence[Any] | None = None) -> list[dict[str, Any]]:
    """The attributes :func:`encode_attributes` encoded, per object, read together."""
    decoder = _Decoder(None, refs)
    return [{name: decoder(node) for name, node in attributes.items()} for attributes in encoded]


def encode(value: Any, arrays: dict[str, np.ndarray] | None = None, refs: Mapping[int, int] | None = None) -> Any:
    """``value`` as a JSON-able tree (see the module's doc).

    :param arrays: where arrays go, keyed by the names the tree refers to them by; ``None``: inline lists
    :param refs: ``id(obj) -> n`` for objects to write as references (``{"__ref__": n}``) instead of by value
    :raises PlainDataError: naming what is not plain data: an object of a class outside :data:`TRUSTED_MODULES`,
        a lambda or local function, an object that holds itself
    """
    encoder = _Encoder(arrays, refs)
    encoder.count(value)
    return encoder(value)


class _Decoder:
    def __init__(self, arrays: Mapping[str, np.ndarray] | None, refs: Sequence[Any] | None):
        self.arrays = arrays
        self.refs = list(refs or [])
        self.memo: dict[int, Any] = {}

    def array(self, node: Mapping[str, Any]) -> np.ndarray:
        key = node["__array__"]
        if key is None:
            return np.array(node["data"], dtype=np.dtype(node["dtype"])).reshape(node["shape"])
        if self.arrays is None or key not in self.arrays:
            raise PlainDataError(f"the array {key!r} is missing")
        return np.array(self.arrays[key])

    def __call__(self, node: Any) -> Any:
        if isinstance(node, list):
            return [self(v) for v in node]
        if not isinstance(node, dict):
            return node
        node_id = node.get("__id__")
        tags = [k for k in node if k.startswith("__") and k != "__id__"]
        if not tags:
            return self.fill(node_id, {}, lambda d: d.update((k, self(v)) for k, v in node.items() if k != "__id__"))
        tag = tags[0]
        value = node[tag]
        if tag == "__same__":
            if value not in self.memo:
                raise PlainDataError(f"shared object {value!r} is used before it is written")
            return self.memo[value]
        if tag == "__list__":
            return self.fill(node_id, [], lambda out: out.extend(self(v) for v in value))
        if tag == "__deque__":
            return self.fill(node_id, deque(maxlen=node["maxlen"]), lambda out: out.extend(self(v) for v in value))
        if tag == "__dict__":
            return self.fill(node_id, {}, lambda out: out.update((self(k), self(v)) for k, v in value))
        if tag == "__object__":
            return self.object(value, node, node_id)
        result = self.value(tag, value, node)
        if node_id is not None:
            self.memo[node_id] = result
        return result

    def fill(self, node_id: int | None, empty: Any, fill: Any) -> Any:
        """``empty``, entered in the memo before its members are read (they may refer back to it), then filled."""
        if node_id is not None:
            self.memo[node_id] = empty
        fill(empty)
        return empty

    def value(self, tag: str, value: Any, node: Mapping[str, Any]) -> Any:
        if tag == "__array__":
            return self.array(node)
        if tag == "__tensor__":
            return th.from_numpy(self.array(value))
        if tag == "__scalar__":
            return self.array(value)[()]
        if tag == "__dtype__":
            return np.dtype(value)
        if tag == "__device__":
            return th.device(value)
        if tag == "__bytes__":
            return base64.b64decode(value)
        if tag == "__ref__":
            return self.ref(value)
        if tag == "__method__":
            return getattr(self.ref(value), node["name"])
        if tag == "__global__":
            return find_global(value)
        if tag == "__enum__":
            return find_global(value)[node["name"]]
        if tag == "__tuple__":
            return tuple(self(v) for v in value)
        if tag == "__namedtuple__":
            cls = find_global(value)
            if not (isinstance(cls, type) and issubclass(cls, tuple)):
                raise PlainDataError(f"{value!r} is not a named tuple")
            return cls(*(self(v) for v in node["items"]))
        if tag in ("__set__", "__frozenset__"):
            return (set if tag == "__set__" else frozenset)(self(v) for v in value)
        if tag == "__generator__":
            state = self(value)
            generator = np.random.Generator(getattr(np.random, state["bit_generator"])())
            generator.bit_generator.state = state
            return generator
        if tag == "__random_state__":
            random_state = np.random.RandomState()
            random_state.set_state(self(value))
            return random_state
        raise PlainDataError(f"unknown entry {tag!r}")

    def ref(self, index: Any) -> Any:
        if not isinstance(index, int) or not 0 <= index < len(self.refs):
            raise PlainDataError(f"reference {index!r} is not one of the {len(self.refs)} given")
        return self.refs[index]

    def object(self, path: str, node: Mapping[str, Any], node_id: int | None) -> Any:
        cls = find_global(path)
        if not isinstance(cls, type):
            raise PlainDataError(f"{path!r} is not a class")
        obj = cls.__new__(cls)
        if node_id is not None:
            self.memo[node_id] = obj
        if "setstate" in node:
            obj.__setstate__(self(node["setstate"]))
        else:
            vars(obj).update(self(node["attributes"]))
        return obj


def decode(node: Any, arrays: Mapping[str, np.ndarray] | None = None, refs: Sequence[Any] | None = None) -> Any:
    """The value :func:`encode` wrote as ``node``.

    :param arrays: the arrays the tree refers to (an ``.npz`` archive's members)
    :param refs: the objects that ``{"__ref__": n}`` stands for
    :raises PlainDataError: if the tree names a class or function outside the trusted modules, or is malformed
    """
    return _Decoder(arrays, refs)(node)


def save_npz(file: Any, tree: Any, arrays: Mapping[str, np.ndarray]) -> None:
    """Write a JSON tree and its arrays as one ``.npz`` archive (``np.savez``; no pickled member)."""
    np.savez(file, **{METADATA_KEY: np.array(json.dumps(tree))}, **arrays)


def is_npz(file: Any) -> bool:
    """Whether ``file`` (a path or a seekable binary file) is a zip archive, as ``.npz`` files are."""
    if hasattr(file, "read"):
        position = file.tell()
        try:
            return zipfile.is_zipfile(file)
        finally:
            file.seek(position)
    return zipfile.is_zipfile(file)


def load_npz(file: Any) -> tuple[Any, dict[str, np.ndarray]]:
    """The JSON tree and the arrays of a :func:`save_npz` archive, read with ``allow_pickle=False``.

    :raises ValueError: if the file is not such an archive
    """
    try:
        with np.load(file, allow_pickle=False) as archive:
            arrays = {name: archive[name] for name in archive.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as error:
        raise ValueError(f"not an .npz archive of plain data: {error}") from error
    if METADATA_KEY not in arrays:
        raise ValueError(f"an .npz archive without its {METADATA_KEY!r} member")
    try:
        tree = json.loads(str(arrays.pop(METADATA_KEY)))
    except json.JSONDecodeError as error:
        raise ValueError(f"its {METADATA_KEY!r} member is not JSON: {error}") from error
    return tree, arrays


def check_pickle_allowed(path: Any, what: str, allow_pickle: bool, method: str) -> None:
    """Let a file that is not plain data be read as a pickle (the older format) only where the caller allows it.

    :param what: what the file holds (``"training state"``), for the messages
    :param method: the call that takes ``allow_pickle=True``, for the error
    :raises ValueError: if ``allow_pickle`` is False; otherwise warns that unpickling can run code
    """
    if not allow_pickle:
        raise ValueError(
            f"{path!r} holds no {what} in plain data (an .npz archive); it may be a pickle of an older save. "
            f"Unpickling can run code, so it is not read: if you trust the file, {method}(path, allow_pickle=True) "
            "reads it, and saving it again writes plain data"
        )
    warnings.warn(
        f"{path!r} is read as a pickle, the older format of a {what}: unpickling can run code. Save it again to "
        "write plain data.",
        UserWarning,
        stacklevel=3,
    )
