"""Memory over a long run: the process's resident set size (RSS) while MADDPG-K trains for a million steps.

    python -m zoo.benchmark leak                               # 1M steps, a sample every 50k
    python -m zoo.benchmark leak --steps 3000 --every 500 --hyperparams buffer_size:1000 learning_starts:200

MADDPG-K on simple_spread N=3 with the zoo's hyperparameters for it (``zoo/hyperparams/maddpgk.yml``, one env,
buffer 100k), and around it what a zoo run has and where leaks usually hide: TensorBoard logging, the zoo's
``EvalCallback`` (deterministic episodes on a held-out env, ``evaluations.npz``) and a periodic ``model.save``,
all into a temporary folder removed at the end.

An SB3 callback samples the RSS at the start of training, each time the step count passes a multiple of
``--every`` (at the end of that rollout, once its transitions are stored) and at the end, after a garbage
collection, so that only what is still referenced counts. On Linux each sample splits the RSS into anonymous
pages (what the process allocated) and file-backed ones (the code of torch and the other libraries, mapped from
their files): the kernel drops clean file-backed pages when it wants memory and maps them again when they are
next used, so they move RSS up and down whatever the program does. The verdict is on the anonymous part there,
on the whole RSS elsewhere.

Beside it, each row holds the replay buffer's preallocated bytes (its arrays' ``nbytes``) and the share of them
written so far: ``np.zeros`` maps pages lazily, so RSS climbs while the buffer fills and the flat region starts
once it holds ``buffer_size`` transitions. The verdict is on the least-squares slope over the samples from that
point on, in MiB per 100k steps (the slope over all samples, buffer filling included, is printed beside it). The
exit status is 1 when ``|slope| >= --threshold``.

Writes ``docs/benchmarks/leak.csv`` (one row per sample) and ``leak.png``: RSS and its anonymous part against steps
with what the buffer's writes alone would add, the anonymous part less the written buffer bytes, and the
file-backed part.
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
from zoo.algos import create_model, env_position_fn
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

MEASURES = {"rss_mib": "RSS", "anon_mib": "anonymous", "file_mib": "file-backed"}
"""The columns summarized, and their names in the printed table."""


def rss_reader() -> tuple[str, Callable[[], tuple[int, int | None]]]:
    """How this process's resident set size is read here, and a function returning it and its anonymous part in
    bytes (``None`` where the platform does not tell them apart).

    Linux: ``/proc/self/statm``, no dependency: resident pages, and resident less shared (file-backed) pages for the
    anonymous part. Elsewhere psutil's ``memory_info().rss`` where psutil is installed, else ``resource``'s
    ``ru_maxrss``: the *peak* RSS, which shows growth but never a fall (bytes on macOS, kilobytes elsewhere).

    :raises SystemExit: where none of the three is available (Windows without psutil)
    """
    if os.path.exists("/proc/self/statm"):
        page = os.sysconf("SC_PAGE_SIZE")

        def statm() -> tuple[int, int]:
            with open("/proc/self/statm") as f:
                resident, shared = (int(field) for field in f.read().split()[1:3])
            return resident * page, (resident - shared) * page

        return "/proc/self/statm", statm
    try:
        import psutil
    except ImportError:
        pass
    else:
        process = psutil.Process()
        return "psutil (file-backed pages not told apart)", lambda: (int(process.memory_info().rss), None)
    try:
        import resource
    except ImportError:
        raise SystemExit(
            "python -m zoo.benchmark leak reads the RSS from /proc/self/statm, psutil or resource; "
            "none is available here: pip install psutil"
        ) from None
    unit = 1 if sys.platform == "darwin" else 1024
    print("no /proc/self/statm and no psutil: sampling the peak RSS (ru_maxrss), which never falls")
    return "ru_maxrss (peak)", lambda: (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * unit, None)


class MemorySampler(BaseCallback):
    """One row per sample in :attr:`rows`: at the start of training, at the end of each rollout in which the step
    count passes a multiple of ``every``, and at the end of training.

    A row, after ``gc.collect()``: ``steps``, ``seconds`` since the start, ``rss_mib``, its anonymous part
    ``anon_mib`` and file-backed part ``file_mib`` (None where the platform does not tell them apart), the replay
    buffer's preallocated ``buffer_mib`` and written ``buffer_written_mib`` (its share of transitions stored),
    ``buffer_full``, and ``beyond_buffer_mib``: the anonymous part (else the RSS) less the written buffer bytes.

    :param every: steps between samples (of all env copies together)
    :param read_rss: returns the RSS and its anonymous part in bytes (:func:`rss_reader`)
    """

    def __init__(self, every: int, read_rss: Callable[[], tuple[int, int | None]], verbose: int = 0):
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
        rss, anon = self.read_rss()
        buffer = self.model.replay_buffer
        capacity = buffer.buffer_size * buffer.n_envs
        stored = buffer.size() * buffer.n_envs
        written = buffer.nbytes * stored / capacity
        row = {
            "steps": self.num_timesteps,
            "seconds": seconds,
            "rss_mib": rss / MIB,
            "anon_mib": None if anon is None else anon / MIB,
            "file_mib": None if anon is None else (rss - anon) / MIB,
            "buffer_mib": buffer.nbytes / MIB,
            "buffer_written_mib": written / MIB,
            "buffer_full": stored >= capacity,
            "beyond_buffer_mib": (rss if anon is None else anon) / MIB - written / MIB,
        }
        self.rows.append(row)
        if self.verbose >= 1:
            parts = "" if anon is None else f" (anonymous {row['anon_mib']:.1f}, file-backed {row['file_mib']:.1f})"
            print(
                f"{row['steps']:>9,d} steps  {row['seconds']:6.0f} s  RSS {row['rss_mib']:.1f} MiB{parts}  "
                f"buffer written {row['buffer_written_mib']:.1f} of {row['buffer_mib']:.1f} MiB",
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


def summarize(rows: Sequence[Mapping], key: str = "anon_mib") -> dict[str, float]:
    """The column ``key`` (MiB) at the start, at the first sample with the buffer full and at the end, and its slopes
    in MiB per 100k steps over all samples and over those from the buffer's filling on.

    :raises ValueError: fewer than two samples with the buffer full
    """
    full = [row for row in rows if row["buffer_full"]]
    if len(full) < 2:
        raise ValueError(
            f"the RSS slope after the buffer filled needs two or more samples with the buffer full, got {len(full)} "
            f"of {len(rows)}"
        )
    return {
        "start_mib": rows[0][key],
        "full_mib": full[0][key],
        "end_mib": rows[-1][key],
        "full_at_steps": full[0]["steps"],
        "slope_all": slope_per_100k([r["steps"] for r in rows], [r[key] for r in rows]),
        "slope_full": slope_per_100k([r["steps"] for r in full], [r[key] for r in full]),
    }


def verdict(slope: float, threshold: float = THRESHOLD, what: str = "anonymous pages") -> tuple[bool, str]:
    """Whether RSS is flat after the buffer filled (``|slope| < threshold``), and the line that says so.

    :param what: the part of the RSS the slope is of
    """
    flat = abs(slope) < threshold
    line = (
        f"RSS slope after the buffer filled: {slope:+.3f} MiB per 100k steps "
        f"(flat: |X| < {threshold:g}; {what}): {'PASS' if flat else 'FAIL'}"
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
        position_fn = env_position_fn(hyperparams)
        env = make_mpe_env(
            ENV_ID, n_envs=int(zoo_params.get("n_envs", 1)), seed=seed, position_fn=position_fn, **env_kwargs
        )
        eval_env = make_eval_env(ENV_ID, seed, env_kwargs, position_fn=position_fn)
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


def judged(rows: Sequence[Mapping]) -> str:
    """The column the verdict is on: the anonymous part of the RSS where it was read, else the RSS."""
    return "rss_mib" if rows[0]["anon_mib"] is None else "anon_mib"


def plot(rows: Sequence[Mapping], path: str, machine: str) -> str:
    """The anonymous part of the RSS against steps, with its value at the start plus the buffer's written bytes, the
    buffer-full line and the fit after it; the anonymous part less the written buffer bytes; and the file-backed part
    (the RSS in the first two, and no third, where the parts are not told apart)."""
    import numpy as np

    key = judged(rows)
    summary = summarize(rows, key)
    figure, axes = new_figure(3 if key == "anon_mib" else 2, width=5.0)
    steps = np.array([row["steps"] for row in rows], float)
    thousands = steps / 1000
    column = {name: np.array([np.nan if row[name] is None else row[name] for row in rows], float) for name in rows[0]}
    full = column["buffer_full"].astype(bool)
    rss = axes[0]
    rss.plot(thousands, column[key], "o-", ms=3, label=MEASURES[key])
    start = f"{MEASURES[key]} at the start"
    rss.plot(thousands, column[key][0] + column["buffer_written_mib"], "--", label=f"{start} + buffer bytes written")
    fit = np.polyfit(steps[full], column[key][full], 1)
    rss.plot(
        thousands[full],
        np.polyval(fit, steps[full]),
        "-",
        lw=2,
        alpha=0.6,
        label=f"fit after the buffer filled: {summary['slope_full']:+.2f} MiB / 100k steps",
    )
    part = "anonymous part of the RSS" if key == "anon_mib" else "resident set size"
    rss.set_title(f"{ALGO} on {ENV_ID} N={ENV_KWARGS['N']}: {part}", fontsize=9)
    axes[1].plot(thousands, column["beyond_buffer_mib"], "o-", ms=3, color="C3")
    axes[1].set_title(f"{MEASURES[key]} less the buffer bytes written", fontsize=9)
    if key == "anon_mib":
        axes[2].plot(thousands, column["file_mib"], "o-", ms=3, color="C4")
        axes[2].set_title("file-backed part (library code the kernel drops and maps again)", fontsize=9)
    for ax in axes:
        ax.axvline(summary["full_at_steps"] / 1000, color="0.5", ls=":", label="buffer full")
        ax.set_xlabel("env steps (thousands)")
        ax.set_ylabel("MiB")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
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
    print(markdown_table(rows))
    measures = [name for name in MEASURES if rows[0][name] is not None]
    summaries = {name: summarize(rows, name) for name in measures}
    print(
        f"buffer: {rows[0]['buffer_mib']:.1f} MiB preallocated, full from {summaries['rss_mib']['full_at_steps']:,d} "
        f"steps on; MiB, and slopes in MiB per 100k steps:"
    )
    table = [
        {
            "": MEASURES[name],
            "start": summary["start_mib"],
            "buffer full": summary["full_mib"],
            "end": summary["end_mib"],
            "slope, all samples": summary["slope_all"],
            "slope after the buffer filled": summary["slope_full"],
        }
        for name, summary in summaries.items()
    ]
    print(markdown_table(table))
    key = judged(rows)
    what = "anonymous pages" if key == "anon_mib" else "the whole RSS: file-backed pages not told apart here"
    flat, line = verdict(summaries[key]["slope_full"], args.threshold, what)
    print(line)
    write_csv(f"{out}.csv", rows)
    print(f"wrote {out}.csv and {plot(rows, f'{out}.png', machine)}")
    return 0 if flat else 1


if __name__ == "__main__":
    sys.exit(main())
