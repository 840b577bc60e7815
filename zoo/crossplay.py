"""Cross-play: each agent group of a policy against the hand-coded reference (:mod:`zoo.references`) playing
every other group (``python -m zoo.crossplay``).

In a competitive environment (simple_tag_v4, simple_adversary_v3) the team return sums the two sides: in
simple_tag every touch gives each adversary +10 and the good agent -10, so settings that train good chasers and
poor runners score higher than settings that train both well. Cross-play scores each side against a fixed
opponent instead:

- group ``g``'s **cross-play return** is the mean, over the episodes, of ``g``'s return per agent when ``g`` plays
  the policy and every other group plays the environment's reference (:data:`zoo.references.REFERENCES`);
- the **cross-play score** is the sum of the groups' cross-play returns: higher when every side does better
  against the same opponent, whatever the size of each group.

It is what ``zoo.train --optimize --objective cross-play`` maximises, and how ``python -m zoo.crossplay``
compares trained runs (e.g. the runs of ``zoo.reproduce tuned-tag``)::

    python -m zoo.crossplay logs/reproduce/long/tuned/maddpgk/simple_tag_v4_s100 --episodes 50 --seed 1000
    python -m zoo.crossplay logs/reproduce/long/{paper,tuned}/maddpgk/simple_tag_v4_s10? --out crossplay.csv
    python -m zoo.crossplay --env simple_adversary_v3 --env-kwargs N:3 --policies no-op random reference

Episode ``i`` is reset with seed ``seed + i``, so every policy, group and run meets the same episodes. A run is a
folder that ``zoo.train`` wrote (its final ``<env id>.zip`` and ``config.yml``); ``--policies`` scores
:mod:`zoo.references`' policies the same way (``no-op`` is the floor: a side that stands still). The table (one
row per run or policy: each group's cross-play return and the score) is printed and, with ``--out``, written as
CSV.

A reproduction's competitive figure scores its finished runs so, beside the reference policies, and compares its
lines by their cross-play (:func:`write_cross_play`: ``<figure>_crossplay.csv``, ``<figure>_crossplay_compare.csv``).
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch as th

from sb3_maddpgk.common.checks import check_int
from sb3_maddpgk.common.evaluation import evaluate_policy
from sb3_maddpgk.common.vec_env import MultiAgentVecEnv
from wrappers.mpe import check_env_kwargs, make_mpe_env
from zoo.algos import ALGO_CLASSES, env_position_fn
from zoo.config import env_arg, parse_kv
from zoo.enjoy import model_in_run, run_env_kwargs
from zoo.figure_plan import Plan, line_pairs, shown_run_dir
from zoo.references import POLICIES, REFERENCES, make_policy
from zoo.runs import load_run_config
from zoo.tables import columns_of, markdown_table, write_csv
from zoo.yaml_io import to_yaml

SCORE = "score"
"""The column of the cross-play score."""
COMPETITIVE = ("simple_tag_v4", "simple_adversary_v3")
"""The environments with several agent groups and a hand-coded reference: those cross-play scores."""
ROW_KEYS = ("run", "algo", "env", "env_kwargs", "seed", "steps")
"""The columns of a row of :func:`run_row` and :func:`policy_row` before the results."""


def check_cross_play_env(env_id: str, venv: MultiAgentVecEnv) -> None:
    """Cross-play needs a hand-coded reference and more than one group.

    :raises ValueError: naming the environment and the ones that have a reference
    """
    if env_id not in REFERENCES:
        raise ValueError(
            f"{env_id} has no hand-coded reference to play against; environments with one: {sorted(REFERENCES)}"
        )
    if len(venv.agent_groups) < 2:
        raise ValueError(
            f"{env_id} has one agent group ({venv.agent_groups.names[0]}): cross-play scores each group against the "
            "others, so it needs a competitive environment (its team return already is the score)"
        )


class GroupMixPolicy:
    """The actions of ``playing`` for the agents at ``indices``, those of ``opponents`` for the others.

    :param playing: anything with SB3's ``predict`` (a model, a reference policy)
    :param opponents: the same, for every other agent
    :param indices: the playing agents' positions on the agent axis
    """

    def __init__(self, playing, opponents, indices: Sequence[int]):
        self.playing = playing
        self.opponents = opponents
        self.indices = np.asarray(indices, dtype=np.int64)

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        actions, _ = self.opponents.predict(observation, deterministic=True)
        played, _ = self.playing.predict(
            observation, state=None, episode_start=episode_start, deterministic=deterministic
        )
        actions = np.array(actions, copy=True)
        actions[:, self.indices] = np.asarray(played)[:, self.indices]
        return actions, state


def _group_returns(policy, venv: MultiAgentVecEnv, group: str, episodes: int, seed: int) -> list[float]:
    """``group``'s return in each of ``episodes`` episodes of ``policy``, episode ``i`` reset with ``seed + i``."""
    returns: list[float] = []

    def callback(locals_: dict[str, Any], globals_: dict[str, Any]) -> None:
        if locals_["done"]:
            returns.append(float(locals_["info"]["episode"]["group_returns"][group]))

    for i in range(episodes):
        venv.seed(seed + i)
        evaluate_policy(policy, venv, n_eval_episodes=1, callback=callback)
    return returns


def cross_play(policy, venv: MultiAgentVecEnv, env_id: str, episodes: int = 50, seed: int = 1000) -> dict[str, float]:
    """Each group's cross-play return (see the module's doc) and their sum under :data:`SCORE`.

    :param policy: anything with SB3's ``predict`` for ``venv`` (a model trained on ``env_id``)
    :param venv: one env copy of ``env_id`` (its episodes are reset with seeds ``seed``, ``seed + 1``, ...)
    :param episodes: episodes per group
    :return: ``{group: mean return per agent, ..., "score": their sum}``
    :raises ValueError: an environment without a reference or with one group, a bad ``episodes``
    """
    check_int("episodes", episodes)
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ValueError(f"seed must be an integer, got {seed!r}")
    check_cross_play_env(env_id, venv)
    opponents = REFERENCES[env_id](venv)
    result: dict[str, float] = {}
    for group in venv.agent_groups:
        returns = _group_returns(GroupMixPolicy(policy, opponents, group.indices), venv, group.name, episodes, seed)
        result[group.name] = float(np.mean(returns)) / group.size
    result[SCORE] = float(sum(result[group.name] for group in venv.agent_groups))
    return result


# ------------------------------------------------------------------------------------------------ runs


def load_run(run_path: str | Path, device: str = "auto"):
    """A finished run's final model and an env to play it in, as it was trained (its ``config.yml``).

    :return: ``(config, model, venv)``; the caller closes ``venv``
    :raises ValueError: a folder that is not a finished run of ``zoo.train``
    """
    path = Path(run_path)
    config = load_run_config(path)
    if not config or "algo" not in config or "env" not in config:
        raise ValueError(f"{path} is not a run of zoo.train: no config.yml with its algo and env")
    env_id, algo = config["env"], config["algo"]
    if algo not in ALGO_CLASSES:
        raise ValueError(f"{path}: unknown algo {algo!r}; expected one of {sorted(ALGO_CLASSES)}")
    model_path = model_in_run(path, env_id)
    env_kwargs = run_env_kwargs(config)
    check_env_kwargs(env_id, env_kwargs)
    venv = make_mpe_env(env_id, n_envs=1, position_fn=env_position_fn(config.get("hyperparams") or {}), **env_kwargs)
    try:
        # The replay buffer is not needed to play: a one-transition one instead of the trained size.
        model = ALGO_CLASSES[algo].load(str(model_path), env=venv, device=device, buffer_size=1)
    except BaseException:
        venv.close()
        raise
    return config, model, venv


def run_row(run_path: str | Path, episodes: int, seed: int, device: str = "auto") -> dict[str, Any]:
    """The cross-play row of one run: its folder, algo, env, env_kwargs, seed and steps, then the results."""
    config, model, venv = load_run(run_path, device)
    try:
        results = cross_play(model, venv, config["env"], episodes, seed)
    finally:
        venv.close()
    return {
        "run": str(run_path),
        "algo": config["algo"],
        "env": config["env"],
        "env_kwargs": to_yaml(run_env_kwargs(config), flow=True).strip(),
        "seed": config.get("seed"),
        "steps": int(model.num_timesteps),
        **results,
    }


def policy_row(name: str, env_id: str, env_kwargs: Mapping[str, Any], episodes: int, seed: int) -> dict[str, Any]:
    """The cross-play row of one of :mod:`zoo.references`' policies (``no-op``, ``random``, ``reference``)."""
    venv = make_mpe_env(env_id, n_envs=1, **env_kwargs)
    try:
        results = cross_play(make_policy(name, env_id, venv, seed), venv, env_id, episodes, seed)
    finally:
        venv.close()
    return {
        "run": name,
        "algo": name,
        "env": env_id,
        "env_kwargs": to_yaml(dict(env_kwargs), flow=True).strip(),
        "seed": None,
        "steps": 0,
        **results,
    }


CROSS_PLAY_EPISODES = 50
"""Episodes per group of the cross-play of each run (:func:`zoo.crossplay.cross_play`)."""
CROSS_PLAY_SEED = 1000
"""Cross-play episode ``i`` is reset with this seed + ``i``: the held-out seeds of ``zoo.references``."""


def write_cross_play(
    planned: Plan,
    labels_of: Mapping[Path, str],
    groups_of: Mapping[Path, str],
    out: Path,
    episodes: int = CROSS_PLAY_EPISODES,
    seed: int = CROSS_PLAY_SEED,
) -> dict[str, Any]:
    """The cross-play of every finished run of a competitive figure (:mod:`zoo.crossplay`) and of the reference
    policies, per panel: ``<figure>_crossplay.csv`` (a row per run and policy) and ``<figure>_crossplay_compare.csv``
    (the pairs of :func:`line_pairs`: the difference of mean cross-play returns and scores, with a bootstrap CI)."""
    # Here, not at the top: a study's cross-play objective has no use for the statistics (nor scipy).
    from zoo.plots import statistics

    name = planned.figure.name
    runs = [run for run in planned.runs if run.finished and run.path in labels_of]
    if not runs:
        return {}
    rows: list[dict[str, Any]] = []
    panel_kwargs: dict[str, dict[str, Any]] = {}
    for run in runs:
        config = load_run_config(run.path)
        panel_kwargs.setdefault(groups_of[run.path], run_env_kwargs(config))
    for panel, env_kwargs in panel_kwargs.items():
        for policy in POLICIES:
            row = policy_row(policy, planned.figure.env_id, env_kwargs, episodes, seed)
            rows.append({"panel": panel, "line": policy, **row})
    for run in runs:
        row = run_row(run.path, episodes, seed)
        row["run"] = shown_run_dir(run.path, planned.folder)
        rows.append({"panel": groups_of[run.path], "line": labels_of[run.path], **row})
    measures = [column for column in rows[0] if column not in ROW_KEYS and column not in ("panel", "line")]
    columns = ["panel", "line", *ROW_KEYS, *measures]
    files = {"crossplay": out / f"{name}_crossplay.csv", "crossplay_compare": out / f"{name}_crossplay_compare.csv"}
    write_csv(files["crossplay"], rows, columns)

    means = []
    for panel in panel_kwargs:
        for line in dict.fromkeys(row["line"] for row in rows if row["panel"] == panel):
            mine = [row for row in rows if row["panel"] == panel and row["line"] == line]
            means.append(
                {
                    "panel": panel,
                    "line": line,
                    "seeds": len(mine) if mine[0]["algo"] not in POLICIES else "-",
                    **{m: f"{np.mean([row[m] for row in mine]):.2f}" for m in measures},
                }
            )
    compared = []
    lines = [argparse.Namespace(label=labels_of[run.path], algo=run.algo) for run in runs]
    for panel in panel_kwargs:
        for a, b in line_pairs(planned, lines):
            side = {
                label: [
                    row for row in rows if (row["panel"], row["line"]) == (panel, label) and row["algo"] not in POLICIES
                ]
                for label in (a, b)
            }
            if not side[a] or not side[b]:
                continue
            for measure in measures:
                values_a = np.array([row[measure] for row in side[a]], dtype=np.float64)
                values_b = np.array([row[measure] for row in side[b]], dtype=np.float64)
                low, high = statistics.difference_interval(values_a, values_b, 0.95, 2000, 0)
                difference = float(values_a.mean() - values_b.mean())
                verdict = statistics.difference_verdict(a, b, low, high)
                compared.append(
                    {
                        "panel": panel,
                        "measure": measure,
                        "a": a,
                        "b": b,
                        "n_seeds_a": len(values_a),
                        "n_seeds_b": len(values_b),
                        "mean_a": float(values_a.mean()),
                        "mean_b": float(values_b.mean()),
                        "difference": difference,
                        "difference_low": low,
                        "difference_high": high,
                        "verdict": verdict,
                    }
                )
    write_csv(files["crossplay_compare"], compared, columns_of(compared) if compared else None)
    compare_md = ""
    if compared:
        compare_md = markdown_table(
            [
                {
                    "panel": row["panel"] or "-",
                    "measure": row["measure"],
                    "a − b": f"{row['a']} − {row['b']}",
                    "seeds": f"{row['n_seeds_a']} / {row['n_seeds_b']}",
                    "mean a / b": f"{row['mean_a']:.2f} / {row['mean_b']:.2f}",
                    "difference (95% CI)": f"{row['difference']:+.2f} [{row['difference_low']:+.2f}, "
                    f"{row['difference_high']:+.2f}]"
                    if not math.isnan(row["difference_low"])
                    else f"{row['difference']:+.2f} (no CI)",
                    "verdict": row["verdict"],
                }
                for row in compared
            ]
        )
    return {
        "files": files,
        "markdown": markdown_table(
            [{**row, "panel": row["panel"] or "-"} for row in means], ["panel", "line", "seeds", *measures]
        ),
        "compare_markdown": compare_md,
    }


def make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m zoo.crossplay",
        description="Score each agent group of trained runs (or of reference policies) against the hand-coded "
        "reference playing the other groups.",
    )
    parser.add_argument("runs", nargs="*", help="run folders written by zoo.train (their final model is played)")
    parser.add_argument(
        "--policies", nargs="+", default=[], choices=POLICIES, help="reference policies to score the same way"
    )
    parser.add_argument("--env", type=env_arg, help="the environment of --policies (default: the runs')")
    parser.add_argument("--env-kwargs", nargs="+", default=[], help="its arguments, key:value (default: the runs')")
    parser.add_argument("--episodes", type=int, default=50, help="episodes per group (default: 50)")
    parser.add_argument("--seed", type=int, default=1000, help="episode i is reset with seed + i (default: 1000)")
    parser.add_argument("--out", help="write the table as CSV here")
    parser.add_argument("--device", default="auto", help="torch device of the models (default: auto)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default: 1)")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Print (and with ``--out`` write) the cross-play table; return 0."""
    parser = make_parser()
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        check_int("--episodes", args.episodes)
        check_int("--threads", args.threads)
        if not args.runs and not args.policies:
            raise ValueError("give run folders, --policies, or both")
        configs = []
        for run in args.runs:
            config = load_run_config(run)
            if not config or "env" not in config:
                raise ValueError(f"{run} is not a run of zoo.train: no config.yml with its algo and env")
            model_in_run(run, config["env"])
            configs.append(config)
        envs = {(config["env"], repr(run_env_kwargs(config))) for config in configs}
        if len(envs) > 1:
            raise ValueError(f"the runs are of different environments {sorted(envs)}: score one environment at a time")
        env_id = args.env or (configs[0]["env"] if configs else None)
        if env_id is None:
            raise ValueError("--policies needs --env (or run folders to take it from)")
        if configs and env_id != configs[0]["env"]:
            raise ValueError(f"--env {env_id}, but the runs are of {configs[0]['env']}")
        env_kwargs = parse_kv(args.env_kwargs) if args.env_kwargs else (run_env_kwargs(configs[0]) if configs else {})
        check_env_kwargs(env_id, env_kwargs)
        probe = make_mpe_env(env_id, n_envs=1, **env_kwargs)
        try:
            check_cross_play_env(env_id, probe)
            groups = list(probe.agent_groups.names)
        finally:
            probe.close()
    except (ValueError, TypeError) as error:
        parser.error(str(error))
    th.set_num_threads(args.threads)
    rows = [policy_row(name, env_id, env_kwargs, args.episodes, args.seed) for name in args.policies]
    rows += [run_row(run, args.episodes, args.seed, args.device) for run in args.runs]
    columns = [*ROW_KEYS, *groups, SCORE]
    print(markdown_table(rows, columns))
    if args.out:
        write_csv(Path(args.out), rows, columns)
        print(f"Wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
