"""The JaxMARL backend (``wrappers.make_jaxmarl_env``): collection inside ``learn()`` against the backend stepping
alone, ``learn()`` against the mpe2-backed ``learn()``, and the paper's runtime figure past the paper's n.

    python -m zoo.benchmark jaxmarl --repeats 5      # docs/benchmarks/jaxmarl.{csv,png}, jaxmarl_runtime.{csv,png}
    python -m zoo.benchmark jaxmarl --parts collection --settings 3x1024 --repeats 3

simple_spread, discrete actions, one torch thread and one XLA thread, the CPU. Three parts (``--parts``):

``collection`` (``jaxmarl.csv``, ``part=collection``): at N=3 x 1,024 copies and N=48 x 128 copies (N > 3 with
bounded observations, ``num_agent_neighbors=2, num_landmark_neighbors=3``), each round times, interleaved,

- ``jax_step``: the backend alone, the vec env's jitted step (``venv.model.step_batch``) with uniformly random
  actions, its observations, rewards and episode ends copied to numpy (and the ended episodes' last
  observations and positions where some end), as the vec env copies them;
- ``vec_env``: the same through the vec env (``venv.step``, its infos and its ``positions()``);
- ``collect_random``: ``MADDPGK.learn()`` (k=2) before ``learning_starts``: uniformly random actions, neighbour
  search and replay-buffer writes, no updates;
- ``collect_actor``: ``learn()`` past ``learning_starts`` with ``gradient_steps=0``: the actors' actions.

Ratios to ``jax_step`` are taken per round. The goal: ``collect_random`` >= 0.8 of ``jax_step`` at both settings.

``learn`` (``jaxmarl.csv``, ``part=learn``): ``learn()`` env-steps/s at the paper's update ratio (one gradient step
of every agent per 100 transitions, ``update_schedule``; batch 1024, 64x64 networks, MADDPG-K k=2), the jaxmarl
backend at ``--learn-envs`` copies (64: ``train_freq=25, gradient_steps=16``) against mpe2 at one env (the paper's
``train_freq=100, gradient_steps=1``), at N = 3, 12, 48, 100 (bounded observations from N=12 on). Each model is
warmed up over ``learning_starts`` (one update period of transitions: the batch of 1024 is drawn with
replacement while fewer are stored, at the same cost) and one period with updates; a round then times whole
update periods (:func:`learn_steps`).

``runtime`` (``jaxmarl_runtime.csv`` / ``.png``): the paper's runtime figure, ``zoo.benchmark.runtime``'s
definition on this backend: seconds of ``learn()`` per 100 training episodes (2,500 transitions of one env,
an update of every agent every 100 steps, batch 1024, 64x64 networks), MADDPG-K (k=2) against MADDPG and the
backend stepping alone, bounded observations, n = 10 ... 400, ``max(4, 160 // n)`` episodes timed per round.
Warm-up: 100 random steps and one update period (``learning_starts=100``; the batch of 1024 is drawn with
replacement from what is stored, at the same cost as from 100k). Before building a model, its memory is
estimated (:func:`memory_estimate`: the paper's replay buffer of 100k transitions, the networks with targets,
gradients and Adam's moments, the critics' inputs of one update); a model that would not fit the available RAM,
or whose rounds would take longer than ``--max-seconds`` by the slope of its smaller sizes, is skipped, with the
reason in the CSV and the figure.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from zoo.benchmark import common
from zoo.benchmark.common import (
    BENCHMARK_DIR,
    PAPER_BUFFER,
    interleaved,
    log_log,
    loglog_slope,
    machine_line,
    new_figure,
    save_figure,
    set_single_thread,
    summary,
)
from zoo.tables import write_csv

ENV_ID = "simple_spread_v4"
BOUNDED = {"num_agent_neighbors": 2, "num_landmark_neighbors": 3}
"""The bounded observations of every N > 3 here (N >= 12 in the learn part)."""
SETTINGS = [(3, 1024), (48, 128)]
MODES = ("jax_step", "vec_env", "collect_random", "collect_actor")
GOAL_RATIO = 0.8
"""Collection (``collect_random``) over the backend stepping alone, per round, at every setting."""
LEARN_AGENTS = [3, 12, 48, 100]
LEARN_ENVS = 64
RUNTIME_AGENTS = [10, 30, 60, 100, 200, 400]
RUNTIME_ALGOS = ("maddpgk", "maddpg")
MAX_CYCLES = 25


def env_kwargs(n_agents: int, bounded_from: int = 4) -> dict[str, Any]:
    """simple_spread's arguments: N, and the bounded observations from ``bounded_from`` agents on."""
    return {"N": n_agents, **(BOUNDED if n_agents >= bounded_from else {})}


def parse_setting(text: str) -> tuple[int, int]:
    """``"48x128"`` -> ``(48, 128)`` (N agents x copies)."""
    try:
        n, envs = (int(part) for part in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"a setting is N x copies, e.g. 48x128, got {text!r}") from None
    if n < 2 or envs < 1:
        raise argparse.ArgumentTypeError(f"a setting needs N >= 2 and copies >= 1, got {text!r}")
    return n, envs


# collection -------------------------------------------------------------------------------------------------


def timed_steps(n_agents: int, n_envs: int) -> int:
    """Vec-env steps per collection round: whole 25-step episodes, about 100k env steps at N=3, one episode at
    larger N (a step of 128 copies of N=48 takes about as long as 25 of 1,024 copies of N=3)."""
    if n_agents > 3:
        return MAX_CYCLES
    return max(MAX_CYCLES, MAX_CYCLES * round(100_000 / n_envs / MAX_CYCLES))


def jax_steps_per_second(venv, steps: int, rng: np.random.Generator) -> float:
    """The backend alone: the jitted step of every copy with random actions, its outputs copied to numpy as the
    vec env copies them. Goes on from (and leaves) the vec env's carried state."""
    model = venv.model
    n_envs, n_agents = venv.num_envs, venv.n_agents
    carry = venv._carry
    start = time.perf_counter()
    for _ in range(steps):
        actions = rng.integers(0, 5, size=(n_envs, n_agents), dtype=np.int32)
        carry, out = model.step_batch(*carry, actions)
        obs, reward, done = np.array(out[0]), np.array(out[1]), np.asarray(out[2])
        if done.any():
            np.asarray(out[3]), np.asarray(out[4]), np.asarray(out[5])
        del obs, reward
    elapsed = time.perf_counter() - start
    venv._carry = carry
    venv._current_positions = None
    return steps * n_envs / elapsed


def vec_env_steps_per_second(venv, steps: int, rng: np.random.Generator) -> float:
    n_envs, n_agents = venv.num_envs, venv.n_agents
    start = time.perf_counter()
    for _ in range(steps):
        venv.step(rng.integers(0, 5, size=(n_envs, n_agents)))
        venv.positions()
    return steps * n_envs / (time.perf_counter() - start)


def collect_steps_per_second(model, steps: int) -> float:
    n_envs = model.n_envs
    start = time.perf_counter()
    model.learn(steps * n_envs, reset_num_timesteps=False, log_interval=n_envs)
    return steps * n_envs / (time.perf_counter() - start)


def collection_models(n_agents: int, n_envs: int, k: int, steps: int, seed: int = 0) -> dict[str, Any]:
    """:func:`zoo.benchmark.common.collection_models` on the jaxmarl backend."""
    from wrappers import make_jaxmarl_env

    return common.collection_models(
        lambda: make_jaxmarl_env(ENV_ID, n_envs=n_envs, seed=seed, **env_kwargs(n_agents)), k, steps, seed
    )


def collection(
    settings: Sequence[tuple[int, int]], repeats: int, k: int = 2, steps: int | None = None, verbose: bool = True
) -> list[dict[str, Any]]:
    """Per setting ``(N, copies)``, every mode of :data:`MODES` timed ``repeats`` times, interleaved, and its
    ratio to ``jax_step`` in the same round. ``steps``: vec-env steps per round (default :func:`timed_steps`)."""
    from wrappers import make_jaxmarl_env

    rows = []
    for n_agents, n_envs in settings:
        count = steps or timed_steps(n_agents, n_envs)
        bare = make_jaxmarl_env(ENV_ID, n_envs=n_envs, seed=0, **env_kwargs(n_agents))
        bare.reset()
        venv = make_jaxmarl_env(ENV_ID, n_envs=n_envs, seed=1, **env_kwargs(n_agents))
        venv.reset()
        models = collection_models(n_agents, n_envs, k, count)
        rng_bare, rng_vec = np.random.default_rng(0), np.random.default_rng(1)
        jax_steps_per_second(bare, count, rng_bare)  # a warm-up round, not recorded
        candidates = {
            "jax_step": lambda v=bare, c=count, r=rng_bare: jax_steps_per_second(v, c, r),
            "vec_env": lambda v=venv, c=count, r=rng_vec: vec_env_steps_per_second(v, c, r),
            "collect_random": lambda m=models["collect_random"], c=count: collect_steps_per_second(m, c),
            "collect_actor": lambda m=models["collect_actor"], c=count: collect_steps_per_second(m, c),
        }
        results = interleaved(candidates, repeats)
        for mode in MODES:
            median, low, high = summary(results[mode])
            ratio, ratio_low, ratio_high = summary([a / b for a, b in zip(results[mode], results["jax_step"])])
            row = {
                "part": "collection",
                "n_agents": n_agents,
                "n_envs": n_envs,
                "mode": mode,
                "steps_per_s": round(median),
                "min": round(low),
                "max": round(high),
                "ratio": round(ratio, 3),
                "ratio_min": round(ratio_low, 3),
                "ratio_max": round(ratio_high, 3),
                "repeats": repeats,
                "timed_steps": count,
                "env_kwargs": " ".join(f"{key}:{value}" for key, value in env_kwargs(n_agents).items()),
            }
            if mode == "collect_random":
                row["goal"] = f">= {GOAL_RATIO}: " + ("PASS" if ratio >= GOAL_RATIO else "FAIL")
            rows.append(row)
            if verbose:
                print(
                    f"N={n_agents:3d} x {n_envs:5d} copies  {mode:14s} {median:9.0f} env-steps/s (min {low:.0f}, "
                    f"max {high:.0f})  / jax_step {ratio:.2f} (min {ratio_low:.2f}, max {ratio_high:.2f})",
                    flush=True,
                )
        for model in models.values():
            model.env.close()
        bare.close()
        venv.close()
    return rows


# learn() against mpe2 -----------------------------------------------------------------------------------------


def learn_steps(backend: str, n_agents: int, n_envs: int) -> int:
    """Vec-env steps per ``learn()`` round: whole update periods, about 3,200 transitions on the jaxmarl backend
    up to N=12 and one period (1,600 at 64 copies) beyond; on mpe2 (one env, 100 steps a period) 1,000 steps up
    to N=12, 200 at N=48 and one period (100) beyond."""
    from sb3_maddpgk import update_schedule

    period = update_schedule(n_envs)["train_freq"]
    if backend == "jaxmarl":
        periods = 2 if n_agents <= 12 else 1
    else:
        periods = 10 if n_agents <= 12 else (2 if n_agents <= 48 else 1)
    return periods * period


def learn_model(backend: str, n_agents: int, n_envs: int, seed: int = 0, compile: bool = False, bounded_from: int = 12):
    """MADDPG-K (k=2) with the zoo's hyperparameters and the paper's update ratio at ``n_envs`` copies on
    ``backend``, warmed up over ``learning_starts`` (one update period) and one period with updates (which
    compiles the update with ``compile``)."""
    from sb3_maddpgk import update_schedule
    from wrappers import make_jaxmarl_env, make_mpe_env
    from zoo.algos import create_model
    from zoo.config import load_hyperparams

    kwargs = env_kwargs(n_agents, bounded_from=bounded_from)
    schedule = update_schedule(n_envs)
    period = schedule["train_freq"] * n_envs
    hyperparams = load_hyperparams("maddpgk", ENV_ID, kwargs, {**schedule, "learning_starts": period, "n_envs": n_envs})
    hyperparams["env_kwargs"] = {**hyperparams.get("env_kwargs", {}), **kwargs}
    make = make_jaxmarl_env if backend == "jaxmarl" else make_mpe_env
    env = make(ENV_ID, n_envs=n_envs, seed=seed, **hyperparams["env_kwargs"])
    model = create_model("maddpgk", env, hyperparams, seed=seed)
    model.compile = compile
    model.learn(2 * period, log_interval=n_envs)
    return model


# learn() at the paper's update ratio against the backend alone ------------------------------------------------

PAPER_PARTS = ("env", "actions", "store", "train", "loop")
"""Where a ``learn()`` round's time goes (:func:`zoo.benchmark.breakdown.timed`): the vec env's step (on this
backend it also runs the previous step's buffer write, neighbour search included, while JAX computes), choosing
the actions, what ``_store_transition`` does before it leaves the write to the next step, the gradient steps, and
the rest of SB3's loop."""


def paper_ratio(
    settings: Sequence[tuple[int, int]], repeats: int, compile_modes: Sequence[bool] = (False,), verbose: bool = True
) -> list[dict[str, Any]]:
    """Per setting ``(N, copies)``: ``learn()`` at the paper's update ratio (one gradient step of every agent per 100
    transitions, one update period per round) against the backend stepping alone, interleaved, with the share of
    each part of :data:`PAPER_PARTS` in the ``learn()`` rounds; eager and, with ``compile_modes``, compiled."""
    return [row for setting in settings for row in _paper_setting(*setting, repeats, compile_modes, verbose)]


def _paper_setting(
    n_agents: int, n_envs: int, repeats: int, compile_modes: Sequence[bool], verbose: bool
) -> list[dict[str, Any]]:
    from collections import defaultdict

    from wrappers import make_jaxmarl_env
    from zoo.benchmark.breakdown import timed

    bare = make_jaxmarl_env(ENV_ID, n_envs=n_envs, seed=0, **env_kwargs(n_agents))
    bare.reset()
    rng = np.random.default_rng(0)
    jax_steps_per_second(bare, MAX_CYCLES, rng)  # warm-up, not recorded
    models, totals = {}, {}
    for compiled in compile_modes:
        start = time.perf_counter()
        models[compiled] = learn_model("jaxmarl", n_agents, n_envs, compile=compiled, bounded_from=4)
        warm_up = time.perf_counter() - start
        totals[compiled] = defaultdict(float)
        timed(models[compiled], totals[compiled])
        totals[compiled]["warm_up"] = warm_up
    period = models[compile_modes[0]].train_freq.frequency
    times: dict[bool, list[float]] = {compiled: [] for compiled in compile_modes}

    def run(compiled: bool) -> float:
        start = time.perf_counter()
        rate = collect_steps_per_second(models[compiled], period)
        times[compiled].append(time.perf_counter() - start)
        return rate

    candidates = {"jax_step": lambda: jax_steps_per_second(bare, period, rng)}
    candidates.update({compiled: (lambda compiled=compiled: run(compiled)) for compiled in compile_modes})
    results = interleaved(candidates, repeats)
    rows = []
    for compiled in compile_modes:
        model, seen = models[compiled], totals[compiled]
        median, low, high = summary(results[compiled])
        ratio, ratio_low, ratio_high = summary([a / b for a, b in zip(results[compiled], results["jax_step"])])
        total = sum(times[compiled])
        parts = {name: seen[name] for name in ("env", "actions", "store", "train")}
        parts["loop"] = total - sum(parts.values())
        row = {
            "part": "paper",
            "n_agents": n_agents,
            "n_envs": n_envs,
            "mode": "learn_compiled" if compiled else "learn",
            "steps_per_s": round(median, 1),
            "min": round(low, 1),
            "max": round(high, 1),
            "ratio": round(ratio, 4),
            "ratio_min": round(ratio_low, 4),
            "ratio_max": round(ratio_high, 4),
            "repeats": repeats,
            "timed_steps": period * n_envs,
            "train_freq": period,
            "gradient_steps": model.gradient_steps,
            "env_kwargs": " ".join(f"{key}:{value}" for key, value in env_kwargs(n_agents).items()),
            "warm_up_seconds": round(seen["warm_up"], 1),
            "jax_step_steps_per_s": round(summary(results["jax_step"])[0], 1),
            **{f"share_{name}": round(value / total, 4) for name, value in parts.items()},
            "ms_per_gradient_step": round(1e3 * parts["train"] / (repeats * model.gradient_steps), 2),
        }
        rows.append(row)
        if verbose:
            shares = ", ".join(f"{name} {100 * value / total:.1f}%" for name, value in parts.items())
            print(
                f"N={n_agents:3d} x {n_envs:5d} learn{' compiled' if compiled else ''} (train_freq {period}, "
                f"gradient_steps {model.gradient_steps}): {median:9.1f} env-steps/s / jax_step {ratio:.4f} "
                f"(min {ratio_low:.4f}, max {ratio_high:.4f}); {shares}; "
                f"{row['ms_per_gradient_step']:.1f} ms a gradient step",
                flush=True,
            )
    for model in models.values():
        model.env.close()
    bare.close()
    return rows


def learn_versus_mpe2(
    agents: Sequence[int], repeats: int, jax_envs: int = LEARN_ENVS, verbose: bool = True
) -> list[dict[str, Any]]:
    """``learn()`` env-steps/s on the jaxmarl backend (``jax_envs`` copies) and on mpe2 (one env), per N,
    interleaved, and their ratio per round."""
    rows = []
    for n_agents in agents:
        setups = {"learn_jaxmarl": ("jaxmarl", jax_envs), "learn_mpe2": ("mpe2", 1)}
        models = {name: learn_model(backend, n_agents, envs) for name, (backend, envs) in setups.items()}
        steps = {name: learn_steps(backend, n_agents, envs) for name, (backend, envs) in setups.items()}
        candidates = {name: (lambda m=models[name], s=steps[name]: collect_steps_per_second(m, s)) for name in models}
        results = interleaved(candidates, repeats)
        for name, (_, envs) in setups.items():
            median, low, high = summary(results[name])
            ratio, ratio_low, ratio_high = summary([a / b for a, b in zip(results[name], results["learn_mpe2"])])
            model = models[name]
            rows.append(
                {
                    "part": "learn",
                    "n_agents": n_agents,
                    "n_envs": envs,
                    "mode": name,
                    "steps_per_s": round(median, 1),
                    "min": round(low, 1),
                    "max": round(high, 1),
                    "ratio": round(ratio, 3),
                    "ratio_min": round(ratio_low, 3),
                    "ratio_max": round(ratio_high, 3),
                    "repeats": repeats,
                    "timed_steps": steps[name] * envs,
                    "train_freq": model.train_freq.frequency,
                    "gradient_steps": model.gradient_steps,
                    "env_kwargs": " ".join(
                        f"{key}:{value}" for key, value in env_kwargs(n_agents, bounded_from=12).items()
                    ),
                }
            )
            if verbose:
                print(
                    f"N={n_agents:3d} {name:14s} ({envs:3d} envs, train_freq {model.train_freq.frequency}, "
                    f"gradient_steps {model.gradient_steps}) {median:9.1f} env-steps/s (min {low:.1f}, max "
                    f"{high:.1f})  / mpe2 {ratio:.2f} (min {ratio_low:.2f}, max {ratio_high:.2f})",
                    flush=True,
                )
        for model in models.values():
            model.env.close()
    return rows


def plot(rows: Sequence[Mapping[str, Any]], path: str, machine: str) -> str:
    """Collection against the backend alone (env-steps/s and ratio per setting), and ``learn()`` per N: the panels
    of the parts ``rows`` hold."""
    settings = list(dict.fromkeys((r["n_agents"], r["n_envs"]) for r in rows if r["part"] == "collection"))
    learn = [r for r in rows if r["part"] == "learn"]
    figure, axes = new_figure(max(1, 2 * bool(settings) + bool(learn)), width=4.6)
    axes = list(np.atleast_1d(axes))
    if settings:
        _plot_collection(axes[:2], rows, settings)
    if learn:
        _plot_learn(axes[-1], learn)
    return save_figure(figure, path, machine)


def _plot_collection(axes, rows: Sequence[Mapping[str, Any]], settings: Sequence[tuple[int, int]]) -> None:
    styles = {"jax_step": "k", "vec_env": "C0", "collect_random": "C1", "collect_actor": "C2"}
    width = 0.8 / max(len(MODES), 1)
    for i, mode in enumerate(MODES):
        line = [
            next(
                (
                    r
                    for r in rows
                    if r["part"] == "collection" and r["mode"] == mode and (r["n_agents"], r["n_envs"]) == s
                ),
                None,
            )
            for s in settings
        ]
        xs = np.arange(len(settings)) + (i - (len(MODES) - 1) / 2) * width
        for ax, key, low, high in (
            (axes[0], "steps_per_s", "min", "max"),
            (axes[1], "ratio", "ratio_min", "ratio_max"),
        ):
            present = [(x, r) for x, r in zip(xs, line) if r is not None]
            if not present:
                continue
            values = [r[key] for _, r in present]
            errors = [[r[key] - r[low] for _, r in present], [r[high] - r[key] for _, r in present]]
            ax.bar([x for x, _ in present], values, width, yerr=errors, color=styles[mode], label=mode, capsize=2)
    labels = [f"N={n} x {e}" for n, e in settings]
    for ax in axes[:2]:
        ax.set_xticks(np.arange(len(settings)), labels)
    axes[0].set(yscale="log", ylabel="env-steps / s (median, min-max)")
    axes[0].set_title("collection on the jaxmarl backend", fontsize=9)
    axes[1].axhline(GOAL_RATIO, color="0.5", linestyle=":", label=f"goal {GOAL_RATIO}")
    axes[1].set(ylabel="ratio to jax_step (same round)", ylim=(0, 1.3))
    axes[1].set_title("collection / the backend stepping alone", fontsize=9)
    axes[0].legend(fontsize=7)
    axes[1].legend(fontsize=7)


def _plot_learn(ax, learn: Sequence[Mapping[str, Any]]) -> None:
    for name, color, label in (("learn_jaxmarl", "C3", "jaxmarl"), ("learn_mpe2", "C0", "mpe2")):
        mine = sorted((r for r in learn if r["mode"] == name), key=lambda r: r["n_agents"])
        if not mine:
            continue
        n = [r["n_agents"] for r in mine]
        ax.plot(
            n, [r["steps_per_s"] for r in mine], marker="o", color=color, label=f"{label} ({mine[0]['n_envs']} envs)"
        )
        ax.fill_between(n, [r["min"] for r in mine], [r["max"] for r in mine], color=color, alpha=0.2, lw=0)
    log_log(ax, [r["n_agents"] for r in learn])
    ax.legend(fontsize=7)
    ax.set(xlabel="N agents", ylabel="learn() env-steps / s")
    ax.set_title("learn(), one gradient step per 100 transitions", fontsize=9)


# the runtime figure -------------------------------------------------------------------------------------------


def memory_estimate(
    algo: str,
    n_agents: int,
    obs_dim: int,
    action_dim: int,
    k: int = 2,
    batch_size: int = 1024,
    hidden: Sequence[int] = (64, 64),
    buffer_size: int = PAPER_BUFFER,
) -> dict[str, int]:
    """Bytes a model of ``n_agents`` would take, by part: ``buffer`` (``buffer_size`` transitions, as
    ``NeighborReplayBuffer.bytes_per_transition`` counts them, with the index sets of MADDPG-K), ``networks``
    (every actor and critic, float32, with targets, gradients and Adam's two moments: 5 copies) and ``update``
    (one batch's critic inputs, each counted 4 times: online, target, the actor step's and a gradient; MADDPG's
    joint input is one ``batch x n (obs + action)`` for all its critics, MADDPG-K's a gathered one per agent;
    and the hidden activations of every critic)."""
    from sb3_maddpgk.common.neighbors import index_dtype

    width = n_agents if algo == "maddpg" else min(k, n_agents - 1) + 1
    index_bytes = 0 if algo == "maddpg" else 2 * n_agents * width * index_dtype(n_agents).itemsize
    per_transition = 4 * (2 * n_agents * obs_dim + n_agents * action_dim + 2 * n_agents) + index_bytes
    critic_in = width * (obs_dim + action_dim)

    def mlp(inputs: int, outputs: int) -> int:
        sizes = [inputs, *hidden, outputs]
        return sum(a * b + b for a, b in zip(sizes[:-1], sizes[1:]))

    weights = n_agents * (mlp(critic_in, 1) + mlp(obs_dim, action_dim))
    return {
        "buffer": buffer_size * per_transition,
        "networks": 5 * 4 * weights,
        "update": 4 * 4 * batch_size * (critic_in * (1 if algo == "maddpg" else n_agents) + n_agents * sum(hidden)),
    }


def runtime_model(algo: str, n_agents: int, seed: int = 0):
    """``algo`` with the zoo's hyperparameters on one copy of the jaxmarl backend, bounded observations, and
    ``learning_starts=100`` (one update period; the batch is drawn with replacement from what is stored)."""
    from wrappers import make_jaxmarl_env
    from zoo.algos import create_model
    from zoo.config import load_hyperparams

    kwargs = env_kwargs(n_agents)
    hyperparams = load_hyperparams(algo, ENV_ID, kwargs)
    hyperparams["env_kwargs"] = {**hyperparams.get("env_kwargs", {}), **kwargs}
    hyperparams.update(learning_starts=hyperparams["train_freq"], action_noise=None)
    env = make_jaxmarl_env(ENV_ID, n_envs=1, seed=seed, **hyperparams["env_kwargs"])
    return create_model(algo, env, hyperparams, seed=seed)


def runtime_episodes(n_agents: int) -> int:
    """Episodes timed per round: ``zoo.benchmark.runtime``'s ``max(4, 160 // n)``."""
    return max(4, 160 // n_agents)


def _skip_reason(
    algo: str,
    n: int,
    spaces: tuple[int, int],
    done: Sequence[Mapping[str, Any]],
    repeats: int,
    max_seconds: float,
    reserved: int,
) -> str | None:
    from sb3_maddpgk.common.memory import available_memory, format_bytes

    estimate = memory_estimate(algo, n, *spaces)
    need = sum(estimate.values())
    available = available_memory() - reserved
    if need > available:
        parts = ", ".join(f"{name} {format_bytes(b)}" for name, b in estimate.items())
        return f"memory: needs about {format_bytes(need)} ({parts}), {format_bytes(available)} available"
    measured = [
        (r["n_agents"], r["seconds_per_100_episodes"])
        for r in done
        if r["algo"] == algo and r.get("seconds_per_100_episodes")
    ]
    if len(measured) >= 2:
        slope = loglog_slope([m[0] for m in measured], [m[1] for m in measured])
        last_n, last_s = measured[-1]
        per_100 = last_s * (n / last_n) ** max(slope, 1.0)
        # a round is runtime_episodes(n) episodes; the warm-up about two more rounds' worth
        seconds = per_100 * runtime_episodes(n) / 100 * (repeats + 2)
        if seconds > max_seconds:
            return (
                f"time: about {per_100:.0f} s per 100 episodes by the slope {slope:.2f} of n <= {last_n}, "
                f"{seconds:.0f} s for its rounds > {max_seconds:.0f} s"
            )
    return None


def runtime(
    agents: Sequence[int],
    repeats: int,
    max_seconds: float = 900.0,
    verbose: bool = True,
    episodes: int | None = None,
) -> list[dict]:
    """Seconds per 100 training episodes at each n on the jaxmarl backend: MADDPG-K, MADDPG and the backend alone,
    ``runtime_episodes(n)`` episodes per round, interleaved; a model that would not fit (memory, or
    ``max_seconds`` for its warm-up and rounds) is a row with its ``skipped`` reason instead. ``episodes``: the
    episodes timed per round at every n (default :func:`runtime_episodes`)."""
    from sb3_maddpgk.common.memory import format_bytes
    from wrappers import make_jaxmarl_env
    from zoo.benchmark.runtime import print_row, timed_rows

    rows: list[dict] = []
    for n in agents:
        episodes_timed = episodes or runtime_episodes(n)
        steps = episodes_timed * MAX_CYCLES
        probe = make_jaxmarl_env(ENV_ID, n_envs=1, seed=0, **env_kwargs(n))
        spaces = (probe.agent_groups.obs_max, probe.agent_groups.action_max)
        models, reserved = {}, 0
        for algo in RUNTIME_ALGOS:
            reason = _skip_reason(algo, n, spaces, rows, repeats, max_seconds, reserved)
            if reason is not None:
                rows.append(
                    {
                        "n_agents": n,
                        "algo": algo,
                        "skipped": reason,
                        "repeats": repeats,
                        "episodes_timed": episodes_timed,
                    }
                )
                if verbose:
                    print(f"n={n:3d} {algo:8s} skipped: {reason}", flush=True)
                continue
            reserved += sum(memory_estimate(algo, n, *spaces).values())
            models[algo] = runtime_model(algo, n)
        for model in models.values():
            model.learn(2 * model.learning_starts)

        probe.reset()
        rng = np.random.default_rng(0)
        alone = {"jaxmarl": lambda v=probe, s=steps, r=rng: s / jax_steps_per_second(v, s, r)}

        for row in timed_rows(n, models, alone, episodes_timed, repeats):
            estimate = memory_estimate(row["algo"], n, *spaces) if row["algo"] in models else {}
            rows.append({**row, "memory_estimate": format_bytes(sum(estimate.values())) if estimate else ""})
            if verbose:
                print_row(row)
        for model in models.values():
            model.env.close()
        probe.close()
    return rows


RUNTIME_LABELS = {"maddpgk": "MADDPG-K (k=2)", "maddpg": "MADDPG", "jaxmarl": "jaxmarl alone (random actions)"}


def plot_runtime(rows: Sequence[Mapping[str, Any]], path: str, machine: str) -> str:
    figure, ax = new_figure(1, width=6.5, height=4.6)
    notes = []
    for i, algo in enumerate(RUNTIME_LABELS):
        mine = sorted(
            (r for r in rows if r["algo"] == algo and r.get("seconds_per_100_episodes")), key=lambda r: r["n_agents"]
        )
        skipped = [r for r in rows if r["algo"] == algo and r.get("skipped")]
        if skipped:
            first = min(skipped, key=lambda r: r["n_agents"])
            notes.append(f"{RUNTIME_LABELS[algo]} not run from n={first['n_agents']}: {first['skipped']}")
        if not mine:
            continue
        n = [r["n_agents"] for r in mine]
        seconds = [r["seconds_per_100_episodes"] for r in mine]
        slope = f", slope {loglog_slope(n, seconds):.2f}" if len(mine) > 1 else ""
        stop = f", not run from n={min(r['n_agents'] for r in skipped)}" if skipped else ""
        ax.plot(n, seconds, marker="o", color=f"C{i}", label=f"{RUNTIME_LABELS[algo]}{slope}{stop}")
        ax.fill_between(n, [r["min"] for r in mine], [r["max"] for r in mine], color=f"C{i}", alpha=0.2, lw=0)
        for r in skipped:
            ax.axvline(r["n_agents"], color=f"C{i}", linestyle=":", alpha=0.6)
    log_log(ax, [r["n_agents"] for r in rows])
    ax.set_xlabel("number of agents n (bounded observations: 2 agents, 3 landmarks)")
    ax.set_ylabel("seconds per 100 training episodes")
    ax.set_title("Runtime scaling on the jaxmarl backend, simple_spread", fontsize=10)
    ax.legend(fontsize=7)
    if notes:
        ax.text(0.99, 0.01, "\n".join(notes), transform=ax.transAxes, ha="right", va="bottom", fontsize=6)
    return save_figure(figure, path, machine)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--parts",
        nargs="+",
        choices=("collection", "learn", "runtime", "paper"),
        default=["collection", "learn", "runtime"],
        help="paper: learn() at the paper's update ratio against the backend alone, at --settings (writes OUT_paper)",
    )
    parser.add_argument("--compile", choices=["off", "on", "both"], default="both", help="of the paper part's update")
    parser.add_argument("--repeats", type=int, default=5, help="rounds of the collection part")
    parser.add_argument("--settings", type=parse_setting, nargs="+", default=SETTINGS, help="N x copies, e.g. 3x1024")
    parser.add_argument("--steps", type=int, default=None, help="vec-env steps per collection round")
    parser.add_argument("--k", type=int, default=2)
    parser.add_argument("--learn-agents", type=int, nargs="+", default=LEARN_AGENTS)
    parser.add_argument("--learn-envs", type=int, default=LEARN_ENVS, help="copies of the jaxmarl learn() runs")
    parser.add_argument("--learn-repeats", type=int, default=3)
    parser.add_argument("--runtime-agents", type=int, nargs="+", default=RUNTIME_AGENTS)
    parser.add_argument("--runtime-repeats", type=int, default=3)
    parser.add_argument("--runtime-episodes", type=int, default=None, help="episodes per round (max(4, 160 // n))")
    parser.add_argument(
        "--max-seconds", type=float, default=900.0, help="a runtime model's budget (warm-up and rounds)"
    )
    parser.add_argument("--out", default=f"{BENCHMARK_DIR}/jaxmarl", help="writes OUT.csv/png and OUT_runtime.csv/png")
    args = parser.parse_args(argv)
    for name in ("repeats", "learn_repeats", "runtime_repeats", "learn_envs"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1")
    set_single_thread()
    machine = machine_line()
    print(machine, flush=True)
    out = args.out.removesuffix(".csv")
    rows: list[dict] = []
    if "collection" in args.parts:
        rows += collection(args.settings, args.repeats, k=args.k, steps=args.steps)
        for row in rows:
            if row.get("goal"):
                print(
                    f"goal at N={row['n_agents']} x {row['n_envs']}: collection / jax_step "
                    f"{row['ratio']:.2f} {row['goal']}"
                )
    if "learn" in args.parts:
        rows += learn_versus_mpe2(args.learn_agents, args.learn_repeats, jax_envs=args.learn_envs)
    if rows:
        write_csv(f"{out}.csv", rows)
        plot(rows, f"{out}.png", machine)
        print(f"wrote {out}.csv and {out}.png")
    if "paper" in args.parts:
        modes = {"off": (False,), "on": (True,), "both": (False, True)}[args.compile]
        paper_rows = paper_ratio(args.settings, args.repeats, modes)
        write_csv(f"{out}_paper.csv", paper_rows)
        print(f"wrote {out}_paper.csv")
    if "runtime" in args.parts:
        runtime_rows = runtime(
            args.runtime_agents, args.runtime_repeats, max_seconds=args.max_seconds, episodes=args.runtime_episodes
        )
        write_csv(f"{out}_runtime.csv", runtime_rows)
        plot_runtime(runtime_rows, f"{out}_runtime.png", machine)
        by = {(r["n_agents"], r["algo"]): r.get("seconds_per_100_episodes") for r in runtime_rows}
        for n in dict.fromkeys(r["n_agents"] for r in runtime_rows):
            if by.get((n, "maddpgk")) and by.get((n, "maddpg")):
                print(f"n={n:3d} MADDPG-K / MADDPG time {by[n, 'maddpgk'] / by[n, 'maddpg']:.2f}")
        print(f"wrote {out}_runtime.csv and {out}_runtime.png")


if __name__ == "__main__":
    main()
