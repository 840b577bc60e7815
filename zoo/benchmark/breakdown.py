"""Where ``learn()``'s time goes, per environment step: the parts between the simulator and the learner.

    python -m zoo.benchmark breakdown --agents 3 9 24 48 --repeats 3

Paper settings (k=2, an update every 100 steps, batch 1024, 64x64), simple_spread, one env, one torch
thread, as ``zoo.benchmark.throughput``. Each part of SB3's loop is timed with ``perf_counter`` around the
call (a few hundred nanoseconds each, far less than a sampling profiler adds to Python code):

- ``env``: the vec env's ``step`` (mpe2, the adapter and ``AgentPositions``);
- ``actions``: ``_sample_action`` (the actors, Gumbel sampling, noise, the critic and env forms);
- ``neighbors``: the neighbour search of the next state, inside ``_store_transition``;
- ``buffer``: the rest of ``_store_transition`` (the replay buffer's ``add``);
- ``train``: the gradient steps, spread over the steps between updates;
- ``loop``: the rest of ``learn()`` (SB3's rollout loop, callbacks, info and progress bookkeeping);

and ``bare`` is mpe2 alone with random actions, in the same rounds. Rounds are interleaved (bare, learn,
bare, learn, ...) and each figure is the median over rounds, in microseconds per env step. Writes
``docs/benchmarks/breakdown.csv`` and, beside it, ``breakdown.png``: the parts stacked per N, in units of one
bare mpe2 step (so that 3 and 48 agents share an axis; the bar's top is the inverse of the throughput ratio).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from collections import defaultdict

from zoo.benchmark.adapter import bare_steps_per_second
from zoo.benchmark.common import BENCHMARK_DIR, interleaved, machine_line, new_figure, save_figure, set_single_thread
from zoo.benchmark.throughput import AGENTS, GOALS, timed_steps, warmed_up_model
from zoo.tables import markdown_table, write_csv

PARTS = ("env", "actions", "neighbors", "buffer", "train", "loop")


def timed(model, totals: dict[str, float]) -> None:
    """Wrap the parts of ``model``'s loop so that each call adds its seconds to ``totals``."""

    def wrap(owner, name: str, part: str) -> None:
        inner = getattr(owner, name)

        def call(*args, **kwargs):
            start = time.perf_counter()
            try:
                return inner(*args, **kwargs)
            finally:
                totals[part] += time.perf_counter() - start

        setattr(owner, name, call)

    wrap(model.env, "step", "env")
    wrap(model, "_sample_action", "actions")
    wrap(model, "_store_transition", "store")
    wrap(model, "_neighbors", "neighbors")
    wrap(model, "train", "train")


def breakdown(n: int, k: int, steps: int) -> dict[str, float]:
    """Microseconds per env step of each part of one timed ``learn(steps)`` after a warm-up."""
    model = warmed_up_model(n, k)
    totals: dict[str, float] = defaultdict(float)
    timed(model, totals)
    start = time.perf_counter()
    model.learn(steps, reset_num_timesteps=False)
    total = time.perf_counter() - start
    # _neighbors also runs once at the start of learn(), outside _store_transition; both are small.
    parts = {
        "env": totals["env"],
        "actions": totals["actions"],
        "neighbors": totals["neighbors"],
        "buffer": totals["store"] - totals["neighbors"],
        "train": totals["train"],
    }
    parts["loop"] = total - sum(parts.values())
    return {name: 1e6 * seconds / steps for name, seconds in parts.items()}


def plot(rows: list[dict], path: str, machine: str) -> str:
    """Each N's parts stacked, in bare mpe2 steps, with the goals' bounds (the most a step may cost)."""
    figure, axes = new_figure(1, width=7.0)
    positions = range(len(rows))
    bottom = [0.0] * len(rows)
    for part in PARTS:
        heights = [row[f"{part}_us"] / row["bare_us"] for row in rows]
        axes.bar(positions, heights, bottom=bottom, label=part)
        bottom = [b + h for b, h in zip(bottom, heights)]
    axes.axhline(1.0, color="k", lw=0.8, ls=":", label="bare mpe2 step")
    for i, row in enumerate(rows):
        goal = GOALS.get(row["n_agents"])
        if goal is not None:
            axes.plot([i - 0.4, i + 0.4], [1 / goal] * 2, "k-", lw=2, label="goal: 1 / ratio" if i == 0 else None)
        axes.annotate(f"{row['learn_us'] / 1000:.2f} ms", (i, bottom[i]), ha="center", va="bottom", fontsize=8)
    axes.set_xticks(list(positions), [f"N={row['n_agents']}" for row in rows])
    axes.set(ylabel="time per env step / bare mpe2 step", title="learn() per env step, simple_spread, k=2, one env")
    axes.legend(fontsize=8, ncol=2)
    return save_figure(figure, path, machine)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--agents", type=int, nargs="+", default=list(AGENTS))
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--k", type=int, default=2)
    parser.add_argument("--out", default=os.path.join(BENCHMARK_DIR, "breakdown.csv"), help="CSV; the PNG goes beside")
    args = parser.parse_args(argv)
    set_single_thread()
    machine = machine_line()
    print(machine)
    rows = []
    for n in args.agents:
        steps = timed_steps(n)
        figures: dict[str, list[dict[str, float]]] = {"learn": []}
        bare: list[float] = []

        def run_bare(n=n, steps=steps, bare=bare):
            bare.append(1e6 / bare_steps_per_second(n, steps))

        def run_learn(n=n, steps=steps, figures=figures):
            figures["learn"].append(breakdown(n, args.k, steps))

        interleaved({"bare": run_bare, "learn": run_learn}, args.repeats)
        row = {"n_agents": n, "k": args.k, "bare_us": statistics.median(bare)}
        for part in PARTS:
            row[f"{part}_us"] = statistics.median(f[part] for f in figures["learn"])
        row["learn_us"] = statistics.median(sum(f.values()) for f in figures["learn"])
        row["overhead_us"] = row["learn_us"] - row["bare_us"]
        rows.append(row)
        print(f"N={n:3d}  " + "  ".join(f"{c[:-3]} {row[c]:.0f}" for c in row if c.endswith("_us")), flush=True)
    columns = ["n_agents", "bare_us", *(f"{p}_us" for p in PARTS), "learn_us", "overhead_us"]
    print(markdown_table([{c: f"{r[c]:.0f}" if c != "n_agents" else r[c] for c in columns} for r in rows], columns))
    write_csv(args.out, rows)
    print(f"wrote {args.out}")
    print(f"wrote {plot(rows, os.path.splitext(args.out)[0] + '.png', machine)}")


if __name__ == "__main__":
    main()
