"""One writer per run folder: an exclusive ``flock`` on a lock file inside it, held for the run's whole life.

Two processes writing one run folder at once (the same command started twice, two machines sharing a file system)
would both report success and leave one run's monitor beside the other's model. A writer takes the lock before it
writes anything (:func:`lock_run_folder`); a second one is refused with :class:`RunFolderBusy`, which names the
folder and the holder: the lock file holds the holder's pid, host, start time and command line (JSON).

The kernel releases a ``flock`` when its process dies, however it dies: the lock file a killed run leaves behind
holds no lock and blocks nobody (``--resume`` takes it over). A run that ends removes its lock file, so a finished
folder holds none. On a network file system ``flock`` is a byte-range lock over the whole file (Linux NFS), seen
from every machine. Where files cannot be locked (Windows) nothing is locked.

A process may hand its lock to a child it starts (``zoo.sweep`` does, so that no other sweep writes the run's
``sweep.log`` between its start and the training's): the child inherits the locked file, named by the file
descriptor in :data:`INHERITED_LOCK_ENV`, and takes it as its own; the process that took the lock first removes
the lock file.
"""

from __future__ import annotations

import datetime
import errno
import json
import os
import shlex
import socket
import sys
from pathlib import Path
from typing import Any

try:
    import fcntl
except ImportError:  # Windows: no flock
    fcntl = None

LOCK_NAME = ".run.lock"
"""The lock file in a run folder; the leading dot keeps it out of ``ls`` and of globs such as ``*``."""
INHERITED_LOCK_ENV = "ZOO_RUN_LOCK_FD"
"""Environment variable naming the file descriptor of a run folder's lock handed down by a parent process."""


class RunFolderBusy(RuntimeError):
    """Another process holds the lock of the run folder ``path``.

    :param path: the run folder
    :param holder: what the holder wrote in the lock file (``pid``, ``host``, ``started``, ``command``), None when
        it could not be read
    """

    def __init__(self, path: Path, holder: dict[str, Any] | None):
        self.path, self.holder = path, holder
        if holder is None:
            who = f"another process (its lock file {path / LOCK_NAME} does not say which)"
        else:
            who = (
                f"pid {holder.get('pid')} on {holder.get('host')}, started {holder.get('started')}: "
                f"{holder.get('command')}"
            )
        super().__init__(f"the run folder {path} is being written by {who}; wait for it to end or stop it")


def read_holder(path: str | os.PathLike) -> dict[str, Any] | None:
    """What the holder of the run folder ``path``'s lock wrote in its lock file, None when nothing can be read."""
    try:
        holder = json.loads((Path(path) / LOCK_NAME).read_text())
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    return holder if isinstance(holder, dict) else None


def _same_file(fd: int, path: Path) -> bool:
    try:
        here, there = os.fstat(fd), os.stat(path)
    except OSError:
        return False
    return (here.st_dev, here.st_ino) == (there.st_dev, there.st_ino)


def _try_lock(fd: int) -> bool:
    """Take the exclusive lock of ``fd`` at once, or return False where another open file holds it."""
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as error:
        # EACCES: a lock held elsewhere on some network file systems, where flock is emulated by fcntl locks
        if error.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EACCES):
            return False
        raise
    return True


def _inherited_fd(path: Path) -> int | None:
    """The file descriptor of ``path``'s lock handed down in :data:`INHERITED_LOCK_ENV`, if it is one."""
    text = os.environ.get(INHERITED_LOCK_ENV, "")
    if not text.isdigit():
        return None
    fd = int(text)
    # The variable is inherited by every descendant; only the lock file of this very folder counts.
    return fd if _same_file(fd, path) else None


class RunLock:
    """The lock of one run folder, taken by :func:`lock_run_folder`; :meth:`release` (or the end of a ``with``
    block) gives it up.

    :param path: the run folder
    :param fd: the locked lock file, None where files cannot be locked
    :param inherited: whether the lock was handed down by a parent process, which then removes the lock file
    """

    def __init__(self, path: Path, fd: int | None, inherited: bool = False):
        self.path, self.fd, self.inherited = path, fd, inherited

    @property
    def lock_path(self) -> Path:
        return self.path / LOCK_NAME

    def fileno(self) -> int | None:
        """The locked file's descriptor, for a child process to inherit (see :data:`INHERITED_LOCK_ENV`)."""
        return self.fd

    def child_env(self) -> dict[str, str]:
        """The environment variable that hands this lock to a child started with ``pass_fds=(lock.fileno(),)``."""
        return {} if self.fd is None else {INHERITED_LOCK_ENV: str(self.fd)}

    def release(self) -> None:
        """Remove the lock file (unless the lock was inherited) and unlock it; a second call does nothing."""
        if self.fd is None:
            return
        fd, self.fd = self.fd, None
        try:
            # Removed while still locked, and only if it is still this lock's: a writer that opened it meanwhile
            # finds it gone once it holds it (lock_run_folder checks), and takes a new one.
            if not self.inherited and _same_file(fd, self.lock_path):
                self.lock_path.unlink(missing_ok=True)
        finally:
            os.close(fd)

    def __enter__(self) -> RunLock:
        return self

    def __exit__(self, *exc_info: Any) -> None:
        self.release()


def _write_holder(fd: int, command: str) -> None:
    holder = {
        "pid": os.getpid(),
        "host": socket.gethostname(),
        "started": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        "command": command,
    }
    data = (json.dumps(holder) + "\n").encode()
    os.ftruncate(fd, 0)
    os.pwrite(fd, data, 0)


def _take_inherited(path: Path, command: str) -> RunLock:
    """The lock of ``path`` handed down by the parent process, else :class:`RunFolderBusy`."""
    fd = _inherited_fd(path / LOCK_NAME)
    # The parent's lock is this process's too (one open file, shared): locking it again is a no-op.
    if fd is None or not _try_lock(fd):
        raise RunFolderBusy(path, read_holder(path))
    # Not handed on further: a worker process this one starts must not keep the folder locked after it.
    os.set_inheritable(fd, False)
    _write_holder(fd, command)
    return RunLock(path, fd, inherited=True)


def lock_run_folder(path: str | os.PathLike, command: str | None = None) -> RunLock:
    """Lock the run folder ``path`` (which must exist) for this process, or refuse.

    A lock file no process holds (one a killed run left) is taken over. A lock handed down by the parent process
    (:data:`INHERITED_LOCK_ENV`) is taken as this process's own.

    :param command: the command line written in the lock file for a refused writer to read (default: this
        process's)
    :raises RunFolderBusy: another process holds the lock
    """
    path = Path(path)
    if not path.is_dir():
        raise ValueError(f"the run folder {path} must exist to be locked")
    if fcntl is None:
        return RunLock(path, None)
    command = shlex.join(sys.orig_argv) if command is None else command
    lock_path = path / LOCK_NAME
    while True:
        # Read-write: on NFS, flock is a byte-range lock, and an exclusive one needs a writable file.
        fd = os.open(lock_path, os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0), 0o644)
        try:
            locked = _try_lock(fd)
        except BaseException:
            os.close(fd)
            raise
        if not locked:
            os.close(fd)
            return _take_inherited(path, command)
        if _same_file(fd, lock_path):
            break
        # The holder removed the file between this open and this lock: lock the one at the path now.
        os.close(fd)
    try:
        _write_holder(fd, command)
    except BaseException:
        os.close(fd)
        raise
    return RunLock(path, fd)
