"""Neighbour search: for every agent, itself and then its nearest agents, as index sets.

Stacked arrays put agents on axis 1: ``positions [E, n, d] -> indices [E, n, K]``. Row ``i`` holds
agent ``i`` itself first, then its neighbours by increasing distance, ties broken by the lower
agent index. Every strategy returns exactly what the brute-force oracle returns, duplicate and
tied positions included: the accelerated ones only propose candidates, then rank them with the
oracle's own arithmetic, and send rows they cannot prove complete back to brute force.

``k`` (see :func:`validate_k`):

- ``int``: the number of neighbours excluding the agent itself, ``K = min(k, n - 1) + 1``
  (``k >= n - 1`` means every agent, sorted by distance; ``0`` means the agent alone);
- ``None``: MADDPG, every agent in the fixed environment order ``0 .. n-1`` (no sorting, and the
  agent itself is not moved to the front);
- ``dict[group, int]``: per-group counts. For an agent of group ``g`` the row is laid out in
  blocks: its own group first (itself, then its ``k_g`` nearest other members of ``g``), then each
  other group ``h`` in the environment's group order (its ``k_h`` nearest members), every block
  by increasing distance. Counts are clamped to what a group holds (``size - 1`` for the own
  group, ``size`` for the others) and groups missing from the dict count 0. Rows of a group whose
  total is shorter than the widest group's are padded at the end with the agent's own index;
  those columns are never read (:attr:`NeighborSearch.group_widths` says how many are real).

Metrics: ``"euclidean"`` on the positions; a plain callable or :class:`Distance` for a distance
function ``f(a [..., d], b [..., d]) -> [...]`` broadcasting over the leading axes (brute force
only); an :class:`Embedding` for a map ``f(x [E, n, d_in]) -> [E, n, d_out]`` after which the
Euclidean search runs in the embedded space (any strategy; the learned metric of the paper's
future work fits here). :class:`Lookahead` is a hand-made one: ``Embedding(Lookahead(h))`` ranks
agents by where they will be in ``h`` seconds if they keep their velocities, on states
``[p, v]`` (an env made with ``position_fn=wrappers.mpe_positions_and_velocities``).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from sb3_maddpgk.common.agent_groups import AgentGroups
from sb3_maddpgk.common.checks import check_int

STRATEGIES = ("auto", "brute", "kdtree", "grid")

# Brute force works on [rows, m] distance blocks of at most this many float64 elements (32 MiB),
# so that 16 envs x 4096 agents does not ask for a 2 GiB matrix.
_BRUTE_BLOCK = 1 << 22

# Volume of the unit ball in 1, 2 and 3 dimensions, to size grid cells from the point density.
_UNIT_BALL = {1: 2.0, 2: math.pi, 3: 4.0 * math.pi / 3.0}

# Index dtypes by size and the largest index each holds (np.iinfo costs microseconds per call).
_INDEX_DTYPES = tuple((np.dtype(t), int(np.iinfo(t).max)) for t in (np.uint8, np.uint16, np.uint32, np.uint64))

# Up to this many columns a whole stable sort of each row is cheaper than a partition and a sort
# of the part (per-call costs dominate; at 24 columns about 8x, at 64 the partition wins):
# python -m zoo.benchmark.neighbors does not reach rows this short, so the figure is from timing
# _smallest against _sorted alone.
_SORT_WHOLE_UP_TO = 48

# Pairs (envs x agents x agents) up to which one piece of brute force serves a whole search.
_SMALL_PAIRS = 1 << 15

# A few smallest of each row are picked by rounds of argmin (each round one pass over the rows, its pick then
# masked) rather than sorted or partitioned, up to this many: at 128 envs x 48 agents and K = 2 about 8x
# cheaper than a whole sort, at one env of 48 agents 2x; beyond about 8 picks (or on short rows of one env) the
# sort wins. Timed against _smallest's other paths alone, at 48 and 6,144 rows of 16 to 400 columns.
_ROUNDS_UP_TO = 8
# Distance entries (rows x columns) from which a call has rows enough for rounds on rows as short as 16 to 24.
_ROUNDS_MANY = 1 << 16

# Rounding slack when a candidate radius from scipy's or the grid's own arithmetic is compared
# with the oracle's exact squared distances; far above a few ulps, far below any real gap.
_SLACK = 1e-9


def index_dtype(n: int) -> np.dtype:
    """Smallest unsigned integer dtype that holds every agent index ``0 .. n-1``.

    ``uint8`` up to 256 agents, then ``uint16`` up to 65,536, then ``uint32``.

    :param n: number of agents
    """
    check_int("the number of agents", n)
    for dtype, largest in _INDEX_DTYPES:
        if n - 1 <= largest:
            return dtype
    raise ValueError(f"{n} agents do not fit a 64-bit index")


@dataclass(frozen=True)
class Distance:
    """A distance function ``fn(a [..., d], b [..., d]) -> distances [...]`` that broadcasts.

    Searched by brute force only: nothing is known about its geometry.

    :param fn: the function; it receives float64 numpy arrays
    """

    fn: Callable

    def __call__(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return self.fn(a, b)


@dataclass(frozen=True)
class Embedding:
    """A map ``fn(x [E, n, d_in]) -> [E, n, d_out]``; neighbours are Euclidean in its output space.

    :param fn: the function; it receives a float64 numpy array and may return a numpy array or a
        torch tensor
    """

    fn: Callable

    def __call__(self, x: np.ndarray) -> np.ndarray:
        out = self.fn(x)
        if hasattr(out, "detach"):
            out = out.detach().cpu().numpy()
        return np.asarray(out)


@dataclass(frozen=True)
class Lookahead:
    """Where each agent will be in ``horizon`` seconds if it keeps its velocity: ``p + horizon * v``.

    A map for :class:`Embedding` from states ``x [E, n, 2 * dim]``, each agent's position then its
    velocity ``[p, v]``, to ``[E, n, dim]``. For mpe2 (``dim=2``) the states are
    ``[p_x, p_y, v_x, v_y]``, what ``wrappers.mpe_positions_and_velocities`` reports:
    ``MADDPGK(..., env=make_mpe_env(..., position_fn=mpe_positions_and_velocities),
    metric=Embedding(Lookahead(1.0)))``. Two agents moving apart rank farther than they stand, two
    closing in nearer; a still agent ranks by its position. Picklable, so a model saved with it loads.

    :param horizon: seconds ahead, finite and > 0 (mpe2 steps 0.1 s at a time)
    :param dim: coordinates of a position (2 in mpe2); the states have twice as many columns
    :raises ValueError: for a horizon that is not a finite number > 0, or a ``dim`` below 1
    """

    horizon: float
    dim: int = 2

    def __post_init__(self):
        horizon = self.horizon
        if isinstance(horizon, bool) or not isinstance(horizon, numbers.Real) or not math.isfinite(horizon):
            raise ValueError(f"Lookahead horizon must be a finite number of seconds > 0, got {horizon!r}")
        if horizon <= 0:
            raise ValueError(f"Lookahead horizon must be > 0 seconds, got {horizon!r}")
        if not _is_int(self.dim) or self.dim < 1:
            raise ValueError(f"Lookahead dim must be an integer >= 1 (coordinates of a position), got {self.dim!r}")
        object.__setattr__(self, "horizon", float(horizon))
        object.__setattr__(self, "dim", int(self.dim))

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """``x [..., 2 * dim]`` -> ``[..., dim]``: ``x[..., :dim] + horizon * x[..., dim:]``.

        :raises ValueError: if the last axis does not hold ``2 * dim`` columns, saying which
            ``position_fn`` gives them
        """
        x = np.asarray(x, dtype=np.float64)
        width = 2 * self.dim
        if x.ndim == 0 or x.shape[-1] != width:
            got = "a scalar" if x.ndim == 0 else f"{x.shape[-1]} columns (shape {x.shape})"
            raise ValueError(
                f"Lookahead(dim={self.dim}) expects each agent's position and velocity [p, v], {width} columns "
                f"([p_x, p_y, v_x, v_y] in mpe2), got {got}: make the env with "
                "position_fn=wrappers.mpe_positions_and_velocities, or a position_fn of your own that reports [p, v]"
            )
        return x[..., : self.dim] + self.horizon * x[..., self.dim :]


def _is_int(value) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def validate_k(k, groups: AgentGroups | None = None) -> int | None | dict[str, int]:
    """Check a ``k`` and return it normalised: an ``int``, ``None``, or a dict over every group.

    :param k: neighbours per agent excluding itself (``int``), ``None`` for all agents in fixed
        order, or per-group counts ``dict[group_name, int]`` (missing groups count 0)
    :param groups: the agent groups; required for a dict
    :raises TypeError: if ``k`` or a count is not an integer (``bool`` is not one)
    :raises ValueError: if a count is negative, or a dict names unknown groups or has no groups
    """
    if k is None:
        return None
    if _is_int(k):
        if k < 0:
            raise ValueError(f"k must be >= 0 (neighbours excluding the agent itself), got {k}")
        return int(k)
    if isinstance(k, Mapping):
        if groups is None:
            raise ValueError(f"k={dict(k)!r} gives per-group counts, which need the agent groups (groups=None)")
        unknown = [name for name in k if name not in groups.names]
        if unknown:
            raise ValueError(f"k names unknown groups {unknown}; the groups are {list(groups.names)}")
        for name, count in k.items():
            if not _is_int(count):
                raise TypeError(f"k[{name!r}] must be an int, got {count!r} of type {type(count).__name__}")
            if count < 0:
                raise ValueError(f"k[{name!r}] must be >= 0, got {count}")
        return {name: int(k.get(name, 0)) for name in groups.names}
    raise TypeError(f"k must be an int, None or a dict of per-group ints, got {k!r} of type {type(k).__name__}")


def group_blocks(groups: AgentGroups, k: Mapping[str, int]) -> dict[str, tuple[tuple[int, int], ...]]:
    """Blocks of a per-group ``k`` for each group: ``(group number, count)`` in row order.

    The first block is the group itself with the agent at its head (count includes the agent);
    then every other group in environment order, zero counts kept.

    :param groups: the agent groups
    :param k: per-group counts, normalised by :func:`validate_k`
    """
    blocks = {}
    for g, group in enumerate(groups.groups):
        row = [(g, min(k[group.name], group.size - 1) + 1)]
        for h, other in enumerate(groups.groups):
            if h != g:
                row.append((h, min(k[other.name], other.size)))
        blocks[group.name] = tuple(row)
    return blocks


def _validate_metric(metric):
    if isinstance(metric, str):
        if metric != "euclidean":
            raise ValueError(f"Unknown metric {metric!r}: expected 'euclidean', a callable, Distance or Embedding")
        return "euclidean", None
    if isinstance(metric, Embedding):
        return "embedding", metric
    if isinstance(metric, Distance):
        return "distance", metric
    if callable(metric):
        return "distance", Distance(metric)
    raise TypeError(f"metric must be 'euclidean', a distance callable, Distance or Embedding, got {metric!r}")


class NeighborSearch:
    """Index sets of each agent and its nearest agents, for a batch of environments.

    ``search(positions [E, n, d]) -> [E, n, width]`` in :func:`index_dtype` ``(n)``; see the
    module docstring for the ``k`` modes and the row layout.

    Strategies (all return the brute-force result exactly):

    - ``"brute"``: pairwise squared distances in blocks of at most 4M pairs, then a partial sort
      with exact ties;
    - ``"kdtree"``: ``scipy.spatial.cKDTree`` asked for ``K + 1`` candidates (one tree per env
      from 256 agents on; below that, one tree over all envs, each shifted along an extra axis so
      that they never mix); rows whose distances come too close to call are re-ranked exactly;
    - ``"grid"``: uniform cells sized from the point density, candidates from the ``3^d`` cells
      around each agent; ``d <= 3`` only;
    - ``"auto"``: brute force up to :attr:`AUTO_BRUTE_MAX_AGENTS` agents per env, or when ``K``
      is at least :attr:`AUTO_BRUTE_MIN_SHARE` of the agents; the KD-tree otherwise. The thresholds come from
      ``python -m zoo.benchmark.neighbors`` (``docs/benchmarks-neighbors.md``); the grid was never
      the fastest there, so ``"auto"`` does not pick it. A distance callable is always searched by
      brute force.

    :param k: neighbours per agent excluding itself (``int``), ``None`` for all agents in fixed
        environment order (MADDPG), or per-group counts ``dict[group_name, int]``
    :param groups: the agent groups; required for a dict ``k``, and if given, positions must
        have ``groups.n_agents`` agents
    :param strategy: ``"auto"``, ``"brute"``, ``"kdtree"`` or ``"grid"``
    :param metric: ``"euclidean"``, a distance callable (or :class:`Distance`), or an
        :class:`Embedding` (e.g. ``Embedding(Lookahead(1.0))``)
    """

    #: ``"auto"`` uses brute force up to this many agents per environment, ...
    AUTO_BRUTE_MAX_AGENTS = 64
    #: ... or while ``K`` is at least this share of the agents (the tree's work grows with ``K``,
    #: brute force's hardly).
    AUTO_BRUTE_MIN_SHARE = 0.125

    def __init__(
        self,
        k: int | None | Mapping[str, int],
        groups: AgentGroups | None = None,
        strategy: str = "auto",
        metric: str | Callable | Distance | Embedding = "euclidean",
    ):
        if groups is not None and not isinstance(groups, AgentGroups):
            raise TypeError(f"groups must be an AgentGroups or None, got {type(groups).__name__}")
        self.k = validate_k(k, groups)
        self.groups = groups
        if not isinstance(strategy, str) or strategy not in STRATEGIES:
            raise ValueError(f"Unknown strategy {strategy!r}: expected one of {list(STRATEGIES)}")
        self.strategy = strategy
        self.metric_kind, self.metric = _validate_metric(metric)
        if self.metric_kind == "distance" and strategy not in ("auto", "brute"):
            raise ValueError(
                f"strategy={strategy!r} cannot search a distance callable; use 'brute' or 'auto' "
                "(or wrap a map to a Euclidean space in Embedding)"
            )

    def __repr__(self) -> str:
        return f"NeighborSearch(k={self.k!r}, strategy={self.strategy!r}, metric={self.metric_kind!r})"

    def width_for(self, n: int) -> int:
        """Number of columns of the result for ``n`` agents.

        :param n: number of agents
        """
        if not _is_int(n) or n < 1:
            raise ValueError(f"Expected a positive number of agents, got {n!r}")
        if self.k is None:
            return int(n)
        if isinstance(self.k, dict):
            if n != self.groups.n_agents:
                raise ValueError(f"Per-group k is for {self.groups.n_agents} agents, got n={n}")
            return max(self.group_widths.values())
        return min(self.k, n - 1) + 1

    @property
    def width(self) -> int:
        """Number of columns of the result (needs ``groups``; else use :meth:`width_for`)."""
        if self.groups is None:
            raise ValueError("width needs the number of agents: pass groups or call width_for(n)")
        return self.width_for(self.groups.n_agents)

    @property
    def group_widths(self) -> dict[str, int]:
        """Columns actually used in the rows of each group's agents (needs ``groups``)."""
        if self.groups is None:
            raise ValueError("group_widths needs the agent groups: pass groups")
        if isinstance(self.k, dict):
            return {name: sum(c for _, c in row) for name, row in group_blocks(self.groups, self.k).items()}
        width = self.width_for(self.groups.n_agents)
        return {name: width for name in self.groups.names}

    def __call__(self, positions) -> np.ndarray:
        """Neighbour index sets of every agent.

        :param positions: ``[E, n, d]`` agent positions (inputs of the metric)
        :return: ``[E, n, width]`` agent indices in :func:`index_dtype` ``(n)``
        :raises ValueError: if positions are not 3-D, have the wrong number of agents, or hold
            NaN or inf
        """
        positions = self._check_positions(positions)
        n_envs, n = positions.shape[:2]
        dtype = index_dtype(n)
        if n_envs == 0:
            return np.zeros((0, n, self.width_for(n)), dtype=dtype)
        if self.k is None:
            return np.broadcast_to(np.arange(n, dtype=dtype), (n_envs, n, n)).copy()
        if self.metric_kind == "embedding":
            positions = self._embed(positions)
        if isinstance(self.k, dict):
            return self._per_group(positions, dtype)
        width = min(self.k, n - 1) + 1
        if width == 1:
            return np.broadcast_to(np.arange(n, dtype=dtype)[:, None], (n_envs, n, 1)).copy()
        if self.strategy in ("auto", "brute") and self.metric_kind != "distance" and _small(n_envs, n):
            return _knn_small(positions, width).astype(dtype)
        own = np.arange(n)
        return self._knn(positions, positions, width, own).astype(dtype)

    def _check_positions(self, positions) -> np.ndarray:
        positions = np.asarray(positions)
        if positions.dtype.kind not in "fiu":
            raise TypeError(f"positions must be a real numeric array, got dtype {positions.dtype}")
        if positions.ndim != 3:
            raise ValueError(
                f"positions must have shape [n_envs, n_agents, d], got shape {positions.shape} ({positions.ndim}-D)"
            )
        if positions.shape[1] == 0:
            raise ValueError(f"positions have no agents (shape {positions.shape})")
        if positions.shape[2] == 0:
            raise ValueError(f"positions have no coordinates (shape {positions.shape}); expected d >= 1")
        if self.groups is not None and positions.shape[1] != self.groups.n_agents:
            raise ValueError(
                f"positions have {positions.shape[1]} agents (shape {positions.shape}), "
                f"the groups have {self.groups.n_agents}"
            )
        positions = positions.astype(np.float64, copy=False)
        if not np.isfinite(positions).all():
            env, agent = np.argwhere(~np.isfinite(positions))[0][:2]
            raise ValueError(
                f"positions must be finite, found NaN or inf at env {env}, agent {agent}: {positions[env, agent]}"
            )
        return positions

    def _embed(self, positions: np.ndarray) -> np.ndarray:
        out = np.asarray(self.metric(positions), dtype=np.float64)
        if out.ndim != 3 or out.shape[:2] != positions.shape[:2]:
            raise ValueError(
                f"The embedding must map [E, n, d_in] to [E, n, d_out]; it mapped {positions.shape} to {out.shape}"
            )
        if not np.isfinite(out).all():
            raise ValueError("The embedding returned NaN or inf")
        return out

    def _per_group(self, positions: np.ndarray, dtype: np.dtype) -> np.ndarray:
        groups = self.groups
        n_envs, n = positions.shape[:2]
        width = self.width_for(n)
        out = np.broadcast_to(np.arange(n, dtype=dtype)[:, None], (n_envs, n, width)).copy()
        blocks = group_blocks(groups, self.k)
        for g, group in enumerate(groups.groups):
            queries = positions[:, group.indices]
            col = 0
            for h, count in blocks[group.name]:
                if count == 0:
                    continue
                target = groups.groups[h]
                own = np.arange(group.size) if h == g else None
                local = self._knn(positions[:, target.indices], queries, count, own)
                out[:, group.indices, col : col + count] = target.indices[local]
                col += count
        return out

    def _knn(self, points: np.ndarray, queries: np.ndarray, count: int, own: np.ndarray | None) -> np.ndarray:
        """``[E, q, count]`` indices into ``points``, self (``own[r]``, if given) first."""
        n_envs, m, d = points.shape
        strategy = self._resolve(n_envs, queries.shape[1], m, d, count)
        if strategy == "brute":
            return _knn_brute(points, queries, count, own, self.metric if self.metric_kind == "distance" else None)
        if count == 1 and own is not None:
            return np.broadcast_to(own[:, None], (n_envs, len(own), 1)).copy()
        if strategy == "kdtree":
            return _knn_kdtree(points, queries, count, own)
        return _knn_grid(points, queries, count, own)

    def _resolve(self, n_envs: int, q: int, m: int, d: int, count: int) -> str:
        """The strategy for ``q`` queries among ``m`` points in each of ``n_envs`` envs."""
        if self.metric_kind == "distance":
            return "brute"
        if self.strategy == "grid" and not 1 <= d <= 3:
            raise ValueError(f"strategy='grid' needs 1 <= d <= 3 coordinates, got d={d}")
        if self.strategy != "auto":
            return self.strategy
        if m <= self.AUTO_BRUTE_MAX_AGENTS or count >= self.AUTO_BRUTE_MIN_SHARE * m:
            return "brute"
        return "kdtree"


def _sq_dists(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Squared Euclidean distances, broadcasting ``a [..., d]`` against ``b [..., d]``.

    Every strategy ranks with this arithmetic (coordinate differences squared and summed in
    coordinate order), so equal distances compare equal everywhere.
    """
    total = None
    for c in range(a.shape[-1]):
        diff = a[..., c] - b[..., c]
        diff *= diff
        if total is None:
            total = diff
        else:
            total += diff
    if total is None:
        total = np.zeros(np.broadcast_shapes(a.shape[:-1], b.shape[:-1]))
    return total


def _sq_dists_to(queries: np.ndarray, points: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """``[R, W]`` squared distances from ``queries [R, d]`` to the rows ``idx [R, W]`` of ``points [N, d]``.

    The same arithmetic as :func:`_sq_dists`, one coordinate at a time (contiguous 1-D takes are
    much cheaper than gathering ``[R, W, d]`` rows).
    """
    total = None
    for c in range(points.shape[1]):
        diff = np.ascontiguousarray(queries[:, c])[:, None] - np.ascontiguousarray(points[:, c]).take(idx)
        diff *= diff
        if total is None:
            total = diff
        else:
            total += diff
    if total is None:
        total = np.zeros(idx.shape)
    return total


def _smallest(dist: np.ndarray, count: int, labels: np.ndarray | None = None) -> np.ndarray:
    """Column positions of each row's ``count`` smallest entries of ``dist [..., w]``, ordered by (value, label).

    ``labels`` (the shape of ``dist``) default to the positions themselves; ties go to the lower label, across
    the cut too.
    """
    w = dist.shape[-1]
    if labels is None and count < w and _by_rounds(dist.size // max(w, 1), w, count):
        cols = _argmin_rounds(dist, count)
        if cols is not None:
            return cols
    if count >= w or w <= _SORT_WHOLE_UP_TO:
        return _sorted(dist, labels)[..., :count]
    part = np.argpartition(dist, count, axis=-1)
    cols = part[..., :count]
    values = np.take_along_axis(dist, cols, axis=-1)
    edge = np.take_along_axis(dist, part[..., count : count + 1], axis=-1)[..., 0]
    keys = cols if labels is None else np.take_along_axis(labels, cols, axis=-1)
    cols = np.take_along_axis(cols, np.lexsort((keys, values), axis=-1), axis=-1)
    # argpartition is not stable: where a value ties across the cut, which of the tied entries it kept is
    # arbitrary, so those rows are sorted whole.
    whole = values.max(axis=-1) >= edge
    if whole.any():
        cols[whole] = _sorted(dist[whole], None if labels is None else labels[whole])[..., :count]
    return cols


def _by_rounds(rows: int, w: int, count: int) -> bool:
    """Whether :func:`_argmin_rounds` is the cheaper way to the ``count`` smallest of ``rows`` rows of ``w``."""
    if count > _ROUNDS_UP_TO:
        return False
    if rows * w >= _ROUNDS_MANY:
        return w >= 24 or count <= 3
    return w >= 100 or (w >= _SORT_WHOLE_UP_TO and count <= 3)


def _argmin_rounds(dist: np.ndarray, count: int) -> np.ndarray | None:
    """Column positions of each row's ``count`` smallest entries of ``dist [..., w]`` in (value, position) order,
    as a stable sort gives them: ``count`` rounds of ``argmin`` (the first of equal values, the lower position),
    each masking its pick with +inf in a copy. None where a row has fewer than ``count`` entries below +inf (a
    masked pick could not be told from a real one); the caller sorts then."""
    w = dist.shape[-1]
    rows = np.array(dist, dtype=np.float64, copy=True).reshape(-1, w)
    out = np.empty((rows.shape[0], count), dtype=np.intp)
    every = np.arange(rows.shape[0])
    for j in range(count):
        cols = rows.argmin(axis=1)
        if np.isposinf(rows[every, cols]).any():
            return None
        out[:, j] = cols
        if j + 1 < count:
            rows[every, cols] = np.inf
    return out.reshape(*dist.shape[:-1], count)


def _sorted(dist: np.ndarray, labels: np.ndarray | None) -> np.ndarray:
    """Column positions of each row sorted by (value, label); a stable sort when the labels are the positions."""
    if labels is None:
        return np.argsort(dist, axis=-1, kind="stable")
    return np.lexsort((labels, dist), axis=-1)


def _small(n_envs: int, n: int) -> bool:
    """Whether :func:`_knn_small` takes ``n_envs`` envs of ``n`` agents: rows short enough to sort whole, and few
    enough pairs in all for one piece (an env step of MPE: 3 to 48 agents, one env or a few)."""
    return n <= _SORT_WHOLE_UP_TO and n_envs * n * n <= _SMALL_PAIRS


def _knn_small(positions: np.ndarray, count: int) -> np.ndarray:
    """``[E, n, count]`` by brute force in one piece, self first: :func:`_knn_brute`'s distances and order
    (coordinates squared and summed in order, a stable sort of each whole row) in a handful of numpy calls,
    where its blocks, masks and partial sorts cost more than the search itself."""
    n_envs, n = positions.shape[:2]
    dist = _sq_dists(positions[:, :, None, :], positions[:, None, :, :])  # a fresh [E, n, n]
    dist.reshape(n_envs, n * n)[:, :: n + 1] = -np.inf  # the diagonal: each agent first in its own row
    return np.argsort(dist, axis=-1, kind="stable")[..., :count]


def _knn_brute(points, queries, count, own, distance=None) -> np.ndarray:
    n_envs, q = queries.shape[:2]
    m = points.shape[1]
    out = np.empty((n_envs, q, count), dtype=np.int64)
    rows = max(1, min(q, _BRUTE_BLOCK // max(m, 1)))
    envs = max(1, min(n_envs, _BRUTE_BLOCK // max(m * q, 1)))
    for e0 in range(0, n_envs, envs):
        e1 = min(e0 + envs, n_envs)
        for r0 in range(0, q, rows):
            r1 = min(r0 + rows, q)
            a = queries[e0:e1, r0:r1, None, :]
            b = points[e0:e1, None, :, :]
            dist = _sq_dists(a, b) if distance is None else _call_distance(distance, a, b, (e1 - e0, r1 - r0, m))
            if own is not None:
                dist[:, np.arange(r1 - r0), own[r0:r1]] = -np.inf
            out[e0:e1, r0:r1] = _smallest(dist, count)
    return out


def _call_distance(distance, a, b, shape) -> np.ndarray:
    dist = np.asarray(distance(a, b), dtype=np.float64)
    try:
        dist = np.broadcast_to(dist, shape).copy()
    except ValueError:
        raise ValueError(
            f"The distance callable must broadcast a {a.shape} and b {b.shape} to {shape}, returned {dist.shape}"
        ) from None
    if not np.isfinite(dist).all():
        raise ValueError("The distance callable returned NaN or inf")
    return dist


def _brute_rows(points, queries, count, own, env_of, row_of) -> np.ndarray:
    """Brute force for chosen (env, query) rows only: what the accelerated strategies fall back on."""
    m = points.shape[1]
    out = np.empty((len(env_of), count), dtype=np.int64)
    step = max(1, _BRUTE_BLOCK // max(m, 1))
    for s in range(0, len(env_of), step):
        env, row = env_of[s : s + step], row_of[s : s + step]
        dist = _sq_dists(queries[env, row][:, None, :], points[env])
        if own is not None:
            dist[np.arange(len(env)), own[row]] = -np.inf
        out[s : s + step] = _smallest(dist, count)
    return out


def _rank(cand: np.ndarray, dist: np.ndarray, count: int, own_of_row: np.ndarray | None):
    """Order candidates by (distance, index), self first; return the first ``count`` and the ``count``-th distance.

    :param cand: ``[rows, c]`` candidate point indices (``c >= count``)
    :param dist: ``[rows, c]`` their exact squared distances, ``inf`` in empty slots; overwritten
    :param own_of_row: each row's own point index, or ``None``
    :return: ``ranked [rows, count]``, the ``count``-th distance ``[rows]`` (``nan`` where the
        row's own point was not among its candidates, so that the row is never taken as complete)
    """
    if own_of_row is not None:
        dist[cand == own_of_row[:, None]] = -np.inf
    cols = _smallest(dist, count, labels=cand)
    ranked = np.take_along_axis(cand, cols, axis=1)
    last = np.take_along_axis(dist, cols[:, -1:], axis=1)[:, 0]
    if own_of_row is not None:
        last[ranked[:, 0] != own_of_row] = np.nan
    return ranked, last


def _flat_rows(n_envs: int, q: int) -> tuple[np.ndarray, np.ndarray]:
    return np.repeat(np.arange(n_envs), q), np.tile(np.arange(q), n_envs)


class _Trees:
    """KD-tree queries over all envs at once, answering with env-local point indices."""

    # Above this many points per env one tree per env is cheaper than one shifted tree for all.
    PER_ENV_FROM = 256

    def __init__(self, points: np.ndarray, queries: np.ndarray):
        from scipy.spatial import cKDTree

        self.n_envs, self.m, d = points.shape
        self.q = queries.shape[1]
        self.queries = queries
        if self.n_envs == 1 or self.m >= self.PER_ENV_FROM:
            self.trees = [cKDTree(p, balanced_tree=False, compact_nodes=False) for p in points]
            return
        # One tree for all envs: each env moves along an extra axis by more than any in-env
        # distance, so the nearest `fetch <= m` points of a query are always its own env's.
        flat_p = points.reshape(-1, d)
        flat_q = queries.reshape(-1, d)
        lo = np.minimum(flat_p.min(axis=0), flat_q.min(axis=0))
        hi = np.maximum(flat_p.max(axis=0), flat_q.max(axis=0))
        shift = 2.0 * float(np.sqrt(np.sum((hi - lo) ** 2))) + 1.0
        env_axis = np.arange(self.n_envs, dtype=np.float64) * shift
        self.trees = None
        self.tree = cKDTree(
            np.concatenate([flat_p, np.repeat(env_axis, self.m)[:, None]], axis=1),
            balanced_tree=False,
            compact_nodes=False,
        )
        self.shifted = np.concatenate([flat_q, np.repeat(env_axis, self.q)[:, None]], axis=1)

    def query(self, rows: np.ndarray, fetch: int, bounded: bool) -> tuple[np.ndarray, np.ndarray]:
        """Tree distances ``[len(rows), fetch]``, in increasing order, and env-local point indices.

        ``bounded`` prunes the walk of the per-env trees at about 1.3 times the radius that holds
        ``fetch`` points of a uniform spread; rows short of answers get ``inf`` distances then.
        """
        env_of = rows // self.q
        if self.trees is None:
            radius, found = self.tree.query(self.shifted[rows], k=fetch)
            found = found.reshape(len(rows), fetch) - (env_of * self.m)[:, None]
            return radius.reshape(len(rows), fetch), found
        radius = np.empty((len(rows), fetch))
        found = np.empty((len(rows), fetch), dtype=np.int64)
        bounds = np.searchsorted(env_of, np.arange(self.n_envs + 1))
        for e in range(self.n_envs):
            lo, hi = bounds[e], bounds[e + 1]
            if lo == hi:
                continue
            tree = self.trees[e]
            reach = np.inf
            if bounded:
                extent = tree.maxes - tree.mins
                extent = np.maximum(extent, extent.max() * 1e-3) if extent.max() > 0 else np.ones_like(extent)
                d = len(extent)
                ball = math.pi ** (d / 2) / math.gamma(d / 2 + 1)
                reach = 1.3 * (fetch * float(np.prod(extent)) / (self.m * ball)) ** (1.0 / d)
            wanted = self.queries[e] if hi - lo == self.q else self.queries[e, rows[lo:hi] % self.q]
            r, f = tree.query(wanted, k=fetch, distance_upper_bound=reach)
            radius[lo:hi], found[lo:hi] = r.reshape(hi - lo, fetch), f.reshape(hi - lo, fetch)
        return radius, found


def _knn_kdtree(points, queries, count, own, rows: np.ndarray | None = None) -> np.ndarray:
    """``[E, q, count]`` by KD-tree; with ``rows`` (flat ``env * q + query``), ``[len(rows), count]``."""
    n_envs, m, d = points.shape
    q = queries.shape[1]
    trees = _Trees(points, queries)
    env_of, row_of = _flat_rows(n_envs, q)
    flat_q = queries.reshape(-1, d)
    flat_p = points.reshape(-1, d)
    out = np.empty((n_envs * q, count), dtype=np.int64)
    pending = np.arange(n_envs * q) if rows is None else np.sort(np.asarray(rows))
    # One spare candidate proves the cut in most rows; rows with ties at the cut ask for more.
    fetch = min(m, count + 1)
    bounded = trees.trees is not None
    while len(pending):
        radius, found = trees.query(pending, fetch, bounded)
        own_of_row = None if own is None else own[row_of[pending]]
        short = np.isinf(radius[:, -1])
        # Where the tree's distances are apart by more than rounding, the exact distances are in
        # the same strict order: the row is ranked, tie-free, and the spare proves the cut.
        clean = ~short & (radius[:, 1:] > radius[:, :-1] * (1.0 + _SLACK)).all(axis=1)
        if own_of_row is not None:
            clean &= found[:, 0] == own_of_row
        out[pending[clean]] = found[clean, :count]
        unranked = ~clean & ~short
        retry = [pending[short]]
        if unranked.any():
            rows_u, found_u = pending[unranked], found[unranked]
            dist = _sq_dists_to(flat_q[rows_u], flat_p, found_u + (env_of[rows_u] * m)[:, None])
            ranked, last = _rank(found_u, dist, count, None if own is None else own_of_row[unranked])
            # A point the tree did not return lies at least as far as its farthest answer.
            complete = np.isfinite(last) if fetch == m else last < radius[unranked, -1] ** 2 * (1.0 - _SLACK)
            out[rows_u[complete]] = ranked[complete]
            retry.append(rows_u[~complete])
        pending = np.sort(np.concatenate(retry))
        if not len(pending) or (fetch == m and not bounded):
            break
        if not bounded:
            fetch = min(m, 4 * fetch)
        bounded = False
    if len(pending):
        out[pending] = _brute_rows(points, queries, count, own, env_of[pending], row_of[pending])
    if rows is not None:
        return out[rows]
    return out.reshape(n_envs, q, count)


def _knn_grid(points, queries, count, own) -> np.ndarray:
    n_envs, m, d = points.shape
    q = queries.shape[1]
    if not 1 <= d <= 3:
        raise ValueError(f"strategy='grid' needs 1 <= d <= 3 coordinates, got d={d}")
    lo = np.minimum(points.min(axis=1), queries.min(axis=1))
    hi = np.maximum(points.max(axis=1), queries.max(axis=1))
    extent = hi - lo
    longest = extent.max(axis=1, keepdims=True)
    extent = np.where(longest > 0, np.maximum(extent, longest * 1e-3), 1.0)
    # Cells about as large as the ball that holds 2 * count points of a uniform spread.
    cell = (2.0 * count * np.prod(extent, axis=1) / (m * _UNIT_BALL[d])) ** (1.0 / d)
    cell = np.maximum(cell, np.finfo(np.float64).tiny)
    # +1 keeps a free ring of cells around each env, so neighbour cells never reach the next env.
    point_cells = np.floor((points - lo[:, None]) / cell[:, None, None]).astype(np.int64) + 1
    query_cells = np.floor((queries - lo[:, None]) / cell[:, None, None]).astype(np.int64) + 1
    dims = np.maximum(point_cells.max(axis=(0, 1)), query_cells.max(axis=(0, 1))) + 2
    if float(np.prod(dims.astype(np.float64))) * n_envs >= 2.0**62:
        return _knn_kdtree(points, queries, count, own)
    strides = np.ones(d, dtype=np.int64)
    for c in range(d - 2, -1, -1):
        strides[c] = strides[c + 1] * dims[c + 1]
    per_env = int(strides[0] * dims[0])
    key_p = (point_cells @ strides + (np.arange(n_envs) * per_env)[:, None]).ravel()
    key_q = (query_cells @ strides + (np.arange(n_envs) * per_env)[:, None]).ravel()
    order = np.argsort(key_p, kind="stable")
    sorted_keys = key_p[order]
    sorted_points = points.reshape(-1, d)[order]
    # The 3^d cells around a query are 3^(d-1) runs of 3 consecutive keys along the last axis,
    # and so 3^(d-1) contiguous stretches of the sorted points.
    run_keys = np.zeros(1, dtype=np.int64)
    for c in range(d - 1):
        run_keys = (run_keys[:, None] + np.arange(-1, 2) * strides[c]).ravel()
    first = np.searchsorted(sorted_keys, key_q[:, None] + run_keys - 1, side="left")
    length = np.searchsorted(sorted_keys, key_q[:, None] + run_keys + 1, side="right") - first
    cap = max(int(length.max()), -(-count // len(run_keys)))
    if n_envs * q * len(run_keys) * cap > 4 * _BRUTE_BLOCK:
        # Clustered points crowd a few cells; the tree copes with those.
        return _knn_kdtree(points, queries, count, own)
    step = np.arange(cap)
    pos = (first[:, :, None] + step).reshape(n_envs * q, -1)
    empty = (step >= length[:, :, None]).reshape(n_envs * q, -1)
    pos[empty] = 0
    dist = _sq_dists_to(queries.reshape(-1, d), sorted_points, pos)
    dist[empty] = np.inf
    env_of, row_of = _flat_rows(n_envs, q)
    cand = order[pos] - (env_of * m)[:, None]
    cand[empty] = -1
    if own is not None:
        dist[cand == own[row_of][:, None]] = -np.inf
    ranked, last = _rank(cand, dist, count, None if own is None else own[row_of])
    # Every point within `cell` of a query (in each coordinate) lies in the 3^d cells around it.
    complete = last < np.repeat(cell * (1.0 - 1e-6), q) ** 2
    if not complete.all():
        incomplete = np.flatnonzero(~complete)
        ranked[incomplete] = _knn_kdtree(points, queries, count, own, rows=incomplete)
    return ranked.reshape(n_envs, q, count)
