"""What every benchmark shares: the machine line, one-thread set-up, interleaved repetitions (CSV: zoo.tables)."""

from __future__ import annotations

import os
import platform
import statistics
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

PAPER_BUFFER = 100_000
"""The paper's replay buffer, in transitions."""


def set_single_thread(threads: int = 1) -> None:
    """Pin torch to ``threads`` threads, as the protocol asks (BLAS is pinned by ``python -m zoo.benchmark``,
    which must act before numpy loads: by the time a script calls this, it has)."""
    import torch as th

    th.set_num_threads(threads)


def machine_line() -> str:
    """CPU model, cores and library versions, printed above every table."""
    import numpy as np
    import torch as th

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    gpu = f", GPU {th.cuda.get_device_name()}" if th.cuda.is_available() else ""
    return (
        f"machine: {cpu}, {os.cpu_count()} cores{gpu}, python {platform.python_version()}, "
        f"torch {th.__version__} ({th.get_num_threads()} threads), numpy {np.__version__}"
    )


def interleaved(candidates: Mapping[str, Callable[[], float | None]], repeats: int) -> dict[str, list[float]]:
    """Run each candidate once per round, A B A B ..., and collect what each returns (or its wall time).

    A candidate returns the figure it measured itself (e.g. seconds for its timed part), or ``None``
    to have its whole call timed.
    """
    results: dict[str, list[float]] = {name: [] for name in candidates}
    for _ in range(repeats):
        for name, fn in candidates.items():
            start = time.perf_counter()
            value = fn()
            elapsed = time.perf_counter() - start
            results[name].append(elapsed if value is None else float(value))
    return results


def summary(values: Sequence[float]) -> tuple[float, float, float]:
    """Median, min and max."""
    return statistics.median(values), min(values), max(values)


BENCHMARK_DIR = "docs/benchmarks"
"""Where ``python -m zoo.benchmark NAME`` writes ``NAME.csv`` and ``NAME.png``."""


def least_squares_slope(xs: Sequence[float], ys: Sequence[float], name: str = "least_squares_slope") -> float:
    """Slope of the least-squares line through the points ``(xs[i], ys[i])``.

    :param name: what the error message calls the caller
    :raises ValueError: fewer than two pairs, unequal lengths, or a single distinct x
    """
    import numpy as np

    if len(xs) != len(ys) or len(xs) < 2:
        raise ValueError(f"{name} needs two or more (x, y) pairs, got {len(xs)} x and {len(ys)} y")
    if len(set(xs)) < 2:
        raise ValueError(f"{name} needs two or more distinct x, got {list(xs)}")
    return float(np.polyfit(np.asarray(xs, float), np.asarray(ys, float), 1)[0])


def loglog_slope(xs: Sequence[float], ys: Sequence[float]) -> float:
    """Least-squares slope of log(y) against log(x): the exponent of a power law ``y ~ x^slope``."""
    import numpy as np

    logs = np.log(np.asarray(xs, float)).tolist(), np.log(np.asarray(ys, float)).tolist()
    return least_squares_slope(*logs, name="loglog_slope")


def new_figure(n_axes: int = 1, width: float = 6.0, height: float = 4.2):
    """A matplotlib ``Figure`` (headless: no pyplot, no global state) and its axes, one row of ``n_axes``."""
    from matplotlib.figure import Figure

    figure = Figure(figsize=(width * n_axes, height), layout="constrained")
    axes = figure.subplots(1, n_axes)
    return figure, axes


def save_figure(figure, path: str, machine: str) -> str:
    """Write ``figure`` as a PNG to ``path`` atomically, with the machine line along its foot."""
    import io

    from sb3_maddpgk.common.save_util import atomic_write_bytes

    figure.text(0.5, 0.0, machine, ha="center", va="bottom", fontsize=6, color="0.4", wrap=True)
    figure.get_layout_engine().set(rect=(0, 0.04, 1, 0.96))
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=120)
    atomic_write_bytes(path, buffer.getvalue())
    return path


def log_log(ax, xs: Sequence[float]) -> None:
    """Log-log axes whose x ticks are the measured values, written plainly (3, 6, 12 rather than 10^0.5)."""
    from matplotlib.ticker import NullFormatter, ScalarFormatter

    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xticks(sorted(set(xs)))
    ax.xaxis.set_major_formatter(ScalarFormatter())
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.grid(alpha=0.3, which="both")


def collection_models(make_env: Callable[[], Any], k: int, steps: int, seed: int = 0, **model_kwargs) -> dict[str, Any]:
    """The two collecting models, each on its own ``make_env()`` and warmed up over one round: one before
    ``learning_starts`` (random actions), one past it with ``gradient_steps=0`` (actor actions, no updates). Each
    ``learn()`` call collects ``steps`` vec-env steps (``train_freq``: SB3 collects a whole ``train_freq`` per
    call); the buffer holds the paper's 100k transitions, or two rounds where those are more."""
    from sb3_maddpgk import MADDPGK

    models = {}
    for name, learning_starts in (("collect_random", 10**12), ("collect_actor", 0)):
        env = make_env()
        model = MADDPGK(
            "MlpPolicy",
            env,
            k=k,
            learning_starts=learning_starts,
            gradient_steps=0,
            train_freq=steps,
            buffer_size=max(PAPER_BUFFER, 2 * steps * env.num_envs),
            seed=seed,
            **model_kwargs,
        )
        model.learn(steps * env.num_envs, log_interval=env.num_envs)
        models[name] = model
    return models


def check_device(parser, device: str) -> None:
    """Stop with a clear error where ``device`` is not a torch device, or names a GPU this machine lacks."""
    import torch as th

    try:
        device = th.device(device)
    except (RuntimeError, TypeError) as error:
        parser.error(f"--device {device!r} is not a torch device ({error}); expected e.g. 'cpu' or 'cuda'")
    if device.type == "cuda" and not th.cuda.is_available():
        parser.error(f"--device {device} asks for a CUDA GPU, but torch {th.__version__} sees none here")
