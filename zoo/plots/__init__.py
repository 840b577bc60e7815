"""Learning curves and final returns of zoo runs, as rl_zoo3's ``plots``: :mod:`~zoo.plots.load` reads runs into
curves, :mod:`~zoo.plots.statistics` puts seeds together with bootstrap intervals and compares lines,
:mod:`~zoo.plots.drawing` draws them, and :mod:`~zoo.plots.plot` is the command line (``python -m zoo.plots``).
"""
