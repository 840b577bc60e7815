"""Benchmarks: scripts that print figures (``python -m zoo.benchmark <name>``).

BLAS libraries (numpy's OpenBLAS, MKL) read their thread count once, when numpy is first imported; the
benchmarks measure one thread, so ``python -m zoo.benchmark`` sets the count (a value already in the environment
is kept) before it imports any benchmark: run them that way. Importing the package sets nothing.
``torch.set_num_threads(1)`` is set by each script (``set_single_thread``).
"""
