"""The main job: train MADDPG-K (k=2) on MPE simple_spread, save it, and compare it with doing nothing, random play
and a hand-coded controller.

    python -m zoo.quickstart                     # N=3, 150k steps on 256 JaxMARL copies, 3-4 minutes on one core
    python -m zoo.quickstart --backend mpe2      # N=3, 50k steps on one mpe2 copy (no JaxMARL needed)
    python -m zoo.quickstart --N 5 --timesteps 200000 --tensorboard-log runs/

Training runs on the ``jaxmarl`` backend (:func:`wrappers.make_jaxmarl_env`: every copy stepped in one jitted JAX
call) where JaxMARL is installed, or on mpe2 itself (``--backend mpe2``); either way the policy is evaluated on
mpe2 (:func:`wrappers.make_mpe_env`), on held-out seeds. Prints the mean team return (the sum over agents, per
25-step episode) of every agent idle (no-op: on MPE standing still beats random play), of random joint actions,
of the hand-coded reference (:class:`zoo.references.SpreadReference`: each agent to its landmark of the optimal
assignment) and of the trained policy, all on the same evaluation seeds, with the part of the gap from no-op to the
reference the policy closes, and saves the model zip.
"""

from __future__ import annotations

import argparse
import importlib.util
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch as th

from sb3_maddpgk import MADDPGK, update_schedule
from sb3_maddpgk.common.evaluation import evaluate_policy
from wrappers import make_mpe_env
from zoo.references import NoOpPolicy, gap_closed, make_policy

ENV_ID = "simple_spread_v4"

BACKENDS: dict[str, dict[str, Any]] = {
    # 256 copies make collection cheap (a few seconds per 100k transitions), so the time goes to gradient steps:
    # batches of 256 instead of 1024 cost about half as much per step, which buys 4x the paper's ratio (1 per 25
    # transitions, 6,000 steps in all) at a learning rate of 3e-3 and tau 0.02 (1e-2 learned slower here)
    "jaxmarl": {
        "timesteps": 150_000,
        "n_envs": 256,
        "transitions_per_gradient_step": 25,
        "model": {"batch_size": 256, "learning_rate": 3e-3, "tau": 0.02, "learning_starts": 1024},
    },
    # the paper's settings (MADDPGK's defaults) on one copy: about a minute, a fifth of the gap
    "mpe2": {"timesteps": 50_000, "n_envs": 1, "transitions_per_gradient_step": 100, "model": {}},
}
"""Each backend's default budget and settings; ``--timesteps`` and ``--n-envs`` override the first two."""

INSTALL_HINT = 'pip install "sb3-maddpgk[jaxmarl]"'


class RandomPolicy:
    """Uniformly random joint actions, through the same ``predict`` interface as a model."""

    def __init__(self, action_space, seed: int):
        self.action_space = action_space
        self.action_space.seed(seed)

    def predict(self, obs, state=None, episode_start=None, deterministic=False):
        return np.stack([self.action_space.sample() for _ in range(len(obs))]), None


def jaxmarl_available() -> bool:
    """Whether JaxMARL (and so the ``jaxmarl`` backend) is installed."""
    return importlib.util.find_spec("jaxmarl") is not None


def choose_backend(requested: str | None) -> str:
    """The backend to train on: ``requested``, or without it ``jaxmarl`` where JaxMARL is installed and ``mpe2``
    otherwise (with a note saying so).

    :raises SystemExit: ``jaxmarl`` requested and JaxMARL not installed
    """
    if requested == "jaxmarl" and not jaxmarl_available():
        raise SystemExit(
            f"--backend jaxmarl needs JaxMARL, which is not installed: {INSTALL_HINT} (Python 3.11 or newer), "
            "or train on mpe2 with --backend mpe2"
        )
    if requested is not None:
        return requested
    if jaxmarl_available():
        return "jaxmarl"
    print(
        f"JaxMARL is not installed, so training runs on mpe2 at one copy ({BACKENDS['mpe2']['timesteps']:,} steps): "
        f"{INSTALL_HINT} (Python 3.11 or newer) for the faster jaxmarl backend, or pass --backend mpe2 to choose mpe2"
    )
    return "mpe2"


def make_train_env(backend: str, N: int, n_envs: int, seed: int):
    """The training env: ``n_envs`` copies of simple_spread with ``N`` agents on ``backend``."""
    if backend == "jaxmarl":
        from wrappers.jaxmarl import make_jaxmarl_env

        return make_jaxmarl_env(ENV_ID, n_envs=n_envs, seed=seed, N=N)
    return make_mpe_env(ENV_ID, N=N, n_envs=n_envs, seed=seed)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--N", type=int, default=3, help="agents (and landmarks)")
    parser.add_argument("--k", type=int, default=2, help="neighbours in each critic, excluding the agent")
    parser.add_argument(
        "--backend",
        choices=sorted(BACKENDS),
        default=None,
        help="simulator to train on (default: jaxmarl where JaxMARL is installed, else mpe2); evaluation is on mpe2",
    )
    parser.add_argument("--timesteps", type=int, default=None, help="default: 150000 on jaxmarl, 50000 on mpe2")
    parser.add_argument("--n-envs", type=int, default=None, help="env copies (default: 256 on jaxmarl, 1 on mpe2)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval-episodes", type=int, default=50)
    parser.add_argument("--out", default="logs/quickstart/simple_spread_v4_k2", help="model path (.zip added)")
    parser.add_argument("--tensorboard-log", default=None)
    parser.add_argument("--threads", type=int, default=1, help="torch (and XLA) threads; 1 is fastest on small nets")
    args = parser.parse_args(argv)
    th.set_num_threads(args.threads)  # before JAX is imported: make_jaxmarl_env gives XLA the same thread count
    backend = choose_backend(args.backend)
    settings = BACKENDS[backend]
    timesteps = settings["timesteps"] if args.timesteps is None else args.timesteps
    n_envs = settings["n_envs"] if args.n_envs is None else args.n_envs

    eval_seed = 10_000 + args.seed
    label = f"{ENV_ID} N={args.N}"

    def evaluate(policy_of) -> tuple[float, float]:
        """Mean and std of the team return over the evaluation episodes, on a fresh mpe2 env of the held-out seeds."""
        env = make_mpe_env(ENV_ID, N=args.N, seed=eval_seed)
        return evaluate_policy(policy_of(env), env, n_eval_episodes=args.eval_episodes)

    noop_mean, noop_std = evaluate(NoOpPolicy)
    print(f"{label}: no-op (every agent idle) team return {noop_mean:.1f} +- {noop_std:.1f}")
    random_mean, random_std = evaluate(lambda env: RandomPolicy(env.action_space, args.seed))
    print(f"{label}: random policy team return {random_mean:.1f} +- {random_std:.1f}")
    reference_mean, reference_std = evaluate(lambda env: make_policy("reference", ENV_ID, env))
    print(f"{label}: hand-coded reference team return {reference_mean:.1f} +- {reference_std:.1f}")

    start = time.time()
    env = make_train_env(backend, args.N, n_envs, args.seed)
    print(f"training on {backend}, {n_envs} cop{'y' if n_envs == 1 else 'ies'} ({time.time() - start:.0f} s to set up)")
    model = MADDPGK(
        "MlpPolicy",
        env,
        k=args.k,
        seed=args.seed,
        verbose=1,
        tensorboard_log=args.tensorboard_log,
        **update_schedule(n_envs, settings["transitions_per_gradient_step"]),
        **settings["model"],
    )
    start = time.time()
    # about ten progress tables: one per tenth of the episodes (a step of n_envs copies ends n_envs at once)
    model.learn(timesteps, log_interval=max(1, timesteps // 25 // 10))
    elapsed = time.time() - start
    env.close()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    model.save(args.out)

    mean, std = evaluate(lambda env: model)
    gap = 100 * gap_closed(mean, noop_mean, reference_mean)
    print(
        f"MADDPG-K k={args.k} after {model.num_timesteps} steps on {backend} ({elapsed:.0f} s): team return "
        f"{mean:.1f} +- {std:.1f} (no-op {noop_mean:.1f}, random {random_mean:.1f}, reference {reference_mean:.1f}: "
        f"{gap:.0f}% of the gap from no-op to the reference closed); model saved to {args.out}.zip"
    )


if __name__ == "__main__":
    main()
