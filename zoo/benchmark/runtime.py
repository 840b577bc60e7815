"""The paper's runtime figure over its own range: seconds per 100 training episodes against n = 10 ... 60.

    python -m zoo.benchmark runtime --repeats 3

simple_spread with n agents, the zoo's hyperparameters (the paper's settings: an update of every agent every
100 steps, batch 1024, 64x64 networks for both algorithms), one env, one thread. Per n, MADDPG-K (k=2),
MADDPG and mpe2 stepping alone with random actions are timed over ``--episodes`` episodes each, after a
warm-up past one batch, interleaved ``--repeats`` times (:func:`zoo.reproduce.runtime`), and scaled to 100
episodes. By default the episodes timed fall with n (``max(4, 160 // n)``: 16 at n=10, 4 from n=40 on), so
that every n times a similar stretch of work. The paper measured MADDPG-K slower than MADDPG below n = 45;
the goal here is MADDPG-K faster at every n >= 10.
"""

from __future__ import annotations

import argparse

from zoo.benchmark.common import (
    BENCHMARK_DIR,
    log_log,
    loglog_slope,
    machine_line,
    new_figure,
    save_figure,
    set_single_thread,
)
from zoo.tables import write_csv

LABELS = {"maddpgk": "MADDPG-K (k=2)", "maddpg": "MADDPG", "mpe2": "mpe2 alone (random actions)"}


def ratios(rows: list[dict]) -> list[dict]:
    """Per n, MADDPG-K's time over MADDPG's (below 1: MADDPG-K is faster)."""
    by = {(row["n_agents"], row["algo"]): row["seconds_per_100_episodes"] for row in rows}
    return [
        {"n_agents": n, "maddpgk_over_maddpg": by[n, "maddpgk"] / by[n, "maddpg"]}
        for n in sorted({row["n_agents"] for row in rows})
        if (n, "maddpgk") in by and (n, "maddpg") in by
    ]


def plot(rows: list[dict], path: str, machine: str) -> None:
    figure, ax = new_figure()
    for i, algo in enumerate(LABELS):
        mine = sorted((row for row in rows if row["algo"] == algo), key=lambda row: row["n_agents"])
        if not mine:
            continue
        n = [row["n_agents"] for row in mine]
        seconds = [row["seconds_per_100_episodes"] for row in mine]
        slope = f", slope {loglog_slope(n, seconds):.2f}" if len(mine) > 1 else ""
        ax.plot(n, seconds, marker="o", color=f"C{i}", label=f"{LABELS[algo]}{slope}")
        ax.fill_between(n, [r["min"] for r in mine], [r["max"] for r in mine], color=f"C{i}", alpha=0.2, lw=0)
    log_log(ax, [row["n_agents"] for row in rows])
    ax.set_xlabel("number of agents n")
    ax.set_ylabel("seconds per 100 training episodes")
    ax.set_title("Runtime scaling, simple_spread (the paper's figure)")
    ax.legend(fontsize="small")
    save_figure(figure, path, machine)


def main(argv: list[str] | None = None) -> None:
    from zoo.reproduce import _check_runtime, runtime

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--agents", type=int, nargs="+", default=[10, 20, 30, 40, 50, 60])
    parser.add_argument(
        "--episodes", type=int, default=None, help="episodes timed per repeat (25 steps each; default max(4, 160 // n))"
    )
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", default=f"{BENCHMARK_DIR}/runtime", help="writes OUT.csv and OUT.png")
    args = parser.parse_args(argv)
    episodes = {n: args.episodes or max(4, 160 // n) for n in args.agents}
    try:
        _check_runtime(args.agents, max(episodes.values()), args.repeats)
    except ValueError as error:
        parser.error(str(error))
    set_single_thread()
    machine = machine_line()
    print(machine)
    rows = [row for n in args.agents for row in runtime([n], episodes[n], args.repeats)]
    faster = True
    for row in ratios(rows):
        faster &= row["n_agents"] < 10 or row["maddpgk_over_maddpg"] < 1
        print(f"n={row['n_agents']:3d} MADDPG-K / MADDPG time {row['maddpgk_over_maddpg']:.2f}")
    print("goal: MADDPG-K faster than MADDPG at every n >= 10: " + ("PASS" if faster else "FAIL"))
    write_csv(f"{args.out}.csv", rows)
    plot(rows, f"{args.out}.png", machine)
    print(f"wrote {args.out}.csv and {args.out}.png")


if __name__ == "__main__":
    main()
