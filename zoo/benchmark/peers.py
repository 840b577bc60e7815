"""Training throughput beside a peer: our ``learn()`` against AgileRL's MADDPG, in the same run.

    python -m zoo.benchmark peers --agents 3 9 --repeats 5

Env steps per second, updates included, on simple_spread (discrete actions, one env, one thread) of

- ``maddpgk``: our MADDPG-K, k=2, through ``learn()``;
- ``maddpg``: our MADDPG (k=None, every agent in each critic), through ``learn()``;
- ``agilerl``: AgileRL's MADDPG in the loop of ``agilerl.training.train_multi_agent_off_policy`` (its vec env,
  ``get_action``, ``ReplayBuffer.add`` of a ``MultiAgentTransition``, ``learn`` every ``learn_step``), without
  the evolution, evaluation and logging around it;
- ``bare``: mpe2 alone with random actions, the floor.

Matched: an update of every agent (one gradient step each) every 100 env steps, batch 1024, buffer 100k,
learning from 1024 steps on, gamma 0.95, tau 0.01, Adam at 1e-2 for actors and critics, ReLU layers of 64
without layer norm. AgileRL's actor always has an encoder, a latent layer and a head, so it has three hidden
layers of 64 (ours two); its critic takes the actions at its second layer; it shares one actor and one critic
among agents named ``agent_<i>`` (ours has one per agent, the same multiply-adds); it clips no gradients (ours at
0.5 per agent). Both sides are warmed up past the learning start, and rounds are interleaved (bare, maddpgk,
maddpg, agilerl, bare, ...); the ratios to AgileRL are taken per round.
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Mapping, Sequence

from zoo.benchmark.adapter import bare_steps_per_second
from zoo.benchmark.common import (
    BENCHMARK_DIR,
    interleaved,
    machine_line,
    new_figure,
    save_figure,
    set_single_thread,
    summary,
)
from zoo.benchmark.throughput import learn_steps_per_second, timed_steps, warmed_up_model
from zoo.checks import check_ints
from zoo.tables import markdown_table, write_csv

GOAL = 2.0
"""Our ``learn()`` should run at least this many times as many env steps per second as AgileRL's loop."""

SETTINGS = {
    "learning_rate": 1e-2,
    "gamma": 0.95,
    "tau": 0.01,
    "batch_size": 1024,
    "buffer_size": 100_000,
    "learning_starts": 1024,
    "train_freq": 100,
}
"""The settings both sides share (AgileRL's names differ: ``lr_actor``/``lr_critic``, ``learn_step``, ...)."""

HIDDEN = 64

METHODS = ("maddpgk", "maddpg", "agilerl")
"""What is timed beside ``bare``: ours with k=2, ours with k=None, AgileRL's MADDPG."""

LABELS = {
    "bare": "bare mpe2 (random actions)",
    "maddpgk": "ours, MADDPG-K k=2",
    "maddpg": "ours, MADDPG (k=None)",
    "agilerl": "AgileRL MADDPG",
}

INSTALL = (
    "pip install torch==2.13.0 first (a bare `pip install torch` may fetch a multi-GB CUDA build), then "
    'pip install "sb3-maddpgk[peers]"; the tested set: pip install torch==2.13.0 -c constraints-peers.txt && '
    'pip install -e ".[zoo,peers]" -c constraints-peers.txt'
)


def require_agilerl() -> str:
    """AgileRL's version, once it imports.

    :raises SystemExit: with the install command, when AgileRL (or what it imports) is missing
    """
    try:
        import agilerl.algorithms  # noqa: F401  (what the benchmark uses; it imports the rest of AgileRL)
    except ImportError as error:
        raise SystemExit(f"python -m zoo.benchmark peers needs AgileRL ({error}): {INSTALL}") from error
    from importlib.metadata import version

    return version("agilerl")


class AgileRLRun:
    """AgileRL's MADDPG training on simple_spread with ``n`` agents, one env, at :data:`SETTINGS`.

    The loop is the one of ``agilerl.training.train_multi_agent_off_policy`` (AgileRL 2.58), one call of
    :meth:`run` standing for one of its ``evo_steps`` blocks; the env and the step count carry over between
    calls, as ours do between calls of ``learn(reset_num_timesteps=False)``.
    """

    def __init__(self, n: int, seed: int = 0):
        import numpy as np
        import torch as th
        from agilerl.algorithms import MADDPG
        from agilerl.components.replay_buffer import ReplayBuffer
        from agilerl.components.sampler import Sampler
        from agilerl.vector import PzDummyVecEnv
        from mpe2 import simple_spread_v4

        th.manual_seed(seed)
        np.random.seed(seed)
        self.env = PzDummyVecEnv(simple_spread_v4.parallel_env(N=n))
        agents = self.env.possible_agents
        layer = {"layer_norm": False, "output_layernorm": False}
        self.agent = MADDPG(
            [self.env.single_observation_space(agent) for agent in agents],
            [self.env.single_action_space(agent) for agent in agents],
            agent_ids=list(agents),
            net_config={
                "latent_dim": HIDDEN,
                "encoder_config": {"hidden_size": [HIDDEN], **layer},
                "head_config": {"hidden_size": [HIDDEN], **layer},
            },
            batch_size=SETTINGS["batch_size"],
            lr_actor=SETTINGS["learning_rate"],
            lr_critic=SETTINGS["learning_rate"],
            learn_step=SETTINGS["train_freq"],
            gamma=SETTINGS["gamma"],
            tau=SETTINGS["tau"],
        )
        self.memory = ReplayBuffer(max_size=SETTINGS["buffer_size"])
        self.sample = Sampler(memory=self.memory).sample
        self.obs, self.info = self.env.reset(seed=seed)
        self.steps = 0

    def run(self, steps: int) -> None:
        """``steps`` env steps of training, with ``learn`` every ``learn_step`` once the buffer holds enough."""
        import numpy as np
        import torch as th
        from agilerl.components.data import MultiAgentTransition, transition_to_tensordict

        agent, memory, env = self.agent, self.memory, self.env
        agent.set_training_mode(True)
        agent.init_training_step(False)
        scores = np.zeros((1, 1))
        completed_episode_scores = []
        obs, info = self.obs, self.info
        for _ in range(steps):
            action, raw_action = agent.get_action(obs=obs, infos=info)
            next_obs, reward, termination, truncation, info = env.step(action)
            agent_rewards = np.column_stack([np.asarray(v).ravel() for v in reward.values()])
            scores += np.sum(np.where(np.isnan(agent_rewards), 0, agent_rewards), axis=-1)[:, np.newaxis]
            transition = transition_to_tensordict(
                MultiAgentTransition(obs=obs, action=raw_action, reward=reward, next_obs=next_obs, done=termination)
            )
            transition.batch_size = th.Size([1])
            memory.add(transition)
            if (
                self.steps % agent.learn_step == 0
                and len(memory) >= agent.batch_size
                and memory.counter > SETTINGS["learning_starts"]
            ):
                agent.learn(self.sample(agent.batch_size))
            self.steps += 1
            obs = next_obs
            # An agent missing from the step, or NaN (inactive), counts as terminated, as in AgileRL's loop.
            dones = [
                np.where(np.isnan(termination.get(a, True)), True, termination.get(a, True)).astype(bool)
                | np.where(np.isnan(truncation.get(a, False)), False, truncation.get(a, False)).astype(bool)
                for a in agent.agent_ids
            ]
            if np.all(dones):
                completed_episode_scores.append(scores[0].item())
                scores.fill(0)
                agent.reset_action_noise([0])
        self.obs, self.info = obs, info
        agent.add_scores(completed_episode_scores)
        agent.finalize_training_step(steps)

    def steps_per_second(self, steps: int) -> float:
        start = time.perf_counter()
        self.run(steps)
        return steps / (time.perf_counter() - start)


def warmed_up_agilerl(n: int) -> AgileRLRun:
    """:class:`AgileRLRun` trained past the learning start, as :func:`warmed_up_model` is for ours."""
    run = AgileRLRun(n)
    run.run(SETTINGS["learning_starts"] + 200)
    return run


def verdict(ratio: float, goal: float = GOAL) -> str:
    return "PASS" if ratio >= goal else "FAIL"


def rows_for(n: int, results: Mapping[str, Sequence[float]], goal: float = GOAL) -> list[dict]:
    """One CSV row per method (``bare`` and :data:`METHODS`) at ``n`` agents, from one run's rounds.

    :param results: steps per second of each method, one value per round, rounds in the same order
    :return: rows with the median and min-max steps/s; ours also carry the ratio to AgileRL, taken per round
        (median and min-max), and the verdict on ``ratio >= goal``
    """
    missing = {"bare", *METHODS} - set(results)
    if missing:
        raise ValueError(f"results lack {sorted(missing)}; expected bare and {list(METHODS)}")
    if len({len(values) for values in results.values()}) != 1 or not results["bare"]:
        raise ValueError(f"every method needs the same non-zero number of rounds, got {dict(results)}")
    rows = []
    for method in ("bare", *METHODS):
        median, low, high = summary(results[method])
        row = {"n_agents": n, "method": method, "steps_per_s": median, "min": low, "max": high}
        if method in ("maddpgk", "maddpg"):
            ratio, ratio_low, ratio_high = summary([a / b for a, b in zip(results[method], results["agilerl"])])
            row.update(ratio_to_agilerl=ratio, ratio_min=ratio_low, ratio_max=ratio_high)
            row.update(goal=goal, verdict=verdict(ratio, goal))
        rows.append(row)
    return rows


def measure(n: int, steps: int, repeats: int) -> dict[str, list[float]]:
    """Steps per second of ``bare`` and of each of :data:`METHODS` at ``n`` agents, ``repeats`` interleaved rounds
    of ``steps`` env steps each, every learner warmed up past the learning start first."""
    ours = {method: warmed_up_model(n, k, **SETTINGS) for method, k in (("maddpgk", 2), ("maddpg", None))}
    peer = warmed_up_agilerl(n)
    return interleaved(
        {
            "bare": lambda: bare_steps_per_second(n, steps),
            "maddpgk": lambda: learn_steps_per_second(ours["maddpgk"], steps),
            "maddpg": lambda: learn_steps_per_second(ours["maddpg"], steps),
            "agilerl": lambda: peer.steps_per_second(steps),
        },
        repeats,
    )


def format_row(row: Mapping) -> str:
    """One printed line of a :func:`rows_for` row: steps/s (min-max) and, for ours, the ratio and the verdict."""
    line = f"N={row['n_agents']:3d}  {LABELS[row['method']]:27s} {row['steps_per_s']:7.0f} steps/s "
    line += f"({row['min']:.0f}-{row['max']:.0f})"
    if "ratio_to_agilerl" in row:
        line += (
            f"  ours/AgileRL {row['ratio_to_agilerl']:.2f} (min {row['ratio_min']:.2f}, max {row['ratio_max']:.2f})"
            f"  goal >= {row['goal']:g}x: {row['verdict']}"
        )
    return line


def plot(rows: Sequence[Mapping], path: str, machine: str) -> str:
    """Grouped bars: steps/s of each method at each N (log scale), min-max whiskers, ratios to AgileRL on ours."""
    import numpy as np

    figure, axes = new_figure()
    ns = sorted({row["n_agents"] for row in rows})
    methods = ("bare", *METHODS)
    width = 0.8 / len(methods)
    for i, method in enumerate(methods):
        mine = {row["n_agents"]: row for row in rows if row["method"] == method}
        xs = np.arange(len(ns)) + (i - (len(methods) - 1) / 2) * width
        heights = [mine[n]["steps_per_s"] for n in ns]
        errors = [[h - mine[n]["min"] for n, h in zip(ns, heights)], [mine[n]["max"] - h for n, h in zip(ns, heights)]]
        axes.bar(xs, heights, width, yerr=errors, capsize=2, label=LABELS[method])
        for x, n in zip(xs, ns):
            if "ratio_to_agilerl" in mine[n]:
                axes.annotate(
                    f"{mine[n]['ratio_to_agilerl']:.1f}x",
                    (x, mine[n]["max"]),
                    xytext=(0, 3),
                    textcoords="offset points",
                    ha="center",
                    va="bottom",
                    fontsize=7,
                )
    axes.set_xticks(np.arange(len(ns)), [f"N={n}" for n in ns])
    axes.set_yscale("log")
    axes.set_ylabel("env steps / s, updates included")
    axes.set_title("simple_spread, one env: ours against AgileRL's MADDPG (x: ratio to AgileRL)", fontsize=9)
    axes.legend(fontsize=7)
    return save_figure(figure, path, machine)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--agents", type=int, nargs="+", default=[3, 9])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--steps", type=int, default=None, help="env steps per round (default: timed_steps(N))")
    parser.add_argument("--out", default=os.path.join(BENCHMARK_DIR, "peers.csv"), help="CSV path; the PNG beside")
    args = parser.parse_args(argv)
    try:
        check_ints("--agents", args.agents, minimum=2)
        check_ints("--repeats", [args.repeats], minimum=1)
        if args.steps is not None:
            check_ints("--steps", [args.steps], minimum=1)
    except ValueError as error:
        parser.error(str(error))
    agilerl_version = require_agilerl()
    set_single_thread()
    machine = f"{machine_line()}, agilerl {agilerl_version}"
    print(machine)
    rows = []
    for n in args.agents:
        rows += rows_for(n, measure(n, args.steps or timed_steps(n), args.repeats))
        for row in rows[-1 - len(METHODS) :]:
            print(format_row(row), flush=True)
    print(markdown_table(rows))
    write_csv(args.out, rows)
    png = plot(rows, os.path.splitext(args.out)[0] + ".png", machine)
    print(f"wrote {args.out} and {png}")


if __name__ == "__main__":
    main()
