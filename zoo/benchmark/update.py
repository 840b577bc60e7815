"""One update of all agents, MADDPG-K against MADDPG, beside its FLOP bound.

    python -m zoo.benchmark update --repeats 5

One update is ``model.train(gradient_steps=1, batch_size=1024)``: a batch drawn from the replay buffer,
the targets through the target actors and critics, one critic step and one actor step of every agent,
the soft target updates. The buffer is filled with random transitions (the cost of an update does not
depend on what the numbers are), so no environment is stepped. simple_spread, 64x64 networks, k=2,
one thread, MADDPG-K and MADDPG interleaved round by round at each n.

The FLOP bound is the time the update's matrix multiplications alone would take: every layer the
update runs, forward and backward, counted as the batched matmul it is (``[m, B, in] x [m, in, out]``
forward, ``[m, in, B] x [m, B, out]`` for a weight gradient, ``[m, B, out] x [m, out, in]`` for an input
gradient), each timed by itself at its own shape in the same run. Only the gradients an update needs
are counted: the critic step needs no gradient of its input, and the actor step needs, of the critic,
only the gradient of the agent's own action (the first layer's rows of the action, not of the whole
input) and none of the critic's weights. ``measured / bound`` is how far the update is from what its
arithmetic allows; the ratio of the two methods' multiply-adds is what identical networks allow for
their ratio of speeds.

Observations are the full ones (``--obs full``: an agent sees every other agent and landmark, so its
width grows with n) or bounded (``--obs bounded``: mpe2's ``num_agent_neighbors=4,
num_landmark_neighbors=4``, a width that does not grow).
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from zoo.benchmark.common import (
    BENCHMARK_DIR,
    check_device,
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

ALGOS = {"maddpgk": 2, "maddpg": None}
COMPILE_MODES = {"off": (False,), "on": (True,), "both": (False, True)}
LABELS = {"maddpgk": "MADDPG-K (k=2)", "maddpg": "MADDPG"}
OBS_KWARGS = {"full": {}, "bounded": {"num_agent_neighbors": 4, "num_landmark_neighbors": 4}}
# MADDPG's critic input at n=96 with full observations is 55,776 wide: one update needs tens of GB.
MADDPG_FULL_MAX = 48
GOALS = {
    "full_bound_n3": 2.0,  # MADDPG-K measured / bound at n=3 (the paper's settings), full observations
    "full_speedup_n48": 10.0,  # MADDPG / MADDPG-K time at n=48, full observations
    "full_bound_n48": 1.5,  # MADDPG-K measured / bound at n=48, full observations
    "bounded_slope": 1.15,  # log-log slope of MADDPG-K's time against n, bounded observations
    "bounded_vs_flops": 1.3,  # MADDPG-K/MADDPG speed ratio within this factor of their FLOP ratio
}


@dataclass(frozen=True)
class Matmul:
    """One batched matmul ``[members, rows, inner] x [members, inner, cols]`` and how often an update runs it."""

    members: int
    rows: int
    inner: int
    cols: int
    count: int = 1

    @property
    def shape(self) -> tuple[int, int, int, int]:
        return self.members, self.rows, self.inner, self.cols

    @property
    def macs(self) -> int:
        return self.count * self.members * self.rows * self.inner * self.cols


def _layers(mlp) -> list[tuple[int, int, int]]:
    """(stored members, in, out) of each ``BatchedLinear`` of a ``BatchedMLP``."""
    return [tuple(layer.weight.shape) for layer in mlp.net if hasattr(layer, "weight")]


def _network_matmuls(mlp, members: int, batch: int, forward: int, weight_grads: bool, input_grads: int | None):
    """The matmuls of one batched MLP run ``forward`` times, with its weight gradients once if asked, and the
    gradient of its input down to the first layer, whose input gradient covers only ``input_grads`` columns
    (None: no input gradient at all; weight gradients then still flow through the layers above the first)."""
    out = []
    layers = _layers(mlp)
    for i, (stored, w_in, w_out) in enumerate(layers):
        rows = batch * members // stored  # shared weights fold the members into the batch
        if forward:
            out.append(Matmul(stored, rows, w_in, w_out, forward))
        if weight_grads:
            out.append(Matmul(stored, w_in, rows, w_out))
        needs_input_grad = i > 0 and (weight_grads or input_grads is not None)
        if needs_input_grad:
            out.append(Matmul(stored, rows, w_out, w_in))
        elif i == 0 and input_grads is not None:
            out.append(Matmul(stored, rows, w_out, input_grads))
    return out


def update_matmuls(policy, batch: int) -> list[Matmul]:
    """Every matmul one update of all agents needs (see the module's docstring)."""
    out: list[Matmul] = []
    for group in policy.agent_groups:
        name, m = group.name, group.size
        actor, critic = policy.actors[name].mlp, policy.critics[name].mlp
        out += _network_matmuls(policy.actor_targets[name].mlp, m, batch, 1, False, None)  # next actions
        out += _network_matmuls(policy.critic_targets[name].mlp, m, batch, 1, False, None)  # target Q
        out += _network_matmuls(critic, m, batch, 1, True, None)  # critic step
        out += _network_matmuls(actor, m, batch, 1, True, None)  # actor step: the actor ...
        out += _network_matmuls(critic, m, batch, 1, False, group.action_dim)  # ... through its critic
    return out


def _merged(matmuls: list[Matmul]) -> dict[tuple[int, int, int, int], int]:
    counts: dict[tuple[int, int, int, int], int] = {}
    for mm in matmuls:
        counts[mm.shape] = counts.get(mm.shape, 0) + mm.count
    return counts


def synchronize(device) -> None:
    """Wait for the device's queued work (CUDA runs asynchronously); nothing to do on the CPU."""
    import torch as th

    if th.device(device).type == "cuda":
        th.cuda.synchronize(device)


def time_matmul(shape: tuple[int, int, int, int], min_seconds: float = 0.02, repeats: int = 1, device="cpu") -> float:
    """Median seconds of one ``th.bmm`` at ``shape``, each repetition looped to at least ``min_seconds``."""
    import torch as th

    members, rows, inner, cols = shape
    a = th.randn(members, rows, inner, device=device)
    b = th.randn(members, inner, cols, device=device)
    out = th.empty(members, rows, cols, device=device)
    th.bmm(a, b, out=out)
    synchronize(device)
    times = []
    for _ in range(repeats):
        loops, start = 0, time.perf_counter()
        while True:
            th.bmm(a, b, out=out)
            loops += 1
            synchronize(device)
            elapsed = time.perf_counter() - start
            if elapsed >= min_seconds:
                break
        times.append(elapsed / loops)
    return statistics.median(times)


def flop_bound(policy, batch: int) -> tuple[float, int]:
    """Seconds the update's matmuls take alone (each shape timed now) and their multiply-adds."""
    matmuls = update_matmuls(policy, batch)
    seconds = sum(count * time_matmul(shape, device=policy.device) for shape, count in _merged(matmuls).items())
    return seconds, sum(mm.macs for mm in matmuls)


def filled_model(algo: str, n: int, obs: str, batch: int, seed: int = 0, device: str = "cpu", compile: bool = False):
    """A model on simple_spread with ``n`` agents whose replay buffer holds ``batch`` random transitions."""
    from stable_baselines3.common.logger import configure

    from sb3_maddpgk import MADDPGK
    from wrappers import make_mpe_env

    env = make_mpe_env("simple_spread_v4", N=n, seed=seed, **OBS_KWARGS[obs])
    model = MADDPGK(
        "MlpPolicy", env, k=ALGOS[algo], buffer_size=batch, batch_size=batch, seed=seed, device=device, compile=compile
    )
    model.set_logger(configure(None, []))
    rng = np.random.default_rng(seed)
    groups = model.agent_groups
    buffer = model.replay_buffer
    for _ in range(batch):
        actions = rng.integers(0, groups.action_max, size=(1, n))
        neighbors = [model.search(rng.uniform(-1, 1, size=(1, n, 2))) for _ in range(2)]
        if buffer.neighbor_width is None:
            neighbors = [None, None]
        buffer.add(
            rng.standard_normal((1, n, groups.obs_max), dtype=np.float32),
            rng.standard_normal((1, n, groups.obs_max), dtype=np.float32),
            actions,
            rng.standard_normal((1, n), dtype=np.float32),
            np.zeros((1, n), dtype=bool),
            np.zeros((1, n), dtype=bool),
            *neighbors,
        )
    env.close()
    return model


def timed_update(model, batch: int) -> float:
    synchronize(model.device)
    start = time.perf_counter()
    model.train(gradient_steps=1, batch_size=batch)
    synchronize(model.device)
    return time.perf_counter() - start


def measure(
    obs: str,
    sizes: list[int],
    repeats: int,
    batch: int,
    algos: list[str],
    device: str = "cpu",
    compile_modes: tuple[bool, ...] = (False,),
) -> Iterator[dict]:
    """One row per (n, algo, compiled): update seconds (median, min, max), the FLOP bound, the multiply-adds, and
    the seconds the first update took (for a compiled model, its compilation).

    Each round times every model's update and then its bound, so that measured / bound is taken within a
    round, under the same load.
    """
    for n in sizes:
        models, first = {}, {}
        for algo in algos:
            if algo == "maddpg" and obs == "full" and n > MADDPG_FULL_MAX:
                continue
            for compiled in compile_modes:
                key = (algo, compiled)
                models[key] = filled_model(algo, n, obs, batch, device=device, compile=compiled)
                first[key] = timed_update(models[key], batch)  # warm-up: compiles
        candidates = {}
        for key, model in models.items():
            candidates[key] = lambda model=model: timed_update(model, batch)
            candidates[(*key, "bound")] = lambda model=model: flop_bound(model.policy, batch)[0]
        results = interleaved(candidates, repeats)
        for (algo, compiled), model in models.items():
            key = (algo, compiled)
            macs = sum(mm.macs for mm in update_matmuls(model.policy, batch))
            median, low, high = summary(results[key])
            bound = statistics.median(results[(*key, "bound")])
            ratio = statistics.median(t / b for t, b in zip(results[key], results[(*key, "bound")], strict=True))
            row = {
                "device": str(model.device),
                "obs": obs,
                "n_agents": n,
                "algo": algo,
                "compiled": compiled,
                "first_update_seconds": first[key],
                "critic_input": model.policy.critic_input_dims[model.agent_groups.names[0]],
                "seconds": median,
                "min": low,
                "max": high,
                "bound_seconds": bound,
                "measured_over_bound": ratio,
                "gmacs": macs / 1e9,
            }
            print(
                f"{obs:7s} n={n:3d} {algo:8s} {'compiled' if compiled else 'eager':8s} input {row['critic_input']:6d} "
                f"{median * 1e3:9.1f} ms (min {low * 1e3:.1f}, max {high * 1e3:.1f})  bound {bound * 1e3:9.1f} ms  "
                f"measured/bound {ratio:5.2f}  {macs / 1e9:7.2f} GMAC  first update {first[key]:.1f} s",
                flush=True,
            )
            yield row
        del models


def _verdict(passed: bool) -> str:
    return "PASS" if passed else "FAIL"


def comparisons(rows: list[dict]) -> list[str]:
    """The ratios and slopes the goals are judged on, as printable lines (eager and compiled updates apart)."""
    lines = []
    for compiled in dict.fromkeys(bool(row.get("compiled", False)) for row in rows):
        kind = "compiled" if compiled else "eager"
        for obs in dict.fromkeys(row["obs"] for row in rows):
            mine = [row for row in rows if row["obs"] == obs and bool(row.get("compiled", False)) == compiled]
            lines += [f"{kind} {line}" for line in _comparisons(obs, mine)]
    return lines


def _comparisons(obs: str, mine: list[dict]) -> list[str]:
    lines = []
    by = {(row["n_agents"], row["algo"]): row for row in mine}
    for algo in ALGOS:
        curve = sorted((row["n_agents"], row["seconds"]) for row in mine if row["algo"] == algo)
        if len(curve) >= 2:
            slope = loglog_slope(*zip(*curve))
            line = f"{obs}: {LABELS[algo]} log-log slope {slope:.2f} over n={curve[0][0]}..{curve[-1][0]}"
            if obs == "bounded" and algo == "maddpgk":
                line += f" goal <= {GOALS['bounded_slope']}: {_verdict(slope <= GOALS['bounded_slope'])}"
            lines.append(line)
    for n in sorted({row["n_agents"] for row in mine}):
        k, full = by.get((n, "maddpgk")), by.get((n, "maddpg"))
        if k is not None and obs == "full" and n == 3:
            over = k["measured_over_bound"]
            lines.append(
                f"{obs}: n=  3 MADDPG-K measured/bound {over:.2f}, goal <= {GOALS['full_bound_n3']}: "
                + _verdict(over <= GOALS["full_bound_n3"])
            )
        if k is None or full is None:
            continue
        speedup, flops = full["seconds"] / k["seconds"], full["gmacs"] / k["gmacs"]
        line = (
            f"{obs}: n={n:3d} MADDPG / MADDPG-K time {speedup:5.2f}x, multiply-adds {flops:5.2f}x "
            f"(speed ratio / FLOP ratio {speedup / flops:.2f})"
        )
        if obs == "full" and n == 48:
            over = k["measured_over_bound"]
            line += f"; goal >= {GOALS['full_speedup_n48']}x: {_verdict(speedup >= GOALS['full_speedup_n48'])}"
            line += f"; MADDPG-K measured/bound {over:.2f}, goal <= {GOALS['full_bound_n48']}: "
            line += _verdict(over <= GOALS["full_bound_n48"])
        if obs == "bounded":
            within = max(speedup / flops, flops / speedup) <= GOALS["bounded_vs_flops"]
            line += f"; goal within {GOALS['bounded_vs_flops']}x of the FLOP ratio: {_verdict(within)}"
        lines.append(line)
    return lines


def plot(rows: list[dict], path: str, machine: str) -> None:
    observations = list(dict.fromkeys(row["obs"] for row in rows))
    figure, axes = new_figure(len(observations))
    axes = np.atleast_1d(axes)
    for ax, obs in zip(axes, observations, strict=True):
        for i, algo in enumerate(ALGOS):
            color, label = f"C{i}", LABELS[algo]
            bound_rows: list[dict] = []
            for compiled in (False, True):
                mine = [
                    row
                    for row in rows
                    if row["obs"] == obs and row["algo"] == algo and bool(row.get("compiled", False)) == compiled
                ]
                mine.sort(key=lambda row: row["n_agents"])
                if not mine:
                    continue
                bound_rows = mine
                n = [row["n_agents"] for row in mine]
                kind = "compiled" if compiled else "eager"
                style = {"marker": "o", "color": color, "ls": "-" if compiled else ":"}
                ax.plot(n, [row["seconds"] for row in mine], **style, label=f"{label}, {kind}")
                ax.fill_between(n, [r["min"] for r in mine], [r["max"] for r in mine], color=color, alpha=0.15, lw=0)
            if bound_rows:
                n = [row["n_agents"] for row in bound_rows]
                ax.plot(
                    n, [row["bound_seconds"] for row in bound_rows], ls="--", color=color, label=f"{label}: FLOP bound"
                )
        log_log(ax, [row["n_agents"] for row in rows if row["obs"] == obs])
        ax.set_xlabel("number of agents n")
        ax.set_ylabel("seconds per update of all agents (batch 1024)")
        ax.set_title(f"One update, {obs} observations")
        ax.legend(fontsize="small")
    save_figure(figure, path, machine)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--obs", nargs="+", choices=list(OBS_KWARGS), default=list(OBS_KWARGS))
    parser.add_argument("--agents", type=int, nargs="+", default=[3, 6, 12, 24, 48, 96])
    parser.add_argument("--algos", nargs="+", choices=list(ALGOS), default=list(ALGOS))
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--batch-size", type=int, default=1024)
    parser.add_argument("--device", default="cpu", help='torch device of the networks and the buffer ("cuda")')
    parser.add_argument(
        "--compile",
        choices=["off", "on", "both"],
        default="both",
        help="time the eager update, the compiled one (compile=True), or both side by side",
    )
    parser.add_argument("--out", default=f"{BENCHMARK_DIR}/update", help="writes OUT.csv and OUT.png")
    args = parser.parse_args(argv)
    check_device(parser, args.device)
    for name in ("repeats", "batch_size"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if min(args.agents) < 2:
        parser.error(f"--agents must all be >= 2, got {args.agents}")
    set_single_thread()
    machine = machine_line()
    print(machine)
    rows = [
        row
        for obs in args.obs
        for row in measure(
            obs, args.agents, args.repeats, args.batch_size, args.algos, args.device, COMPILE_MODES[args.compile]
        )
    ]
    for line in comparisons(rows):
        print(line)
    write_csv(f"{args.out}.csv", rows)
    plot(rows, f"{args.out}.png", machine)
    print(f"wrote {args.out}.csv and {args.out}.png")


if __name__ == "__main__":
    main()
