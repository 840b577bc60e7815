"""Neighbour search, critic-input gather and replay-buffer memory: the figures behind ``"auto"``.

    python -m zoo.benchmark neighbors --repeats 5

Writes ``docs/benchmarks/neighbors.csv`` (every row) and ``docs/benchmarks/neighbors.png`` (seconds per
call against E x n for each strategy, and replay-buffer bytes per transition against n).

Positions are uniform in ``[-1, 1]^2`` (MPE spawns agents uniformly in that square, whatever N).
Each (E, n, k) row times every strategy interleaved, checks that each returns exactly what
brute force returns, and reports the median, min and max seconds per call and the ratio to
brute force. Brute force at 16 x 4096 (268M pairs, in blocks) is timed once, outside the
interleaving, to keep the run short.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from gymnasium import spaces

from zoo.benchmark.common import (
    BENCHMARK_DIR,
    interleaved,
    log_log,
    machine_line,
    new_figure,
    save_figure,
    set_single_thread,
    summary,
)
from zoo.tables import write_csv

KS = (2, 8)
SIZES = [(1, 1000, KS), (64, 200, KS), (1024, 10, KS), (1024, 50, KS), (16, 4096, KS)]
# Extra rows around the crossovers between brute force and the tree, for the "auto" thresholds:
# agents per env, pairs in all, and K as a share of the agents.
CALIBRATION = [
    (64, 64, KS),
    (256, 64, KS),
    (256, 100, KS),
    (1, 150, KS),
    (1, 300, KS),
    (64, 128, (8, 16, 24)),
]
STRATEGIES = ["brute", "kdtree", "grid", "auto"]
# Above this many pairs per call, brute force runs once instead of in every round.
BRUTE_ONCE_PAIRS = 1 << 26


def _groups(n: int, obs_dim: int, n_actions: int):
    from sb3_maddpgk.common.agent_groups import AgentGroups

    agents = [f"agent_{i}" for i in range(n)]
    return AgentGroups.from_spaces(
        agents,
        {a: spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32) for a in agents},
        {a: spaces.Discrete(n_actions) for a in agents},
    )


def _timed_call(search, positions):
    def call() -> None:
        search(positions)

    return call


def bench_search(sizes, repeats: int, rng: np.random.Generator, section: str) -> list[dict]:
    from sb3_maddpgk.common.neighbors import NeighborSearch

    rows = []
    for n_envs, n, ks in sizes:
        positions = rng.uniform(-1.0, 1.0, (n_envs, n, 2))
        for k in ks:
            searches = {s: NeighborSearch(k, strategy=s) for s in STRATEGIES}
            reference = searches["brute"](positions)
            brute_once = n_envs * n * n > BRUTE_ONCE_PAIRS
            candidates = {}
            for name, search in searches.items():
                if name == "brute" and brute_once:
                    continue
                result = search(positions)
                if not np.array_equal(result, reference):
                    raise RuntimeError(f"{name} differs from brute force at E={n_envs}, n={n}, k={k}")
                candidates[name] = _timed_call(search, positions)
            times = interleaved(candidates, repeats)
            if brute_once:
                start = time.perf_counter()
                searches["brute"](positions)
                times["brute"] = [time.perf_counter() - start]
            brute_median = summary(times["brute"])[0]
            picked = searches["auto"]._resolve(n_envs, n, n, 2, min(k, n - 1) + 1)
            for name in STRATEGIES:
                median, low, high = summary(times[name])
                rows.append(
                    {
                        "section": section,
                        "n_envs": n_envs,
                        "n_agents": n,
                        "k": k,
                        "what": name if name != "auto" else f"auto ({picked})",
                        "unit": "s",
                        "median": median,
                        "min": low,
                        "max": high,
                        "ratio": median / brute_median,
                        "runs": len(times[name]),
                    }
                )
    return rows


def bench_gather(repeats: int, rng: np.random.Generator, n: int = 48, k: int = 2, batch: int = 1024) -> list[dict]:
    import torch as th

    from sb3_maddpgk.common.critic_inputs import critic_layout, gather_critic_input
    from sb3_maddpgk.common.neighbors import NeighborSearch

    obs_dim, n_actions = 18, 5
    groups = _groups(n, obs_dim, n_actions)
    group = groups.groups[0]
    obs = th.as_tensor(rng.normal(size=(batch, n, obs_dim)), dtype=th.float32)
    act = th.nn.functional.one_hot(th.as_tensor(rng.integers(0, n_actions, (batch, n))), n_actions).float()
    search = NeighborSearch(k, groups)
    rows_k = th.as_tensor(search(rng.uniform(-1, 1, (batch, n, 2))).astype(np.int64))
    layout_k = critic_layout(groups, k)[group.name]
    layout_all = critic_layout(groups, None)[group.name]

    def update(rows, layout):
        # An update gathers twice: the critic's input (which the actor step reuses) and the target's.
        gather_critic_input(obs, act, rows, group, groups, layout)
        gather_critic_input(obs, act, rows, group, groups, layout)

    times = interleaved(
        {
            f"k={k}": lambda: update(rows_k, layout_k),
            "k=None (all agents)": lambda: update(None, layout_all),
        },
        repeats,
    )
    out = []
    for name, values in times.items():
        median, low, high = summary(values)
        out.append(
            {
                "section": "gather",
                "n_envs": batch,
                "n_agents": n,
                "k": name,
                "what": f"2 gathers, obs {obs_dim}, action {n_actions}",
                "unit": "s",
                "median": median,
                "min": low,
                "max": high,
                "ratio": "",
                "runs": len(values),
            }
        )
    return out


def bench_memory() -> list[dict]:
    from sb3_maddpgk.common.buffers import NeighborReplayBuffer
    from sb3_maddpgk.common.neighbors import NeighborSearch

    out = []
    for n, k in [(n, k) for n in (3, 12, 24, 48, 96, 300) for k in (2, 8, None)]:
        groups = _groups(n, 18, 5)
        width = None if k is None else NeighborSearch(k).width_for(n)
        buffer = NeighborReplayBuffer(1000, agent_groups=groups, device="cpu", neighbor_width=width)
        measured = buffer.nbytes / 1000
        formula = NeighborReplayBuffer.bytes_per_transition(groups, width)
        out.append(
            {
                "section": "memory",
                "n_envs": 1,
                "n_agents": n,
                "k": "None" if k is None else k,
                "what": "bytes per transition: median = measured, min = max = formula, ratio = measured / formula",
                "unit": "bytes",
                "median": measured,
                "min": formula,
                "max": formula,
                "ratio": measured / formula,
                "runs": 1,
            }
        )
    return out


def _print_search(rows: list[dict]) -> None:
    print(f"{'E':>5} {'n':>5} {'k':>2}  {'strategy':<16} {'median ms':>10} {'min-max ms':>17} {'x brute':>8}")
    for r in rows:
        print(
            f"{r['n_envs']:>5} {r['n_agents']:>5} {r['k']:>2}  {r['what']:<16} {1e3 * r['median']:>10.2f} "
            f"{1e3 * r['min']:>8.2f}-{1e3 * r['max']:<8.2f} {r['ratio']:>8.3f}"
            + ("  (1 run)" if r["runs"] == 1 else "")
        )


def _goals(rows: list[dict]) -> bool:
    ok = True
    keys = sorted({(r["n_envs"], r["n_agents"], r["k"]) for r in rows}, key=lambda x: (x[1], x[0], x[2]))
    for key in keys:
        group = [r for r in rows if (r["n_envs"], r["n_agents"], r["k"]) == key]
        best = min(r["median"] for r in group if not r["what"].startswith("auto"))
        auto = next(r for r in group if r["what"].startswith("auto"))
        passed = auto["median"] <= 1.2 * best
        ok &= passed
        print(
            f"goal auto within 20% of best at E={key[0]}, n={key[1]}, k={key[2]}: "
            f"{auto['median'] / best:.2f}x best -> {'PASS' if passed else 'FAIL'}"
        )
    big = [r for r in rows if (r["n_envs"], r["n_agents"], r["k"]) == (16, 4096, 8) and r["what"].startswith("auto")]
    for r in big:
        passed = r["median"] < 0.2
        ok &= passed
        print(f"goal E=16, n=4096, k=8 under 0.2 s with auto: {r['median']:.3f} s -> {'PASS' if passed else 'FAIL'}")
    return ok


def plot(search: list[dict], memory: list[dict], path: str, machine: str) -> None:
    """Seconds per call of each strategy for each (E envs, n agents), one panel per k, and bytes per transition
    against n."""
    import numpy as np

    figure, axes = new_figure(len(KS) + 1, width=5.0)
    shapes = list(dict.fromkeys((r["n_envs"], r["n_agents"]) for r in search))
    width = 0.8 / len(STRATEGIES)
    for ax, k in zip(axes, KS, strict=False):
        for i, strategy in enumerate(STRATEGIES):
            times = {
                (r["n_envs"], r["n_agents"]): r["median"]
                for r in search
                if r["k"] == k and r["what"].split(" ")[0] == strategy
            }
            xs = [j + (i - (len(STRATEGIES) - 1) / 2) * width for j, shape in enumerate(shapes) if shape in times]
            ax.bar(xs, [times[shape] for shape in shapes if shape in times], width, color=f"C{i}", label=strategy)
        ax.set_yscale("log")
        ax.set_xticks(np.arange(len(shapes)), [f"{e} x {n}" for e, n in shapes], rotation=45, fontsize=7)
        ax.set_xlabel("E envs x n agents")
        ax.set_ylabel("seconds per call")
        ax.set_title(f"Neighbour search, k={k} (uniform positions)")
        ax.grid(alpha=0.3, axis="y", which="both")
        ax.legend(fontsize="x-small")
    mem = axes[-1]
    for i, k in enumerate(dict.fromkeys(r["k"] for r in memory)):
        mine = sorted((r["n_agents"], r["median"]) for r in memory if r["k"] == k)
        mem.plot(*zip(*mine), marker="o", color=f"C{i}", label="MADDPG (no index sets)" if k == "None" else f"k={k}")
    log_log(mem, [r["n_agents"] for r in memory])
    mem.set_xlabel("number of agents n")
    mem.set_ylabel("replay-buffer bytes per transition")
    mem.set_title("Buffer memory (obs 18, Discrete(5))")
    mem.legend(fontsize="small")
    save_figure(figure, path, machine)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=5, help="interleaved repetitions per row")
    parser.add_argument("--out", default=f"{BENCHMARK_DIR}/neighbors", help="writes OUT.csv and OUT.png")
    parser.add_argument("--no-calibration", action="store_true", help="skip the extra rows behind the auto thresholds")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    set_single_thread()
    machine = machine_line()
    print(machine)
    rng = np.random.default_rng(args.seed)

    search = bench_search(SIZES, args.repeats, rng, "search")
    print("\nneighbour search, seconds per call (uniform positions in [-1, 1]^2)")
    _print_search(search)
    calibration = [] if args.no_calibration else bench_search(CALIBRATION, args.repeats, rng, "calibration")
    if calibration:
        print("\ncalibration rows for the auto thresholds")
        _print_search(calibration)

    gather = bench_gather(args.repeats, rng)
    print("\ncritic-input gather per update (2 gathers), n=48, batch 1024, obs 18, Discrete(5)")
    for r in gather:
        print(f"  {r['k']:<22} {1e3 * r['median']:8.2f} ms ({1e3 * r['min']:.2f}-{1e3 * r['max']:.2f})")

    memory = bench_memory()
    print("\nreplay-buffer bytes per transition (obs 18, Discrete(5)): measured vs formula")
    for r in memory:
        print(f"  n={r['n_agents']:<4} k={r['k']!s:<5} {r['median']:8.0f} B  formula {r['min']:8.0f} B")

    print()
    ok = _goals(search)
    print(f"all goals: {'PASS' if ok else 'FAIL'}")
    write_csv(f"{args.out}.csv", search + calibration + gather + memory)
    plot(search, memory, f"{args.out}.png", machine)
    print(f"wrote {args.out}.csv and {args.out}.png")


if __name__ == "__main__":
    main()
