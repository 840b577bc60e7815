import dataclasses
import pickle
import re

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from sb3_maddpgk.common import neighbors
from sb3_maddpgk.common.agent_groups import AgentGroups
from sb3_maddpgk.common.neighbors import Distance, Embedding, Lookahead, NeighborSearch, index_dtype

EXAMPLES = settings(max_examples=60, deadline=None)


def _groups(labels):
    """Agent groups from one label per agent, in agent order (labels may interleave)."""
    agents = [f"{label}_{i}" for i, label in enumerate(labels)]
    obs = {a: spaces.Box(-1, 1, (3,), np.float32) for a in agents}
    act = {a: spaces.Discrete(2) for a in agents}
    return AgentGroups.from_spaces(agents, obs, act)


def _sq(a, b):
    return sum((float(a[c]) - float(b[c])) * (float(a[c]) - float(b[c])) for c in range(len(a)))


def _nearest(p, i, members, count, dist):
    """The `count` members nearest to agent i by (distance, index), i itself left out."""
    ranked = sorted((dist(p[i], p[j]), j) for j in members if j != i)
    return [j for _, j in ranked[:count]]


def oracle(positions, k, groups=None, dist=_sq):
    """Plain-Python reference: self first, then neighbours by (distance, index)."""
    n_envs, n = positions.shape[:2]
    rows = []
    for e in range(n_envs):
        p = positions[e]
        env_rows = []
        for i in range(n):
            if k is None:
                row = list(range(n))
            elif isinstance(k, int):
                row = [i] + _nearest(p, i, range(n), k, dist)
            else:
                g = groups.group_index[i]
                own = groups.groups[g]
                row = [i] + _nearest(p, i, own.indices.tolist(), k.get(own.name, 0), dist)
                for h, other in enumerate(groups.groups):
                    if h != g:
                        row += _nearest(p, i, other.indices.tolist(), k.get(other.name, 0), dist)
            env_rows.append(row)
        width = max(len(r) for r in env_rows)
        rows.append([r + [i] * (width - len(r)) for i, r in enumerate(env_rows)])
    return np.asarray(rows, dtype=np.int64)


# Small integers make duplicate and tied positions common; floats make the generic case.
coordinates = st.one_of(st.integers(0, 3).map(float), st.floats(-10, 10, allow_nan=False, width=32))


@st.composite
def position_arrays(draw, max_agents=40, max_d=3):
    n_envs = draw(st.integers(1, 3))
    n = draw(st.integers(1, max_agents))
    d = draw(st.integers(1, max_d))
    return draw(hnp.arrays(np.float64, (n_envs, n, d), elements=coordinates))


@EXAMPLES
@given(positions=position_arrays(), k=st.integers(0, 45))
def test_int_k_equals_oracle_for_every_strategy(positions, k):
    expected = oracle(positions, k)
    for strategy in ("brute", "kdtree", "grid", "auto"):
        got = NeighborSearch(k, strategy=strategy)(positions)
        assert got.dtype == index_dtype(positions.shape[1])
        np.testing.assert_array_equal(got, expected, err_msg=strategy)


@EXAMPLES
@given(
    data=st.data(),
    labels=st.lists(st.sampled_from("ab"), min_size=2, max_size=24).filter(lambda x: len(set(x)) == 2),
    k_a=st.one_of(st.none(), st.integers(0, 12)),
    k_b=st.one_of(st.none(), st.integers(0, 12)),
)
def test_dict_k_blocks_equal_oracle_with_clamping(data, labels, k_a, k_b):
    groups = _groups(labels)
    k = {name: count for name, count in (("a", k_a), ("b", k_b)) if count is not None}
    n_envs = data.draw(st.integers(1, 3))
    d = data.draw(st.integers(1, 3))
    positions = data.draw(hnp.arrays(np.float64, (n_envs, len(labels), d), elements=coordinates))
    expected = oracle(positions, k, groups)
    for strategy in ("brute", "kdtree", "grid", "auto"):
        search = NeighborSearch(k, groups, strategy=strategy)
        got = search(positions)
        assert got.shape == (n_envs, len(labels), search.width)
        np.testing.assert_array_equal(got, expected, err_msg=strategy)


def test_dict_k_widths_and_padding_with_own_index():
    # Group a has 3 agents, b has 1: k_a=5 clamps to 2 for a's own block and to 3 for b's rows.
    groups = _groups(["a", "b", "a", "a"])
    search = NeighborSearch({"a": 5, "b": 4}, groups)
    assert search.group_widths == {"a": 3 + 1, "b": 1 + 3}
    positions = np.array([[[0.0], [1.0], [3.0], [7.0]]])
    got = search(positions)
    np.testing.assert_array_equal(got[0], [[0, 2, 3, 1], [1, 0, 2, 3], [2, 0, 3, 1], [3, 2, 0, 1]])
    search = NeighborSearch({"b": 1}, groups)
    assert search.group_widths == {"a": 2, "b": 1}
    # The b agent's row is itself only; its unused column repeats its own index.
    np.testing.assert_array_equal(search(positions)[0], [[0, 1], [1, 1], [2, 1], [3, 1]])


@EXAMPLES
@given(positions=position_arrays(max_agents=12))
def test_k_none_is_every_agent_in_env_order(positions):
    n_envs, n = positions.shape[:2]
    got = NeighborSearch(None)(positions)
    np.testing.assert_array_equal(got, oracle(positions, None))
    assert got.shape == (n_envs, n, n)


@EXAMPLES
@given(positions=position_arrays(max_agents=20), k=st.integers(0, 6))
def test_distance_callable_searched_by_brute_force(positions, k):
    def chebyshev(a, b):
        return np.abs(np.asarray(a) - np.asarray(b)).max(axis=-1)

    expected = oracle(positions, k, dist=chebyshev)
    for metric in (chebyshev, Distance(chebyshev)):
        np.testing.assert_array_equal(NeighborSearch(k, metric=metric)(positions), expected)


@EXAMPLES
@given(positions=position_arrays(max_agents=30), k=st.integers(0, 6))
def test_embedding_searches_in_the_embedded_space(positions, k):
    def first_axis_doubled(x):
        return 2.0 * x[..., :1]

    expected = oracle(first_axis_doubled(positions), k)
    for strategy in ("brute", "kdtree", "grid", "auto"):
        got = NeighborSearch(k, strategy=strategy, metric=Embedding(first_axis_doubled))(positions)
        np.testing.assert_array_equal(got, expected, err_msg=strategy)


def test_embedding_may_return_a_torch_tensor():
    positions = np.array([[[0.0, 5.0], [1.0, 0.0], [3.0, 1.0]]])
    search = NeighborSearch(1, metric=Embedding(lambda x: th.as_tensor(x[..., 1:]).requires_grad_()))
    np.testing.assert_array_equal(search(positions)[0], [[0, 2], [1, 2], [2, 1]])


def test_lookahead_moves_each_position_along_its_velocity():
    # [p_x, p_y, v_x, v_y] of three agents in two envs
    states = np.array(
        [
            [[0.0, 0.0, 1.0, 0.0], [1.0, 1.0, 0.0, -1.0], [2.0, -3.0, 0.5, 0.25]],
            [[0.0, 0.0, 0.0, 0.0], [-1.0, 2.0, 2.0, 2.0], [4.0, 4.0, -4.0, 0.0]],
        ]
    )
    got = Lookahead(2.0)(states)
    assert got.shape == (2, 3, 2) and got.dtype == np.float64
    np.testing.assert_array_equal(got, [[[2.0, 0.0], [1.0, -1.0], [3.0, -2.5]], [[0.0, 0.0], [3.0, 6.0], [-4.0, 4.0]]])
    # Integer states, one coordinate and three coordinates.
    np.testing.assert_array_equal(Lookahead(0.5, dim=1)(np.array([[[2, 4]]])), [[[4.0]]])
    three = Lookahead(1, dim=3)(np.array([[[1.0, 2.0, 3.0, -1.0, 0.0, 1.0]]]))
    np.testing.assert_array_equal(three, [[[0.0, 2.0, 4.0]]])
    assert Lookahead(1).horizon == 1.0 and isinstance(Lookahead(1).horizon, float)


@pytest.mark.parametrize("horizon", [0, 0.0, -1.0, float("nan"), float("inf"), -float("inf"), "1", None, True])
def test_lookahead_horizon_must_be_finite_and_positive(horizon):
    with pytest.raises(ValueError, match=r"Lookahead horizon must be .*got " + re.escape(repr(horizon))):
        Lookahead(horizon)


@pytest.mark.parametrize("dim", [0, -2, 1.5, True])
def test_lookahead_dim_must_be_a_positive_integer(dim):
    with pytest.raises(ValueError, match=r"Lookahead dim must be an integer >= 1.*got " + re.escape(repr(dim))):
        Lookahead(1.0, dim=dim)


@pytest.mark.parametrize(
    "shape, got",
    [
        ((1, 3, 3), r"got 3 columns \(shape \(1, 3, 3\)\)"),  # odd: no split into [p, v]
        ((1, 3, 2), r"got 2 columns"),  # positions alone: the default position_fn
        ((2, 5), r"got 5 columns"),
        ((), r"got a scalar"),
    ],
)
def test_lookahead_names_the_states_it_expects_and_their_position_fn(shape, got):
    with pytest.raises(ValueError, match=r"4 columns \(\[p_x, p_y, v_x, v_y\].*" + got) as error:
        Lookahead(1.0)(np.zeros(shape))
    assert "position_fn=wrappers.mpe_positions_and_velocities" in str(error.value)


def test_lookahead_through_the_search_refuses_positions_without_velocities():
    search = NeighborSearch(1, metric=Embedding(Lookahead(1.0)))
    with pytest.raises(ValueError, match="mpe_positions_and_velocities"):
        search(np.zeros((1, 3, 2)))


def test_lookahead_is_frozen_and_pickles():
    lookahead = Lookahead(0.5)
    with pytest.raises(dataclasses.FrozenInstanceError):
        lookahead.horizon = 2.0
    metric = pickle.loads(pickle.dumps(Embedding(lookahead)))
    assert metric == Embedding(Lookahead(0.5)) and metric.fn.horizon == 0.5
    states = np.array([[[0.0, 1.0, 2.0, 3.0]]])
    np.testing.assert_array_equal(metric(states), lookahead(states))


def _lookahead_oracle(states, k, horizon):
    """Brute force by hand: each agent's extrapolated position, then (distance, index) ranking."""
    future = [[[s[0] + horizon * s[2], s[1] + horizon * s[3]] for s in env] for env in states.tolist()]
    return oracle(np.array(future), k)


def test_lookahead_neighbours_are_where_agents_will_be_not_where_they_are():
    # Agent 0 stands still at the origin; agent 1 is next to it but moving away at 3 units/s; agent 2
    # stands twice as far; agent 3 is far but coming straight at agent 0.
    states = np.array([[[0.0, 0.0, 0.0, 0.0], [1.0, 0.0, 3.0, 0.0], [-2.0, 0.0, 0.0, 0.0], [0.0, 5.0, 0.0, -4.5]]])
    euclidean = NeighborSearch(3)(states[..., :2])
    np.testing.assert_array_equal(euclidean[0, 0], [0, 1, 2, 3])
    for strategy in ("brute", "kdtree", "grid", "auto"):
        got = NeighborSearch(3, strategy=strategy, metric=Embedding(Lookahead(1.0)))(states)
        np.testing.assert_array_equal(got[0, 0], [0, 3, 2, 1], err_msg=strategy)  # (0, 0.5), (-2, 0), (4, 0)
        np.testing.assert_array_equal(got, _lookahead_oracle(states, 3, 1.0), err_msg=strategy)
    # A short horizon changes little: at 0.1 s agent 1 is still the nearest.
    short = NeighborSearch(1, metric=Embedding(Lookahead(0.1)))(states)
    np.testing.assert_array_equal(short[0, 0], [0, 1])
    np.testing.assert_array_equal(short, _lookahead_oracle(states, 1, 0.1))


@EXAMPLES
@given(
    states=hnp.arrays(np.float64, st.tuples(st.integers(1, 3), st.integers(3, 20), st.just(4)), elements=coordinates),
    k=st.integers(0, 6),
    horizon=st.sampled_from([0.1, 0.5, 1.0, 3.0]),
)
def test_lookahead_search_equals_brute_force_on_the_extrapolated_positions(states, k, horizon):
    expected = _lookahead_oracle(states, k, horizon)
    for strategy in ("brute", "kdtree", "grid", "auto"):
        got = NeighborSearch(k, strategy=strategy, metric=Embedding(Lookahead(horizon)))(states)
        np.testing.assert_array_equal(got, expected, err_msg=strategy)


def test_self_first_even_behind_duplicates_of_lower_index():
    positions = np.zeros((2, 6, 2))
    for strategy in ("brute", "kdtree", "grid"):
        got = NeighborSearch(2, strategy=strategy)(positions)
        np.testing.assert_array_equal(got[0, :, 0], np.arange(6))
        np.testing.assert_array_equal(got[1, 5], [5, 0, 1])


@pytest.mark.parametrize("strategy", ["kdtree", "grid"])
def test_many_agents_per_env_and_lattice_ties(strategy):
    # 300 agents take the one-tree-per-env path; a lattice ties most distances.
    rng = np.random.default_rng(0)
    lattice = np.stack(np.meshgrid(np.arange(15.0), np.arange(20.0)), -1).reshape(1, 300, 2)
    positions = np.concatenate([lattice, rng.normal(size=(1, 300, 2))])
    np.testing.assert_array_equal(
        NeighborSearch(7, strategy=strategy)(positions), NeighborSearch(7, strategy="brute")(positions)
    )


def test_brute_force_in_small_blocks_is_unchanged(monkeypatch):
    rng = np.random.default_rng(1)
    positions = rng.integers(0, 4, (3, 30, 2)).astype(float)
    expected = oracle(positions, 4)
    monkeypatch.setattr(neighbors, "_BRUTE_BLOCK", 50)
    np.testing.assert_array_equal(NeighborSearch(4, strategy="brute")(positions), expected)


def test_index_dtype_is_the_smallest_that_holds_n_minus_one():
    assert index_dtype(1) == np.uint8
    assert index_dtype(256) == np.uint8
    assert index_dtype(257) == np.uint16
    assert index_dtype(65536) == np.uint16
    assert index_dtype(65537) == np.uint32
    assert NeighborSearch(2)(np.zeros((1, 300, 2))).dtype == np.uint16


def test_widths():
    assert NeighborSearch(2).width_for(10) == 3
    assert NeighborSearch(20).width_for(10) == 10
    assert NeighborSearch(0).width_for(10) == 1
    assert NeighborSearch(None).width_for(10) == 10
    groups = _groups(["a", "a", "b"])
    assert NeighborSearch(5, groups).width == 3
    assert NeighborSearch(None, groups).group_widths == {"a": 3, "b": 3}
    with pytest.raises(ValueError, match="width_for"):
        _ = NeighborSearch(2).width


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        ({"k": -1}, ValueError, "k must be >= 0"),
        ({"k": 1.5}, TypeError, "k must be an int"),
        ({"k": True}, TypeError, "k must be an int"),
        ({"k": "2"}, TypeError, "k must be an int"),
        ({"k": {"a": 1}}, ValueError, "need the agent groups"),
        ({"k": {"c": 1}, "groups": "ab"}, ValueError, r"unknown groups \['c'\]"),
        ({"k": {"a": -2}, "groups": "ab"}, ValueError, r"k\['a'\] must be >= 0"),
        ({"k": {"a": 1.0}, "groups": "ab"}, TypeError, r"k\['a'\] must be an int"),
        ({"k": {"a": False}, "groups": "ab"}, TypeError, r"k\['a'\] must be an int"),
        ({"k": 2, "strategy": "octree"}, ValueError, "Unknown strategy 'octree'"),
        ({"k": 2, "metric": "cosine"}, ValueError, "Unknown metric 'cosine'"),
        ({"k": 2, "metric": 3}, TypeError, "metric must be"),
        ({"k": 2, "metric": lambda a, b: a, "strategy": "kdtree"}, ValueError, "cannot search a distance"),
    ],
)
def test_construction_rejects_bad_arguments(kwargs, error, match):
    if kwargs.get("groups") == "ab":
        kwargs["groups"] = _groups(["a", "b"])
    with pytest.raises(error, match=match):
        NeighborSearch(**kwargs)


@pytest.mark.parametrize(
    "positions, match",
    [
        (np.zeros((4, 2)), r"\[n_envs, n_agents, d\], got shape \(4, 2\)"),
        (np.zeros((1, 3, 2, 1)), "4-D"),
        (np.zeros((1, 0, 2)), "no agents"),
        (np.zeros((1, 3, 0)), "no coordinates"),
        (np.array([[[0.0, 1.0], [np.nan, 0.0]]]), "NaN or inf at env 0, agent 1"),
        (np.array([[[0.0, np.inf], [1.0, 0.0]]]), "NaN or inf at env 0, agent 0"),
    ],
)
def test_call_rejects_bad_positions(positions, match):
    with pytest.raises(ValueError, match=match):
        NeighborSearch(1)(positions)


def test_call_rejects_wrong_agent_count_and_grid_beyond_3d():
    with pytest.raises(ValueError, match="have 3 agents .* the groups have 2"):
        NeighborSearch(1, _groups(["a", "b"]))(np.zeros((1, 3, 2)))
    with pytest.raises(ValueError, match="grid' needs 1 <= d <= 3"):
        NeighborSearch(1, strategy="grid")(np.zeros((1, 5, 4)))
    with pytest.raises(TypeError, match="real numeric"):
        NeighborSearch(1)(np.array([[["a", "b"]]]))
    with pytest.raises(ValueError, match="embedding must map"):
        NeighborSearch(1, metric=Embedding(lambda x: x[0]))(np.zeros((1, 3, 2)))


def test_auto_picks_brute_for_small_and_tree_for_large_envs():
    search = NeighborSearch(2)
    assert search._resolve(1, 10, 50, 2, 3) == "brute"
    assert search._resolve(16, 4096, 4096, 2, 3) == "kdtree"
    assert NeighborSearch(2, metric=lambda a, b: a[..., 0])._resolve(16, 4096, 4096, 2, 3) == "brute"


@pytest.mark.parametrize("width", [16, 17, 24, 48, 49, 64, 100])
def test_smallest_is_the_stable_order_on_both_sides_of_the_whole_sort_cutover(width):
    rng = np.random.default_rng(width)
    dist = rng.integers(0, 6, size=(40, width)).astype(np.float64)  # many ties, across the cut too
    for count in (1, 3, 9):
        np.testing.assert_array_equal(neighbors._smallest(dist, count), neighbors._sorted(dist, None)[:, :count])


@pytest.mark.parametrize("n", [2, 3, 9, 24, 48])
@pytest.mark.parametrize("d", [1, 2, 3])
def test_one_piece_search_of_few_agents_equals_blocked_brute_force(n, d):
    rng = np.random.default_rng(n * 10 + d)
    spread = rng.normal(size=(4, n, d))
    tied = rng.integers(0, 3, size=(4, n, d)).astype(np.float64)  # duplicates and equal distances
    for positions in (spread, tied, spread[:1]):
        assert neighbors._small(*positions.shape[:2])
        for count in {1, 2, min(3, n), n}:
            np.testing.assert_array_equal(
                neighbors._knn_small(positions, count), neighbors._knn_brute(positions, positions, count, np.arange(n))
            )


def test_many_agents_or_envs_leave_the_one_piece_search():
    assert not neighbors._small(1, neighbors._SORT_WHOLE_UP_TO + 1)
    assert not neighbors._small(64, 24)  # 64 x 24 x 24 pairs: blocked brute force
    positions = np.random.default_rng(0).normal(size=(64, 24, 2))
    np.testing.assert_array_equal(NeighborSearch(2)(positions), NeighborSearch(2, strategy="kdtree")(positions))
