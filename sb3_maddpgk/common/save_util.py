"""Atomic saves: a reader of the target sees the old file or the whole new one, never a part, even after ``kill -9``.

:func:`atomic_write` writes to a temporary file in the target's folder (same file system), flushes it to disk
(``os.fsync``), moves it over the target with :func:`os.replace` and syncs the folder, so that the rename itself
survives a crash. :func:`atomic_sb3_save` does the same for Stable-Baselines3's savers, with the names SB3 gives
(``model`` -> ``model.zip``).

A process killed while it writes leaves its temporary file behind: ``.<target name>.<8 random characters>.tmp``.
The leading dot keeps it out of globs such as ``*.zip`` and out of ``ls``; SB3 never reads it. Each writer holds an
exclusive ``flock`` on its temporary while it writes, and a later write of the same target removes the temporaries
that no writer holds and that have not changed for :data:`STALE_AFTER_S` seconds (where files can be locked: POSIX).
"""

from __future__ import annotations

import io
import os
import tempfile
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

try:
    import fcntl
except ImportError:  # Windows: no flock, so temporaries are not cleaned there
    fcntl = None

TEMPORARY_SUFFIX = ".tmp"
"""Ending of a temporary file (after ``.<target name>.<random>``)."""
STALE_AFTER_S = 60.0
"""A temporary that no writer holds locked is removed once it is this old. A writer locks its temporary right
after creating it: the age only guards that moment, and clocks that differ a little on a network file system."""


def check_path(path: Any) -> Path:
    """``path`` as a :class:`~pathlib.Path` if it is a ``str`` or an ``os.PathLike``.

    :raises TypeError: naming the value and what was expected
    """
    if isinstance(path, (str, os.PathLike)):
        return Path(path)
    raise TypeError(f"path must be a str or an os.PathLike, got {type(path).__name__} {path!r}")


def temporary_prefix(path: Path) -> str:
    """Start of the name of a temporary file written for ``path``: ``.<name>.``."""
    return f".{path.name}."


def is_temporary_of(path: Path, name: str, suffix: str = TEMPORARY_SUFFIX) -> bool:
    """Whether ``name`` (a file name in ``path``'s folder) is a temporary that :func:`atomic_write` makes for
    ``path``: ``.<path name>.<random part without a dot><suffix>``."""
    prefix = temporary_prefix(path)
    if not (name.startswith(prefix) and name.endswith(suffix)) or len(name) <= len(prefix) + len(suffix):
        return False
    return "." not in name[len(prefix) : len(name) - len(suffix)]


def temporaries_of(path: str | os.PathLike, suffix: str = TEMPORARY_SUFFIX) -> list[Path]:
    """The temporary files of ``path`` in its folder, locked or not, sorted by name."""
    path = check_path(path)
    try:
        entries = list(os.scandir(path.parent))
    except FileNotFoundError:
        return []
    return sorted(
        path.parent / entry.name
        for entry in entries
        if is_temporary_of(path, entry.name, suffix) and entry.is_file(follow_symlinks=False)
    )


def remove_stale_temporaries(
    path: str | os.PathLike, suffix: str = TEMPORARY_SUFFIX, min_age_s: float = STALE_AFTER_S
) -> list[Path]:
    """Remove the temporaries of ``path`` that a killed writer left: those no process holds locked and that have
    not changed for ``min_age_s`` seconds. Nothing is removed where files cannot be locked (Windows).

    :return: the files removed
    """
    if fcntl is None:
        return []
    if not isinstance(min_age_s, (int, float)) or isinstance(min_age_s, bool) or min_age_s < 0:
        raise ValueError(f"min_age_s must be a number of seconds >= 0, got {min_age_s!r}")
    removed = []
    for candidate in temporaries_of(path, suffix):
        try:
            # Read-write: on NFS, flock is a byte-range lock, and an exclusive one needs a writable file.
            fd = os.open(candidate, os.O_RDWR | getattr(os, "O_NOFOLLOW", 0))
        except OSError:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            continue  # a live writer holds it
        try:
            if os.fstat(fd).st_mtime <= time.time() - min_age_s:
                candidate.unlink(missing_ok=True)
                removed.append(candidate)
        finally:
            os.close(fd)
    return removed


def _fsync_folder(folder: Path) -> None:
    """Flush ``folder``'s entries (a rename) to disk, where the OS can open a folder (not Windows)."""
    flags = getattr(os, "O_DIRECTORY", None)
    if flags is None:
        return
    fd = os.open(folder, os.O_RDONLY | flags)
    try:
        os.fsync(fd)
    except OSError:
        pass  # some file systems (network ones, some FUSE) cannot sync a folder; the rename is still atomic
    finally:
        os.close(fd)


def atomic_write(
    path: str | os.PathLike, write: Callable[[io.BufferedWriter], object], suffix: str = TEMPORARY_SUFFIX
) -> Path:
    """Call ``write(file)`` on a temporary file beside ``path``, flush it to disk, then move it over ``path``.

    Readers see the old file or the whole new one, never a part, even if the process is killed: the temporary
    file is in the same folder (same file system), is synced with ``os.fsync`` and replaces ``path`` with
    :func:`os.replace`, after which the folder is synced too. Missing parent folders are created. On any error
    (``write`` raising included) the temporary file is removed and ``path`` is left as it was. The file is made
    readable by all (``0o644``: :func:`tempfile.mkstemp` makes it private). Stale temporaries of ``path`` are
    removed first (:func:`remove_stale_temporaries`).

    :param path: the file to write
    :param write: called once with the temporary file, opened ``"wb"``; it must not close it
    :param suffix: ending of the temporary file's name
    :return: ``path``
    """
    path = check_path(path)
    if not callable(write):
        raise TypeError(f"write must be a callable taking a binary file, got {write!r}")
    if not isinstance(suffix, str) or os.sep in suffix or (os.altsep and os.altsep in suffix):
        raise ValueError(f"suffix must be a file name ending such as '.tmp', got {suffix!r}")
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path, suffix)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=temporary_prefix(path), suffix=suffix)
    try:
        with os.fdopen(fd, "wb") as file:
            if fcntl is not None:
                fcntl.flock(file.fileno(), fcntl.LOCK_EX)
            write(file)
            file.flush()
            os.fsync(file.fileno())
            os.chmod(tmp, 0o644)
            if fcntl is not None:
                # Still locked: no cleaner can take the file between its last write and the rename.
                os.replace(tmp, path)
        if fcntl is None:
            os.replace(tmp, path)  # Windows renames only closed files
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_folder(path.parent)
    return path


def sb3_save_path(path: str | os.PathLike, extension: str) -> Path:
    """The file SB3's ``open_path`` writes for ``path``: ``.<extension>`` appended where the name has no suffix,
    ``<path>_2`` (with SB3's warning) where that is a folder.

    :param extension: without its dot, as SB3 spells it (``"zip"``, ``"pkl"``)
    """
    path = check_path(path)
    if path.suffix == "" and extension:
        path = Path(f"{path}.{extension}")
    while path.is_dir():
        # stacklevel: past atomic_sb3_save and the model's save, to their caller
        warnings.warn(f"Path '{path}' is a folder. Will save instead to {path}_2", stacklevel=4)
        path = Path(f"{path}_2")
    return path


def atomic_sb3_save(
    path: str | os.PathLike | io.BufferedIOBase, save: Callable[[io.BufferedIOBase], object], extension: str
) -> Path | None:
    """Run an SB3 saver (``save_to_zip_file``, ``save_to_pkl`` or a method that calls them) atomically.

    A path gets SB3's name (:func:`sb3_save_path`) and is written with :func:`atomic_write`; a file object
    (``io.BufferedIOBase``) is handed to ``save`` as it is, as SB3 does.

    :param save: called with the open file
    :param extension: SB3's suffix for a path without one (``"zip"`` for models, ``"pkl"`` for buffers)
    :return: the file written, or ``None`` for a file object
    """
    if isinstance(path, io.BufferedIOBase):
        save(path)
        return None
    if not isinstance(path, (str, os.PathLike)):
        raise TypeError(
            f"path must be a str, an os.PathLike or a binary file (io.BufferedIOBase), got {type(path).__name__}"
        )
    return atomic_write(sb3_save_path(path, extension), save)


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically, flushed to disk first (:func:`sb3_maddpgk.common.save_util.atomic_write`:
    readers see the old file or the whole new one; missing folders are created)."""
    return atomic_write(path, lambda file: file.write(data))


def atomic_write_text(path: str | Path, text: str, encoding: str = "utf-8") -> Path:
    """:func:`atomic_write_bytes` for text."""
    return atomic_write_bytes(path, text.encode(encoding))
