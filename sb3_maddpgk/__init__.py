"""sb3-maddpgk: MADDPG-K, multi-agent actor-critic whose critics see only the k nearest agents."""

import os

with open(os.path.join(os.path.dirname(__file__), "version.txt")) as file_handler:
    __version__ = file_handler.read().strip()

__all__ = ["__version__"]
