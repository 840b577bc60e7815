"""Vectorized simulators (figure 7): collection inside ``learn()`` on VMAS against VMAS stepping alone.

    python -m zoo.benchmark vmas --repeats 5                 # throughput: docs/benchmarks/vmas.{csv,png}
    python -m zoo.benchmark vmas --learning --seeds 3        # a learning run: docs/benchmarks/vmas_learning.*

Throughput, simple_spread with N=3 at n_envs in {64, 1024, 4096} (and N=24 at 256), discrete actions, one
thread, the CPU. Each round times, interleaved (A B C D A B C D ...):

- ``vmas``: VMAS's own ``step`` with uniformly random actions drawn as torch tensors, all copies reset
  together when the 25-step episode ends;
- ``vec_env``: the same through ``make_vmas_env`` (stacked numpy arrays, SB3's infos, auto-reset);
- ``collect_random``: ``MADDPGK.learn()`` (k=2) before ``learning_starts``: uniformly random actions,
  neighbour search and replay-buffer writes, no updates;
- ``collect_actor``: ``learn()`` past ``learning_starts`` with ``gradient_steps=0``: the actors choose the
  actions (with exploration), still no updates;
- ``collect_random_gc_frozen``: ``collect_random`` inside ``gc.freeze()`` ... ``gc.unfreeze()``: SB3's
  interface builds ``n_envs`` info dicts per step, and at thousands of copies that churn runs Python's cyclic
  garbage collector over every live object often; frozen objects are left out of its passes.

Ratios to ``vmas`` are taken per round. The goal: ``collect_random`` at N=3 x 1,024 copies >= 100,000
env-steps/s. ``learn()`` runs with ``log_interval=n_envs`` (one log dump per episode end of all copies;
SB3's default of 4 episodes would dump n_envs / 4 times at every episode end).

The learning run trains MADDPG-K (k=2) on VMAS simple_spread N=3 with the paper's ratio of one gradient step
per 100 transitions (``update_schedule``), evaluates the deterministic policy on held-out seeds along the way,
and reports random play, the no-op policy (every agent idle) and a hand-coded reference (each agent heads for
its landmark under the best assignment) on the same evaluation episodes.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from zoo.benchmark import common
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
from zoo.tables import write_csv

GOAL_STEPS_PER_S = 100_000
GOAL_AT = (3, 1024)
SETTINGS = [(3, 64), (3, 1024), (3, 4096), (24, 256)]
MODES = ("vmas", "vec_env", "collect_random", "collect_actor", "collect_random_gc_frozen")


def timed_steps(n_agents: int, n_envs: int) -> int:
    """Vec-env steps per round: whole 25-step episodes, about 50k env steps at N=3 (one episode at larger N,
    where VMAS's simple_spread costs O(N^3) Python-level tensor calls per step)."""
    if n_agents > 3:
        return 25
    return max(50, 25 * round(50_000 / n_envs / 25))


def vmas_steps_per_second(env, steps: int, generator) -> float:
    """VMAS stepping alone: random discrete actions as tensors, a vectorized reset when the episodes end."""
    import torch as th

    n_envs, n_agents = env.num_envs, env.n_agents
    start = time.perf_counter()
    for _ in range(steps):
        actions = th.randint(0, 9, (n_agents, n_envs), generator=generator, device=generator.device)
        _, _, terminated, truncated, _ = env.step(list(actions))
        if bool((terminated | truncated).all()):
            env.reset()
    return steps * n_envs / (time.perf_counter() - start)


def vec_env_steps_per_second(venv, steps: int, rng: np.random.Generator) -> float:
    nvec = venv.action_space.nvec
    start = time.perf_counter()
    for _ in range(steps):
        venv.step(rng.integers(0, nvec, size=(venv.num_envs, len(nvec))))
    return steps * venv.num_envs / (time.perf_counter() - start)


def collect_steps_per_second(model, steps: int) -> float:
    n_envs = model.n_envs
    start = time.perf_counter()
    model.learn(steps * n_envs, reset_num_timesteps=False, log_interval=n_envs)
    return steps * n_envs / (time.perf_counter() - start)


def collect_frozen_steps_per_second(model, steps: int) -> float:
    """:func:`collect_steps_per_second` with every object alive now left out of the garbage collector's passes."""
    import gc

    gc.freeze()
    try:
        return collect_steps_per_second(model, steps)
    finally:
        gc.unfreeze()


def collection_models(n_agents: int, n_envs: int, k: int, steps: int, seed: int = 0, device: str = "cpu"):
    """:func:`zoo.benchmark.common.collection_models` on VMAS's simple_spread."""
    from wrappers import make_vmas_env

    return common.collection_models(
        lambda: make_vmas_env("simple_spread", n_envs=n_envs, N=n_agents, seed=seed, device=device),
        k,
        steps,
        seed,
        device=device,
    )


def throughput(args) -> list[dict]:
    import torch as th
    import vmas

    from wrappers import make_vmas_env

    rows = []
    for n_agents, n_envs in SETTINGS:
        if args.quick and n_envs > 1024:
            continue
        steps = timed_steps(n_agents, n_envs) if not args.quick else 25
        bare = vmas.make_env(
            "simple_spread",
            num_envs=n_envs,
            continuous_actions=False,
            max_steps=25,
            seed=0,
            terminated_truncated=True,
            n_agents=n_agents,
            device=args.device,
        )
        venv = make_vmas_env("simple_spread", n_envs=n_envs, N=n_agents, seed=0, device=args.device)
        venv.reset()
        models = collection_models(n_agents, n_envs, args.k, steps, device=args.device)
        generator, rng = th.Generator(device=args.device).manual_seed(0), np.random.default_rng(0)
        candidates = {
            "vmas": lambda bare=bare, steps=steps, generator=generator: vmas_steps_per_second(bare, steps, generator),
            "vec_env": lambda venv=venv, steps=steps, rng=rng: vec_env_steps_per_second(venv, steps, rng),
            "collect_random": lambda m=models["collect_random"], steps=steps: collect_steps_per_second(m, steps),
            "collect_actor": lambda m=models["collect_actor"], steps=steps: collect_steps_per_second(m, steps),
            "collect_random_gc_frozen": lambda m=models["collect_random"], steps=steps: collect_frozen_steps_per_second(
                m, steps
            ),
        }
        results = interleaved(candidates, args.repeats)
        for mode in MODES:
            median, low, high = summary(results[mode])
            ratio, ratio_low, ratio_high = summary([a / b for a, b in zip(results[mode], results["vmas"])])
            rows.append(
                {
                    "device": args.device,
                    "n_agents": n_agents,
                    "n_envs": n_envs,
                    "mode": mode,
                    "steps_per_s": round(median),
                    "min": round(low),
                    "max": round(high),
                    "ratio_to_vmas": round(ratio, 3),
                    "ratio_min": round(ratio_low, 3),
                    "ratio_max": round(ratio_high, 3),
                    "repeats": args.repeats,
                    "timed_steps": steps,
                }
            )
            print(
                f"N={n_agents:2d} x {n_envs:4d} envs  {mode:14s} {median:9.0f} env-steps/s "
                f"(min {low:.0f}, max {high:.0f})  / vmas {ratio:.2f} (min {ratio_low:.2f}, max {ratio_high:.2f})"
            )
    goal = next((r for r in rows if (r["n_agents"], r["n_envs"]) == GOAL_AT and r["mode"] == "collect_random"), None)
    if goal is not None:
        verdict = "PASS" if goal["steps_per_s"] >= GOAL_STEPS_PER_S else "FAIL"
        print(
            f"goal: collection at N={GOAL_AT[0]} x {GOAL_AT[1]} envs >= {GOAL_STEPS_PER_S:,} env-steps/s: "
            f"{goal['steps_per_s']:,} -> {verdict}"
        )
    return rows


def plot_throughput(rows: list[dict], path: str, machine: str) -> None:
    figure, axes = new_figure(2, width=5.5)
    styles = {
        "vmas": "k-o",
        "vec_env": "C0-s",
        "collect_random": "C1-^",
        "collect_actor": "C2-v",
        "collect_random_gc_frozen": "C4--^",
    }
    for mode in MODES:
        line = [r for r in rows if r["mode"] == mode and r["n_agents"] == 3]
        if not line:
            continue
        xs = [r["n_envs"] for r in line]
        axes[0].errorbar(
            xs,
            [r["steps_per_s"] for r in line],
            yerr=[[r["steps_per_s"] - r["min"] for r in line], [r["max"] - r["steps_per_s"] for r in line]],
            fmt=styles[mode],
            label=mode,
            capsize=3,
        )
        axes[1].plot(xs, [r["ratio_to_vmas"] for r in line], styles[mode], label=mode)
        for r in rows:
            if r["mode"] == mode and r["n_agents"] != 3:
                axes[0].plot([r["n_envs"]], [r["steps_per_s"]], styles[mode][:2] + "*", markersize=11)
                axes[1].plot([r["n_envs"]], [r["ratio_to_vmas"]], styles[mode][:2] + "*", markersize=11)
    axes[0].axhline(GOAL_STEPS_PER_S, color="0.6", linestyle=":", label=f"goal {GOAL_STEPS_PER_S:,} at 1,024")
    axes[0].set(xscale="log", yscale="log", xlabel="n_envs (VMAS copies)", ylabel="env-steps / s")
    axes[0].set_title("simple_spread N=3 (stars: N=24 x 256)", fontsize=9)
    axes[1].set(xscale="log", xlabel="n_envs", ylabel="ratio to VMAS stepping alone (same round)", ylim=(0, 1.2))
    axes[0].legend(fontsize=7)
    save_figure(figure, path, machine)


# the learning run -------------------------------------------------------------------------------------------


def evaluate(policy_fn, n_episodes: int, seed: int, n_agents: int = 3) -> list[float]:
    """Team returns (sum over agents and steps) of ``policy_fn(obs) -> actions`` on ``n_episodes`` held-out
    episodes: one batch of copies seeded with ``seed``, 25 steps each."""
    from wrappers import make_vmas_env

    env = make_vmas_env("simple_spread", n_envs=n_episodes, N=n_agents, seed=seed)
    obs = env.reset()
    returns = np.zeros(n_episodes)
    for _ in range(25):
        obs, rewards, dones, infos = env.step(policy_fn(obs))
        returns += rewards.sum(axis=1)
    assert dones.all()
    return returns.tolist()


def reference_actions(obs: np.ndarray, dead_zone: float = 0.02) -> np.ndarray:
    """A hand-coded simple_spread policy from VMAS's observations: every step, the agent-to-landmark assignment
    with the least total distance (all permutations, so for small N), and each agent pushes toward its
    landmark on each axis (VMAS's discrete action ``3 * x + y`` with 0 stay, 1 minus, 2 plus), staying within
    ``dead_zone``."""
    import itertools

    n_envs, n = obs.shape[:2]
    offsets = obs[:, :, 4 : 4 + 2 * n].reshape(n_envs, n, n, 2)  # [env, agent, landmark, xy], landmark - agent
    perms = np.array(list(itertools.permutations(range(n))))  # [P, n]: agent i takes landmark perm[i]
    cost = np.linalg.norm(offsets, axis=-1)[:, np.arange(n), perms].sum(-1)  # [env, P]
    best = perms[cost.argmin(axis=1)]  # [env, n]
    target = offsets[np.arange(n_envs)[:, None], np.arange(n)[None, :], best]  # [env, n, xy]
    axis = np.where(target > dead_zone, 2, np.where(target < -dead_zone, 1, 0))
    return axis[..., 0] * 3 + axis[..., 1]


def learning(args) -> list[dict]:
    import torch as th

    from sb3_maddpgk import MADDPGK, update_schedule
    from wrappers import make_vmas_env

    n_agents, eval_seed, n_eval = 3, 10_000, args.eval_episodes
    rng = np.random.default_rng(eval_seed)
    random_returns = evaluate(lambda obs: rng.integers(0, 9, size=obs.shape[:2]), n_eval, eval_seed, n_agents)
    noop_returns = evaluate(lambda obs: np.zeros(obs.shape[:2], dtype=np.int64), n_eval, eval_seed, n_agents)
    reference_returns = evaluate(reference_actions, n_eval, eval_seed, n_agents)
    rows = [
        {"policy": name, "seed": "", "env_steps": "", "return_mean": float(np.mean(r)), "return_std": float(np.std(r))}
        for name, r in (("random", random_returns), ("no-op", noop_returns), ("reference", reference_returns))
    ]
    print(
        f"random play {np.mean(random_returns):.1f}, no-op (all idle) {np.mean(noop_returns):.1f}, hand-coded "
        f"reference {np.mean(reference_returns):.1f} (team return over {n_eval} held-out episodes)"
    )
    schedule = update_schedule(args.n_envs, args.transitions_per_gradient_step)
    print(
        f"n_envs {args.n_envs}, schedule {schedule} (one gradient step per {args.transitions_per_gradient_step} "
        f"transitions), batch 1024, {args.steps:,} env steps per seed"
    )
    for seed in range(args.seeds):
        env = make_vmas_env("simple_spread", n_envs=args.n_envs, N=n_agents, seed=seed)
        model = MADDPGK(
            "MlpPolicy",
            env,
            k=2,
            learning_rate=args.learning_rate,
            batch_size=1024,
            learning_starts=args.learning_starts,
            buffer_size=args.buffer_size,
            seed=seed,
            **schedule,
        )
        start = time.perf_counter()
        chunk = args.steps // args.evaluations
        for point in range(args.evaluations + 1):
            if point:
                model.learn(chunk, reset_num_timesteps=False, log_interval=args.n_envs)
            with th.no_grad():
                returns = evaluate(
                    lambda obs, model=model: model.predict(obs, deterministic=True)[0], n_eval, eval_seed, n_agents
                )
            row = {
                "policy": "maddpgk_k2",
                "seed": seed,
                "env_steps": model.num_timesteps,
                "return_mean": float(np.mean(returns)),
                "return_std": float(np.std(returns)),
                "gradient_steps": model._n_updates,
                "seconds": round(time.perf_counter() - start, 1),
            }
            rows.append(row)
            print(
                f"seed {seed}  {row['env_steps']:8d} env steps  return {row['return_mean']:8.1f} "
                f"(std {row['return_std']:.1f})  {row['gradient_steps']} gradient steps  {row['seconds']} s"
            )
    return rows


def plot_learning(rows: list[dict], path: str, machine: str) -> None:
    figure, axes = new_figure(1, width=6.5)
    curves = [r for r in rows if r["policy"] == "maddpgk_k2"]
    seeds = sorted({r["seed"] for r in curves})
    steps = sorted({r["env_steps"] for r in curves})
    table = np.array([[r["return_mean"] for r in curves if r["seed"] == s] for s in seeds])
    for values in table:
        axes.plot(steps, values, color="C0", alpha=0.35, linewidth=1)
    axes.plot(steps, table.mean(axis=0), color="C0", linewidth=2, label=f"MADDPG-K k=2, mean of {len(seeds)} seeds")
    for policy, color, linestyle in (("random", "C3", "--"), ("no-op", "k", ":"), ("reference", "C2", "-.")):
        value = next(r["return_mean"] for r in rows if r["policy"] == policy)
        axes.axhline(value, color=color, linestyle=linestyle, label=f"{policy} ({value:.0f})")
    axes.set(xlabel="env steps (transitions)", ylabel="team return, held-out episodes")
    axes.set_title("VMAS simple_spread N=3", fontsize=9)
    axes.legend(fontsize=7)
    save_figure(figure, path, machine)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--k", type=int, default=2)
    parser.add_argument("--quick", action="store_true", help="one short round per setting up to 1,024 copies")
    parser.add_argument("--learning", action="store_true", help="the learning run instead of the throughput")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--n-envs", type=int, default=64)
    parser.add_argument("--steps", type=int, default=600_000, help="env steps per seed (learning run)")
    parser.add_argument("--evaluations", type=int, default=12)
    parser.add_argument("--eval-episodes", type=int, default=200)
    parser.add_argument("--transitions-per-gradient-step", type=int, default=100)
    parser.add_argument("--learning-rate", type=float, default=1e-2)
    parser.add_argument("--learning-starts", type=int, default=25_600)
    parser.add_argument("--buffer-size", type=int, default=100_000)
    parser.add_argument("--device", default="cpu", help='torch device of VMAS and the networks ("cuda")')
    parser.add_argument("--out", default=None, help="writes OUT.csv and OUT.png (default docs/benchmarks/NAME)")
    args = parser.parse_args(argv)
    check_device(parser, args.device)
    set_single_thread()
    machine = machine_line()
    print(machine)
    name = "vmas_learning" if args.learning else "vmas"
    out = (args.out or f"{BENCHMARK_DIR}/{name}").removesuffix(".csv")
    if args.learning:
        rows = learning(args)
        write_csv(f"{out}.csv", rows)
        plot_learning(rows, f"{out}.png", machine)
    else:
        rows = throughput(args)
        write_csv(f"{out}.csv", rows)
        plot_throughput(rows, f"{out}.png", machine)
    print(f"wrote {out}.csv and {out}.png")


if __name__ == "__main__":
    main()
