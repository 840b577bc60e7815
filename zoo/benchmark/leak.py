"""Memory over a long run: the process's resident set size (RSS) while MADDPG-K trains for a million steps.

    python -m zoo.benchmark leak                               # 1M steps, a sample every 50k
    python -m zoo.benchmark leak --steps 3000 --every 500 --hyperparams buffer_size:1000 learning_starts:200

MADDPG-K on simple_spread N=3 with the zoo's hyperparameters for it (``zoo/hyperparams/maddpgk.yml``, one env,
buffer 100k), and around it what a zoo run has and where leaks usually hide: TensorBoard logging, the zoo's
``EvalCallback`` (deterministic episodes on a held-out env, ``evaluations.npz``) and a periodic ``model.save``,
all into a temporary folder removed at the end.

An SB3 callback samples the RSS at the start of training, each time the step count passes a multiple of
``--every`` (at the end of that rollout, once its transitions are stored) and at the end, after a garbage
collection, so that only what is still referenced counts. Beside it, each row holds the replay buffer's
preallocated bytes (its arrays' ``nbytes``) and the share of them written so far: ``np.zeros`` maps pages
lazily, so RSS climbs while the buffer fills and the flat region starts once it holds ``buffer_size``
transitions. The verdict is on the least-squares slope of RSS over the samples from that point on, in MiB per
100k steps (the slope over all samples, buffer filling included, is printed beside it). The exit status is 1
when ``|slope| >= --threshold``.

Writes ``docs/benchmarks/leak.csv`` (one row per sample) and ``leak.png``: RSS against steps with the RSS the
buffer's writes alone would give, and RSS less the written buffer bytes.
"""

from __future__ import annotations

import argparse
import gc
import os
import sys
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

from stable_baselines3.common.callbacks import BaseCallback, EveryNTimesteps

from wrappers import make_mpe_env
from zoo.algos import create_model
from zoo.benchmark.common import (
    BENCHMARK_DIR,
    least_squares_slope,
    machine_line,
    new_figure,
    save_figure,
    set_single_thread,
)
from zoo.callbacks import EvalCallback, StepSchedule
from zoo.config import load_hyperparams, split_hyperparams
from zoo.experiment import make_eval_env
from zoo.tables import markdown_table, write_csv

ALGO = "maddpgk"
ENV_ID = "simple_spread_v4"
ENV_KWARGS = {"N": 3}

THRESHOLD = 1.0
"""Largest ``|slope|`` of RSS after the buffer filled, in MiB per 100k steps, that counts as flat: about 10 bytes a
step, a quarter of what keeping one Python float a step would take (about 40 bytes with its list slot)."""

MIB = 1 << 20
PER = 100_000
"""Slopes are given in MiB per this many steps."""


def rss_reader() -> tuple[str, Callable[[], int]]:
    """How this process's resident set size is read here, and a function returning it in bytes.

    Linux: ``/proc/self/statm`` (resident pages times the page size), no dependency. Elsewhere psutil's
    ``memory_info().rss`` where psutil is installed, else ``resource``'s ``ru_maxrss``: the *peak* RSS, which shows
    growth but never a fall (bytes on macOS, kilobytes elsewhere).

    :raises SystemExit: where none of the three is available (Windows without psutil)
    """
    if os.path.exists("/proc/self/statm"):
        page = os.sysconf("SC_PAGE_SIZE")

        def statm() -> int:
            with open("/proc/self/statm") as f:
                return int(f.read().split()[1]) * page

        return "/proc/self/statm", statm
    try:
        import psutil
    except ImportError:
        pass
    else:
        process = psutil.Process()
        return "psutil", lambda: int(process.memory_info().rss)
    try:
        import resource
    except ImportError:
        raise SystemExit(
            "python -m zoo.benchmark leak reads the RSS from /proc/self/statm, psutil or resource; "
            "none is available here: pip install psutil"
        ) from None
    unit = 1 if sys.platform == "darwin" else 1024
    print("no /proc/self/statm and no psutil: sampling the peak RSS (ru_maxrss), which never falls")
    return "ru_maxrss (peak)", lambda: resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * unit


class MemorySampler(BaseCallback):
    """One row per sample in :attr:`rows`: at the start of training, at the end of each rollout in which the step
    count passes a multiple of ``every``, and at the end of training.

    A row: ``steps``, ``seconds`` since the start, ``rss_mib`` after ``gc.collect()``, the replay buffer's
    preallocated ``buffer_mib`` and written ``buffer_written_mib`` (its share of transitions stored), ``buffer_full``,
    and ``rss_minus_buffer_mib`` (RSS less the written buffer bytes).

    :param every: steps between samples (of all env copies together)
    :param read_rss: returns the RSS in bytes (:func:`rss_reader`)
    """

    def __init__(self, every: int, read_rss: Callable[[], int], verbose: int = 0):
        super().__init__(verbose)
        self.schedule = StepSchedule(every)
        self.read_rss = read_rss
        self.rows: list[dict] = []
        self.start = 0.0

    def _on_training_start(self) -> None:
        self.start = time.perf_counter()
        self.schedule.start(self.num_timesteps)
        self.sample()

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        # Here rather than in _on_step: SB3 calls _on_step before it stores the step's transition.
        if self.schedule.due(self.num_timesteps):
            self.sample()

    def _on_training_end(self) -> None:
        if self.rows[-1]["steps"] != self.num_timesteps:
            self.sample()

    def sample(self) -> dict:
        seconds = time.perf_counter() - self.start
        gc.collect()
        rss = self.read_rss()
        buffer = self.model.replay_buffer
        capacity = buffer.buffer_size * buffer.n_envs
        stored = buffer.size() * buffer.n_envs
        written = buffer.nbytes * stored / capacity
        row = {
            "steps": self.num_timesteps,
            "seconds": seconds,
            "rss_mib": rss / MIB,
            "buffer_mib": buffer.nbytes / MIB,
            "buffer_written_mib": written / MIB,
            "buffer_full": stored >= capacity,
            "rss_minus_buffer_mib": (rss - written) / MIB,
        }
        self.rows.append(row)
        if self.verbose >= 1:
            print(
                f"{row['steps']:>9,d} steps  {row['seconds']:7.0f} s  RSS {row['rss_mib']:7.1f} MiB  "
                f"buffer written {row['buffer_written_mib']:6.1f} of {row['buffer_mib']:.1f} MiB",
                flush=True,
            )
        return row


class SaveModel(BaseCallback):
    """``model.save(path)``, the same file each time: the child of SB3's ``EveryNTimesteps``."""

    def __init__(self, path: str | os.PathLike):
        super().__init__()
        self.path = Path(path)

    def _on_step(self) -> bool:
        self.model.save(self.path)
        return True


def slope_per_100k(steps: Sequence[float], rss_mib: Sequence[float]) -> float:
    """Least-squares slope of RSS (MiB) against steps, in MiB per 100k steps.

    :raises ValueError: fewer than two samples, or all at one step
    """
    return least_squares_slope(steps, rss_mib, name="slope_per_100k") * PER


def summarize(rows: Sequence[Mapping]) -> dict[str, float]:
    """RSS at the start, at the first sample with the buffer full and at the end (MiB), and the slopes of RSS in MiB
    per 100k steps over all samples and over those from the buffer's filling on.

    :raises ValueError: fewer than two samples with the buffer full
    """
    full = [row for row in rows if row["buffer_full"]]
    if len(full) < 2:
        raise ValueError(
            f"the RSS slope after the buffer filled needs two or more samples with the buffer full, got {len(full)} "
            f"of {len(rows)}"
        )
    return {
        "rss_start_mib": rows[0]["rss_mib"],
        "rss_full_mib": full[0]["rss_mib"],
        "rss_end_mib": rows[-1]["rss_mib"],
        "full_at_steps": full[0]["steps"],
        "slope_all": slope_per_100k([r["steps"] for r in rows], [r["rss_mib"] for r in rows]),
        "slope_full": slope_per_100k([r["steps"] for r in full], [r["rss_mib"] for r in full]),
    }


def verdict(slope: float, threshold: float = THRESHOLD) -> tuple[bool, str]:
    """Whether RSS is flat after the buffer filled (``|slope| < threshold``), and the line that says so."""
    flat = abs(slope) < threshold
    line = (
        f"RSS slope after the buffer filled: {slope:+.3f} MiB per 100k steps "
        f"(flat: |X| < {threshold:g}): {'PASS' if flat else 'FAIL'}"
    )
    return flat, line


def planned_samples(steps: int, every: int) -> list[int]:
    """The step counts at which :class:`MemorySampler` samples a run of ``steps`` steps with one env copy and
    rollouts that end on multiples of ``every``: 0, every, 2 every, ..., and ``steps``."""
    return sorted({*range(0, steps + 1, every), steps})


def train(hyperparams: Mapping, steps: int, every: int, eval_freq: int, eval_episodes: int, save_freq: int, seed: int):
    """Train MADDPG-K for ``steps`` steps with TensorBoard, evaluations and saves into a temporary folder.

    :return: the :class:`MemorySampler` rows
    """
    source, read_rss = rss_reader()
    print(f"RSS from {source}")
    zoo_params, _ = split_hyperparams(hyperparams)
    env_kwargs = dict(zoo_params.get("env_kwargs") or {})
    with tempfile.TemporaryDirectory(prefix="zoo-leak-") as folder:
        env = make_mpe_env(ENV_ID, n_envs=int(zoo_params.get("n_envs", 1)), seed=seed, **env_kwargs)
        eval_env = make_eval_env(ENV_ID, seed, env_kwargs)
        model = create_model(ALGO, env, hyperparams, seed=seed, tensorboard_log=folder, verbose=0, device="cpu")
        sampler = MemorySampler(every, read_rss, verbose=1)
        callbacks = [
            sampler,
            EvalCallback(eval_env, n_eval_episodes=eval_episodes, eval_freq=eval_freq, log_path=folder, verbose=0),
            EveryNTimesteps(save_freq, SaveModel(Path(folder) / "model.zip")),
        ]
        model.learn(steps, callback=callbacks, tb_log_name="leak")
        env.close()
        eval_env.close()
    return sampler.rows


def plot(rows: Sequence[Mapping], summary: Mapping, path: str, machine: str) -> str:
    """RSS against steps with the start's RSS plus the buffer's written bytes, the buffer-full line and the fit
    after it; and RSS less the written buffer bytes."""
    import numpy as np

    figure, (rss, rest) = new_figure(2)
    steps = np.array([row["steps"] for row in rows], float)
    thousands = steps / 1000
    rss_mib = np.array([row["rss_mib"] for row in rows])
    written = np.array([row["buffer_written_mib"] for row in rows])
    full = np.array([bool(row["buffer_full"]) for row in rows])
    rss.plot(thousands, rss_mib, "o-", ms=3, label="RSS")
    rss.plot(thousands, rows[0]["rss_mib"] + written, "--", label="RSS at start + buffer bytes written")
    fit = np.polyfit(steps[full], rss_mib[full], 1)
    rss.plot(
        thousands[full],
        np.polyval(fit, steps[full]),
        "-",
        lw=2,
        alpha=0.6,
        label=f"fit after the buffer filled: {summary['slope_full']:+.2f} MiB / 100k steps",
    )
    rest.plot(thousands, rss_mib - written, "o-", ms=3, color="C3")
    for ax in (rss, rest):
        ax.axvline(summary["full_at_steps"] / 1000, color="0.5", ls=":", label="buffer full")
        ax.set_xlabel("env steps (thousands)")
        ax.grid(alpha=0.3)
    rss.set_ylabel("MiB")
    rss.set_title(f"{ALGO} on {ENV_ID} N={ENV_KWARGS['N']}: resident set size", fontsize=9)
    rss.legend(fontsize=7)
    rest.set_ylabel("MiB")
    rest.set_title("RSS less the buffer bytes written", fontsize=9)
    rest.legend(fontsize=7)
    return save_figure(figure, path, machine)


def main(argv: list[str] | None = None) -> int:
    """Run the check; return 0 when RSS is flat after the buffer filled, 1 when it is not."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=1_000_000, help="training steps")
    parser.add_argument("--every", type=int, default=50_000, help="steps between RSS samples")
    parser.add_argument("--eval-freq", type=int, default=25_000, help="evaluate every this many steps")
    parser.add_argument("--eval-episodes", type=int, default=5, help="episodes per evaluation")
    parser.add_argument("--save-freq", type=int, default=25_000, help="model.save every this many steps")
    parser.add_argument(
        "--threshold", type=float, default=THRESHOLD, help="largest |slope| that is flat, MiB per 100k steps"
    )
    parser.add_argument(
        "--hyperparams", nargs="+", action="extend", default=[], metavar="K:V", help="overrides, e.g. buffer_size:1000"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=os.path.join(BENCHMARK_DIR, "leak"), help="writes OUT.csv and OUT.png")
    args = parser.parse_args(argv)
    for name in ("steps", "every", "eval_freq", "eval_episodes", "save_freq"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be an integer >= 1, got {getattr(args, name)}")
    if not args.threshold > 0:
        parser.error(f"--threshold must be a number > 0 (MiB per 100k steps), got {args.threshold}")
    try:
        hyperparams = load_hyperparams(ALGO, ENV_ID, ENV_KWARGS, args.hyperparams)
    except (ValueError, TypeError) as error:
        parser.error(str(error))
    n_envs = int(hyperparams.get("n_envs", 1))
    capacity = max(hyperparams["buffer_size"] // n_envs, 1) * n_envs
    after_full = [s for s in planned_samples(args.steps, args.every) if s >= capacity]
    if len(after_full) < 2:
        parser.error(
            f"--steps {args.steps} with --every {args.every} leaves {len(after_full)} sample(s) after the buffer's "
            f"{capacity} transitions are stored; expected two or more (e.g. --steps {capacity + 2 * args.every})"
        )
    out = args.out.removesuffix(".csv")
    set_single_thread()
    machine = machine_line()
    print(machine)
    rows = train(hyperparams, args.steps, args.every, args.eval_freq, args.eval_episodes, args.save_freq, args.seed)
    summary = summarize(rows)
    print(markdown_table(rows))
    print(
        f"RSS at the start {summary['rss_start_mib']:.1f} MiB, with the buffer full ({summary['full_at_steps']:,d} "
        f"steps) {summary['rss_full_mib']:.1f} MiB, at the end {summary['rss_end_mib']:.1f} MiB; "
        f"buffer {rows[0]['buffer_mib']:.1f} MiB preallocated"
    )
    print(f"RSS slope over all samples: {summary['slope_all']:+.3f} MiB per 100k steps (buffer filling included)")
    flat, line = verdict(summary["slope_full"], args.threshold)
    print(line)
    write_csv(f"{out}.csv", rows)
    print(f"wrote {out}.csv and {plot(rows, summary, f'{out}.png', machine)}")
    return 0 if flat else 1


if __name__ == "__main__":
    sys.exit(main())
