"""Tiny training budgets for the zoo's command-line tests: each run is a second or two on one core."""

import os
import signal

from stable_baselines3.common.callbacks import BaseCallback

from tests.conftest import tiny
from zoo import experiment
from zoo.config import format_kv


def tiny_hyperparams(**overrides) -> list[str]:
    """:func:`tests.conftest.tiny` (with ``overrides``) as ``zoo.train`` arguments: ``--hyperparams KEY:VALUE ...``."""
    return ["--hyperparams", *(format_kv(key, value) for key, value in tiny(**overrides).items())]


FAST_HYPERPARAMS = tiny_hyperparams()
"""``zoo.train`` arguments: learn after 50 steps, small batches and buffer, one hidden layer of 16."""


class SigtermAt(BaseCallback):
    """Sends this process SIGTERM at one step, as a sweep or a cluster's time limit would."""

    def __init__(self, step: int):
        super().__init__()
        self.step = step

    def _on_step(self) -> bool:
        if self.num_timesteps == self.step:
            os.kill(os.getpid(), signal.SIGTERM)
        return True


def sigterm_fresh_runs_at(monkeypatch, step: int) -> None:
    """Make every ``zoo.train`` run that does not resume a checkpoint send itself SIGTERM at ``step``."""
    create = experiment.ExperimentManager._create_callbacks
    monkeypatch.setattr(
        experiment.ExperimentManager,
        "_create_callbacks",
        lambda self: [*create(self), SigtermAt(step)] if self.checkpoint is None else create(self),
    )
