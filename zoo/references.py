"""Reference policies for the MPE evaluations (``python -m zoo.references``): the returns a learned policy is
measured against.

Three policies, each with SB3's ``predict`` so that :func:`sb3_maddpgk.common.evaluation.evaluate_policy` scores
it as it scores a model:

- ``no-op`` (:class:`NoOpPolicy`): every agent takes action 0, mpe2's "no action" (all zeros with continuous
  actions);
- ``random`` (:class:`RandomPolicy`): uniform random actions from a seeded generator;
- ``reference`` (:class:`SpreadReference`, :class:`TagReference`, :class:`AdversaryReference`): a hand-coded
  controller that reads the simulator state of every env copy (a :class:`Scene`: the agents' positions and
  velocities and the landmarks' positions), from mpe2's ``env.unwrapped.world`` or from a
  :class:`~wrappers.jaxmarl.JaxMarlVecEnv`'s JAX state (``venv.state``):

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

Example (the references of ``docs/results/references.csv`` and ``references_jaxmarl.csv``, see
docs/reproducing.md)::

    python -m zoo.references --out docs/results/references.csv
    python -m zoo.references --envs simple_spread_v4 --N 3 5 9 --episodes 200 --seed 1000
    python -m zoo.references --envs simple_spread_v4 --N 3 --backend mpe2 jaxmarl --episodes 100 \
        --out docs/results/references_jaxmarl.csv
    python -m zoo.references --envs simple_spread_v4 --env-kwargs-grid N:24,48 num_agent_neighbors:2 \
        num_landmark_neighbors:3 --backend jaxmarl --episodes 100 --out docs/results/references_jaxmarl.csv --append

``--backend`` evaluates on mpe2 (the default: one copy, as the zoo's evaluation env) and/or on JaxMARL's MPE
(``jaxmarl``: ``--n-envs`` copies stepped together, :func:`wrappers.make_jaxmarl_env`; no benchmark metrics),
each row saying which in its ``backend`` column. Episode ``i`` is reset with seed ``seed + i`` (the held-out
evaluation seeds) on either (the two simulators draw other starts from the same seed, so they agree in the
mean, not episode by episode); its score is the team return (the sum over agents) that ``evaluate_policy`` and
the zoo's ``EvalCallback`` report, with each group's return and the MADDPG paper's benchmark metrics
(:mod:`wrappers.task_metrics`) where the environment has them. :func:`load_references` reads the CSV back (one
backend's rows) and :func:`gap_closed` places a return between no-op and reference.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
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
from zoo.config import BACKENDS, check_backend_name, env_arg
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
"""The columns every row of the CSV has, first; ``backend``, group returns and benchmark metrics follow (a row
without ``backend``, as the CSVs written before it, is of mpe2)."""

REFERENCES_OUT = {"mpe2": "docs/results/references.csv", "jaxmarl": "docs/results/references_jaxmarl.csv"}
"""``--out`` without it: the mpe2 references' CSV when only mpe2 is evaluated, else the jaxmarl one's."""

JAXMARL_EVAL_ENVS = 100
"""Copies of a jaxmarl evaluation without ``--n-envs`` (at most the episodes)."""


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


@dataclass(frozen=True)
class Scene:
    """What a hand-coded controller reads of one env copy, its agents in the simulator's order."""

    positions: np.ndarray
    """The agents' positions, ``[n_agents, 2]``."""
    velocities: np.ndarray
    """The agents' velocities, ``[n_agents, 2]``."""
    landmarks: np.ndarray
    """The landmarks' positions (simple_tag's obstacles), ``[n_landmarks, 2]``."""
    adversary: np.ndarray
    """Which agents are adversaries, ``[n_agents]`` booleans."""
    coast: float
    """Distance travelled with no force per unit of speed (``dt / damping``)."""

    @classmethod
    def of_world(cls, world) -> Scene:
        """The scene of an mpe2 ``world``."""
        return cls(
            np.array([agent.state.p_pos for agent in world.agents]),
            np.array([agent.state.p_vel for agent in world.agents]),
            np.array([landmark.state.p_pos for landmark in world.landmarks]).reshape(-1, 2),
            np.array([bool(getattr(agent, "adversary", False)) for agent in world.agents]),
            world.dt / world.damping,
        )


def _jaxmarl_vec_env_class():
    try:
        from wrappers.jaxmarl import JaxMarlVecEnv
    except ImportError:  # pragma: no cover - the wrapper imports no JAX until an env is made
        return None
    return JaxMarlVecEnv


class WorldController:
    """A hand-coded policy that reads each env copy's simulator state as a :class:`Scene`; subclasses give
    :meth:`targets`.

    :param venv: the env it acts in: mpe2 copies (a :class:`~sb3_maddpgk.common.vec_env.PettingZooVecEnv` reads
        the worlds in place, a subprocess one copies them every step) or a
        :class:`~wrappers.jaxmarl.JaxMarlVecEnv` (its JAX state, every copy in one transfer)
    :raises ValueError: if the env has neither an mpe2 world nor a JaxMARL state
    """

    env_id = ""

    def __init__(self, venv: MultiAgentVecEnv):
        self.venv = venv
        jaxmarl = _jaxmarl_vec_env_class()
        self.jaxmarl = jaxmarl is not None and isinstance(venv, jaxmarl)
        if self.jaxmarl:
            env = venv.model.env
            self.agent_names = list(venv.model.agents)
            self._adversary = np.asarray(venv.model.is_adversary, dtype=bool)
            self._coast = float(env.dt) / float(env.damping)
        else:
            try:
                worlds = venv.get_attr("world")
            except AttributeError:
                raise ValueError(
                    f"{type(self).__name__} reads the mpe2 world or the JaxMARL state, which "
                    f"{type(venv).__name__} has not"
                ) from None
            self.agent_names = [agent.name for agent in worlds[0].agents]
        names = self.agent_names
        if sorted(names) != sorted(venv.possible_agents):
            raise ValueError(f"the world's agents {names} are not the env's {venv.possible_agents}")
        self.order = [names.index(agent) for agent in venv.possible_agents]

    def scenes(self) -> list[Scene]:
        """Every copy's :class:`Scene`, the agents in the simulator's order.

        :raises RuntimeError: a JaxMARL env not reset yet
        """
        if not self.jaxmarl:
            return [Scene.of_world(world) for world in self.venv.get_attr("world")]
        state = self.venv.state
        if state is None:
            raise RuntimeError("Call reset() before predict(): the JaxMARL env has no state yet")
        n = self.venv.n_agents
        positions, velocities = np.asarray(state.p_pos, dtype=np.float64), np.asarray(state.p_vel, dtype=np.float64)
        return [
            Scene(positions[e, :n], velocities[e, :n], positions[e, n:], self._adversary, self._coast)
            for e in range(self.venv.num_envs)
        ]

    def targets(self, scene: Scene) -> np.ndarray:
        """Where each agent of ``scene`` should go, ``[n_agents, 2]`` (the scene's order)."""
        raise NotImplementedError

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        actions = _zero_actions(self.venv)
        for e, scene in enumerate(self.scenes()):
            positions, velocities = scene.positions[self.order], scene.velocities[self.order]
            targets = self.targets(scene)[self.order]
            moves = move_actions(targets - positions, velocities, scene.coast)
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

    def targets(self, scene: Scene) -> np.ndarray:
        return scene.landmarks[assign(scene.positions, scene.landmarks)]


class TagReference(WorldController):
    """simple_tag_v4: adversaries chase the nearest good agent, good agents flee and keep off the edge."""

    env_id = "simple_tag_v4"

    def targets(self, scene: Scene) -> np.ndarray:
        positions, adversary = scene.positions, scene.adversary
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

    def targets(self, scene: Scene) -> np.ndarray:
        positions, adversary, landmarks = scene.positions, scene.adversary, scene.landmarks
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


def check_backend(backend: str, env_id: str, env_kwargs: Mapping[str, Any]) -> None:
    """Check that ``backend`` (one of :data:`zoo.config.BACKENDS`) runs ``env_id`` with ``env_kwargs``, without
    making an env (nor, on jaxmarl, importing JAX).

    :raises ValueError: an unknown backend, or arguments it does not take, naming them
    """
    check_backend_name(backend)
    if backend == "jaxmarl":
        from wrappers.jaxmarl import task_arguments

        task_arguments(env_id, dict(env_kwargs))
    else:
        from wrappers.mpe import check_env_kwargs

        check_env_kwargs(env_id, env_kwargs)


def make_reference_env(
    env_id: str, env_kwargs: Mapping[str, Any], backend: str = "mpe2", n_envs: int = 1
) -> MultiAgentVecEnv:
    """The env of an evaluation: on mpe2, one copy made as the zoo's evaluation env
    (:func:`zoo.experiment.make_eval_env`), with mpe2's ``benchmark_data=True`` where the environment has benchmark
    metrics; on jaxmarl, ``n_envs`` copies of :func:`wrappers.make_jaxmarl_env` (which has no benchmark data).

    :raises ValueError: an unknown backend, ``n_envs`` other than 1 on mpe2, or arguments the backend does not take
    """
    check_backend(backend, env_id, env_kwargs)
    check_int("n_envs", n_envs)
    if backend == "jaxmarl":
        from wrappers.jaxmarl import make_jaxmarl_env

        return make_jaxmarl_env(env_id, n_envs=n_envs, **env_kwargs)
    if n_envs != 1:
        raise ValueError(f"n_envs={n_envs}: the mpe2 references are evaluated on one copy, as the zoo's evaluation")
    kwargs = {**env_kwargs, "benchmark_data": True} if has_benchmark(env_id) else dict(env_kwargs)
    return make_mpe_env(env_id, n_envs=1, **kwargs)


def _batches(episodes: int, n_envs: int, seed: int) -> list[tuple[int, int]]:
    """``(episodes, seed)`` of each ``evaluate_policy`` call that plays episode ``i`` from seed ``seed + i`` on
    ``n_envs`` copies (copy ``e`` reset with ``seed + e``): a full batch on every copy; a last, smaller one of
    ``r`` episodes counts SB3's last ``r`` copies, so its seed is shifted back by the copies it does not count."""
    out = []
    for start in range(0, episodes, n_envs):
        count = min(n_envs, episodes - start)
        out.append((count, seed + start - (n_envs - count)))
    return out


def evaluate_reference(
    policy_name: str,
    env_id: str,
    env_kwargs: Mapping[str, Any],
    episodes: int = 200,
    seed: int = 1000,
    backend: str = "mpe2",
    n_envs: int | None = None,
) -> dict[str, np.ndarray]:
    """Per-episode results of a reference policy: episode ``i`` reset with seed ``seed + i``, through
    :func:`sb3_maddpgk.common.evaluation.evaluate_policy`.

    :param backend: ``mpe2`` (one copy, an episode at a time) or ``jaxmarl`` (``n_envs`` copies at a time,
        default ``min(episodes, JAXMARL_EVAL_ENVS)``; no benchmark metrics)
    :return: ``"return"`` (team return), ``"return_<group>"`` for each group of an env with several, and each
        benchmark metric, ``[episodes]`` arrays
    """
    check_int("episodes", episodes)
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ValueError(f"seed must be an integer, got {seed!r}")
    if n_envs is None:
        n_envs = min(episodes, JAXMARL_EVAL_ENVS) if backend == "jaxmarl" else 1
    venv = make_reference_env(env_id, env_kwargs, backend, n_envs)
    try:
        policy = make_policy(policy_name, env_id, venv, seed)
        groups = [group.name for group in venv.agent_groups] if len(venv.agent_groups.groups) > 1 else []
        recorder = BenchmarkRecorder(env_id) if backend == "mpe2" and has_benchmark(env_id) else None
        returns, group_returns = [], {group: [] for group in groups}

        def callback(locals_: dict[str, Any], globals_: dict[str, Any]) -> None:
            if recorder is not None:
                recorder(locals_, globals_)
            if locals_["done"]:
                for group in groups:
                    group_returns[group].append(locals_["info"]["episode"]["group_returns"][group])

        for count, first in _batches(episodes, venv.num_envs, seed):
            venv.seed(first)
            episode_returns, _ = evaluate_policy(
                policy, venv, n_eval_episodes=count, callback=callback, return_episode_rewards=True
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
    env_id: str,
    env_kwargs: Mapping[str, Any],
    policy: str,
    episodes: int,
    seed: int,
    results: Mapping[str, np.ndarray],
    backend: str = "mpe2",
) -> dict[str, Any]:
    """One CSV row: :data:`KEY_COLUMNS`, ``backend``, then ``<name>_mean`` and ``<name>_sem`` of each other
    result."""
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
        "backend": backend,
    }
    for name, values in results.items():
        if name != "return":
            row[f"{name}_mean"] = float(values.mean())
            row[f"{name}_sem"] = float(values.std(ddof=1) / math.sqrt(len(values))) if len(values) > 1 else 0.0
    return row


def reference_rows(
    points: Sequence[tuple[str, Mapping[str, Any]]],
    episodes: int = 200,
    seed: int = 1000,
    verbose: bool = False,
    backends: Sequence[str] = ("mpe2",),
    n_envs: int | None = None,
) -> list[dict[str, Any]]:
    """The rows of every policy (the hand-coded one where the environment has it) at every point
    ``(env id, env kwargs)``, on each of ``backends`` (``n_envs``: jaxmarl's copies)."""
    rows = []
    for env_id, env_kwargs in points:
        for backend in backends:
            for policy in POLICIES:
                if policy == "reference" and env_id not in REFERENCES:
                    continue
                copies = n_envs if backend == "jaxmarl" else None
                results = evaluate_reference(policy, env_id, env_kwargs, episodes, seed, backend, copies)
                rows.append(summary_row(env_id, env_kwargs, policy, episodes, seed, results, backend))
                if verbose:
                    label = kwargs_label(env_kwargs) or "-"
                    print(f"{env_id} {label} {backend} {policy}: {rows[-1]['return_mean']:.2f}", flush=True)
    return rows


def gap_closed(value: float, noop: float, reference: float) -> float:
    """How much of the way from no-op to the reference a return goes: ``(value - noop) / (reference - noop)``;
    0 at no-op, 1 at the reference, above 1 past it.

    :raises ValueError: if ``reference`` equals ``noop`` (no gap to close)
    """
    if reference == noop:
        raise ValueError(f"the reference return {reference!r} equals the no-op return: there is no gap to close")
    return (value - noop) / (reference - noop)


def load_references(path: str | Path, backend: str = "mpe2") -> dict[tuple[str, str], dict[str, dict[str, Any]]]:
    """The rows of one backend of the CSV of ``python -m zoo.references`` by ``(env id, env kwargs label)`` (the
    label as :func:`zoo.runs.kwargs_label` writes it, ``"N5"``, ``""`` for none: the ``group`` of
    :mod:`zoo.plots`), then by policy: that row, numbers as floats (``episodes`` and ``seed`` as ints).

    :param backend: whose rows: ``mpe2`` (the default, and the rows without a ``backend``, as the CSVs written
        before it) or ``jaxmarl``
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
        if (row.get("backend") or "mpe2") != backend:
            continue
        env_kwargs = load_yaml(row["env_kwargs"]) if row["env_kwargs"] else {}
        if not isinstance(env_kwargs, Mapping):
            raise ValueError(
                f"{path}, line {line}: env_kwargs must be a mapping such as {{N: 3}}, got {row['env_kwargs']!r}"
            )
        values: dict[str, Any] = {}
        for key, cell in row.items():
            if key in ("env", "env_kwargs", "policy", "backend"):
                values[key] = cell
            elif key in ("episodes", "seed"):
                values[key] = int(cell)
            else:
                values[key] = float(cell) if cell != "" else math.nan
        values["env_kwargs"] = dict(env_kwargs)
        values["backend"] = backend
        out.setdefault((row["env"], kwargs_label(env_kwargs)), {})[row["policy"]] = values
    return out


def table(rows: Sequence[Mapping[str, Any]]) -> str:
    """The rows as a Markdown table: the team return (and its standard error) and the group returns and
    benchmark metrics."""
    extra = [column for row in rows for column in row if column.endswith("_mean") and column != "return_mean"]
    columns = ["env", "env_kwargs", "policy", "backend", "return_mean", "return_sem", *dict.fromkeys(extra)]
    headers = [
        "env",
        "env_kwargs",
        "policy",
        "backend",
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
    parser.add_argument(
        "--backend",
        nargs="+",
        choices=BACKENDS,
        default=["mpe2"],
        help="the simulators to evaluate on: mpe2 (the default: one copy, as the zoo's evaluation env) and/or "
        "jaxmarl (--n-envs copies stepped together; no benchmark metrics)",
    )
    parser.add_argument(
        "--n-envs",
        type=int,
        default=None,
        help=f"jaxmarl: copies evaluated together (default: the episodes, at most {JAXMARL_EVAL_ENVS})",
    )
    parser.add_argument(
        "--out",
        default=None,
        help=f"the CSV to write (default: {REFERENCES_OUT['mpe2']} for mpe2 alone, else {REFERENCES_OUT['jaxmarl']})",
    )
    parser.add_argument(
        "--append",
        action="store_true",
        help="keep the rows of --out, replacing those of the same environment, arguments, backend and policy",
    )
    return parser


def merge_rows(old: Sequence[Mapping[str, Any]], new: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """``old`` rows (read back from a CSV) without those ``new`` replaces (the same env, env kwargs, backend and
    policy; a row without a backend is of mpe2), then ``new``."""

    def key(row: Mapping[str, Any]) -> tuple:
        kwargs = row["env_kwargs"]
        kwargs = kwargs_label(load_yaml(kwargs) or {}) if isinstance(kwargs, str) else kwargs_label(kwargs)
        return row["env"], kwargs, row.get("backend") or "mpe2", row["policy"]

    replaced = {key(row) for row in new}
    return [dict(row) for row in old if key(row) not in replaced] + [dict(row) for row in new]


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
    backends = list(dict.fromkeys(args.backend))
    out = Path(args.out or REFERENCES_OUT["mpe2" if backends == ["mpe2"] else "jaxmarl"])
    old: list[dict[str, Any]] = []
    try:
        check_int("--episodes", args.episodes)
        if args.n_envs is not None:
            check_int("--n-envs", args.n_envs)
            if "jaxmarl" not in backends:
                raise ValueError(f"--n-envs {args.n_envs} is for --backend jaxmarl; mpe2 is evaluated on one copy")
        points = points_of(args)
        for env_id, env_kwargs in points:
            for backend in backends:  # every point's arguments checked before any episode (and before JAX)
                if backend == "mpe2":
                    make_reference_env(env_id, env_kwargs).close()
                else:
                    check_backend(backend, env_id, env_kwargs)
        if args.append and out.is_file():
            load_references(out)  # a CSV of references, or refused before any episode
            with open(out, newline="") as f:
                old = list(csv.DictReader(f))
    except (ValueError, OSError) as error:
        parser.error(str(error))
    rows = reference_rows(points, args.episodes, args.seed, verbose=True, backends=backends, n_envs=args.n_envs)
    print(table(rows))
    rows = merge_rows(old, rows)
    columns = [*KEY_COLUMNS, *dict.fromkeys(c for row in rows for c in row if c not in KEY_COLUMNS)]
    print(f"references: {write_csv(out, rows, columns)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
