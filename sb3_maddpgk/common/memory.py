"""The memory guard: refuse an allocation that would not fit the available RAM, before it is made."""

from __future__ import annotations

import os


def available_memory() -> int:
    """Bytes of RAM available now: ``psutil`` if installed, else Linux's ``MemAvailable``, else free pages.

    Free pages alone leave out the page cache the kernel would give back, so they are the last resort.
    """
    try:
        import psutil
    except ImportError:
        pass
    else:
        return int(psutil.virtual_memory().available)
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))


def format_bytes(n: float) -> str:
    """``n`` bytes in binary units, as a log line shows them (``"1.5 MiB"``)."""
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if abs(n) < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    raise AssertionError("unreachable")


def require_memory(what: str, nbytes: int, verb: str = "needs") -> None:
    """Refuse ``nbytes`` that would not fit the RAM available now.

    :param what: what would take the memory, as the error's subject (``"a sampled batch"``)
    :param nbytes: the bytes it takes
    :param verb: the error's verb after ``what`` (``"need"`` for a plural subject)
    :raises MemoryError: ``"<what> needs <n> bytes (<n in MiB>), but only <m> bytes (...) are available"``
    """
    available = available_memory()
    if nbytes > available:
        raise MemoryError(
            f"{what} {verb} {nbytes} bytes ({format_bytes(nbytes)}), but only {available} bytes "
            f"({format_bytes(available)}) are available"
        )
