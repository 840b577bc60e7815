"""Training throughput: ``learn()`` steps per second against bare mpe2 stepping with random actions.

    python -m zoo.benchmark throughput --agents 3 9 24 48 --repeats 5

Paper settings (update every 100 steps, batch 1024, 64x64 networks, k=2), simple_spread, one env,
one thread. The model is warmed up past ``learning_starts`` first, so every timed round includes
updates. Rounds are interleaved (bare, learn, bare, learn, ...) and the ratio is taken per round.
Writes ``docs/benchmarks/throughput.csv`` and, beside it, ``throughput.png``: steps/s of both against N
on log-log axes, and their ratio with the goals.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

from zoo.benchmark.adapter import bare_steps_per_second
from zoo.benchmark.common import (
    BENCHMARK_DIR,
    check_device,
    interleaved,
    machine_line,
    new_figure,
    save_figure,
    set_single_thread,
    summary,
)
from zoo.tables import markdown_table, write_csv

AGENTS = (3, 9, 24, 48)
GOALS = {3: 0.65, 9: 0.8, 24: 0.9}
"""Least ratio of ``learn()`` steps/s to bare mpe2 steps/s, by number of agents."""


def timed_steps(n: int) -> int:
    """Steps of one timed ``learn()`` for ``n`` agents: about 6,000 agent-steps, in whole update periods, and at
    least two of them (200 steps: at N=48 a bare mpe2 step alone takes tens of milliseconds)."""
    steps = max(200, 6000 // n)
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


def verdict(n: int, ratio: float) -> str:
    """``PASS``/``FAIL`` against the goal for ``n`` agents, or ``""`` where there is none."""
    goal = GOALS.get(n)
    if goal is None:
        return ""
    return "PASS" if ratio >= goal else "FAIL"


def plot(rows: list[dict], path: str, machine: str) -> str:
    """Steps/s of bare mpe2 and of ``learn()`` against N (log-log), and their ratio with the goals."""
    figure, (speed, ratio) = new_figure(2)
    agents = [row["n_agents"] for row in rows]
    for key, label in (("bare_steps_per_s", "bare mpe2 (random actions)"), ("learn_steps_per_s", "learn()")):
        speed.plot(agents, [row[key] for row in rows], marker="o", label=label)
    speed.set(xscale="log", yscale="log", xlabel="agents N", ylabel="env steps / s", title="simple_spread, one env")
    speed.set_xticks(agents, [str(n) for n in agents])
    speed.set_xticks([], minor=True)
    speed.legend()
    medians = [row["ratio"] for row in rows]
    errors = [[m - row["min"] for m, row in zip(medians, rows)], [row["max"] - m for m, row in zip(medians, rows)]]
    ratio.errorbar(agents, medians, yerr=errors, marker="o", capsize=3, label="learn() / bare (median, min-max)")
    goals = sorted(GOALS.items())
    ratio.plot([n for n, _ in goals], [g for _, g in goals], "k_", markersize=14, mew=2, label="goal")
    ratio.set(xscale="log", xlabel="agents N", ylabel="steps/s ratio", ylim=(0, 1.05), title="learn() / bare mpe2")
    ratio.set_xticks(agents, [str(n) for n in agents])
    ratio.set_xticks([], minor=True)
    ratio.legend(loc="lower right")
    return save_figure(figure, path, machine)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--agents", type=int, nargs="+", default=list(AGENTS))
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--k", type=int, default=2)
    parser.add_argument("--device", default="cpu", help='torch device of the networks and the buffer ("cuda")')
    parser.add_argument("--out", default=os.path.join(BENCHMARK_DIR, "throughput"), help="writes OUT.csv and OUT.png")
    args = parser.parse_args(argv)
    check_device(parser, args.device)
    out = args.out.removesuffix(".csv")
    set_single_thread()
    machine = machine_line()
    print(machine)
    rows = []
    for n in args.agents:
        steps = timed_steps(n)
        model = warmed_up_model(n, args.k, device=args.device)
        results = interleaved(
            {
                "bare": lambda n=n, steps=steps: bare_steps_per_second(n, steps),
                "learn": lambda model=model, steps=steps: learn_steps_per_second(model, steps),
            },
            args.repeats,
        )
        ratios = [learn / bare for learn, bare in zip(results["learn"], results["bare"])]
        ratio, low, high = summary(ratios)
        row = {
            "device": args.device,
            "n_agents": n,
            "k": args.k,
            "timed_steps": steps,
            "bare_steps_per_s": statistics.median(results["bare"]),
            "learn_steps_per_s": statistics.median(results["learn"]),
            "ratio": ratio,
            "min": low,
            "max": high,
            "goal": GOALS.get(n, ""),
            "verdict": verdict(n, ratio),
        }
        print(
            f"N={n:3d}  bare {row['bare_steps_per_s']:7.1f} steps/s  learn() {row['learn_steps_per_s']:7.1f} steps/s  "
            f"ratio {ratio:.2f} (min {low:.2f}, max {high:.2f}) {row['verdict']}",
            flush=True,
        )
        rows.append(row)
    table = [
        {
            "N": r["n_agents"],
            "bare steps/s": f"{r['bare_steps_per_s']:.1f}",
            "learn() steps/s": f"{r['learn_steps_per_s']:.1f}",
            "ratio": f"{r['ratio']:.2f} ({r['min']:.2f}-{r['max']:.2f})",
            "goal": f">= {r['goal']}: {r['verdict']}" if r["verdict"] else "",
        }
        for r in rows
    ]
    print(markdown_table(table))
    write_csv(f"{out}.csv", rows)
    print(f"wrote {out}.csv and {plot(rows, f'{out}.png', machine)}")


if __name__ == "__main__":
    main()
