"""``python -m zoo.train`` with a fault for chosen seeds, to show what a sweep does with runs that fail.

    python -m tests.sweep_faults --nan-seeds 3 --kill-seeds 7 --hang-seeds 11 <zoo.train arguments>

A run of any other seed is ``zoo.train``'s own. From step ``--fault-step`` (default 100) on, a run whose
seed is in

- ``--nan-seeds`` gets NaN rewards from its environment, so that training stops with the algorithm's
  ``FloatingPointError`` (a Python traceback, exit status 1) at its next update that samples one;
- ``--kill-seeds`` kills itself with SIGKILL, as the kernel's OOM killer would;
- ``--hang-seeds`` sleeps for an hour, for a sweep's ``--timeout`` to stop it.

A sweep runs it with ``--train-command "python -m tests.sweep_faults --nan-seeds 3"`` (see
``docs/reproducing.md``); the sweep's own arguments follow those given here.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import time
from collections.abc import Sequence

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from zoo import train
from zoo.experiment import ExperimentManager

FAULTS = ("nan", "kill", "hang")


class FaultCallback(BaseCallback):
    """From step ``step`` on, the fault ``fault`` (one of :data:`FAULTS`)."""

    def __init__(self, fault: str, step: int):
        super().__init__()
        if fault not in FAULTS:
            raise ValueError(f"fault must be one of {FAULTS}, got {fault!r}")
        self.fault, self.step = fault, step

    def _on_step(self) -> bool:
        if self.num_timesteps < self.step:
            return True
        if self.fault == "nan":
            # The step's rewards, the very array SB3 stores in the replay buffer after this callback.
            self.locals["rewards"][...] = np.nan
        elif self.fault == "kill":
            os.kill(os.getpid(), signal.SIGKILL)
        else:
            time.sleep(3600)
        return True


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.sweep_faults", description=__doc__, allow_abbrev=False)
    for fault in FAULTS:
        parser.add_argument(f"--{fault}-seeds", type=int, nargs="+", default=[], metavar="SEED")
    parser.add_argument("--fault-step", type=int, default=100, help="the step the fault starts at")
    faults, train_argv = parser.parse_known_args(sys.argv[1:] if argv is None else argv)
    fault_of = {seed: fault for fault in FAULTS for seed in getattr(faults, f"{fault}_seeds")}
    create_callbacks = ExperimentManager._create_callbacks

    def with_fault(experiment: ExperimentManager) -> list[BaseCallback]:
        callbacks = create_callbacks(experiment)
        if experiment.args.seed in fault_of:
            callbacks.append(FaultCallback(fault_of[experiment.args.seed], faults.fault_step))
        return callbacks

    ExperimentManager._create_callbacks = with_fault
    return train.main(train_argv)


if __name__ == "__main__":
    sys.exit(main())
