"""Stopping on Ctrl-C or SIGTERM, and the exit statuses of a stopped, failed or refused run."""

from __future__ import annotations

import contextlib
import signal
import sys
from collections.abc import Callable, Iterator

EXIT_INTERRUPTED = 130
"""Exit status of a run or a study stopped by Ctrl-C or SIGTERM (128 + SIGINT, as shells report Ctrl-C)."""
EXIT_FAILED = 1
"""Exit status of a run that stopped on an error (a non-finite loss, an env worker that died)."""
EXIT_BUSY = 75
"""Exit status of a run refused because another process writes its folder (``EX_TEMPFAIL`` of BSD's
``sysexits.h``: a temporary failure, to try again later)."""


def _raise_keyboard_interrupt(signum, frame):
    raise KeyboardInterrupt(f"signal {signum}")


@contextlib.contextmanager
def stop_on_signal(request_stop: Callable[[], None]) -> Iterator[None]:
    """Within the block, the first Ctrl-C or SIGTERM (a sweep stopping its runs, a cluster's time limit) calls
    ``request_stop`` (``MADDPGK.request_stop``: training stops where it can be continued exactly, once the
    current rollout's updates are done); a second one raises ``KeyboardInterrupt`` at once.

    Outside the main thread signals cannot be handled: there Ctrl-C raises ``KeyboardInterrupt`` as usual.
    """
    signals = (signal.SIGINT, signal.SIGTERM)
    asked = []

    def handler(signum, frame):
        if asked:
            raise KeyboardInterrupt(f"signal {signum}")
        asked.append(signum)
        request_stop()
        print(
            f"{signal.Signals(signum).name}: stopping after the current rollout's updates "
            "(again to stop at once, without an exact resume)",
            file=sys.stderr,
            flush=True,
        )

    previous = {}
    try:
        for signum in signals:
            previous[signum] = signal.signal(signum, handler)
    except ValueError:  # not the main thread
        pass
    try:
        yield
    finally:
        for signum, old in previous.items():
            signal.signal(signum, old)


@contextlib.contextmanager
def sigterm_as_keyboard_interrupt() -> Iterator[None]:
    """Within the block SIGTERM (a sweep stopping its runs, a cluster's time limit) raises
    ``KeyboardInterrupt`` as Ctrl-C does, so one ``except`` saves what a stop must not lose.

    Outside the main thread signals cannot be handled: there only Ctrl-C stops the block.
    """
    previous = None
    with contextlib.suppress(ValueError):
        previous = signal.signal(signal.SIGTERM, _raise_keyboard_interrupt)
    try:
        yield
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
