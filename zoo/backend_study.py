"""Training on JaxMARL against training on mpe2, and learning at scale on JaxMARL, from the runs' own files.

    python -m zoo.backend_study equivalence logs/jaxmarl/equivalence --out docs/results/jaxmarl_equivalence.csv
    python -m zoo.backend_study scale logs/jaxmarl/scale --episodes 10 --out docs/results/jaxmarl_scale.csv

``equivalence``: the folder holds one log folder per training set-up, named ``<backend>_n<n_envs>``
(``jaxmarl_n1``, ``mpe2_n1``, ``jaxmarl_n64``, ``mpe2_n64``), each with zoo.train runs of one algorithm whose
evaluations ran on mpe2 (zoo.train's default). A run's score is its last evaluation's mean team return. For each
``n_envs``, the table gives both backends' mean and standard deviation over seeds and the difference jaxmarl -
mpe2 with its 95% percentile-bootstrap interval (seeds resampled on each side apart) and Welch's t interval. The
two train alike where the intervals hold 0.

``scale``: zoo.train runs of several algorithms at one or more N (evaluations along the way on JaxMARL,
``--eval-backend jaxmarl``). Each run's final model is scored again on **mpe2** itself (``--episodes`` held-out
episodes, seeded as zoo.train's evaluations), beside the no-op, random and reference policies on the same
episodes; the gap closed is ``(score - no-op) / (reference - no-op)``. Wall-clock: a run's elapsed time at each
evaluation comes from its ``monitor.csv``; for each seed, the algorithms are compared at the wall-clock time the
first of them finished, each by its last evaluation before then. Beside the CSV go ``_wall_clock.csv`` (that
comparison), ``_summary.csv`` (per N and algorithm over seeds: the score, the gap closed, the seeds ahead at
equal wall-clock) and a figure of the evaluations against wall-clock time (``.png``).
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from zoo.plots.load import load_evaluations
from zoo.plots.statistics import difference_interval
from zoo.runs import load_monitor, load_run_config
from zoo.tables import markdown_table, write_csv

CONFIDENCE = 0.95
N_RESAMPLES = 10_000
EPISODE_STEPS = 25


def _runs(folder: Path) -> list[tuple[str, Path]]:
    """``(algo, run folder)`` of every finished run under ``folder`` (``<folder>/<algo>/<run>/``, with its
    evaluations and its final model)."""
    return sorted(
        (path.parent.parent.name, path.parent)
        for path in folder.glob("*/*/evaluations.npz")
        if path.is_file() and any(path.parent.glob("*.zip"))
    )


def _seed(run: Path) -> int:
    name = run.name
    return int(name.rsplit("_s", 1)[1]) if "_s" in name else -1


def welch_interval(a: np.ndarray, b: np.ndarray, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Welch's t interval of ``mean(a) - mean(b)``."""
    if len(a) < 2 or len(b) < 2:
        return math.nan, math.nan
    va, vb = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)
    diff = a.mean() - b.mean()
    se = math.sqrt(va + vb)
    if se == 0:
        return diff, diff
    dof = (va + vb) ** 2 / (va**2 / (len(a) - 1) + vb**2 / (len(b) - 1))
    half = stats.t.ppf(0.5 + confidence / 2, dof) * se
    return diff - half, diff + half


def equivalence(root: Path) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """The runs' scores and, per ``n_envs``, the comparison of the two backends (see the module doc)."""
    runs: list[dict[str, Any]] = []
    for setup in sorted(p for p in root.iterdir() if p.is_dir()):
        backend, _, n = setup.name.partition("_n")
        if not n.isdigit():
            continue
        for algo, run in _runs(setup):
            curve = load_evaluations(run, algo)
            runs.append(
                {
                    "backend": backend,
                    "n_envs": int(n),
                    "algo": algo,
                    "seed": _seed(run),
                    "steps": int(curve.x[-1]),
                    "final_return": float(curve.returns[-1]),
                    "run": str(run),
                }
            )
    summary = []
    for n_envs in sorted({r["n_envs"] for r in runs}):
        side = {
            b: np.array([r["final_return"] for r in runs if r["n_envs"] == n_envs and r["backend"] == b])
            for b in ("jaxmarl", "mpe2")
        }
        a, b = side["jaxmarl"], side["mpe2"]
        row: dict[str, Any] = {"n_envs": n_envs, "seeds_jaxmarl": len(a), "seeds_mpe2": len(b)}
        for name, values in side.items():
            row[f"{name}_mean"] = float(values.mean()) if len(values) else math.nan
            row[f"{name}_std"] = float(values.std(ddof=1)) if len(values) > 1 else math.nan
        row["difference"] = row["jaxmarl_mean"] - row["mpe2_mean"]
        row["bootstrap_low"], row["bootstrap_high"] = difference_interval(a, b, CONFIDENCE, N_RESAMPLES, seed=0)
        row["welch_low"], row["welch_high"] = welch_interval(a, b)
        low, high = row["bootstrap_low"], row["bootstrap_high"]
        row["interval_holds_0"] = None if math.isnan(low) else bool(low <= 0 <= high)
        summary.append(row)
    return runs, summary


# learning at scale -----------------------------------------------------------------------------------------


def wall_clock(run: Path, timesteps: np.ndarray) -> np.ndarray:
    """Elapsed seconds of ``run`` when it reached each of ``timesteps``, from its ``monitor.csv`` (one row per
    finished episode of one copy, ``t`` its end since the start)."""
    episodes = load_monitor(run / "monitor.csv")
    steps = np.cumsum(episodes["l"])
    index = np.searchsorted(steps, timesteps, side="left").clip(0, len(episodes["t"]) - 1)
    return episodes["t"][index]


def _score_on_mpe2(run: Path, algo: str, episodes: int) -> tuple[float, float, dict[str, float], dict[str, Any]]:
    """The final model of ``run`` and the reference policies, ``episodes`` each on mpe2 itself; kept in the run's
    ``mpe2_final_<episodes>.json`` (at N=48 mpe2 steps a few times a second), read from there the next time."""
    import json

    cache = run / f"mpe2_final_{episodes}.json"
    if cache.is_file():
        saved = json.loads(cache.read_text())
        return saved["mean"], saved["std"], saved["references"], saved["env_kwargs"]
    scored = _score_on_mpe2_now(run, algo, episodes)
    mean, std, references, env_kwargs = scored
    payload = {"mean": mean, "std": std, "references": references, "env_kwargs": env_kwargs}
    cache.write_text(json.dumps(payload))
    return scored


def _saved_references(run: Path, episodes: int, env_kwargs: dict[str, Any]) -> dict[str, float] | None:
    """The references another algorithm's run of the same seed and environment arguments scored on the same
    ``episodes`` episodes (its ``mpe2_final_<episodes>.json``), else None."""
    import json

    for other in sorted(run.parent.parent.glob(f"*/{run.name}/mpe2_final_{episodes}.json")):
        if other.parent == run:
            continue
        saved = json.loads(other.read_text())
        if saved.get("env_kwargs") == env_kwargs:
            return saved["references"]
    return None


def _score_on_mpe2_now(run: Path, algo: str, episodes: int) -> tuple[float, float, dict[str, float], dict[str, Any]]:
    import torch as th

    from sb3_maddpgk.common.evaluation import evaluate_policy
    from wrappers import make_mpe_env
    from zoo.algos import ALGO_CLASSES
    from zoo.experiment import EVAL_SEED_OFFSET
    from zoo.references import NoOpPolicy, RandomPolicy, SpreadReference

    th.set_num_threads(1)
    config = load_run_config(run)
    env_kwargs = dict(config.get("env_kwargs") or {})
    env_id = config.get("env") or run.name.split("_N")[0]
    seed = _seed(run) + EVAL_SEED_OFFSET
    model_file = next(iter(sorted(run.glob("*.zip"))))

    def env():
        return make_mpe_env(env_id, n_envs=1, seed=seed, **env_kwargs)

    model = ALGO_CLASSES[algo].load(model_file, device="cpu")
    mean, std = evaluate_policy(model, env(), n_eval_episodes=episodes, deterministic=True)
    references = _saved_references(run, episodes, env_kwargs)
    if references is not None:
        return float(mean), float(std), references, env_kwargs
    references = {}
    for name, make in (
        ("no-op", lambda e: NoOpPolicy(e)),
        ("random", lambda e: RandomPolicy(e, seed=seed)),
        ("reference", lambda e: SpreadReference(e)),
    ):
        e = env()
        references[name] = float(evaluate_policy(make(e), e, n_eval_episodes=episodes)[0])
    return float(mean), float(std), references, env_kwargs


def scale(root: Path, episodes: int) -> list[dict[str, Any]]:
    """A row per run with evaluations: finished ones scored again on mpe2 (see the module doc), unfinished ones
    with their evaluations along the way only (``finished`` False), for the wall-clock comparison."""
    rows = []
    finished = set(_runs(root))
    every = sorted(
        (path.parent.parent.name, path.parent) for path in root.glob("*/*/evaluations.npz") if path.is_file()
    )
    for algo, run in every:
        curve = load_evaluations(run, algo)
        seconds = wall_clock(run, curve.x)
        done = (algo, run) in finished
        scored: dict[str, Any] = {}
        if done:
            mean, std, references, env_kwargs = _score_on_mpe2(run, algo, episodes)
            scored = {
                "mpe2_return": mean,
                "mpe2_std": std,
                "mpe2_noop": references["no-op"],
                "mpe2_random": references["random"],
                "mpe2_reference": references["reference"],
                "gap_closed": (mean - references["no-op"]) / (references["reference"] - references["no-op"]),
            }
        else:
            env_kwargs = dict(load_run_config(run).get("env_kwargs") or {})
        rows.append(
            {
                "algo": algo,
                "N": env_kwargs.get("N"),
                "seed": _seed(run),
                "finished": done,
                "steps": int(curve.x[-1]),
                "seconds": float(seconds[-1]),
                **scored,
                "jaxmarl_eval_last": float(curve.returns[-1]),
                "eval_steps": " ".join(str(int(x)) for x in curve.x),
                "eval_seconds": " ".join(f"{s:.0f}" for s in seconds),
                "eval_returns": " ".join(f"{r:.1f}" for r in curve.returns),
                "run": str(run),
            }
        )
    return rows


def equal_wall_clock(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per N and seed: each algorithm's last evaluation at or before the time the first of them made its last
    (a run still going counts with the evaluations it has made)."""
    out = []
    for key in sorted({(r["N"], r["seed"]) for r in rows}):
        group = [r for r in rows if (r["N"], r["seed"]) == key]
        if len(group) < 2:
            continue
        cut = min(float(r["eval_seconds"].split()[-1]) for r in group)
        entry: dict[str, Any] = {"N": key[0], "seed": key[1], "seconds": round(cut)}
        for r in sorted(group, key=lambda r: r["algo"], reverse=True):
            seconds = np.array([float(s) for s in r["eval_seconds"].split()])
            returns = np.array([float(x) for x in r["eval_returns"].split()])
            before = np.flatnonzero(seconds <= cut + 1e-6)
            entry[f"{r['algo']}_steps"] = int(r["eval_steps"].split()[before[-1]]) if len(before) else 0
            entry[f"{r['algo']}_return"] = float(returns[before[-1]]) if len(before) else math.nan
        out.append(entry)
    return out


def scale_summary(rows: Sequence[dict[str, Any]], clock: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per N and algorithm, over its finished seeds: the mpe2 score's mean and standard deviation, the gap closed
    (mean, lowest, each seed's), and against every other algorithm at equal wall-clock (``clock``, from
    :func:`equal_wall_clock`) the seeds it was ahead in and the mean difference of the returns there."""
    out = []
    for n, algo in sorted({(r["N"], r["algo"]) for r in rows}, key=lambda key: (key[0], key[1] != "maddpgk", key[1])):
        done = sorted((r for r in rows if (r["N"], r["algo"]) == (n, algo) and r["finished"]), key=lambda r: r["seed"])
        scores = np.array([r["mpe2_return"] for r in done])
        gaps = np.array([r["gap_closed"] for r in done])
        entry: dict[str, Any] = {
            "N": n,
            "algo": algo,
            "seeds_finished": len(done),
            "seeds_running": sum(1 for r in rows if (r["N"], r["algo"]) == (n, algo) and not r["finished"]),
            "mpe2_return_mean": float(scores.mean()) if len(done) else math.nan,
            "mpe2_return_std": float(scores.std(ddof=1)) if len(done) > 1 else math.nan,
            "gap_closed_mean": float(gaps.mean()) if len(done) else math.nan,
            "gap_closed_min": float(gaps.min()) if len(done) else math.nan,
            "gap_closed_seeds": " ".join(f"s{r['seed']}:{r['gap_closed']:.2f}" for r in done),
        }
        for other in sorted({r["algo"] for r in rows if r["N"] == n} - {algo}):
            pairs = [
                (c[f"{algo}_return"], c[f"{other}_return"])
                for c in clock
                if c["N"] == n and f"{algo}_return" in c and f"{other}_return" in c
            ]
            pairs = [(a, b) for a, b in pairs if not (math.isnan(a) or math.isnan(b))]
            entry[f"ahead_of_{other}_at_equal_wall_clock"] = f"{sum(a > b for a, b in pairs)}/{len(pairs)}"
            entry[f"minus_{other}_at_equal_wall_clock"] = (
                float(np.mean([a - b for a, b in pairs])) if pairs else math.nan
            )
        out.append(entry)
    return out


def _figure(rows: Sequence[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sizes = sorted({r["N"] for r in rows})
    fig, axes = plt.subplots(1, len(sizes), figsize=(6 * len(sizes), 4), squeeze=False)
    colours = {"maddpgk": "tab:blue", "maddpg": "tab:orange", "iddpg": "tab:green"}
    for ax, n in zip(axes[0], sizes):
        for r in rows:
            if r["N"] != n:
                continue
            seconds = [float(s) / 60 for s in r["eval_seconds"].split()]
            returns = [float(x) for x in r["eval_returns"].split()]
            ax.plot(
                seconds, returns, marker="o", color=colours.get(r["algo"], "grey"), label=f"{r['algo']} s{r['seed']}"
            )
        scored = [x for x in rows if x["N"] == n and x.get("mpe2_noop") is not None]
        if scored:
            ax.axhline(scored[0]["mpe2_noop"], color="grey", linestyle="--", label="no-op (mpe2)")
            ax.axhline(scored[0]["mpe2_reference"], color="black", linestyle=":", label="reference (mpe2)")
        ax.set_title(f"simple_spread N={n}, bounded obs.: evaluations on JaxMARL", fontsize=10)
        ax.set_xlabel("wall-clock minutes")
        ax.set_ylabel("team return")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("study", choices=("equivalence", "scale"))
    parser.add_argument("root", type=Path)
    parser.add_argument("--out", type=Path, default=None, help="CSV of the per-run rows (a summary CSV beside it)")
    parser.add_argument("--episodes", type=int, default=10, help="scale: mpe2 episodes per final model and reference")
    args = parser.parse_args(argv)
    if not args.root.is_dir():
        parser.error(f"{args.root} is not a folder of runs")
    if args.study == "equivalence":
        runs, summary = equivalence(args.root)
        print(markdown_table(runs))
        print()
        print(markdown_table(summary))
        if args.out:
            write_csv(args.out, runs)
            write_csv(args.out.with_name(args.out.stem + "_summary.csv"), summary)
        return 0
    rows = scale(args.root, args.episodes)
    print(markdown_table([{k: v for k, v in r.items() if not k.startswith("eval_") and k != "run"} for r in rows]))
    print()
    print(
        markdown_table(
            [{k: r[k] for k in ("algo", "N", "seed", "eval_steps", "eval_seconds", "eval_returns")} for r in rows]
        )
    )
    clock = equal_wall_clock(rows)
    print()
    print(markdown_table(clock))
    summary = scale_summary(rows, clock)
    print()
    print(markdown_table(summary))
    if args.out:
        write_csv(args.out, rows)
        write_csv(args.out.with_name(args.out.stem + "_wall_clock.csv"), clock)
        write_csv(args.out.with_name(args.out.stem + "_summary.csv"), summary)
        _figure(rows, args.out.with_suffix(".png"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
