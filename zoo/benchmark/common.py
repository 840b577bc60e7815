"""What every benchmark shares: the machine line, one-thread set-up, interleaved repetitions (CSV: zoo.tables)."""

from __future__ import annotations

import os
import platform
import statistics
import time
from collections.abc import Callable, Mapping, Sequence


def set_single_thread(threads: int = 1) -> None:
    """Pin torch (and BLAS via the environment) to ``threads`` threads, as the protocol asks."""
    os.environ.setdefault("OMP_NUM_THREADS", str(threads))
    os.environ.setdefault("MKL_NUM_THREADS", str(threads))
    import torch as th

    th.set_num_threads(threads)


def machine_line() -> str:
    """CPU model, cores and library versions, printed above every table."""
    import numpy as np
    import torch as th

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return (
        f"machine: {cpu}, {os.cpu_count()} cores, python {platform.python_version()}, "
        f"torch {th.__version__} ({th.get_num_threads()} threads), numpy {np.__version__}"
    )


def interleaved(candidates: Mapping[str, Callable[[], float | None]], repeats: int) -> dict[str, list[float]]:
    """Run each candidate once per round, A B A B ..., and collect what each returns (or its wall time).

    A candidate returns the figure it measured itself (e.g. seconds for its timed part), or ``None``
    to have its whole call timed.
    """
    results: dict[str, list[float]] = {name: [] for name in candidates}
    for _ in range(repeats):
        for name, fn in candidates.items():
            start = time.perf_counter()
            value = fn()
            elapsed = time.perf_counter() - start
            results[name].append(elapsed if value is None else float(value))
    return results


def summary(values: Sequence[float]) -> tuple[float, float, float]:
    """Median, min and max."""
    return statistics.median(values), min(values), max(values)
