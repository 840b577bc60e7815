"""The main job: train MADDPG-K (k=2) on MPE simple_spread, save it, and compare it with doing nothing and random play.

    python -m zoo.quickstart                     # N=3, 50k steps, a few minutes on one core
    python -m zoo.quickstart --N 5 --timesteps 100000 --tensorboard-log runs/

Prints the mean team return (the sum over agents, per 25-step episode) of every agent idle (no-op: on MPE
standing still beats random play), of random joint actions and of the trained policy, on the same evaluation
seeds, and saves the model zip.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch as th

from sb3_maddpgk import MADDPGK
from sb3_maddpgk.common.evaluation import evaluate_policy
from wrappers import make_mpe_env
from zoo.references import NoOpPolicy


class RandomPolicy:
    """Uniformly random joint actions, through the same ``predict`` interface as a model."""

    def __init__(self, action_space, seed: int):
        self.action_space = action_space
        self.action_space.seed(seed)

    def predict(self, obs, state=None, episode_start=None, deterministic=False):
        return np.stack([self.action_space.sample() for _ in range(len(obs))]), None


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--N", type=int, default=3, help="agents (and landmarks)")
    parser.add_argument("--k", type=int, default=2, help="neighbours in each critic, excluding the agent")
    parser.add_argument("--timesteps", type=int, default=50_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval-episodes", type=int, default=50)
    parser.add_argument("--out", default="logs/quickstart/simple_spread_v4_k2", help="model path (.zip added)")
    parser.add_argument("--tensorboard-log", default=None)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest on small networks)")
    args = parser.parse_args(argv)
    th.set_num_threads(args.threads)

    env = make_mpe_env("simple_spread_v4", N=args.N, seed=args.seed)
    eval_seed = 10_000 + args.seed
    noop_env = make_mpe_env("simple_spread_v4", N=args.N, seed=eval_seed)
    noop_mean, noop_std = evaluate_policy(NoOpPolicy(noop_env), noop_env, n_eval_episodes=args.eval_episodes)
    print(f"simple_spread_v4 N={args.N}: no-op (every agent idle) team return {noop_mean:.1f} +- {noop_std:.1f}")
    random_mean, random_std = evaluate_policy(
        RandomPolicy(env.action_space, args.seed),
        make_mpe_env("simple_spread_v4", N=args.N, seed=eval_seed),
        n_eval_episodes=args.eval_episodes,
    )
    print(f"simple_spread_v4 N={args.N}: random policy team return {random_mean:.1f} +- {random_std:.1f}")

    model = MADDPGK("MlpPolicy", env, k=args.k, seed=args.seed, verbose=1, tensorboard_log=args.tensorboard_log)
    start = time.time()
    model.learn(args.timesteps, log_interval=200)
    elapsed = time.time() - start
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    model.save(args.out)

    mean, std = evaluate_policy(
        model, make_mpe_env("simple_spread_v4", N=args.N, seed=eval_seed), n_eval_episodes=args.eval_episodes
    )
    print(
        f"MADDPG-K k={args.k} after {model.num_timesteps} steps ({elapsed:.0f} s): team return {mean:.1f} +- {std:.1f} "
        f"(no-op {noop_mean:.1f}, random {random_mean:.1f}); model saved to {args.out}.zip"
    )


if __name__ == "__main__":
    main()
