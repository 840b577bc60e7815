"""The thread count of the BLAS libraries (numpy's OpenBLAS, MKL), which read it once, when numpy is first imported.

It can only be given to a process before its numpy loads: through the environment of a child process
(``zoo.sweep`` hands each run its ``--threads``), or by ``python -m zoo.benchmark`` before it imports any
benchmark. No module sets it when imported.
"""

from __future__ import annotations

BLAS_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
"""The environment variables the BLAS libraries (and torch's OpenMP pool) read their thread count from."""


def blas_thread_env(threads: int | str) -> dict[str, str]:
    """The variables of :data:`BLAS_THREAD_VARIABLES`, each set to ``threads``."""
    return {name: str(threads) for name in BLAS_THREAD_VARIABLES}
