"""Training throughput: ``learn()`` steps per second against bare mpe2 stepping with random actions.

    python -m zoo.benchmark.throughput --agents 3 24 --repeats 5

Paper settings (update every 100 steps, batch 1024, 64x64 networks, k=2), simple_spread, one env,
one thread. The model is warmed up past ``learning_starts`` first, so every timed round includes
updates. Rounds are interleaved (bare, learn, bare, learn, ...) and the ratio is taken per round.
"""

from __future__ import annotations

import argparse
import statistics
import time

from zoo.benchmark.adapter import bare_steps_per_second
from zoo.benchmark.common import interleaved, machine_line, set_single_thread, summary
from zoo.tables import write_csv

GOALS = {3: 0.65, 24: 0.9}


def timed_steps(n: int) -> int:
    """Steps of one timed ``learn()`` for ``n`` agents: about 6,000 agent-steps, in whole update periods."""
    steps = max(300, 6000 // n)
    return steps - steps % 100


def warmed_up_model(n: int, k: int | None, **kwargs):
    """MADDPG-K at the paper's settings on simple_spread with ``n`` agents, trained past ``learning_starts`` so
    that every timed round includes updates.

    :param kwargs: other arguments of ``MADDPGK`` (default: its own, the paper's settings)
    """
    from sb3_maddpgk import MADDPGK
    from wrappers import make_mpe_env

    model = MADDPGK("MlpPolicy", make_mpe_env("simple_spread_v4", N=n, seed=0), k=k, seed=0, **kwargs)
    model.learn(model.learning_starts + 200)
    return model


def learn_steps_per_second(model, steps: int) -> float:
    """Env steps per second of one ``learn(steps)`` that continues ``model``'s run (updates included)."""
    start = time.perf_counter()
    model.learn(steps, reset_num_timesteps=False)
    return steps / (time.perf_counter() - start)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--agents", type=int, nargs="+", default=[3, 24])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--k", type=int, default=2)
    parser.add_argument("--out", default="docs/results/throughput.csv")
    args = parser.parse_args(argv)
    set_single_thread()
    print(machine_line())
    rows = []
    for n in args.agents:
        steps = timed_steps(n)
        model = warmed_up_model(n, args.k)
        results = interleaved(
            {
                "bare": lambda n=n, steps=steps: bare_steps_per_second(n, steps),
                "learn": lambda model=model, steps=steps: learn_steps_per_second(model, steps),
            },
            args.repeats,
        )
        ratios = [learn / bare for learn, bare in zip(results["learn"], results["bare"])]
        ratio, low, high = summary(ratios)
        goal = GOALS.get(n)
        verdict = "" if goal is None else f" goal >= {goal}: " + ("PASS" if ratio >= goal else "FAIL")
        print(
            f"N={n:3d}  bare {statistics.median(results['bare']):7.0f} steps/s  learn() "
            f"{statistics.median(results['learn']):7.0f} steps/s  ratio {ratio:.2f} (min {low:.2f}, max {high:.2f})"
            f"{verdict}"
        )
        rows.append(
            {
                "n_agents": n,
                "k": args.k,
                "bare_steps_per_s": statistics.median(results["bare"]),
                "learn_steps_per_s": statistics.median(results["learn"]),
                "ratio": ratio,
                "min": low,
                "max": high,
            }
        )
    write_csv(args.out, rows)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
