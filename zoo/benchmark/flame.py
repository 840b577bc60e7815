"""Where ``learn()`` spends its time, by pyinstrument's sampling profiler: the top of the call tree.

    python -m zoo.benchmark flame --agents 3 24

The model of ``zoo.benchmark.throughput`` (paper settings, simple_spread, one env, one thread), warmed up past
``learning_starts``, runs one ``learn()`` of ``throughput.timed_steps(N)`` steps under the profiler. The tree is
walked from SB3's ``learn``: each frame of this project or of SB3's loop is opened, each frame of another library
(mpe2, PettingZoo, torch, numpy) is a leaf, so every row says where our code hands work over; rows under
``--min-share`` of ``learn()`` are left out. The profiler's own cost falls mostly on Python code, so its shares
overstate the Python-heavy parts a little against the breakdown (``zoo.benchmark.breakdown``). Needs
``pip install pyinstrument``. Writes ``docs/benchmarks/flame.csv``.
"""

from __future__ import annotations

import argparse
import os

from zoo.benchmark.common import BENCHMARK_DIR, machine_line, set_single_thread
from zoo.benchmark.throughput import timed_steps, warmed_up_model
from zoo.tables import markdown_table, write_csv

OPENED = ("sb3_maddpgk", "wrappers", os.path.join("stable_baselines3", "common", "off_policy_algorithm.py"))
"""Frames from these paths are opened; every other frame is a leaf."""

PASS_ON = 0.95
"""Share of a frame's time its largest child must hold for the two to be shown as one row."""


def _name(frame) -> str:
    return f"{frame.class_name}.{frame.function}" if frame.class_name else frame.function


def _opened(frame) -> bool:
    path = frame.file_path or ""
    return any(part in path for part in OPENED)


def top_frames(root, min_share: float, max_depth: int) -> list[dict]:
    """Rows ``depth, frame, where, seconds, share`` of the tree below ``root`` (share: of ``root``'s time).

    A frame of ours that only passes its time on (one child holds :data:`PASS_ON` of it, and the rest would not make
    a row) is shown with that child in one row, ``outer > inner``, with the outer frame's time and the inner
    frame's place.
    """
    total = root.time
    rows: list[dict] = []

    def walk(frame, depth: int) -> None:
        seconds = frame.time
        if seconds / total < min_share:
            return
        names = [_name(frame)]
        while _opened(frame) and frame.children:
            inner = max(frame.children, key=lambda c: c.time)
            rest = frame.time - inner.time  # what the other children and the frame itself hold
            if inner.is_synthetic or inner.time < PASS_ON * frame.time or rest >= min_share * total:
                break
            frame = inner
            names.append(_name(frame))
        where = f"{frame.file_path_short}:{frame.line_no}" if frame.file_path_short else ""
        rows.append(
            {"depth": depth, "frame": " > ".join(names), "where": where, "seconds": seconds, "share": seconds / total}
        )
        if depth < max_depth and (depth == 0 or _opened(frame)):
            for child in sorted(frame.children, key=lambda c: -c.time):
                walk(child, depth + 1)

    walk(root, 0)
    return rows


def _find(frame, function: str, path_part: str):
    """The first frame, depth first, of ``function`` in a file whose path holds ``path_part``."""
    if frame.function == function and path_part in (frame.file_path or ""):
        return frame
    for child in frame.children:
        found = _find(child, function, path_part)
        if found is not None:
            return found
    return None


def profile_learn(n: int, k: int, interval: float) -> list[dict]:
    """The top frames of one timed ``learn()`` at ``n`` agents after a warm-up."""
    from pyinstrument import Profiler, processors

    model = warmed_up_model(n, k)
    steps = timed_steps(n)
    profiler = Profiler(interval=interval)
    profiler.start()
    model.learn(steps, reset_num_timesteps=False)
    profiler.stop()
    root = profiler.last_session.root_frame()
    # the processors of pyinstrument's own text output: calls of the same frame merged, self time in one node
    for processor in (
        processors.remove_importlib,
        processors.aggregate_repeated_calls,
        processors.merge_consecutive_self_time,
        processors.remove_unnecessary_self_time_nodes,
    ):
        root = processor(root, options={})
    learn = _find(root, "learn", os.path.join("stable_baselines3", "common", "off_policy_algorithm.py"))
    return root if learn is None else learn


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--agents", type=int, nargs="+", default=[3, 24])
    parser.add_argument("--k", type=int, default=2)
    parser.add_argument("--min-share", type=float, default=0.02, help="least share of learn() a row needs")
    parser.add_argument("--max-depth", type=int, default=6)
    parser.add_argument("--interval", type=float, default=0.0005, help="sampling interval, seconds")
    parser.add_argument("--out", default=os.path.join(BENCHMARK_DIR, "flame.csv"))
    args = parser.parse_args(argv)
    set_single_thread()
    print(machine_line())
    rows = []
    for n in args.agents:
        learn = profile_learn(n, args.k, args.interval)
        frames = top_frames(learn, args.min_share, args.max_depth)
        print(f"\nN={n}: learn() of {timed_steps(n)} steps, {learn.time:.2f} s under the profiler")
        table = [
            {
                "frame": "· " * r["depth"] + r["frame"],
                "where": r["where"],
                "share of learn()": f"{100 * r['share']:.1f}%",
                "µs per env step": f"{1e6 * r['seconds'] / timed_steps(n):.0f}",
            }
            for r in frames
        ]
        print(markdown_table(table))
        rows += [{"n_agents": n, **r} for r in frames]
    write_csv(args.out, rows)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
