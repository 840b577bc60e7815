"""The paper's runtime figure over its own range: seconds per 100 training episodes against n = 10 ... 60.

    python -m zoo.benchmark runtime --repeats 3

simple_spread with n agents, the zoo's hyperparameters (the paper's settings: an update of every agent every
100 steps, batch 1024, 64x64 networks for both algorithms), one env, one thread. Per n, MADDPG-K (k=2),
MADDPG and mpe2 stepping alone with random actions are timed over ``--episodes`` episodes each, after a
warm-up past one batch, interleaved ``--repeats`` times (:func:`runtime`), and scaled to 100
episodes. By default the episodes timed fall with n (``max(4, 160 // n)``: 16 at n=10, 4 from n=40 on), so
that every n times a similar stretch of work. The paper measured MADDPG-K slower than MADDPG below n = 45;
the goal here is MADDPG-K faster at every n >= 10.

``python -m zoo.reproduce runtime`` times the same way over its budget's sizes, and writes its figure, CSV and
Markdown with :func:`write_runtime`.
"""

from __future__ import annotations

import argparse
import io
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from sb3_maddpgk.common.checks import check_int
from sb3_maddpgk.common.save_util import atomic_write_bytes, atomic_write_text
from zoo.benchmark.common import (
    BENCHMARK_DIR,
    log_log,
    loglog_slope,
    machine_line,
    new_figure,
    save_figure,
    set_single_thread,
)
from zoo.figure_plan import MAX_CYCLES, check_sizes
from zoo.tables import dims_label, markdown_table, write_csv

LABELS = {"maddpgk": "MADDPG-K (k=2)", "maddpg": "MADDPG", "mpe2": "mpe2 alone (random actions)"}


RUNTIME_ALGOS = ("maddpgk", "maddpg")


def check_runtime(sizes: Sequence[int], episodes: int, repeats: int) -> None:
    check_sizes(sizes)
    check_int("episodes", episodes)
    check_int("repeats", repeats)


def _runtime_model(algo: str, n: int, seed: int = 0, overrides: Mapping[str, Any] | None = None):
    from wrappers.mpe import make_mpe_env
    from zoo.algos import create_model, env_position_fn
    from zoo.config import load_hyperparams

    hyperparams = load_hyperparams(algo, "simple_spread_v4", {"N": n}, overrides)
    position_fn = env_position_fn(hyperparams)
    env = make_mpe_env("simple_spread_v4", seed=seed, position_fn=position_fn, **hyperparams.get("env_kwargs", {}))
    # Warm up past one batch rather than the paper's 25 600 random steps: only the timed part counts.
    hyperparams.update(learning_starts=hyperparams["batch_size"], action_noise=None)
    return create_model(algo, env, hyperparams, seed=seed)


def timed_rows(
    n: int,
    models: Mapping[str, Any],
    alone: Mapping[str, Any],
    episodes: int,
    repeats: int,
) -> list[dict[str, Any]]:
    """Rows of seconds per 100 episodes at ``n``: each warmed-up model's ``learn()`` over ``episodes`` episodes
    and each ``alone`` callable (the simulator with random actions; it returns seconds) timed ``repeats`` times,
    interleaved."""
    from zoo.benchmark.common import interleaved, summary

    steps = episodes * MAX_CYCLES

    def timed(model) -> float:
        start = time.perf_counter()
        model.learn(steps, reset_num_timesteps=False)
        return time.perf_counter() - start

    candidates = {algo: (lambda model=model: timed(model)) for algo, model in models.items()}
    candidates.update(alone)
    rows = []
    for name, values in interleaved(candidates, repeats).items():
        median, low, high = summary([value * 100 / episodes for value in values])
        dims = models[name].policy.critic_input_dims if name in models else {}
        rows.append(
            {
                "n_agents": n,
                "algo": name,
                "seconds_per_100_episodes": median,
                "min": low,
                "max": high,
                "repeats": repeats,
                "episodes_timed": episodes,
                "critic_input_dims": dims_label(dims),
            }
        )
    return rows


def print_row(row: Mapping[str, Any]) -> None:
    """One timed row as a line: n, the name, the median and its range."""
    print(
        f"n={row['n_agents']:3d} {row['algo']:8s} {row['seconds_per_100_episodes']:8.2f} s / 100 episodes "
        f"(min {row['min']:.2f}, max {row['max']:.2f})",
        flush=True,
    )


def runtime(
    sizes: Sequence[int],
    episodes: int,
    repeats: int,
    algos: Sequence[str] = RUNTIME_ALGOS,
    verbose: bool = True,
    overrides: Mapping[str, Any] | None = None,
) -> list[dict[str, Any]]:
    """Seconds per 100 training episodes of simple_spread at each n, for each algorithm and for mpe2 alone.

    Per n, each model is warmed up past ``learning_starts``, then ``learn()`` over ``episodes`` episodes
    and mpe2 stepping with random actions over as many steps are timed ``repeats`` times, interleaved.

    :param overrides: hyperparameters instead of ``zoo/hyperparams``' (the same for every algorithm)
    """
    from zoo.benchmark.adapter import bare_steps_per_second

    check_runtime(sizes, episodes, repeats)
    steps = episodes * MAX_CYCLES
    rows = []
    for n in sizes:
        models = {algo: _runtime_model(algo, n, overrides=overrides) for algo in algos}
        for model in models.values():
            model.learn(model.learning_starts + MAX_CYCLES * 4)

        alone = {"mpe2": lambda n=n: steps / bare_steps_per_second(n, steps)}
        for row in timed_rows(n, models, alone, episodes, repeats):
            rows.append(row)
            if verbose:
                print_row(row)
        for model in models.values():
            model.env.close()
    return rows


def write_runtime(
    rows: Sequence[Mapping[str, Any]], out: str | Path, budget: str, command: str = "", machine: str = ""
) -> dict[str, Path]:
    """``runtime.png`` (time per 100 episodes against n), ``runtime.csv`` and ``runtime.md``."""
    from matplotlib.figure import Figure

    out = Path(out)
    files = {"png": out / "runtime.png", "csv": out / "runtime.csv", "md": out / "runtime.md"}
    write_csv(files["csv"], rows)
    figure = Figure(figsize=(6, 4.2), layout="constrained")
    ax = figure.subplots()
    labels = {"maddpgk": "MADDPG-K (k=2)", "maddpg": "MADDPG", "iddpg": "DDPG", "mpe2": "mpe2 alone (random actions)"}
    for i, algo in enumerate(dict.fromkeys(row["algo"] for row in rows)):
        mine = [row for row in rows if row["algo"] == algo]
        n = [row["n_agents"] for row in mine]
        ax.plot(
            n,
            [row["seconds_per_100_episodes"] for row in mine],
            marker="o",
            color=f"C{i}",
            label=labels.get(algo, algo),
        )
        ax.fill_between(
            n, [row["min"] for row in mine], [row["max"] for row in mine], color=f"C{i}", alpha=0.2, linewidth=0
        )
    ax.set_xlabel("number of agents")
    ax.set_ylabel("seconds per 100 training episodes")
    ax.set_title(f"Runtime scaling, simple_spread ({budget} budget)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=120)
    atomic_write_bytes(files["png"], buffer.getvalue())
    text = io.StringIO()
    text.write(f"# Runtime scaling: {budget} budget\n\n")
    if command:
        text.write(f"Command: `{command}`\n\n")
    if machine:
        text.write(f"{machine}\n\n")
    text.write(
        "Seconds per 100 training episodes of simple_spread (updates every 100 steps, batch 1024, 64x64 networks "
        "for both algorithms), median (min-max) of interleaved repeats, scaled from the episodes timed.\n\n"
        f"![runtime]({files['png'].name})\n\n"
    )
    text.write(
        markdown_table(rows, ("n_agents", "algo", "seconds_per_100_episodes", "min", "max", "critic_input_dims")) + "\n"
    )
    atomic_write_text(files["md"], text.getvalue())
    return files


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
        check_runtime(args.agents, max(episodes.values()), args.repeats)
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
