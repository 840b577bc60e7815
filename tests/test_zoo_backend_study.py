"""zoo.backend_study: the backends' comparison and the wall-clock reading, from run folders written here."""

import numpy as np
import pytest

from zoo import backend_study


def _run(root, setup, seed, finals, episodes=4, finished=True):
    run = root / setup / "maddpgk" / f"simple_spread_v4_N3_s{seed}"
    run.mkdir(parents=True)
    timesteps = np.array([50, 100])
    results = np.stack([np.full(episodes, -80.0), np.full(episodes, finals)])
    np.savez(run / "evaluations.npz", timesteps=timesteps, results=results, ep_lengths=np.full((2, episodes), 25))
    if finished:
        (run / "simple_spread_v4.zip").write_bytes(b"")
    return run


def test_equivalence_compares_final_evaluations_per_n_envs(tmp_path):
    for seed, value in enumerate([-40.0, -42.0, -44.0]):
        _run(tmp_path, "jaxmarl_n1", seed, value)
    for seed, value in enumerate([-41.0, -43.0, -45.0]):
        _run(tmp_path, "mpe2_n1", seed, value)
    _run(tmp_path, "mpe2_n1", 9, -10.0, finished=False)  # unfinished: left out
    for seed, value in enumerate([-20.0, -21.0]):
        _run(tmp_path, "jaxmarl_n64", seed, value)
    for seed, value in enumerate([-60.0, -61.0]):
        _run(tmp_path, "mpe2_n64", seed, value)
    runs, summary = backend_study.equivalence(tmp_path)
    assert len(runs) == 10
    one, many = summary
    assert (one["n_envs"], one["seeds_jaxmarl"], one["seeds_mpe2"]) == (1, 3, 3)
    assert one["difference"] == pytest.approx(1.0)
    assert one["welch_low"] < 0 < one["welch_high"] and one["interval_holds_0"] is True
    assert many["difference"] == pytest.approx(40.0)
    assert many["bootstrap_low"] > 0 and many["interval_holds_0"] is False


def test_welch_interval_matches_scipy():
    from scipy import stats

    a, b = np.array([1.0, 2.0, 4.0, 3.5]), np.array([0.0, 1.0, 0.5])
    low, high = backend_study.welch_interval(a, b)
    result = stats.ttest_ind(a, b, equal_var=False).confidence_interval(0.95)
    assert (low, high) == pytest.approx((result.low, result.high))


def test_wall_clock_reads_the_monitor(tmp_path):
    (tmp_path / "monitor.csv").write_text('#{"t_start": 0}\nr,l,t\n-1,25,1.5\n-1,25,1.6\n-1,25,4.0\n-1,25,9.0\n')
    seconds = backend_study.wall_clock(tmp_path, np.array([50, 100]))
    assert seconds.tolist() == [1.6, 9.0]


def test_equal_wall_clock_takes_each_last_evaluation_before_the_first_finish():
    rows = [
        {
            "algo": "maddpgk",
            "N": 48,
            "seed": 0,
            "seconds": 100.0,
            "eval_seconds": "40 100",
            "eval_returns": "-9 -5",
            "eval_steps": "0 0",
        },
        {
            "algo": "maddpg",
            "N": 48,
            "seed": 0,
            "seconds": 300.0,
            "eval_seconds": "90 300",
            "eval_returns": "-8 -4",
            "eval_steps": "0 0",
        },
    ]
    (entry,) = backend_study.equal_wall_clock(rows)
    assert entry == {
        "N": 48,
        "seed": 0,
        "seconds": 100,
        "maddpgk_steps": 0,
        "maddpgk_return": -5.0,
        "maddpg_steps": 0,
        "maddpg_return": -8.0,
    }


def test_scale_summary_averages_finished_seeds_and_counts_the_seeds_ahead():
    def row(algo, seed, gap, score, finished=True):
        return {"algo": algo, "N": 48, "seed": seed, "finished": finished, "gap_closed": gap, "mpe2_return": score}

    rows = [
        row("maddpgk", 0, 0.6, -7000.0),
        row("maddpgk", 1, 0.2, -8000.0),
        row("maddpg", 0, -0.5, -10000.0),
        row("maddpg", 1, None, None, finished=False),
    ]
    clock = [
        {"N": 48, "seed": 0, "maddpgk_return": -6000.0, "maddpg_return": -9000.0},
        {"N": 48, "seed": 1, "maddpgk_return": -8000.0, "maddpg_return": -7000.0},
        {"N": 48, "seed": 2, "maddpgk_return": -8000.0, "maddpg_return": float("nan")},  # no evaluation yet
    ]
    mine, theirs = backend_study.scale_summary(rows, clock)
    assert (mine["algo"], mine["seeds_finished"], mine["seeds_running"]) == ("maddpgk", 2, 0)
    assert mine["mpe2_return_mean"] == pytest.approx(-7500.0)
    assert mine["mpe2_return_std"] == pytest.approx(np.std([-7000.0, -8000.0], ddof=1))
    assert (mine["gap_closed_mean"], mine["gap_closed_min"]) == pytest.approx((0.4, 0.2))
    assert mine["gap_closed_seeds"] == "s0:0.60 s1:0.20"
    assert mine["ahead_of_maddpg_at_equal_wall_clock"] == "1/2"
    assert mine["minus_maddpg_at_equal_wall_clock"] == pytest.approx(1000.0)
    assert (theirs["algo"], theirs["seeds_finished"], theirs["seeds_running"]) == ("maddpg", 1, 1)
    assert np.isnan(theirs["mpe2_return_std"])
    assert theirs["ahead_of_maddpgk_at_equal_wall_clock"] == "1/2"


def test_references_are_read_from_the_other_algorithms_run_of_the_same_seed(tmp_path):
    import json

    name = "simple_spread_v4_N48_s1"
    kwargs = {"N": 48, "num_agent_neighbors": 2}
    mine, theirs, other_seed = (tmp_path / a / n for a, n in (("maddpg", name), ("maddpgk", name), ("x", "s2")))
    for path in (mine, theirs, other_seed):
        path.mkdir(parents=True)
    references = {"no-op": -9.0, "random": -10.0, "reference": -6.0}
    saved = {"mean": -7.0, "std": 1.0, "references": references, "env_kwargs": kwargs}
    (theirs / "mpe2_final_10.json").write_text(json.dumps(saved))
    (other_seed / "mpe2_final_10.json").write_text(json.dumps({**saved, "references": {}}))
    assert backend_study._saved_references(mine, 10, kwargs) == references
    assert backend_study._saved_references(mine, 20, kwargs) is None  # other episodes
    assert backend_study._saved_references(mine, 10, {"N": 24}) is None  # other arguments
    assert backend_study._saved_references(theirs, 10, kwargs) is None  # its own is not another's
