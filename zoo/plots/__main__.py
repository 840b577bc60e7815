"""``python -m zoo.plots``: :func:`zoo.plots.plot.main`."""

import sys

from zoo.plots.plot import main

if __name__ == "__main__":
    sys.exit(main())
