"""``python -m zoo.benchmark NAME [options]``: run one benchmark; ``NAME --help`` lists its options.

Each benchmark prints the machine line and its table, and writes ``docs/benchmarks/NAME.csv`` and
``docs/benchmarks/NAME.png`` unless told otherwise (``--out``). The exit status is the benchmark's own where it
checks something (``kill_save``: 1 when a killed save left a file that does not load; ``leak``: 1 when memory
grows), else 0.
"""

from __future__ import annotations

import importlib
import os
import sys

from zoo.threads import blas_thread_env

BENCHMARKS = {
    "throughput": "learn() steps/s against bare mpe2 stepping (N = 3, 9, 24, 48)",
    "breakdown": "where learn()'s time goes per env step, beside bare mpe2",
    "flame": "the top of learn()'s call tree under pyinstrument's sampling profiler",
    "update": "one update of all agents against its FLOP bound, MADDPG-K vs MADDPG, n = 3 ... 96",
    "runtime": "the paper's runtime figure: seconds per 100 episodes, n = 10 ... 60",
    "neighbors": "neighbour search strategies against brute force, gather cost, buffer memory",
    "adapter": "the vec env's overhead over bare mpe2 stepping",
    "vmas": "collection inside learn() on VMAS against VMAS stepping alone",
    "jaxmarl": "the JaxMARL backend: collection against its step, learn() against mpe2's, runtime to n=400",
    "peers": "learn() steps/s beside AgileRL's MADDPG, in the same run",
    "gpu": "the throughput and update figures on a CUDA device",
    "kill_save": "saves killed with SIGKILL mid-write: does the target still load, old or new?",
    "leak": "RSS over a million training steps, the replay buffer's filling set apart",
}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__)
        for name, what in BENCHMARKS.items():
            print(f"  {name:11s} {what}")
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in BENCHMARKS:
        print(f"unknown benchmark {name!r}; expected one of {', '.join(BENCHMARKS)}", file=sys.stderr)
        return 2
    module = importlib.import_module(f"zoo.benchmark.{name}")
    sys.argv = [f"python -m zoo.benchmark {name}", *rest]
    status = module.main(rest)
    # A benchmark that checks something returns its exit status; the others return None.
    return status if isinstance(status, int) else 0


if __name__ == "__main__":
    # Before any benchmark imports numpy, whose BLAS reads its thread count once (see zoo.benchmark).
    for name, value in blas_thread_env(1).items():
        os.environ.setdefault(name, value)
    sys.exit(main())
