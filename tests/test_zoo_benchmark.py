"""The benchmark scripts' own logic: goals, timed steps and the figures they write (no timing here)."""

import pytest

from zoo.benchmark import breakdown, throughput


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
