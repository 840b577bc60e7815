"""Reference policies for the MPE evaluations (``python -m zoo.references``): the returns a learned policy is
measured against.

Three policies, each with SB3's ``predict`` so that :func:`sb3_maddpgk.common.evaluation.evaluate_policy` scores
it as it scores a model:

- ``no-op`` (:class:`NoOpPolicy`): every agent takes action 0, mpe2's "no action" (all zeros with continuous
  actions);
- ``random`` (:class:`RandomPolicy`): uniform random actions from a seeded generator;
- ``reference`` (:class:`SpreadReference`, :class:`TagReference`, :class:`AdversaryReference`): a hand-coded
  controller that reads the simulator state (``env.unwrapped.world``) of every env copy:

  - simple_spread_v4: each step, the optimal assignment of agents to landmarks (the Hungarian algorithm,
    ``scipy.optimize.linear_sum_assignment`` on their distances), each agent moving to its landmark;
  - simple_tag_v4: each adversary chases the nearest good agent, each good agent flees the adversaries
    (weighted by inverse squared distance) and turns back from the edge of the arena;
  - simple_adversary_v3: the good agents split over the landmarks, one on each (optimal assignment, the goal
    landmark always covered: the deception of the MADDPG paper), and the adversary goes to the landmark
    nearest the good agents' centroid.

A controller moves an agent with mpe2's discrete actions (0 none, 1 -x, 2 +x, 3 -y, 4 +y; one axis a step),
on the axis of the larger remaining error once the agent's coasting is taken off: with no force the velocity
decays by ``1 - damping`` a step, so an agent moving at ``v`` still travels ``v * dt / damping``. Within
:data:`DEAD_ZONE` of its target it takes no action, so that it does not oscillate around it.

Example (the references of ``docs/results/references.csv``, see docs/reproducing.md)::

    python -m zoo.references --out docs/results/references.csv
    python -m zoo.references --envs simple_spread_v4 --N 3 5 9 --episodes 200 --seed 1000

Episode ``i`` is reset with seed ``seed + i`` (the held-out evaluation seeds); its score is the team return
(the sum over agents) that ``evaluate_policy`` and the zoo's ``EvalCallback`` report, with each group's return
and the MADDPG paper's benchmark metrics (:mod:`wrappers.task_metrics`) where the environment has them.
:func:`load_references` reads the CSV back and :func:`gap_closed` places a return between no-op and reference.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import spaces
from scipy.optimize import linear_sum_assignment

from sb3_maddpgk.common.checks import check_int
from sb3_maddpgk.common.evaluation import evaluate_policy
from sb3_maddpgk.common.vec_env import MultiAgentVecEnv
from wrappers.mpe import make_mpe_env
from wrappers.task_metrics import BenchmarkRecorder, has_benchmark
from zoo.config import env_arg
from zoo.runs import kwargs_label
from zoo.sweep import parse_grid
from zoo.tables import markdown_table, write_csv
from zoo.yaml_io import load_yaml, to_yaml

DEAD_ZONE = 0.05
"""Remaining error (after coasting) under which a controller takes no action: about a quarter of the distance
one step's push carries a simple_spread agent (accel 5, dt 0.1, damping 0.25: 0.2)."""

EDGE = 0.8
"""Distance from the centre past which a fleeing good agent of simple_tag turns back (its boundary penalty
starts at 0.9)."""

POLICIES = ("no-op", "random", "reference")
"""Policy names, in the order they are evaluated."""

DEFAULT_POINTS: tuple[tuple[str, dict[str, Any]], ...] = (
    ("simple_spread_v4", {"N": 3}),
    ("simple_spread_v4", {"N": 5}),
    ("simple_spread_v4", {"N": 9}),
    ("simple_tag_v4", {}),
    ("simple_adversary_v3", {"N": 2}),
    ("simple_adversary_v3", {"N": 3}),
    ("simple_adversary_v3", {"N": 5}),
)
"""Environments and arguments evaluated without ``--envs``: the sizes of the paper's figures (zoo.reproduce)."""

KEY_COLUMNS = ("env", "env_kwargs", "policy", "episodes", "seed", "return_mean", "return_std", "return_sem")
"""The columns every row of the CSV has, first; group returns and benchmark metrics follow."""


def _zero_actions(venv: MultiAgentVecEnv) -> np.ndarray:
    space = venv.action_space
    return np.zeros((venv.num_envs, *space.shape), dtype=space.dtype)


class NoOpPolicy:
    """Every agent idle: action 0 (mpe2's "no action"), or all zeros with continuous actions.

    :param venv: the env it acts in (for the shape of the actions)
    """

    def __init__(self, venv: MultiAgentVecEnv):
        self.venv = venv

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        return _zero_actions(self.venv), state


class RandomPolicy:
    """Uniform random actions: every discrete action equally likely, continuous ones uniform in their bounds.

    :param venv: the env it acts in
    :param seed: of its generator
    """

    def __init__(self, venv: MultiAgentVecEnv, seed: int | None = None):
        self.venv = venv
        self.rng = np.random.default_rng(seed)

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        space, n_envs = self.venv.action_space, self.venv.num_envs
        if isinstance(space, spaces.MultiDiscrete):
            return self.rng.integers(0, space.nvec, size=(n_envs, *space.shape)).astype(space.dtype), state
        return self.rng.uniform(space.low, space.high, size=(n_envs, *space.shape)).astype(space.dtype), state


def move_actions(error: np.ndarray, velocity: np.ndarray, coast: float, dead_zone: float = DEAD_ZONE) -> np.ndarray:
    """mpe2 discrete movement actions toward targets (see the module docstring).

    :param error: target minus position, ``[n, 2]``
    :param velocity: the agents' velocities, ``[n, 2]``
    :param coast: distance travelled with no force per unit of speed (``dt / damping``)
    :param dead_zone: remaining error under which an agent takes no action
    :return: ``[n]`` actions in 0..4
    """
    remaining = np.asarray(error, dtype=np.float64) - coast * np.asarray(velocity, dtype=np.float64)
    axis = np.argmax(np.abs(remaining), axis=1)
    along = remaining[np.arange(len(remaining)), axis]
    actions = 1 + 2 * axis + (along > 0)
    return np.where(np.abs(along) < dead_zone, 0, actions)


class WorldController:
    """A hand-coded policy that reads each env copy's mpe2 ``world``; subclasses give :meth:`targets`.

    :param venv: the env it acts in; a :class:`~sb3_maddpgk.common.vec_env.PettingZooVecEnv` reads the worlds in
        place, a subprocess one copies them every step
    :raises ValueError: if the env has no mpe2 world
    """

    env_id = ""

    def __init__(self, venv: MultiAgentVecEnv):
        try:
            worlds = venv.get_attr("world")
        except AttributeError:
            raise ValueError(
                f"{type(self).__name__} reads the mpe2 world, which {type(venv).__name__} has not"
            ) from None
        names = [agent.name for agent in worlds[0].agents]
        if sorted(names) != sorted(venv.possible_agents):
            raise ValueError(f"the world's agents {names} are not the env's {venv.possible_agents}")
        self.venv = venv
        self.order = [names.index(agent) for agent in venv.possible_agents]

    def targets(self, world) -> np.ndarray:
        """Where each agent of ``world.agents`` should go, ``[n_agents, 2]``."""
        raise NotImplementedError

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        actions = _zero_actions(self.venv)
        for e, world in enumerate(self.venv.get_attr("world")):
            agents = [world.agents[i] for i in self.order]
            positions = np.array([agent.state.p_pos for agent in agents])
            velocities = np.array([agent.state.p_vel for agent in agents])
            targets = self.targets(world)[self.order]
            moves = move_actions(targets - positions, velocities, world.dt / world.damping)
            if actions.ndim == 2:
                actions[e] = moves
            else:
                # continuous actions [none, -x, +x, -y, +y]: the one-hot of the discrete action pushes the same
                actions[e, np.arange(len(moves)), moves] = 1.0
        return actions, state


def assign(positions: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """The optimal assignment of positions to targets (least total distance): ``targets[assign(...)]`` is
    each position's target, ``[n_positions]`` indices."""
    cost = np.linalg.norm(positions[:, None, :] - targets[None, :, :], axis=-1)
    rows, cols = linear_sum_assignment(cost)
    out = np.zeros(len(positions), dtype=np.int64)
    out[rows] = cols
    return out


class SpreadReference(WorldController):
    """simple_spread_v4: every agent to its landmark of the optimal assignment, recomputed every step."""

    env_id = "simple_spread_v4"

    def targets(self, world) -> np.ndarray:
        positions = np.array([agent.state.p_pos for agent in world.agents])
        landmarks = np.array([landmark.state.p_pos for landmark in world.landmarks])
        return landmarks[assign(positions, landmarks)]


class TagReference(WorldController):
    """simple_tag_v4: adversaries chase the nearest good agent, good agents flee and keep off the edge."""

    env_id = "simple_tag_v4"

    def targets(self, world) -> np.ndarray:
        positions = np.array([agent.state.p_pos for agent in world.agents])
        adversary = np.array([agent.adversary for agent in world.agents])
        targets = positions.copy()
        good, bad = positions[~adversary], positions[adversary]
        for i in np.flatnonzero(adversary):
            targets[i] = good[np.argmin(np.linalg.norm(good - positions[i], axis=1))]
        for i in np.flatnonzero(~adversary):
            away = positions[i] - bad
            flee = (away / np.maximum(np.sum(away**2, axis=1, keepdims=True), 1e-6)).sum(axis=0)
            flee /= max(np.linalg.norm(flee), 1e-6)
            # past EDGE on an axis, head back towards the centre on it
            outside = np.abs(positions[i]) > EDGE
            flee[outside] = -np.sign(positions[i][outside])
            targets[i] = positions[i] + flee
        return targets


class AdversaryReference(WorldController):
    """simple_adversary_v3: good agents cover every landmark (optimal assignment), the adversary goes to the
    landmark nearest the good agents' centroid."""

    env_id = "simple_adversary_v3"

    def targets(self, world) -> np.ndarray:
        positions = np.array([agent.state.p_pos for agent in world.agents])
        adversary = np.array([agent.adversary for agent in world.agents])
        landmarks = np.array([landmark.state.p_pos for landmark in world.landmarks])
        targets = positions.copy()
        targets[~adversary] = landmarks[assign(positions[~adversary], landmarks)]
        centroid = positions[~adversary].mean(axis=0)
        targets[adversary] = landmarks[np.argmin(np.linalg.norm(landmarks - centroid, axis=1))]
        return targets


REFERENCES: dict[str, type[WorldController]] = {
    cls.env_id: cls for cls in (SpreadReference, TagReference, AdversaryReference)
}
"""The hand-coded reference of each environment that has one."""


def make_policy(name: str, env_id: str, venv: MultiAgentVecEnv, seed: int | None = None):
    """The policy ``name`` (one of :data:`POLICIES`) for ``venv``, an env of ``env_id``.

    :raises ValueError: an unknown name, or ``"reference"`` for an environment without one
    """
    if name == "no-op":
        return NoOpPolicy(venv)
    if name == "random":
        return RandomPolicy(venv, seed)
    if name == "reference":
        if env_id not in REFERENCES:
            raise ValueError(f"{env_id} has no hand-coded reference; environments with one: {sorted(REFERENCES)}")
        return REFERENCES[env_id](venv)
    raise ValueError(f"unknown policy {name!r}; expected one of {list(POLICIES)}")


def make_reference_env(env_id: str, env_kwargs: Mapping[str, Any]) -> MultiAgentVecEnv:
    """One env copy made as the zoo's evaluation env (:func:`zoo.experiment.make_eval_env`): mpe2's
    ``benchmark_data=True`` where the environment has benchmark metrics."""
    kwargs = {**env_kwargs, "benchmark_data": True} if has_benchmark(env_id) else dict(env_kwargs)
    return make_mpe_env(env_id, n_envs=1, **kwargs)


def evaluate_reference(
    policy_name: str, env_id: str, env_kwargs: Mapping[str, Any], episodes: int = 200, seed: int = 1000
) -> dict[str, np.ndarray]:
    """Per-episode results of a reference policy: episode ``i`` reset with seed ``seed + i``.

    :return: ``"return"`` (team return), ``"return_<group>"`` for each group of an env with several, and each
        benchmark metric, ``[episodes]`` arrays
    """
    check_int("episodes", episodes)
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ValueError(f"seed must be an integer, got {seed!r}")
    venv = make_reference_env(env_id, env_kwargs)
    try:
        policy = make_policy(policy_name, env_id, venv, seed)
        groups = [group.name for group in venv.agent_groups] if len(venv.agent_groups.groups) > 1 else []
        recorder = BenchmarkRecorder(env_id) if has_benchmark(env_id) else None
        returns, group_returns = [], {group: [] for group in groups}

        def callback(locals_: dict[str, Any], globals_: dict[str, Any]) -> None:
            if recorder is not None:
                recorder(locals_, globals_)
            if locals_["done"]:
                for group in groups:
                    group_returns[group].append(locals_["info"]["episode"]["group_returns"][group])

        for i in range(episodes):
            venv.seed(seed + i)
            episode_returns, _ = evaluate_policy(
                policy, venv, n_eval_episodes=1, callback=callback, return_episode_rewards=True
            )
            returns += episode_returns
    finally:
        venv.close()
    results = {"return": np.array(returns, dtype=np.float64)}
    results.update({f"return_{group}": np.array(values) for group, values in group_returns.items()})
    if recorder is not None:
        results.update(recorder.arrays())
    return results


def summary_row(
    env_id: str, env_kwargs: Mapping[str, Any], policy: str, episodes: int, seed: int, results: Mapping[str, np.ndarray]
) -> dict[str, Any]:
    """One CSV row: :data:`KEY_COLUMNS`, then ``<name>_mean`` and ``<name>_sem`` of each other result."""
    returns = results["return"]
    std = float(returns.std(ddof=1)) if len(returns) > 1 else 0.0
    row: dict[str, Any] = {
        "env": env_id,
        "env_kwargs": to_yaml(dict(env_kwargs), flow=True).strip(),
        "policy": policy,
        "episodes": episodes,
        "seed": seed,
        "return_mean": float(returns.mean()),
        "return_std": std,
        "return_sem": std / math.sqrt(len(returns)),
    }
    for name, values in results.items():
        if name != "return":
            row[f"{name}_mean"] = float(values.mean())
            row[f"{name}_sem"] = float(values.std(ddof=1) / math.sqrt(len(values))) if len(values) > 1 else 0.0
    return row


def reference_rows(
    points: Sequence[tuple[str, Mapping[str, Any]]], episodes: int = 200, seed: int = 1000, verbose: bool = False
) -> list[dict[str, Any]]:
    """The rows of every policy (the hand-coded one where the environment has it) at every point
    ``(env id, env kwargs)``."""
    rows = []
    for env_id, env_kwargs in points:
        for policy in POLICIES:
            if policy == "reference" and env_id not in REFERENCES:
                continue
            results = evaluate_reference(policy, env_id, env_kwargs, episodes, seed)
            rows.append(summary_row(env_id, env_kwargs, policy, episodes, seed, results))
            if verbose:
                print(f"{env_id} {kwargs_label(env_kwargs) or '-'} {policy}: {rows[-1]['return_mean']:.2f}", flush=True)
    return rows


def gap_closed(value: float, noop: float, reference: float) -> float:
    """How much of the way from no-op to the reference a return goes: ``(value - noop) / (reference - noop)``;
    0 at no-op, 1 at the reference, above 1 past it.

    :raises ValueError: if ``reference`` equals ``noop`` (no gap to close)
    """
    if reference == noop:
        raise ValueError(f"the reference return {reference!r} equals the no-op return: there is no gap to close")
    return (value - noop) / (reference - noop)


def load_references(path: str | Path) -> dict[tuple[str, str], dict[str, dict[str, Any]]]:
    """The CSV of ``python -m zoo.references`` by ``(env id, env kwargs label)`` (the label as
    :func:`zoo.runs.kwargs_label` writes it, ``"N5"``, ``""`` for none: the ``group`` of :mod:`zoo.plots`),
    then by policy: that row, numbers as floats (``episodes`` and ``seed`` as ints).

    :raises ValueError: a file without the columns :data:`KEY_COLUMNS`, or a row whose ``env_kwargs`` is not a
        mapping
    """
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        missing = [column for column in KEY_COLUMNS if column not in (reader.fieldnames or [])]
        if missing:
            raise ValueError(
                f"{path} is not a references CSV: it has no columns {missing} (expected {list(KEY_COLUMNS)})"
            )
        rows = list(reader)
    out: dict[tuple[str, str], dict[str, dict[str, Any]]] = {}
    for line, row in enumerate(rows, start=2):
        env_kwargs = load_yaml(row["env_kwargs"]) if row["env_kwargs"] else {}
        if not isinstance(env_kwargs, Mapping):
            raise ValueError(
                f"{path}, line {line}: env_kwargs must be a mapping such as {{N: 3}}, got {row['env_kwargs']!r}"
            )
        values: dict[str, Any] = {}
        for key, cell in row.items():
            if key in ("env", "env_kwargs", "policy"):
                values[key] = cell
            elif key in ("episodes", "seed"):
                values[key] = int(cell)
            else:
                values[key] = float(cell) if cell != "" else math.nan
        values["env_kwargs"] = dict(env_kwargs)
        out.setdefault((row["env"], kwargs_label(env_kwargs)), {})[row["policy"]] = values
    return out


def table(rows: Sequence[Mapping[str, Any]]) -> str:
    """The rows as a Markdown table: the team return (and its standard error) and the group returns and
    benchmark metrics."""
    extra = [column for row in rows for column in row if column.endswith("_mean") and column != "return_mean"]
    columns = ["env", "env_kwargs", "policy", "return_mean", "return_sem", *dict.fromkeys(extra)]
    headers = [
        "env",
        "env_kwargs",
        "policy",
        "team return",
        "sem",
        *(c.removesuffix("_mean") for c in dict.fromkeys(extra)),
    ]
    return markdown_table(rows, columns, headers)


def make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m zoo.references", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--envs",
        nargs="+",
        type=env_arg,
        default=None,
        help="environment ids (default: the sizes of the paper's figures)",
    )
    sizes = parser.add_mutually_exclusive_group()
    sizes.add_argument(
        "--env-kwargs-grid",
        nargs="+",
        default=[],
        metavar="KEY:V1,V2",
        help="environment arguments, every combination: N:3,5,9",
    )
    sizes.add_argument(
        "--N", type=int, nargs="+", default=None, help="values of N (short for --env-kwargs-grid N:3,5,9)"
    )
    parser.add_argument("--episodes", type=int, default=200, help="episodes of each policy and environment")
    parser.add_argument("--seed", type=int, default=1000, help="episode i is reset with seed + i")
    parser.add_argument("--out", default="docs/results/references.csv", help="the CSV to write")
    return parser


def points_of(args: argparse.Namespace) -> list[tuple[str, dict[str, Any]]]:
    """The ``(env id, env kwargs)`` to evaluate for the parsed arguments."""
    if args.envs is None:
        if args.N is not None or args.env_kwargs_grid:
            raise ValueError("--N and --env-kwargs-grid need --envs")
        return [(env_id, dict(kwargs)) for env_id, kwargs in DEFAULT_POINTS]
    grid = [{"N": check_int("--N", n)} for n in args.N] if args.N is not None else parse_grid(args.env_kwargs_grid)
    return [(env_id, point) for env_id in args.envs for point in grid]


def main(argv: Sequence[str] | None = None) -> int:
    import torch as th

    th.set_num_threads(1)
    parser = make_parser()
    args = parser.parse_args(argv)
    try:
        check_int("--episodes", args.episodes)
        points = points_of(args)
        for env_id, env_kwargs in points:
            make_reference_env(env_id, env_kwargs).close()  # every point's arguments checked before any episode
    except ValueError as error:
        parser.error(str(error))
    rows = reference_rows(points, args.episodes, args.seed, verbose=True)
    print(table(rows))
    columns = [*KEY_COLUMNS, *dict.fromkeys(c for row in rows for c in row if c not in KEY_COLUMNS)]
    print(f"references: {write_csv(args.out, rows, columns)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
