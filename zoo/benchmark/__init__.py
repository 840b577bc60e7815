"""Benchmarks: scripts that print figures (``python -m zoo.benchmark <name>``).

BLAS libraries (numpy's OpenBLAS, MKL) read their thread count once, when numpy is first imported; the
benchmarks measure one thread, so the count is set here, before any benchmark imports numpy (a value already
in the environment is kept). ``torch.set_num_threads(1)`` is set by each script (``set_single_thread``).
"""

import os

for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")
