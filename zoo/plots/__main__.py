"""``python -m zoo.plots``: :func:`zoo.plots.plot.main`."""

import sys

from zoo.plots.plot import main

sys.exit(main())
