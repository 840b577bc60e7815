"""Environment ids: mpe2's module names and PettingZoo's registry ids, resolved to one environment.

Two spellings name the same mpe2 environment:

- the module name, as mpe2 documents it (``from mpe2 import simple_spread_v4``): ``simple_spread_v4``;
- the registry id of PettingZoo 1.28's ``pettingzoo.make``: ``mpe/simple_spread-v4`` (``mpe/simple_spread_v4``
  and the unversioned ``mpe/simple_spread``, the newest version, work too).

Both resolve to the module name, the **canonical id** that run names, hyperparameter entries and logs use.
Any other PettingZoo parallel environment in the registry resolves by its registry id, e.g.
``"butterfly/pistonball-v6"``; ``"package:namespace/Name-vN"`` imports ``package`` first, as Gymnasium's
``make`` does, for environments that register themselves on import.

An id that the installed mpe2 no longer has (``simple_spread_v3`` since mpe2 1.2.0) raises
:class:`RetiredEnvError`, which names the installed mpe2 version and the id that replaces it; an id that is
not known at all raises :class:`UnknownEnvError`, with the closest known ids.
"""

from __future__ import annotations

import difflib
import importlib
import inspect
import pkgutil
import re
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import mpe2
import pettingzoo

MPE_NAMESPACE = "mpe"

_MODULE_ID = re.compile(r"(?P<name>[A-Za-z][A-Za-z0-9_]*?)_v(?P<version>\d+)")
_REGISTRY_ID = re.compile(r"(?:(?P<namespace>[\w.-]+)/)?(?P<name>[\w:.-]+?)(?:[-_]v(?P<version>\d+))?")


class UnknownEnvError(ValueError):
    """An environment id that neither mpe2 nor PettingZoo's registry knows."""


class RetiredEnvError(UnknownEnvError):
    """An id of an environment that the installed mpe2 has only at another version."""


def mpe2_version() -> str:
    """The installed mpe2's version."""
    return getattr(mpe2, "__version__", "unknown")


def has_registry() -> bool:
    """Whether the installed PettingZoo has a registry (``pettingzoo.make``, since 1.28)."""
    return callable(getattr(pettingzoo, "make", None)) and isinstance(
        getattr(pettingzoo, "parallel_registry", None), dict
    )


def _mpe_modules() -> dict[str, str]:
    try:
        from mpe2.all_modules import mpe_environments
    except ImportError:  # an mpe2 without the module table: its ``<name>_v<N>`` modules
        names = [info.name for info in pkgutil.iter_modules(mpe2.__path__) if _MODULE_ID.fullmatch(info.name)]
        return {name: f"mpe2.{name}" for name in sorted(names)}
    return {module.__name__.rsplit(".", 1)[-1]: module.__name__ for module in mpe_environments.values()}


MPE_ENVS: dict[str, str] = _mpe_modules()
"""The installed mpe2's environments: canonical id (``simple_spread_v4``) -> module (``mpe2.simple_spread_v4``)."""


def _versions(name: str) -> dict[int, str]:
    """The installed versions of an mpe2 environment family (``simple_spread`` -> {4: "simple_spread_v4"})."""
    found = {}
    for env_id in MPE_ENVS:
        match = _MODULE_ID.fullmatch(env_id)
        if match and match["name"] == name:
            found[int(match["version"])] = env_id
    return found


def registry_id(env_id: str) -> str:
    """PettingZoo's registry id of a canonical mpe2 id (``simple_spread_v4`` -> ``mpe/simple_spread-v4``);
    other ids are registry ids already and come back as they are."""
    match = _MODULE_ID.fullmatch(env_id)
    if env_id in MPE_ENVS and match:
        return f"{MPE_NAMESPACE}/{match['name']}-v{match['version']}"
    return env_id


def module_style_id(name: str) -> str:
    """An mpe2 registry id spelled as a module name (``mpe/simple_spread-v3`` -> ``simple_spread_v3``), whether
    or not the installed mpe2 has it; other ids come back as they are."""
    match = _REGISTRY_ID.fullmatch(name.strip())
    if match and match["namespace"] == MPE_NAMESPACE and match["version"] is not None:
        return f"{match['name']}_v{match['version']}"
    return name


@dataclass(frozen=True)
class EnvId:
    """A resolved environment id.

    :param id: the canonical id: ``simple_spread_v4`` for mpe2, else the registry id (``ns/Name-vN``)
    :param module: mpe2's module of the environment (``mpe2.simple_spread_v4``), None for others
    """

    id: str
    module: str | None = None

    @property
    def is_mpe(self) -> bool:
        return self.module is not None

    @property
    def registry_id(self) -> str:
        return registry_id(self.id)

    def creator(self) -> Callable[..., Any]:
        """What builds the ``ParallelEnv``: ``pettingzoo.make`` where PettingZoo has a registry, else the module's
        ``parallel_env`` (PettingZoo before 1.28)."""
        if has_registry() and self.registry_id in pettingzoo.parallel_registry:
            make, env_id = pettingzoo.make, self.registry_id
            return lambda **kwargs: make("parallel", env_id, **kwargs)
        if self.module is None:
            raise UnknownEnvError(f"{self.id!r} is not in PettingZoo's parallel registry")
        return importlib.import_module(self.module).parallel_env

    def make(self, **kwargs: Any):
        """A new ``ParallelEnv`` with the environment's own arguments."""
        return self.creator()(**kwargs)

    def arguments(self) -> list[str] | None:
        """The keyword arguments the environment takes, None where they cannot be read from a signature."""
        raw_env = None
        if self.module is not None:
            raw_env = getattr(importlib.import_module(self.module), "raw_env", None)
        else:
            entry_point = pettingzoo.parallel_registry[self.id].entry_point
            module_name = entry_point.split(":")[0] if isinstance(entry_point, str) else None
            if module_name is not None:
                try:
                    raw_env = getattr(importlib.import_module(module_name), "raw_env", None)
                except ImportError:  # pettingzoo.make says which extra to install
                    return None
        if raw_env is None:
            return None
        parameters = inspect.signature(raw_env).parameters.values()
        if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters):
            return None
        return [p.name for p in parameters if p.name != "self"]


def _suggest(name: str) -> str:
    known = [*MPE_ENVS, *(registry_id(env_id) for env_id in MPE_ENVS)]
    close = difflib.get_close_matches(name, known, n=3, cutoff=0.6)
    hint = f" (did you mean {' or '.join(repr(c) for c in close)}?)" if close else ""
    return (
        f"Unknown environment {name!r}{hint}. The installed mpe2 {mpe2_version()} has {sorted(MPE_ENVS)}, "
        "also as registry ids such as 'mpe/simple_spread-v4'; any PettingZoo parallel environment in "
        "pettingzoo.parallel_registry works too"
    )


def _family(name: str, version: int | None, asked: str) -> EnvId:
    """The mpe2 environment ``name`` at ``version`` (None: the newest)."""
    versions = _versions(name)
    if not versions:
        raise UnknownEnvError(_suggest(asked))
    if version is None:
        version = max(versions)
    if version in versions:
        env_id = versions[version]
        return EnvId(env_id, MPE_ENVS[env_id])
    newest = versions[max(versions)]
    if version < max(versions):
        raise RetiredEnvError(
            f"{asked!r} is not in the installed mpe2 {mpe2_version()}: it has {newest!r} "
            f"(registry id {registry_id(newest)!r}) instead. Use {newest!r}; the documentation of "
            f"mpe2.{name}.{name} says what changed between versions"
        )
    raise RetiredEnvError(
        f"{asked!r} is newer than the installed mpe2 {mpe2_version()}, which has {newest!r}: "
        f"use {newest!r}, or install the mpe2 release that has version {version}"
    )


def resolve_env(name: str) -> EnvId:
    """Resolve an environment id (module name, registry id, or ``module:id``) to its canonical :class:`EnvId`.

    :raises TypeError: if ``name`` is not a string
    :raises RetiredEnvError: an mpe2 id at a version the installed mpe2 does not have (the error names the one
        it has)
    :raises UnknownEnvError: an id no one knows (the error lists the closest known ids)
    """
    if not isinstance(name, str):
        raise TypeError(f"an environment id must be a string such as 'simple_spread_v4', got {name!r}")
    asked = name.strip()
    if ":" in asked:
        module_name, asked = asked.split(":", 1)
        try:
            importlib.import_module(module_name)
        except (ImportError, ValueError, TypeError) as error:  # the last two: no module name, a relative one
            raise UnknownEnvError(f"cannot import {module_name!r} to register {asked!r}: {error}") from error
    if asked in MPE_ENVS:
        return EnvId(asked, MPE_ENVS[asked])
    match = _REGISTRY_ID.fullmatch(asked)
    if match is None:
        raise UnknownEnvError(_suggest(asked))
    namespace, family, version = match["namespace"], match["name"], match["version"]
    version = int(version) if version is not None else None
    if namespace == MPE_NAMESPACE or (namespace is None and _versions(family)):
        return _family(family, version, name)
    if has_registry():
        normalized = f"{namespace}/{family}" if namespace else family
        candidates = [
            spec
            for spec in pettingzoo.parallel_registry.values()
            if (spec.namespace, spec.name) == (namespace, family) and (version is None or spec.version == version)
        ]
        if candidates:
            spec = max(candidates, key=lambda s: s.version or 0)
            return EnvId(spec.id)
        others = [
            spec.id
            for spec in pettingzoo.parallel_registry.values()
            if (spec.namespace, spec.name) == (namespace, family)
        ]
        if others:
            raise RetiredEnvError(f"{name!r}: PettingZoo's registry has {normalized} only as {sorted(others)}")
    raise UnknownEnvError(_suggest(name))


def canonical_env_id(name: str) -> str:
    """The canonical id of an environment id (``mpe/simple_spread-v4`` -> ``simple_spread_v4``).

    :raises UnknownEnvError: see :func:`resolve_env`
    """
    return resolve_env(name).id
