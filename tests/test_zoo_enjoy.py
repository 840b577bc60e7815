import re
import shutil

import imageio.v3 as iio
import numpy as np
import pytest

from sb3_maddpgk import MADDPGK
from tests.zoo_fast import FAST_HYPERPARAMS
from zoo import enjoy, train
from zoo.runs import run_dir

ENV = "simple_spread_v4"
FRAME_SHAPE = (700, 700, 3)  # mpe2 draws 700 x 700 RGB frames
STEPS_PER_EPISODE = 25  # simple_spread's max_cycles in zoo/hyperparams/maddpgk.yml


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A finished tiny run ``maddpgk/spread_s0`` with checkpoints at 100 and 200 steps."""
    folder = tmp_path_factory.mktemp("trained")
    argv = [
        "--algo", "maddpgk", "--env", ENV, "--env-kwargs", "N:3", "--seed", "0", "-f", str(folder),
        "--run-name", "spread_s0", "-n", "200", "--eval-freq", "0", "--save-freq", "100",
        *FAST_HYPERPARAMS, "--verbose", "0",
    ]  # fmt: skip
    assert train.main(argv) == 0
    return folder


@pytest.fixture
def logs(trained, tmp_path):
    """A copy of the trained log folder that a test may change."""
    shutil.copytree(trained, tmp_path / "logs")
    return tmp_path / "logs"


def enjoy_argv(log_folder, *extra, run_name="spread_s0"):
    names = ["--run-name", run_name] if run_name is not None else []
    return ["--algo", "maddpgk", "--env", ENV, "-f", str(log_folder), *names, *extra]


def gif_frames_and_time(path):
    """The frames imageio reads from a GIF, and the sum of their display times in ms."""
    frames = iio.imread(path, index=None)
    total_ms = sum(iio.immeta(path, index=i)["duration"] for i in range(len(frames)))
    return frames, total_ms


def printed_return(text, label):
    return float(re.search(rf"^{label}: (-?[0-9.]+) \+/- ", text, re.M).group(1))


def test_evaluates_and_writes_a_gif_of_the_final_model(logs, capsys):
    assert enjoy.main(enjoy_argv(logs, "--n-episodes", "3", "--gif-episodes", "2", "--fps", "5")) == 0
    out = capsys.readouterr().out
    path = run_dir(logs, "maddpgk", ENV, "spread_s0")
    assert f"Loaded {path / 'simple_spread_v4.zip'} (200 steps)" in out
    assert "3 episodes, deterministic actions, seed 0" in out
    assert re.search(r"^Team return: -?[0-9.]+ \+/- [0-9.]+$", out, re.M)
    assert f"Episode length: {STEPS_PER_EPISODE}.00 +/- 0.00" in out
    # One group only: no per-group lines.
    assert "  agent:" not in out
    # The MADDPG paper's metrics of simple_spread, measured on the evaluation episodes.
    for metric in ("avg_distance", "collisions", "occupied_landmarks"):
        assert re.search(rf"^{metric}: [0-9.]+ \+/- [0-9.]+$", out, re.M), metric

    gif = path / "videos" / "simple_spread_v4.gif"
    assert f"Saved {gif}: {2 * STEPS_PER_EPISODE} frames at 5 fps, 2 complete episodes" in out
    frames, total_ms = gif_frames_and_time(gif)
    # One frame per step, each shown for 1/5 s.
    assert frames.shape == (2 * STEPS_PER_EPISODE, *FRAME_SHAPE) and frames.dtype == np.uint8
    assert total_ms == 2 * STEPS_PER_EPISODE * 200
    # Drawn entities, not blank frames: white background plus the agents' and landmarks' colours.
    assert len(np.unique(frames[0].reshape(-1, 3), axis=0)) > 2
    assert not (frames[0] == frames[-1]).all()
    # The atomic write leaves no temporary file.
    assert [p.name for p in gif.parent.iterdir()] == ["simple_spread_v4.gif"]


def test_the_gif_replays_the_first_evaluation_episode(logs, capsys):
    gif = logs / "first.gif"
    assert enjoy.main(enjoy_argv(logs, "--n-episodes", "1", "--gif", str(gif))) == 0
    out = capsys.readouterr().out
    # Same seed, deterministic actions: the GIF's episode is the evaluated one.
    assert printed_return(out, "Team return in the GIF") == printed_return(out, "Team return")
    assert iio.improps(gif, index=None).shape == (STEPS_PER_EPISODE, *FRAME_SHAPE)


def test_env_kwargs_update_those_of_the_run(logs, capsys):
    gif = logs / "short.gif"
    assert enjoy.main(enjoy_argv(logs, "--env-kwargs", "max_cycles:10", "--n-episodes", "2", "--gif", str(gif))) == 0
    out = capsys.readouterr().out
    assert "{'N': 3, 'max_cycles': 10}" in out
    assert "Episode length: 10.00 +/- 0.00" in out
    assert iio.improps(gif, index=None).shape == (10, *FRAME_SHAPE)


def test_loads_a_checkpoint_by_steps_and_no_render_writes_no_gif(logs, capsys):
    assert enjoy.main(enjoy_argv(logs, "--load-checkpoint", "100", "--no-render", "--n-episodes", "1")) == 0
    out = capsys.readouterr().out
    path = run_dir(logs, "maddpgk", ENV, "spread_s0")
    assert f"Loaded {path / 'checkpoints' / 'rl_model_100_steps.zip'} (100 steps)" in out
    assert "1 episode, deterministic actions" in out
    assert "Saved" not in out
    assert not (path / "videos").exists() and not list(logs.rglob("*.gif"))


def test_last_checkpoint_gets_a_gif_named_after_it(logs, capsys):
    assert enjoy.main(enjoy_argv(logs, "--load-last-checkpoint", "--record", "--n-episodes", "1")) == 0
    out = capsys.readouterr().out
    path = run_dir(logs, "maddpgk", ENV, "spread_s0")
    assert f"Loaded {path / 'checkpoints' / 'rl_model_200_steps.zip'} (200 steps)" in out
    gif = path / "videos" / "simple_spread_v4_rl_model_200_steps.gif"
    assert iio.improps(gif, index=None).shape == (STEPS_PER_EPISODE, *FRAME_SHAPE)


def test_n_timesteps_plays_whole_episodes_until_that_many_steps(logs, capsys):
    assert enjoy.main(enjoy_argv(logs, "-n", "30", "--stochastic", "--no-render")) == 0
    out = capsys.readouterr().out
    # 25 steps are not yet 30: a second whole episode is played.
    assert "2 episodes, stochastic actions, seed 0" in out


def test_exp_id_picks_the_latest_run_or_the_one_asked_for(logs, capsys):
    algo_path = logs / "maddpgk"
    shutil.copytree(algo_path / "spread_s0", algo_path / f"{ENV}_1")
    shutil.copytree(algo_path / "spread_s0", algo_path / f"{ENV}_3")
    (algo_path / f"{ENV}_3" / "simple_spread_v4.zip").unlink()

    with pytest.raises(SystemExit) as error:
        enjoy.main(enjoy_argv(logs, "--no-render", run_name=None))
    assert error.value.code == 2
    err = capsys.readouterr().err
    # The latest run, simple_spread_v4_3, has no final model; the message lists its checkpoints.
    assert f"no model {algo_path / f'{ENV}_3' / 'simple_spread_v4.zip'}: the run has not finished" in err
    assert "rl_model_100_steps.zip (100 steps), rl_model_200_steps.zip (200 steps)" in err

    assert enjoy.main(enjoy_argv(logs, "--exp-id", "1", "--no-render", "--n-episodes", "1", run_name=None)) == 0
    assert f"Loaded {algo_path / f'{ENV}_1' / 'simple_spread_v4.zip'}" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("extra", "run_name", "message"),
    [
        ([], "nope", "no run folder {algo}/nope; the runs in {algo} are ['spread_s0']"),
        (["--exp-id", "4"], None, "no run folder {algo}/simple_spread_v4_4; the runs in {algo} are ['spread_s0']"),
        ([], None, "no run simple_spread_v4_<N> in {algo}; the runs in {algo} are ['spread_s0']"),
        (
            ["--load-checkpoint", "150"],
            "spread_s0",
            "no checkpoint of 150 steps in {algo}/spread_s0: its checkpoints are rl_model_100_steps.zip (100 steps), "
            "rl_model_200_steps.zip (200 steps)",
        ),
    ],
)
def test_a_missing_run_or_checkpoint_names_it_and_what_exists(logs, capsys, extra, run_name, message):
    with pytest.raises(SystemExit) as error:
        enjoy.main(enjoy_argv(logs, *extra, run_name=run_name))
    assert error.value.code == 2
    assert message.format(algo=logs / "maddpgk") in capsys.readouterr().err


def test_a_missing_algorithm_folder_names_what_the_log_folder_holds(logs, capsys):
    with pytest.raises(SystemExit) as error:
        enjoy.main(["--algo", "maddpg", "--env", ENV, "-f", str(logs)])
    assert error.value.code == 2
    assert f"no runs of maddpg in {logs}: {logs / 'maddpg'} is not a folder ({logs} holds ['maddpgk'])" in (
        capsys.readouterr().err
    )


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--fps", "0"], "fps must be a number in (0, 50], got 0.0"),
        (["--fps", "60"], "fps must be a number in (0, 50], got 60.0"),
        (["--gif", "out.png"], "the GIF path must end in .gif, got 'out.png'"),
        (["--no-render", "--gif"], "--no-render writes no GIF"),
        (["--record", "--gif", "a.gif"], "--record writes to the default path; --gif 'a.gif' names another"),
        (["--n-episodes", "0"], "--n-episodes must be >= 1, got 0"),
        (["--max-frames", "0"], "--max-frames must be >= 1, got 0"),
        (["--seed", "-1"], "--seed must be >= 0, got -1"),
        (["--n-episodes", "2", "-n", "50"], "not allowed with argument"),
        (["--deterministic", "--stochastic"], "not allowed with argument"),
        (["--env-kwargs", "render_mode:human"], "--env-kwargs render_mode:human is not taken"),
        (["--env-kwargs", "M:3"], "simple_spread_v4 takes no argument 'M'"),
        (["--env-kwargs", "N:4"], "Observation spaces do not match"),
        # --env given twice: argparse keeps the last one, and the run is of the first.
        (["--env", "simple_tag_v4"], "holds a run of maddpgk on simple_spread_v4, not maddpgk on simple_tag_v4"),
    ],
)
def test_bad_arguments_fail_with_a_clear_message(logs, capsys, extra, message):
    with pytest.raises(SystemExit) as error:
        enjoy.main(enjoy_argv(logs, *extra))
    assert error.value.code == 2
    assert message in capsys.readouterr().err
    assert not list(logs.rglob("*.gif"))


def test_record_gif_stops_at_max_frames(trained, tmp_path):
    model = MADDPGK.load(run_dir(trained, "maddpgk", ENV, "spread_s0") / "simple_spread_v4.zip")
    recording = enjoy.record_gif(model, ENV, {"N": 3}, tmp_path / "cut.gif", n_episodes=2, max_frames=10, seed=0)
    # The first episode is cut short, so no episode is complete; the env's own 10 fps is used.
    assert (recording.n_frames, recording.fps, len(recording.episodes)) == (10, 10.0, 0)
    frames, total_ms = gif_frames_and_time(tmp_path / "cut.gif")
    assert frames.shape == (10, *FRAME_SHAPE) and total_ms == 10 * 100


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"path": "cut.mp4"}, "cut.mp4'"),
        ({"n_episodes": 0}, "n_episodes must be an integer >= 1, got 0"),
        ({"max_frames": 2.5}, "max_frames must be an integer >= 1, got 2.5"),
        ({"fps": -1}, "fps must be a number in (0, 50], got -1"),
        ({"env_kwargs": {"N": 3, "render_mode": "human"}}, "env_kwargs must not set render_mode (got 'human')"),
        ({"env_kwargs": {"N": 0}}, "simple_spread_v4: N must be an integer >= 1, got 0"),
    ],
)
def test_record_gif_checks_its_arguments_first(trained, tmp_path, kwargs, message):
    model = MADDPGK.load(run_dir(trained, "maddpgk", ENV, "spread_s0") / "simple_spread_v4.zip")
    arguments = {"env_kwargs": {"N": 3}, "path": "cut.gif", **kwargs}
    arguments["path"] = tmp_path / arguments["path"]
    with pytest.raises(ValueError) as error:
        enjoy.record_gif(model, ENV, **arguments)
    assert message in str(error.value)
    if "path" in kwargs:
        assert str(error.value).startswith("the GIF path must end in .gif, got '")
    assert not list(tmp_path.iterdir())


def test_evaluate_needs_one_length():
    with pytest.raises(ValueError, match="give n_episodes or n_timesteps, got 2 and 30"):
        enjoy.evaluate(None, None, n_episodes=2, n_timesteps=30)
