"""The benchmark scripts' own logic, on tiny inputs: goals and verdicts, timed steps, the update's multiply-add
count, the leak check, the entry point and the files they write."""

import csv
import mmap

import pytest

from zoo.benchmark import __main__ as entry
from zoo.benchmark import breakdown, runtime, throughput, update
from zoo.benchmark.common import loglog_slope


def test_timed_steps_are_whole_update_periods_and_shrink_with_the_agents():
    steps = {n: throughput.timed_steps(n) for n in throughput.AGENTS}
    assert steps == {3: 2000, 9: 600, 24: 200, 48: 200}
    assert all(s % 100 == 0 for s in steps.values())


@pytest.mark.parametrize(
    "n, ratio, expected", [(3, 0.65, "PASS"), (9, 0.79, "FAIL"), (24, 0.95, "PASS"), (48, 0.1, "")]
)
def test_verdict_against_the_goal_of_each_agent_count(n, ratio, expected):
    assert throughput.verdict(n, ratio) == expected


def _png(path):
    with open(path, "rb") as f:
        return f.read(8) == b"\x89PNG\r\n\x1a\n"


def test_throughput_and_breakdown_figures_are_written(tmp_path):
    rows = [
        {
            "n_agents": n,
            "bare_steps_per_s": 2000 / n,
            "learn_steps_per_s": 1000 / n,
            "ratio": 0.5,
            "min": 0.4,
            "max": 0.6,
        }
        for n in throughput.AGENTS
    ]
    assert _png(throughput.plot(rows, str(tmp_path / "throughput.png"), "machine: test"))
    parts = {f"{part}_us": 10.0 for part in breakdown.PARTS}
    rows = [{"n_agents": n, "bare_us": 100.0 * n, **parts, "learn_us": 100.0 * n + 60} for n in throughput.AGENTS]
    assert _png(breakdown.plot(rows, str(tmp_path / "breakdown.png"), "machine: test"))


def _frame(function, path, time, *children, class_name=""):
    from types import SimpleNamespace

    return SimpleNamespace(
        function=function,
        class_name=class_name,
        file_path=path,
        file_path_short=path,
        line_no=1,
        time=time,
        children=list(children),
        is_synthetic=False,
    )


def test_flame_rows_open_our_frames_join_pass_through_ones_and_stop_at_libraries():
    from zoo.benchmark import flame

    sim = _frame("step", "site-packages/mpe2/core.py", 6.0, _frame("inner", "site-packages/mpe2/core.py", 6.0))
    adapter = _frame("step", "sb3_maddpgk/common/vec_env.py", 6.5, sim, class_name="Adapter")
    vec = _frame("step", "sb3_maddpgk/common/vec_env.py", 6.6, adapter, class_name="VecEnv")
    tiny = _frame("tiny", "sb3_maddpgk/x.py", 0.1)
    root = _frame("learn", "stable_baselines3/common/off_policy_algorithm.py", 10.0, vec, tiny)
    rows = flame.top_frames(root, min_share=0.02, max_depth=6)
    assert [(r["depth"], r["frame"]) for r in rows] == [(0, "learn"), (1, "VecEnv.step > Adapter.step"), (2, "step")]
    assert [r["share"] for r in rows] == pytest.approx([1.0, 0.66, 0.6])


def test_flame_rows_keep_a_sibling_that_makes_a_row_of_its_own():
    from zoo.benchmark import flame

    env = _frame("step", "site-packages/pettingzoo/conversions.py", 9.6)
    store = _frame("store", "sb3_maddpgk/maddpgk/maddpgk.py", 0.3)
    loop = _frame("collect", "stable_baselines3/common/off_policy_algorithm.py", 9.9, env, store)
    rows = flame.top_frames(_frame("learn", "x.py", 10.0, loop), min_share=0.02, max_depth=6)
    assert [r["frame"] for r in rows] == ["learn", "collect", "step", "store"]


def _leak_rows(steps, rss_mib, capacity):
    return [{"steps": s, "anon_mib": r, "buffer_full": s >= capacity} for s, r in zip(steps, rss_mib)]


def test_leak_slope_is_the_least_squares_line_in_mib_per_100k_steps():
    from zoo.benchmark import leak

    # 0.5 MiB per 50k steps: 1 MiB per 100k. Residuals (0, +0.2, 0, +0.2, 0) are even about the middle step, so
    # they move the intercept only; (0, +0.2, 0, -0.2, 0) tilt the line by sum(x r) / sum(x^2) = -0.4 / 10 per 50k.
    steps = [0, 50_000, 100_000, 150_000, 200_000]
    assert leak.slope_per_100k(steps, [300.0, 300.5, 301.0, 301.5, 302.0]) == pytest.approx(1.0)
    assert leak.slope_per_100k(steps, [300.0, 300.7, 301.0, 301.7, 302.0]) == pytest.approx(1.0)
    assert leak.slope_per_100k(steps, [300.0, 300.7, 301.0, 301.3, 302.0]) == pytest.approx(1.0 - 0.08)
    assert leak.slope_per_100k(steps, [300.0] * 5) == pytest.approx(0.0, abs=1e-9)
    with pytest.raises(ValueError, match="two or more"):
        leak.slope_per_100k([0], [300.0])
    with pytest.raises(ValueError, match="distinct"):
        leak.slope_per_100k([5, 5], [300.0, 301.0])


def test_leak_summary_sets_the_buffer_filling_apart():
    from zoo.benchmark import leak

    # The buffer fills at 100k steps (+50 MiB), then RSS is flat but for residuals (0, +0.2, -0.2, 0) at x = (-1.5,
    # -0.5, 0.5, 1.5) x 50k steps about the middle: sum(x r) / sum(x^2) = -0.2 / 5 per 50k, -0.08 per 100k.
    steps = [0, 50_000, 100_000, 150_000, 200_000, 250_000]
    rows = _leak_rows(steps, [300.0, 325.0, 350.0, 350.2, 349.8, 350.0], capacity=100_000)
    summary = leak.summarize(rows)
    assert summary["start_mib"] == 300.0 and summary["full_mib"] == 350.0 and summary["end_mib"] == 350.0
    assert summary["full_at_steps"] == 100_000
    assert summary["slope_full"] == pytest.approx(-0.08)
    assert summary["slope_all"] > 10
    assert leak.verdict(summary["slope_full"])[0]
    flat, line = leak.verdict(1.5, threshold=1.0)
    assert not flat
    assert line == "RSS slope after the buffer filled: +1.500 MiB per 100k steps (flat: |X| < 1; anonymous pages): FAIL"
    with pytest.raises(ValueError, match="two or more samples with the buffer full, got 1"):
        leak.summarize(rows[:3])


def test_leak_samples_are_planned_on_multiples_of_every_and_the_end():
    from zoo.benchmark import leak

    assert leak.planned_samples(1000, 500) == [0, 500, 1000]
    assert leak.planned_samples(1200, 500) == [0, 500, 1000, 1200]


def test_leak_refuses_a_run_too_short_for_a_slope_before_any_work(tmp_path, capsys):
    from zoo.benchmark import leak

    out = ["--out", str(tmp_path / "leak")]
    # Samples at 0, 500, 1000 and 1400: only the last comes after the 1001st transition.
    with pytest.raises(SystemExit):
        leak.main(["--steps", "1400", "--every", "500", "--hyperparams", "buffer_size:1001", *out])
    assert (
        "--steps 1400 with --every 500 leaves 1 sample(s) after the buffer's 1001 transitions"
        in capsys.readouterr().err
    )
    with pytest.raises(SystemExit):
        leak.main(["--every", "0", *out])
    assert "--every must be an integer >= 1, got 0" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        leak.main(["--threshold", "-1", *out])
    assert "--threshold must be a number > 0" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_leak_rss_reader_sees_memory_this_process_writes():
    from zoo.benchmark import leak

    if not hasattr(mmap, "MAP_ANONYMOUS"):
        pytest.skip("needs anonymous private mappings (POSIX)")
    source, read_rss = leak.rss_reader()
    rss, anon = read_rss()
    # A fresh anonymous mapping, every page written: memory the allocator kept from freed blocks may already be
    # resident (after other tests, np.ones(64 MiB) left the RSS unchanged), and calloc'd zeros may stay unmapped.
    block = mmap.mmap(-1, 64 << 20, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)  # private: not shmem
    block.write(b"\x01" * (64 << 20))
    rss_after, anon_after = read_rss()
    assert source and rss > 0
    if source != "ru_maxrss (peak)":
        assert rss_after - rss >= 48 << 20
    if anon is not None:
        assert 0 < anon < rss and anon_after - anon >= 48 << 20
    block.close()


@pytest.mark.slow
def test_leak_writes_its_samples_and_exits_by_the_verdict(tmp_path, capsys):
    import csv

    from zoo.benchmark import __main__ as entry

    out = tmp_path / "leak"
    hyperparams = ["buffer_size:1000", "learning_starts:200", "batch_size:64"]
    argv = ["--steps", "3000", "--every", "500", "--eval-freq", "1000", "--save-freq", "1000", "--out", str(out)]
    status = entry.main(["leak", *argv, "--threshold", "1e9", "--hyperparams", *hyperparams])
    assert status == 0
    with open(f"{out}.csv") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == [
        "steps",
        "seconds",
        "rss_mib",
        "anon_mib",
        "file_mib",
        "buffer_mib",
        "buffer_written_mib",
        "buffer_full",
        "beyond_buffer_mib",
    ]
    assert [int(row["steps"]) for row in rows] == list(range(0, 3001, 500))
    assert [row["buffer_full"] for row in rows] == ["False", "False"] + ["True"] * 5
    buffer = float(rows[0]["buffer_mib"])
    assert float(rows[0]["buffer_written_mib"]) == 0 and float(rows[1]["buffer_written_mib"]) == pytest.approx(
        buffer / 2
    )
    for row in rows:
        judged = float(row["anon_mib"] or row["rss_mib"])
        assert float(row["beyond_buffer_mib"]) == pytest.approx(judged - float(row["buffer_written_mib"]), abs=1e-6)
        if row["anon_mib"]:
            parts = float(row["anon_mib"]) + float(row["file_mib"])
            assert parts == pytest.approx(float(row["rss_mib"]), abs=1e-6)
    assert (tmp_path / "leak.png").read_bytes()[:4] == b"\x89PNG"
    printed = capsys.readouterr().out
    assert "machine:" in printed and "RSS slope after the buffer filled:" in printed and "PASS" in printed


def test_leak_exits_non_zero_when_memory_grows_after_the_buffer_filled(tmp_path, capsys, monkeypatch):
    from zoo.benchmark import __main__ as entry
    from zoo.benchmark import leak

    def growing(hyperparams, steps, every, *rest):
        # 2 MiB more anonymous memory every 100k steps once the buffer is full.
        rows = []
        for s in leak.planned_samples(steps, every):
            written = min(s, hyperparams["buffer_size"]) / hyperparams["buffer_size"]
            anon = 250 + 50 * written + 2 * max(s - hyperparams["buffer_size"], 0) / 100_000
            rows.append(
                {
                    "steps": s,
                    "seconds": s / 1000,
                    "rss_mib": anon + 100,
                    "anon_mib": anon,
                    "file_mib": 100.0,
                    "buffer_mib": 50.0,
                    "buffer_written_mib": 50 * written,
                    "buffer_full": written == 1,
                    "beyond_buffer_mib": anon - 50 * written,
                }
            )
        return rows

    monkeypatch.setattr(leak, "train", growing)
    out = str(tmp_path / "leak")
    assert entry.main(["leak", "--steps", "400000", "--out", out]) == 1
    printed = capsys.readouterr().out
    assert (
        "RSS slope after the buffer filled: +2.000 MiB per 100k steps (flat: |X| < 1; anonymous pages): FAIL" in printed
    )
    assert entry.main(["leak", "--steps", "400000", "--threshold", "2.5", "--out", out]) == 0
    assert (tmp_path / "leak.png").read_bytes()[:4] == b"\x89PNG"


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
    )  # fmt: skip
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


@pytest.mark.slow
def test_measure_times_the_compiled_update_beside_the_eager_one():
    rows = list(update.measure("bounded", [2], repeats=1, batch=16, algos=["maddpgk"], compile_modes=(False, True)))
    assert [row["compiled"] for row in rows] == [False, True]
    eager, compiled = rows
    assert compiled["first_update_seconds"] > 10 * eager["first_update_seconds"]  # the compilation
    assert compiled["seconds"] > 0 and compiled["gmacs"] == eager["gmacs"]


def _row(obs, n, algo, seconds, gmacs, over=1.0, compiled=False):
    return {
        "obs": obs,
        "n_agents": n,
        "algo": algo,
        "seconds": seconds,
        "gmacs": gmacs,
        "measured_over_bound": over,
        "compiled": compiled,
    }


def test_comparisons_judge_the_goals():
    rows = [
        _row("full", 24, "maddpgk", 1.0, 1.0, 1.2),
        _row("full", 48, "maddpgk", 2.0, 2.0, 1.4),
        _row("full", 48, "maddpg", 24.0, 24.0),
        _row("bounded", 3, "maddpgk", 1.0, 1.0),
        _row("bounded", 6, "maddpgk", 2.0, 1.0),
        _row("bounded", 6, "maddpg", 3.0, 4.0),
    ]
    rows += [_row("full", 3, "maddpgk", 1.0, 1.0, 2.5), _row("full", 3, "maddpgk", 0.5, 1.0, 1.5, compiled=True)]
    lines = update.comparisons(rows)
    n48 = next(line for line in lines if "n= 48" in line)
    assert n48.startswith("eager full:")
    assert "time 12.00x" in n48 and "goal >= 10.0x: PASS" in n48 and "goal <= 1.5: PASS" in n48
    n3 = [line for line in lines if "n=  3 MADDPG-K measured/bound" in line]
    assert n3 == [
        "eager full: n=  3 MADDPG-K measured/bound 2.50, goal <= 2.0: FAIL",
        "compiled full: n=  3 MADDPG-K measured/bound 1.50, goal <= 2.0: PASS",
    ]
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
    argv = ["--obs", "bounded", "--agents", "2", "3", "--repeats", "1", "--batch-size", "16", "--compile", "off"]
    update.main([*argv, "--out", str(out)])
    with open(f"{out}.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 4 and {row["algo"] for row in rows} == {"maddpgk", "maddpg"}
    assert {row["compiled"] for row in rows} == {"False"}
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
    }  # fmt: skip
    for row in rows.values():
        assert row["n_agents"] == "3" and float(row["min"]) <= float(row["median"]) <= float(row["max"])
    # Two rounds: the median of the ratios lies between the ratios of the two sides' slowest and fastest rounds.
    bare, vec = rows["bare_steps_per_s"], rows["adapter_steps_per_s"]
    ratio = float(rows["adapter_over_bare_time_ratio"]["median"])
    assert float(bare["min"]) / float(vec["max"]) <= ratio <= float(bare["max"]) / float(vec["min"])
