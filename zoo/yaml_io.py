"""The zoo's YAML: safe, YAML 1.2 floats (``1e-3``), a key given twice refused, errors in one line."""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from sb3_maddpgk.common.save_util import atomic_write_text

_YAML12_FLOAT = re.compile(
    r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
    |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
    |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
    |[-+]?\.(?:inf|Inf|INF)
    |\.(?:nan|NaN|NAN))$""",
    re.X,
)


class _Loader(yaml.SafeLoader):
    """Safe YAML that reads ``1e-3`` as a float, as YAML 1.2 does (PyYAML alone reads a string), refuses a
    key given twice in one mapping (PyYAML alone keeps the last) and reports a tag that cannot build its
    value (``!!int x``, the date ``2020-13-45``) as a YAML error at its place."""

    def construct_object(self, node: yaml.Node, deep: bool = False) -> Any:
        try:
            return super().construct_object(node, deep)
        except (ValueError, TypeError, OverflowError) as error:
            raise yaml.constructor.ConstructorError(
                None, None, f"cannot build {node.tag.rpartition(':')[2]} {node.value!r}: {error}", node.start_mark
            ) from error

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        seen: set[Any] = set()
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue  # '<<' merges another mapping in, whose keys these may override
            key = self.construct_object(key_node, deep=True)
            try:
                duplicate = key in seen
            except TypeError:  # an unhashable key: SafeLoader's error to report
                continue
            if duplicate:
                raise yaml.constructor.ConstructorError(
                    "while constructing a mapping", node.start_mark, f"found the key {key!r} twice", key_node.start_mark
                )
            seen.add(key)
        return super().construct_mapping(node, deep)


class _Dumper(yaml.SafeDumper):
    """Safe YAML that quotes the strings :class:`_Loader` reads as floats, writes tuples as lists and
    classes as the zoo's files name them (see :func:`_class_name`)."""


def _class_name(cls: type) -> str:
    """torch classes by name (``ReLU``, ``Adam``: the zoo's names), others by import path."""
    if cls.__module__.split(".")[0] == "torch":
        return cls.__name__
    return f"{cls.__module__}.{cls.__qualname__}"


_Loader.add_implicit_resolver("tag:yaml.org,2002:float", _YAML12_FLOAT, list("-+0123456789."))
_Dumper.add_implicit_resolver("tag:yaml.org,2002:float", _YAML12_FLOAT, list("-+0123456789."))
_Dumper.add_representer(tuple, lambda dumper, data: dumper.represent_list(list(data)))
_Dumper.add_multi_representer(type, lambda dumper, data: dumper.represent_str(_class_name(data)))
_Dumper.add_multi_representer(np.generic, lambda dumper, data: dumper.represent_data(data.item()))


def load_yaml(text: str) -> Any:
    """Parse YAML text safely (it can build no Python objects), reading ``1e-3`` as a number.

    :raises yaml.YAMLError: text that is not YAML, a key given twice in one mapping, a value its tag cannot
        build, nesting deeper than Python's recursion limit (see :func:`yaml_error_line` for a message)
    """
    try:
        return yaml.load(text, Loader=_Loader)
    except RecursionError:
        raise yaml.YAMLError("nested too deeply to read") from None


def yaml_error_line(error: yaml.YAMLError) -> str:
    """A YAML error in one line, with its place: ``while parsing a flow sequence: expected ',' or ']', but got
    '<stream end>' (line 1, column 6)``; PyYAML's own spans several, with the offending text drawn."""
    if isinstance(error, yaml.MarkedYAMLError):
        parts = [part for part in (error.context, error.problem) if part]
        mark = error.problem_mark or error.context_mark
        place = f" (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else ""
        return ": ".join(parts) + place
    return " ".join(str(error).split())


def to_yaml(data: Any, flow: bool = False) -> str:
    """``data`` as YAML that :func:`load_yaml` reads back, keys in their order, classes by name.

    Checked hyperparameters written so load again as they were (``activation_fn: ReLU``).

    :param flow: one line (``{net_arch: [64, 64]}``, ``0.001``) instead of block style
    """
    if not flow:
        return yaml.dump(data, Dumper=_Dumper, sort_keys=False, default_flow_style=False)
    text = yaml.dump(data, Dumper=_Dumper, sort_keys=False, default_flow_style=True, width=math.inf).strip()
    # A lone scalar is written as a document, "0.001\n...".
    return text[: -len("\n...")] if text.endswith("\n...") else text


def atomic_save_yaml(path: str | Path, data: Any) -> Path:
    """Write ``data`` as YAML (see :func:`to_yaml`) atomically."""
    return atomic_write_text(path, to_yaml(data))
