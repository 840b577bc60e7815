"""Evaluation return per seed and training step, beside doing nothing and random play (``python -m zoo.seed_table``).

    python -m zoo.seed_table --seeds 0 1 2 3 4 5 --chunk 10000 --chunks 5 --out docs/results/spread_n3_seeds.csv

Each seed trains MADDPG-K (``--k``, the library's default hyperparameters, the paper's) on simple_spread
(``--N``) in chunks of ``learn(chunk, reset_num_timesteps=False)`` and, after each chunk, is evaluated over
``--episodes`` deterministic episodes on its own held-out env (``make_mpe_env(..., seed=1000 + seed)``, never a
training episode). On exactly those episodes (the same env seed, hence the same starts) it also scores two
floors: every agent idle (action 0, "no-op"; on MPE, standing still beats moving at random) and uniform random
actions. Prints a Markdown table (one row per seed, a column per step count, the means) and writes every
evaluation to ``--out`` as CSV: ``seed, steps, policy, return_mean, return_std, episodes``.
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch as th

from sb3_maddpgk import MADDPGK
from sb3_maddpgk.common.evaluation import evaluate_policy
from wrappers import make_mpe_env
from zoo.references import NoOpPolicy, RandomPolicy

EVAL_SEED_OFFSET = 1000
"""Seed ``s`` is evaluated on an env seeded ``1000 + s``."""


def evaluate(policy, n_agents: int, seed: int, episodes: int) -> tuple[float, float]:
    env = make_mpe_env("simple_spread_v4", N=n_agents, seed=EVAL_SEED_OFFSET + seed)
    returns, _ = evaluate_policy(policy, env, n_eval_episodes=episodes, return_episode_rewards=True)
    env.close()
    return float(np.mean(returns)), float(np.std(returns))


def run(seeds: Sequence[int], n_agents: int, k: int, chunk: int, chunks: int, episodes: int) -> list[dict]:
    rows = []
    for seed in seeds:
        probe = make_mpe_env("simple_spread_v4", N=n_agents, seed=EVAL_SEED_OFFSET + seed)
        for kind, policy in (("no-op", NoOpPolicy(probe)), ("random", RandomPolicy(probe, seed))):
            mean, std = evaluate(policy, n_agents, seed, episodes)
            rows.append({"seed": seed, "steps": 0, "policy": kind, "return_mean": mean, "return_std": std})
        probe.close()
        model = MADDPGK("MlpPolicy", make_mpe_env("simple_spread_v4", N=n_agents, seed=seed), k=k, seed=seed)
        start = time.perf_counter()
        for i in range(1, chunks + 1):
            model.learn(chunk, reset_num_timesteps=False)
            mean, std = evaluate(model, n_agents, seed, episodes)
            rows.append({"seed": seed, "steps": i * chunk, "policy": f"maddpgk_k{k}", "return_mean": mean,
                         "return_std": std})  # fmt: skip
            print(f"seed {seed}, {i * chunk} steps: {mean:.1f} ({time.perf_counter() - start:.0f} s)", flush=True)
    for row in rows:
        row["episodes"] = episodes
    return rows


def markdown(rows: Sequence[dict], k: int) -> str:
    seeds = sorted({row["seed"] for row in rows})
    steps = sorted({row["steps"] for row in rows if row["steps"] > 0})
    cell = {(r["seed"], r["policy"], r["steps"]): r["return_mean"] for r in rows}
    head = ["seed", "no-op", "random", *(f"{s // 1000}k steps" if s % 1000 == 0 else f"{s} steps" for s in steps)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for seed in [*seeds, "mean"]:
        chosen = seeds if seed == "mean" else [seed]

        def mean(policy, step, chosen=chosen):
            return np.mean([cell[(s, policy, step)] for s in chosen])

        values = [mean("no-op", 0), mean("random", 0), *(mean(f"maddpgk_k{k}", s) for s in steps)]
        lines.append(f"| {seed} | " + " | ".join(f"{v:.1f}" for v in values) + " |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m zoo.seed_table", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4, 5])
    parser.add_argument("--N", type=int, default=3, help="agents (and landmarks)")
    parser.add_argument("--k", type=int, default=2, help="neighbours in each critic's input")
    parser.add_argument("--chunk", type=int, default=10_000, help="training steps between evaluations")
    parser.add_argument("--chunks", type=int, default=5, help="evaluations per seed")
    parser.add_argument("--episodes", type=int, default=50, help="evaluation episodes")
    parser.add_argument("--out", default="docs/results/spread_n3_seeds.csv")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    args = parser.parse_args(argv)
    for name in ("N", "chunk", "chunks", "episodes", "threads"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    if args.k < 0 or any(seed < 0 for seed in args.seeds):
        parser.error(f"--k and --seeds must be >= 0, got {args.k} and {args.seeds}")
    th.set_num_threads(args.threads)
    rows = run(args.seeds, args.N, args.k, args.chunk, args.chunks, args.episodes)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["seed", "steps", "policy", "return_mean", "return_std", "episodes"])
        writer.writeheader()
        writer.writerows({**row, "return_mean": f"{row['return_mean']:.4f}", "return_std": f"{row['return_std']:.4f}"}
                         for row in rows)  # fmt: skip
    print(markdown(rows, args.k))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
