"""``python -m zoo.benchmark jaxmarl`` on tiny settings: the rows and files it writes, its memory estimate and
its skips. Behaviour, not timing: one shape of N=3 compiles once (two copies for the collection, one for the
runtime figure)."""

import csv

import pytest

pytest.importorskip("jaxmarl")

from zoo.benchmark import jaxmarl as bench  # noqa: E402


def _png(path):
    with open(path, "rb") as f:
        return f.read(8) == b"\x89PNG\r\n\x1a\n"


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_collection_writes_every_mode_with_its_ratio_to_the_jitted_step(tmp_path):
    out = tmp_path / "jaxmarl"
    bench.main(["--parts", "collection", "--settings", "3x2", "--steps", "25", "--repeats", "2", "--out", str(out)])
    rows = _rows(f"{out}.csv")
    assert [r["mode"] for r in rows] == list(bench.MODES)
    for row in rows:
        assert row["part"] == "collection" and (row["n_agents"], row["n_envs"]) == ("3", "2")
        assert float(row["min"]) <= float(row["steps_per_s"]) <= float(row["max"])
        assert float(row["steps_per_s"]) > 0 and float(row["ratio"]) > 0
        assert row["repeats"] == "2" and row["timed_steps"] == "25"
    by_mode = {r["mode"]: r for r in rows}
    assert float(by_mode["jax_step"]["ratio"]) == 1.0
    assert by_mode["collect_random"]["goal"].split(": ")[1] in ("PASS", "FAIL")
    assert _png(f"{out}.png")


def test_runtime_rows_and_figure_with_a_skipped_model(tmp_path):
    rows = bench.runtime([3], repeats=1, episodes=4, verbose=False)
    assert [r["algo"] for r in rows] == ["maddpgk", "maddpg", "jaxmarl"]
    for row in rows:
        assert row["episodes_timed"] == 4
        assert 0 < row["min"] <= row["seconds_per_100_episodes"] <= row["max"]
    assert rows[0]["critic_input_dims"] == "agent:69"  # (k + 1) x (observation 18 + action 5)
    rows.append({"n_agents": 6, "algo": "maddpg", "skipped": "memory: needs about 9 GiB", "repeats": 1})
    path = tmp_path / "runtime.png"
    bench.plot_runtime(rows, str(path), "machine: test")
    assert _png(path)


def test_memory_estimate_counts_the_paper_buffer_as_the_replay_buffer_does():
    from sb3_maddpgk.common.buffers import NeighborReplayBuffer
    from wrappers import make_jaxmarl_env

    env = make_jaxmarl_env("simple_spread_v4", n_envs=1, N=3)
    groups = env.agent_groups
    for algo, width in (("maddpgk", 3), ("maddpg", None)):
        estimate = bench.memory_estimate(algo, 3, groups.obs_max, groups.action_max)
        assert estimate["buffer"] == bench.PAPER_BUFFER * NeighborReplayBuffer.bytes_per_transition(groups, width)
    # bounded observations: MADDPG's critics grow with n^2, MADDPG-K's with n
    small, large = (bench.memory_estimate("maddpg", n, 18, 5)["networks"] for n in (100, 200))
    assert 3.5 < large / small < 4.5
    small, large = (bench.memory_estimate("maddpgk", n, 18, 5)["networks"] for n in (100, 200))
    assert 1.9 < large / small < 2.1


def test_a_model_is_skipped_for_memory_or_for_time_with_its_reason():
    assert bench._skip_reason("maddpg", 10, (18, 5), [], 2, 600.0, reserved=0) is None
    reason = bench._skip_reason("maddpg", 10, (18, 5), [], 2, 600.0, reserved=1 << 62)
    assert reason.startswith("memory: needs about")
    measured = [
        {"n_agents": 10, "algo": "maddpg", "seconds_per_100_episodes": 10.0},
        {"n_agents": 20, "algo": "maddpg", "seconds_per_100_episodes": 80.0},  # slope 3
    ]
    reason = bench._skip_reason("maddpg", 40, (18, 5), measured, 2, 100.0, reserved=0)
    assert reason.startswith("time: about 640 s per 100 episodes by the slope 3.00")
    assert bench._skip_reason("maddpgk", 40, (18, 5), measured, 2, 100.0, reserved=0) is None


def test_settings_and_update_periods():
    assert bench.parse_setting("48x128") == (48, 128)
    with pytest.raises(Exception, match="N x copies"):
        bench.parse_setting("48")
    assert bench.timed_steps(3, 1024) == 100 and bench.timed_steps(48, 128) == 25
    assert bench.learn_steps("jaxmarl", 48, 64) == 25 and bench.learn_steps("mpe2", 100, 1) == 100
    assert bench.env_kwargs(3) == {"N": 3} and bench.env_kwargs(12, bounded_from=12)["num_agent_neighbors"] == 2


def test_the_figure_has_the_panels_of_the_parts_run(tmp_path, monkeypatch):
    panels = []
    save = bench.save_figure
    monkeypatch.setattr(bench, "save_figure", lambda figure, *a: panels.append(len(figure.axes)) or save(figure, *a))
    learn = [
        {"part": "learn", "mode": mode, "n_agents": n, "n_envs": envs, "steps_per_s": 10.0, "min": 9.0, "max": 11.0}
        for n in (48, 100)
        for mode, envs in (("learn_jaxmarl", 64), ("learn_mpe2", 1))
    ]
    collection = [
        {"part": "collection", "mode": mode, "n_agents": 3, "n_envs": 2, "steps_per_s": 5.0, "min": 4.0, "max": 6.0}
        | {"ratio": 1.0, "ratio_min": 0.9, "ratio_max": 1.1}
        for mode in bench.MODES
    ]
    for i, rows in enumerate((learn, collection, collection + learn)):
        assert _png(bench.plot(rows, str(tmp_path / f"{i}.png"), "machine: test"))
    assert panels == [1, 2, 3]


def test_paper_part_times_learn_at_the_update_ratio_and_shares_its_time_among_the_parts(tmp_path):
    out = tmp_path / "jaxmarl"
    bench.main(["--parts", "paper", "--settings", "3x2", "--repeats", "2", "--compile", "off", "--out", str(out)])
    (row,) = _rows(f"{out}_paper.csv")
    assert (row["part"], row["mode"], row["n_agents"], row["n_envs"]) == ("paper", "learn", "3", "2")
    # 2 copies: 50 vec-env steps, 100 transitions, one gradient step of every agent per 100 transitions
    assert (row["train_freq"], row["gradient_steps"], row["timed_steps"]) == ("50", "1", "100")
    shares = [float(row[f"share_{name}"]) for name in bench.PAPER_PARTS]
    assert all(share >= 0 for share in shares[:-1]) and sum(shares) == pytest.approx(1.0, abs=1e-3)
    assert float(row["share_train"]) > 0 and float(row["ms_per_gradient_step"]) > 0
    assert 0 < float(row["ratio"]) < 1  # learn() collects and trains: slower than the backend stepping alone
