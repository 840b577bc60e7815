"""The main job: a short default run on MPE simple_spread (``python -m zoo.quickstart``).

Rolls out random joint actions through the multi-agent vec env and prints the team return per
episode, the figure a trained policy is compared against.
"""

from __future__ import annotations

import argparse

import numpy as np

from wrappers import make_mpe_env


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--env", default="simple_spread_v3")
    parser.add_argument("--N", type=int, default=3)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    venv = make_mpe_env(args.env, N=args.N, seed=args.seed)
    venv.reset()
    rng = np.random.default_rng(args.seed)
    returns = []
    while len(returns) < args.episodes:
        actions = rng.integers(0, venv.action_space.nvec, size=(1, venv.n_agents))
        _, _, dones, infos = venv.step(actions)
        if dones[0]:
            returns.append(infos[0]["episode"]["r"])
    print(f"{args.env} N={args.N}: random policy team return {np.mean(returns):.1f} +- {np.std(returns):.1f}")


if __name__ == "__main__":
    main()
