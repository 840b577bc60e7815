"""The benchmark scripts' own logic: the update's multiply-add count, the verdicts, the entry point."""

import csv

import pytest

from zoo.benchmark import __main__ as entry
from zoo.benchmark import runtime, update
from zoo.benchmark.common import loglog_slope


def test_update_matmuls_count_what_one_update_needs():
    model = update.filled_model("maddpgk", 3, "full", batch=8)
    batch, m = 1024, 3
    obs, act, hidden = 18, 5, 64
    critic_in = 3 * (obs + act)
    actor = obs * hidden + hidden * hidden + hidden * act
    critic = critic_in * hidden + hidden * hidden + hidden
    above_first = {"actor": hidden * hidden + hidden * act, "critic": hidden * hidden + hidden}
    expected = batch * m * (
        actor  # target actors
        + critic  # target critics
        + 2 * critic + above_first["critic"]  # critic step: forward, weight gradients, input gradients above
        + 2 * actor + above_first["actor"]  # actor step: the actor
        + critic + above_first["critic"] + hidden * act  # through the critic, down to the own action's rows
    )
    assert sum(mm.macs for mm in update.update_matmuls(model.policy, batch)) == expected


def test_shared_weights_fold_the_agents_into_the_batch():
    from sb3_maddpgk import MADDPGK
    from wrappers import make_mpe_env

    model = MADDPGK("MlpPolicy", make_mpe_env("simple_spread_v4", N=3), policy_kwargs={"share_parameters": True})
    separate = update.filled_model("maddpgk", 3, "full", batch=8)
    shared = update.update_matmuls(model.policy, 1024)
    assert {mm.members for mm in shared} == {1}
    assert sum(mm.macs for mm in shared) == sum(mm.macs for mm in update.update_matmuls(separate.policy, 1024))


def test_measure_times_both_methods_and_their_bounds():
    rows = list(update.measure("bounded", [2], repeats=1, batch=16, algos=["maddpgk", "maddpg"]))
    assert [row["algo"] for row in rows] == ["maddpgk", "maddpg"]
    for row in rows:
        assert row["seconds"] > 0 and row["bound_seconds"] > 0 and row["gmacs"] > 0
        assert row["min"] <= row["seconds"] <= row["max"]


def _row(obs, n, algo, seconds, gmacs, over=1.0):
    return {"obs": obs, "n_agents": n, "algo": algo, "seconds": seconds, "gmacs": gmacs, "measured_over_bound": over}


def test_comparisons_judge_the_goals():
    rows = [
        _row("full", 24, "maddpgk", 1.0, 1.0, 1.2),
        _row("full", 48, "maddpgk", 2.0, 2.0, 1.4),
        _row("full", 48, "maddpg", 24.0, 24.0),
        _row("bounded", 3, "maddpgk", 1.0, 1.0),
        _row("bounded", 6, "maddpgk", 2.0, 1.0),
        _row("bounded", 6, "maddpg", 3.0, 4.0),
    ]
    lines = update.comparisons(rows)
    n48 = next(line for line in lines if "n= 48" in line)
    assert "time 12.00x" in n48 and "goal >= 10.0x: PASS" in n48 and "goal <= 1.5: PASS" in n48
    assert any("bounded: MADDPG-K (k=2) log-log slope 1.00" in line and "FAIL" not in line for line in lines)
    # 1.5x faster where the arithmetic allows 4x: outside 1.3x of the FLOP ratio.
    assert any("bounded: n=  6" in line and "FLOP ratio: FAIL" in line for line in lines)


def test_runtime_ratio_and_slope():
    rows = [
        {"n_agents": 10, "algo": "maddpgk", "seconds_per_100_episodes": 3.0},
        {"n_agents": 10, "algo": "maddpg", "seconds_per_100_episodes": 4.0},
        {"n_agents": 20, "algo": "mpe2", "seconds_per_100_episodes": 1.0},
    ]
    assert runtime.ratios(rows) == [{"n_agents": 10, "maddpgk_over_maddpg": 0.75}]
    assert loglog_slope([1, 10, 100], [2, 200, 20000]) == pytest.approx(2.0)
    with pytest.raises(ValueError, match="two or more"):
        loglog_slope([1], [1])


def test_update_writes_its_csv_and_png(tmp_path, capsys):
    out = tmp_path / "update"
    update.main(["--obs", "bounded", "--agents", "2", "3", "--repeats", "1", "--batch-size", "16", "--out", str(out)])
    with open(f"{out}.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 4 and {row["algo"] for row in rows} == {"maddpgk", "maddpg"}
    assert (tmp_path / "update.png").read_bytes()[:4] == b"\x89PNG"
    assert "machine:" in capsys.readouterr().out


def test_entry_point_lists_and_refuses(capsys):
    assert entry.main(["--help"]) == 0
    assert "update" in capsys.readouterr().out
    assert entry.main(["nope"]) == 2
    assert "unknown benchmark 'nope'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        update.main(["--device", "no-such-device"])


def test_neighbors_rows_agree_with_brute_force_and_plot(tmp_path):
    import numpy as np

    from zoo.benchmark import neighbors

    search = neighbors.bench_search([(2, 10, (2, 8))], 1, np.random.default_rng(0), "search")
    assert {(row["k"], row["what"].split(" ")[0]) for row in search} == {
        (k, s) for k in (2, 8) for s in neighbors.STRATEGIES
    }
    assert all(row["ratio"] > 0 for row in search)
    memory = neighbors.bench_memory()
    # Index sets cost bytes that MADDPG's buffer does not have, more for a wider k.
    by = {(row["n_agents"], row["k"]): row["median"] for row in memory}
    assert by[48, "None"] < by[48, 2] < by[48, 8]
    assert all(row["ratio"] == pytest.approx(1.0) for row in memory)
    neighbors.plot(search, memory, str(tmp_path / "neighbors.png"), "machine: test")
    assert (tmp_path / "neighbors.png").read_bytes()[:4] == b"\x89PNG"


def test_gpu_benchmark_stops_before_any_work_without_a_gpu(capsys):
    import torch as th

    from zoo.benchmark import gpu

    with pytest.raises(SystemExit):
        gpu.main(["--device", "cpu"])
    assert "measures a CUDA device" in capsys.readouterr().err
    if not th.cuda.is_available():
        with pytest.raises(SystemExit):
            gpu.main([])
        assert "sees no CUDA GPU" in capsys.readouterr().err


@pytest.mark.skipif(not __import__("torch").cuda.is_available(), reason="needs a CUDA GPU")
def test_update_on_the_gpu(tmp_path):
    rows = list(update.measure("bounded", [2], repeats=1, batch=16, algos=["maddpgk"], device="cuda"))
    assert rows[0]["device"].startswith("cuda") and rows[0]["seconds"] > 0


def test_adapter_csv_has_the_speeds_behind_each_ratio(tmp_path):
    from zoo.benchmark import adapter

    out = tmp_path / "adapter.csv"
    adapter.main(["--repeats", "2", "--agents", "3", "--steps", "60", "--subproc-steps", "60", "--out", str(out)])
    with open(out) as f:
        rows = {row["measure"]: row for row in csv.DictReader(f)}
    assert set(rows) == {
        "adapter_over_bare_time_ratio", "bare_steps_per_s", "adapter_steps_per_s",
        "subproc_2_workers_speedup", "in_process_2_envs_steps_per_s", "subproc_2_workers_steps_per_s",
    }
    for row in rows.values():
        assert row["n_agents"] == "3" and float(row["min"]) <= float(row["median"]) <= float(row["max"])
    # Two rounds: the median of the ratios lies between the ratios of the two sides' slowest and fastest rounds.
    bare, vec = rows["bare_steps_per_s"], rows["adapter_steps_per_s"]
    ratio = float(rows["adapter_over_bare_time_ratio"]["median"])
    assert float(bare["min"]) / float(vec["max"]) <= ratio <= float(bare["max"]) / float(vec["min"])
