"""The MADDPG paper's benchmark metrics (Lowe et al., 2017, Tables 2 and 3) for mpe2 environments.

An mpe2 environment made with ``benchmark_data=True`` puts ``{"benchmark_data": value}`` in every agent's
info at every step (not at reset). An :class:`EpisodeBenchmark` is given each step's per-agent infos,
``infos[i]["agent_infos"]`` of env copy ``i`` of a :class:`~sb3_maddpgk.common.vec_env.MultiAgentVecEnv`,
with :meth:`EpisodeBenchmark.step`, and returns the episode's metrics, as floats, with
:meth:`EpisodeBenchmark.end_episode`. :class:`BenchmarkRecorder` does this for every env copy as the
``callback`` of :func:`sb3_maddpgk.common.evaluation.evaluate_policy`.

Metrics by environment (a "step" is one step of the episode, the last one included):

``simple_spread_v4`` (cooperative navigation, :class:`SpreadBenchmark`). Each agent reports
``(reward, collisions, min_dists, occupied_landmarks)``, where ``min_dists`` and ``occupied_landmarks`` are
the same for all agents and ``collisions`` counts the other agents that agent collides with.

- ``avg_distance``: the mean over the episode's steps of ``min_dists``, the sum over landmarks of the
  distance from the landmark to its nearest agent;
- ``collisions``: the number of colliding agent pairs (closer than the sum of their sizes) summed over
  the episode's steps; at each step the agents' collision counts are summed and halved, as each pair
  is counted by both of its agents;
- ``occupied_landmarks``: the number of landmarks with an agent closer than 0.1, at the last step.

``simple_tag_v4`` (predator-prey, :class:`TagBenchmark`). An adversary reports how many good agents it
touches (closer than the sum of their sizes); a good agent reports 0.

- ``touches``: adversary / good agent touches, summed over the adversaries and the episode's steps.

``simple_adversary_v3`` (physical deception, :class:`AdversaryBenchmark`). An adversary reports its squared
distance to the goal landmark; a good agent reports its squared distances to each landmark and then
to the goal landmark. All at the last step of the episode:

- ``agent_goal_distance``: the distance from the goal landmark to the nearest good agent;
- ``adversary_goal_distance``: the distance from the goal landmark to the nearest adversary;
- ``agent_success``: 1.0 if ``agent_goal_distance`` is less than the success distance
  (:data:`SUCCESS_DISTANCE`, 0.1, unless given), else 0.0;
- ``adversary_success``: 1.0 if ``adversary_goal_distance`` is less than the success distance, else 0.0.

Distances are true (Euclidean) distances, the square roots of the values the environment reports.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np

BENCHMARK_KEY = "benchmark_data"
"""Key of an agent's benchmark data in its per-step info (mpe2 with ``benchmark_data=True``)."""

SUCCESS_DISTANCE = 0.1
"""Distance to the goal landmark under which an agent of simple_adversary has reached it."""


def _benchmark_data(agent_infos: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    if not isinstance(agent_infos, Mapping) or not agent_infos:
        raise ValueError(f"Expected a non-empty mapping of agent name -> info dict, got {agent_infos!r}")
    data = {}
    for agent, info in agent_infos.items():
        if not isinstance(info, Mapping) or BENCHMARK_KEY not in info:
            raise ValueError(
                f"The info of agent {agent!r} has no {BENCHMARK_KEY!r} entry (got {info!r}): "
                "make the environment with benchmark_data=True"
            )
        data[agent] = info[BENCHMARK_KEY]
    return data


class EpisodeBenchmark:
    """Accumulates one environment's benchmark metrics over an episode (see the module docstring).

    Call :meth:`step` with the per-agent infos of every step of the episode, then :meth:`end_episode`.
    """

    env_id: ClassVar[str] = ""
    """The environment id the metrics belong to."""
    metrics: ClassVar[tuple[str, ...]] = ()
    """Names of the metrics :meth:`end_episode` returns, in order."""

    def __init__(self) -> None:
        self.n_steps = 0
        self._reset()

    def _reset(self) -> None:
        raise NotImplementedError

    def _step(self, data: dict[str, Any]) -> None:
        raise NotImplementedError

    def _result(self) -> dict[str, float]:
        raise NotImplementedError

    def reset(self) -> None:
        """Forget the steps seen since the last :meth:`end_episode`."""
        self.n_steps = 0
        self._reset()

    def step(self, agent_infos: Mapping[str, Mapping[str, Any]]) -> None:
        """Take one step's per-agent infos (agent name -> info dict holding ``"benchmark_data"``).

        :raises ValueError: an info without benchmark data, or benchmark data not of this environment
        """
        self._step(_benchmark_data(agent_infos))
        self.n_steps += 1

    def end_episode(self) -> dict[str, float]:
        """The metrics of the episode whose steps were given, as floats; starts a new episode.

        :raises ValueError: if no step was given
        """
        if self.n_steps == 0:
            raise ValueError(f"{type(self).__name__}: the episode has no steps; call step() at every step first")
        result = self._result()
        self.reset()
        return result


def _sequence(env_id: str, agent: str, value: Any, length: int | None = None) -> tuple:
    if np.ndim(value) != 1 or (length is not None and len(value) != length):
        expected = f"a sequence of {length} numbers" if length is not None else "a sequence of numbers"
        raise ValueError(f"{env_id}: expected {expected} as {BENCHMARK_KEY} of agent {agent!r}, got {value!r}")
    return tuple(value)


def _number(env_id: str, agent: str, value: Any) -> float:
    if np.ndim(value) != 0 or isinstance(value, (bool, str)):
        raise ValueError(f"{env_id}: expected a number as {BENCHMARK_KEY} of agent {agent!r}, got {value!r}")
    return float(value)


class SpreadBenchmark(EpisodeBenchmark):
    """simple_spread_v4: ``avg_distance``, ``collisions``, ``occupied_landmarks``."""

    env_id = "simple_spread_v4"
    metrics = ("avg_distance", "collisions", "occupied_landmarks")

    def _reset(self) -> None:
        self._distance_sum = 0.0
        self._collision_count = 0.0
        self._occupied = 0.0

    def _step(self, data: dict[str, Any]) -> None:
        values = [_sequence(self.env_id, agent, value, 4) for agent, value in data.items()]
        # min_dists and occupied_landmarks are computed over all agents, so every agent reports the same.
        _, _, min_dists, occupied = values[0]
        self._distance_sum += float(min_dists)
        self._collision_count += sum(float(value[1]) for value in values)
        self._occupied = float(occupied)

    def _result(self) -> dict[str, float]:
        return {
            "avg_distance": self._distance_sum / self.n_steps,
            "collisions": self._collision_count / 2.0,
            "occupied_landmarks": self._occupied,
        }


class TagBenchmark(EpisodeBenchmark):
    """simple_tag_v4: ``touches``."""

    env_id = "simple_tag_v4"
    metrics = ("touches",)

    def _reset(self) -> None:
        self._touches = 0.0

    def _step(self, data: dict[str, Any]) -> None:
        self._touches += sum(_number(self.env_id, agent, value) for agent, value in data.items())

    def _result(self) -> dict[str, float]:
        return {"touches": self._touches}


class AdversaryBenchmark(EpisodeBenchmark):
    """simple_adversary_v3: ``agent_success``, ``adversary_success``, ``agent_goal_distance``,
    ``adversary_goal_distance``.

    Adversaries are told from good agents by their benchmark data: a number for an adversary, a
    sequence for a good agent.

    :param success_distance: a goal distance less than this counts as a success
    :raises ValueError: if ``success_distance`` is not a positive finite number
    """

    env_id = "simple_adversary_v3"
    metrics = ("agent_success", "adversary_success", "agent_goal_distance", "adversary_goal_distance")

    def __init__(self, success_distance: float = SUCCESS_DISTANCE) -> None:
        if (
            isinstance(success_distance, bool)
            or not isinstance(success_distance, (int, float))
            or not math.isfinite(success_distance)
            or success_distance <= 0
        ):
            raise ValueError(f"success_distance must be a positive finite number, got {success_distance!r}")
        self.success_distance = float(success_distance)
        super().__init__()

    def _reset(self) -> None:
        self._agent_distance = math.nan
        self._adversary_distance = math.nan

    def _step(self, data: dict[str, Any]) -> None:
        agent_squared, adversary_squared = [], []
        for agent, value in data.items():
            if np.ndim(value) == 0:
                adversary_squared.append(_number(self.env_id, agent, value))
            else:
                # squared distances to each landmark, then to the goal landmark
                agent_squared.append(float(_sequence(self.env_id, agent, value)[-1]))
        if not agent_squared or not adversary_squared:
            raise ValueError(
                f"{self.env_id}: expected benchmark data of at least one adversary (a number) and one good "
                f"agent (a sequence), got {data!r}"
            )
        self._agent_distance = math.sqrt(min(agent_squared))
        self._adversary_distance = math.sqrt(min(adversary_squared))

    def _result(self) -> dict[str, float]:
        return {
            "agent_success": float(self._agent_distance < self.success_distance),
            "adversary_success": float(self._adversary_distance < self.success_distance),
            "agent_goal_distance": self._agent_distance,
            "adversary_goal_distance": self._adversary_distance,
        }


BENCHMARKS: dict[str, type[EpisodeBenchmark]] = {
    cls.env_id: cls for cls in (SpreadBenchmark, TagBenchmark, AdversaryBenchmark)
}
"""Episode accumulators by environment id."""


def has_benchmark(env_id: str) -> bool:
    """Whether the environment ``env_id`` has benchmark metrics."""
    return env_id in BENCHMARKS


def _benchmark_class(env_id: str) -> type[EpisodeBenchmark]:
    if env_id not in BENCHMARKS:
        raise ValueError(f"{env_id!r} has no benchmark metrics; environments with metrics: {sorted(BENCHMARKS)}")
    return BENCHMARKS[env_id]


def benchmark_metrics(env_id: str) -> tuple[str, ...]:
    """Names of the metrics of ``env_id``.

    :raises ValueError: if ``env_id`` has no metrics
    """
    return _benchmark_class(env_id).metrics


def make_benchmark(env_id: str, **kwargs: Any) -> EpisodeBenchmark:
    """A new episode accumulator for ``env_id`` (``success_distance=`` for simple_adversary_v3).

    :raises ValueError: if ``env_id`` has no metrics
    """
    return _benchmark_class(env_id)(**kwargs)


def reported_benchmark(venv) -> str | None:
    """The id of the environment of ``venv``'s copies when it has metrics and reports benchmark data
    (an mpe2 environment made with ``benchmark_data=True``), else None."""
    try:
        metadata = venv.get_attr("metadata", [0])[0]
        reports = venv.get_attr(BENCHMARK_KEY, [0])[0]
    except AttributeError:
        return None
    env_id = metadata.get("name") if isinstance(metadata, Mapping) else None
    return env_id if reports is True and isinstance(env_id, str) and has_benchmark(env_id) else None


class BenchmarkRecorder:
    """Each episode's metrics during :func:`~sb3_maddpgk.common.evaluation.evaluate_policy`, given as its
    ``callback``; :attr:`episodes` lists them in the order ``evaluate_policy`` lists the episode returns.

    Use a new recorder for each evaluation (``evaluate_policy`` resets the env first).

    :param env_id: the environment whose metrics to compute
    :param kwargs: passed to the accumulator (``success_distance=`` for simple_adversary_v3)
    :raises ValueError: if ``env_id`` has no metrics
    """

    def __init__(self, env_id: str, **kwargs: Any) -> None:
        self.env_id = env_id
        self.kwargs = kwargs
        self.metrics = benchmark_metrics(env_id)
        make_benchmark(env_id, **kwargs)  # fail now on a bad argument, not at the first step
        self.accumulators: dict[int, EpisodeBenchmark] = {}
        self.episodes: list[dict[str, float]] = []

    def __call__(self, locals_: dict[str, Any], globals_: dict[str, Any]) -> None:
        i = int(locals_["i"])
        accumulator = self.accumulators.get(i)
        if accumulator is None:
            accumulator = self.accumulators[i] = make_benchmark(self.env_id, **self.kwargs)
        accumulator.step(locals_["info"]["agent_infos"])
        if locals_["done"]:
            self.episodes.append(accumulator.end_episode())

    def arrays(self) -> dict[str, np.ndarray]:
        """Each metric over the finished episodes, ``[n_episodes]`` float64 arrays."""
        return {name: np.array([episode[name] for episode in self.episodes], dtype=np.float64) for name in self.metrics}
