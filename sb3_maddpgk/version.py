"""The package's version, read from ``version.txt`` (which ``setup.cfg`` reads too)."""

from pathlib import Path

__version__ = (Path(__file__).parent / "version.txt").read_text().strip()
