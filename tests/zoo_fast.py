"""Tiny training budgets for the zoo's command-line tests: each run is a second or two on one core."""

from tests.conftest import tiny
from zoo.config import format_kv


def tiny_hyperparams(**overrides) -> list[str]:
    """:func:`tests.conftest.tiny` (with ``overrides``) as ``zoo.train`` arguments: ``--hyperparams KEY:VALUE ...``."""
    return ["--hyperparams", *(format_kv(key, value) for key, value in tiny(**overrides).items())]


FAST_HYPERPARAMS = tiny_hyperparams()
"""``zoo.train`` arguments: learn after 50 steps, small batches and buffer, one hidden layer of 16."""
