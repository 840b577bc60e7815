"""Deliberate breakages of the update, each of which the core training tests must catch, eager and compiled.

    python -m tests.breakages            # every breakage, against the eager and the compiled core tests
    python -m tests.breakages --path compiled --only 3 7

Each breakage is one textual change to the library (a wrong sign, a target network swapped for its online
network, a missing term...). It is made in a copy of the tree in a temporary folder, never in the checkout, and
the core tests (``tests/test_training_core.py``, ``tests/test_multi_group.py``) run there with pytest's ``-k``
choosing the eager or the compiled parametrisation. A breakage the tests pass is printed as MISSED; the exit
status is the number missed.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ALGORITHM = "sb3_maddpgk/maddpgk/maddpgk.py"
TESTS = ["tests/test_training_core.py", "tests/test_multi_group.py"]


@dataclass(frozen=True)
class Breakage:
    what: str
    old: str
    new: str
    path: str = ALGORITHM


BREAKAGES = (
    Breakage("no discount", "self.gamma * (1.0 - dones", "1.0 * (1.0 - dones"),
    Breakage("dones ignored", "(1.0 - dones.index_select(1, rows).T)", "(1.0 - 0 * dones.index_select(1, rows).T)"),
    Breakage("another agent's rewards", "rewards.index_select(1, rows).T", "rewards.index_select(1, rows.flip(0)).T"),
    Breakage(
        "targets through the current neighbour sets",
        "next_neighbors = self._group_neighbors(data.next_neighbors,",
        "next_neighbors = self._group_neighbors(data.neighbors,",
    ),
    Breakage(
        "online critics for the target",
        "next_q = policy.critic_targets[name](next_input)",
        "next_q = policy.critics[name](next_input).detach()",
    ),
    Breakage(
        "online actors for the next actions",
        "critic_actions(next_observations, target=True",
        "critic_actions(next_observations, target=False",
    ),
    Breakage(
        "next actions from the current observations",
        'functions["next_actions"](data.next_observations)',
        'functions["next_actions"](data.observations)',
    ),
    Breakage(
        "target input from the current observations",
        "data.next_observations,\n                next_actions,",
        "data.observations,\n                next_actions,",
    ),
    Breakage(
        "critic input with the next actions",
        "data.actions,\n                neighbors,",
        "next_actions,\n                neighbors,",
    ),
    Breakage(
        "critic loss a mean over agents", 'reduction="none").mean(dim=1).sum()', 'reduction="none").mean(dim=1).mean()'
    ),
    Breakage("actor ascends the wrong way", "(-q_pi.mean(dim=1)", "(q_pi.mean(dim=1)"),
    Breakage(
        "no actor regularisation",
        "+ self.actor_regularization * actor.action_head.regularizer(raw)",
        "+ 0.0 * actor.action_head.regularizer(raw)",
    ),
    Breakage(
        "own action not replaced",
        "q_pi = policy.critics[name](critic_input, own_actions - stored, columns)",
        "q_pi = policy.critics[name](critic_input, (own_actions - stored).detach(), columns)",
    ),
    Breakage(
        "actor through the target critic",
        "q_pi = policy.critics[name](critic_input, own_actions - stored, columns)",
        "q_pi = policy.critic_targets[name](critic_input, own_actions - stored, columns)",
    ),
    Breakage(
        "actor loss a mean over agents",
        "self.actor_regularization * actor.action_head.regularizer(raw)).sum()",
        "self.actor_regularization * actor.action_head.regularizer(raw)).mean()",
    ),
    Breakage(
        "soft update the wrong way round",
        "th._foreach_lerp_(targets, sources, self.tau)",
        "th._foreach_lerp_(targets, sources, 1 - self.tau)",
    ),
    Breakage(
        "no soft update", "th._foreach_lerp_(targets, sources, self.tau)", "th._foreach_lerp_(targets, sources, 0.0)"
    ),
    Breakage("no gradient clipping", "clip(module, self.max_grad_norm)", "None"),
    Breakage("gradients never zeroed", "module.optimizer.zero_grad()", "None"),
    Breakage("the learning rate schedule not applied", "self._update_learning_rate(policy.optimizers)\n", "\n"),
)


def break_copy(breakage: Breakage | None, folder: Path) -> None:
    """Copy what the core tests import into ``folder`` and make the breakage there (None: none)."""
    for name in ("sb3_maddpgk", "tests", "wrappers", "zoo"):
        shutil.copytree(ROOT / name, folder / name, ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "setup.cfg"):
        shutil.copy(ROOT / name, folder / name)
    if breakage is None:
        return
    target = folder / breakage.path
    text = target.read_text()
    if text.count(breakage.old) != 1:
        raise ValueError(f"{breakage.what!r}: {breakage.old!r} occurs {text.count(breakage.old)} times, not once")
    target.write_text(text.replace(breakage.old, breakage.new))


def caught(breakage: Breakage | None, path: str) -> bool:
    """Whether the core tests of ``path`` ("eager" or "compiled") fail with the breakage made."""
    with tempfile.TemporaryDirectory() as folder:
        break_copy(breakage, Path(folder))
        command = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *TESTS]
        command += ["-k", path if path == "compiled" else "not compiled"]
        result = subprocess.run(command, cwd=folder, capture_output=True, text=True, env=_env(folder))
    if result.returncode not in (0, 1):  # not a test failure: a collection or usage error
        raise RuntimeError(f"pytest exited with {result.returncode}:\n{result.stdout[-2000:]}{result.stderr[-2000:]}")
    return result.returncode == 1


def _env(folder: str) -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": folder}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--path", nargs="+", choices=["eager", "compiled"], default=["eager", "compiled"])
    parser.add_argument("--only", type=int, nargs="+", help="numbers of the breakages to make (default: all)")
    args = parser.parse_args(argv)
    chosen = args.only or range(1, len(BREAKAGES) + 1)
    for path in args.path:
        if caught(None, path):
            print(f"the {path} core tests fail on the unbroken copy: fix them first")
            return len(chosen) * len(args.path)
    missed = 0
    for number in chosen:
        breakage = BREAKAGES[number - 1]
        verdicts = []
        for path in args.path:
            found = caught(breakage, path)
            missed += not found
            verdicts.append(f"{path}: {'caught' if found else 'MISSED'}")
        print(f"{number:2d} {breakage.what:45s} {', '.join(verdicts)}", flush=True)
    print(f"{missed} missed")
    return missed


if __name__ == "__main__":
    sys.exit(main())
