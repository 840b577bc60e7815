"""Overhead of the multi-agent vec env over bare mpe2 parallel stepping, and the subprocess speed-up.

    python -m zoo.benchmark adapter --repeats 7

Both sides step simple_spread with the same pre-drawn random actions and reset when the episode
ends; the vec env side also reads positions (``AgentPositions``), stacks arrays and keeps episode
statistics. Rounds are interleaved (bare, adapter, bare, adapter, ...) and the ratio is taken per round.
Writes ``docs/benchmarks/adapter.csv``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np

from zoo.benchmark.common import BENCHMARK_DIR, interleaved, machine_line, set_single_thread, summary
from zoo.tables import write_csv

GOALS = {3: 1.15, 24: 1.05}


def bare_steps_per_second(n_agents: int, steps: int, seed: int = 0) -> float:
    from mpe2 import simple_spread_v4

    env = simple_spread_v4.parallel_env(N=n_agents)
    env.reset(seed=seed)
    agents = env.possible_agents
    actions = np.random.default_rng(seed).integers(0, 5, size=(steps, n_agents)).tolist()
    start = time.perf_counter()
    for row in actions:
        env.step(dict(zip(agents, row)))
        if not env.agents:
            env.reset()
    return steps / (time.perf_counter() - start)


def vec_steps_per_second(n_agents: int, steps: int, n_envs: int = 1, vec: str = "dummy", seed: int = 0) -> float:
    from wrappers import make_mpe_env

    venv = make_mpe_env("simple_spread_v4", n_envs=n_envs, vec=vec, N=n_agents)
    venv.reset(seed=seed)
    actions = np.random.default_rng(seed).integers(0, 5, size=(steps, n_envs, n_agents))
    start = time.perf_counter()
    for row in actions:
        venv.step(row)
        venv.positions()
    elapsed = time.perf_counter() - start
    venv.close()
    return steps * n_envs / elapsed


def _speed_rows(n: int, speeds: dict[str, list[float]]) -> list[dict[str, float]]:
    """The absolute speeds behind a ratio: median, min and max of each side's rounds."""
    rows = []
    for measure, values in speeds.items():
        median, low, high = summary(values)
        rows.append({"n_agents": n, "measure": measure, "median": median, "min": low, "max": high})
    return rows


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--agents", type=int, nargs="+", default=[3, 24])
    parser.add_argument("--steps", type=int, default=None, help="steps per round (default: 3000 at N=3, scaled by 3/N)")
    parser.add_argument("--subproc-steps", type=int, default=1500)
    parser.add_argument("--out", default=os.path.join(BENCHMARK_DIR, "adapter.csv"))
    args = parser.parse_args(argv)
    set_single_thread()
    print(machine_line())
    rows = []
    for n in args.agents:
        steps = args.steps or max(200, 9000 // n)
        bare_steps_per_second(n, 50)  # warm-up: imports, first allocations
        results = interleaved(
            {
                "bare": lambda n=n, steps=steps: bare_steps_per_second(n, steps),
                "adapter": lambda n=n, steps=steps: vec_steps_per_second(n, steps),
            },
            args.repeats,
        )
        ratios = [b / a for b, a in zip(results["bare"], results["adapter"])]
        ratio, low, high = summary(ratios)
        goal = GOALS.get(n)
        verdict = "" if goal is None else (f" goal <= {goal}: " + ("PASS" if ratio <= goal else "FAIL"))
        print(
            f"N={n:3d}  bare {statistics.median(results['bare']):8.0f} steps/s  "
            f"adapter {statistics.median(results['adapter']):8.0f} steps/s  "
            f"time ratio adapter/bare {ratio:.3f} (min {low:.3f}, max {high:.3f}){verdict}"
        )
        rows.append(
            {"n_agents": n, "measure": "adapter_over_bare_time_ratio", "median": ratio, "min": low, "max": high}
        )
        rows += _speed_rows(n, {"bare_steps_per_s": results["bare"], "adapter_steps_per_s": results["adapter"]})
    for n in args.agents:
        results = interleaved(
            {
                "dummy": lambda n=n: vec_steps_per_second(n, args.subproc_steps // 2, n_envs=2),
                "subproc": lambda n=n: vec_steps_per_second(n, args.subproc_steps // 2, n_envs=2, vec="subproc"),
            },
            max(3, args.repeats // 2),
        )
        speedups = [s / d for s, d in zip(results["subproc"], results["dummy"])]
        speedup, low, high = summary(speedups)
        print(
            f"N={n:3d}  2 envs: in-process {statistics.median(results['dummy']):8.0f} steps/s, "
            f"2 workers {statistics.median(results['subproc']):8.0f} steps/s, speed-up {speedup:.2f}x "
            f"(min {low:.2f}, max {high:.2f})"
        )
        rows.append({"n_agents": n, "measure": "subproc_2_workers_speedup", "median": speedup, "min": low, "max": high})
        rows += _speed_rows(
            n, {"in_process_2_envs_steps_per_s": results["dummy"], "subproc_2_workers_steps_per_s": results["subproc"]}
        )
    write_csv(args.out, rows)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
