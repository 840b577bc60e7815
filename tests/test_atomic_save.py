import fcntl
import io
import os
import time

import numpy as np
import pytest
import stable_baselines3.common.save_util as sb3_save_util

from sb3_maddpgk import MADDPG, MADDPGK
from sb3_maddpgk.common.save_util import (
    STALE_AFTER_S,
    atomic_write,
    remove_stale_temporaries,
    sb3_save_path,
    temporaries_of,
)
from tests.conftest import tiny
from wrappers import make_mpe_env
from zoo.callbacks import newest_checkpoint, save_checkpoint

# Learning from step 10: a learn(20) makes an update, and the files saved after it hold a trained model.
TINY = tiny(learning_starts=10)


@pytest.fixture(scope="module")
def env():
    env = make_mpe_env("simple_spread_v4", N=3, seed=0, max_cycles=10)
    yield env
    env.close()


@pytest.fixture(scope="module")
def observations(env):
    return np.random.default_rng(0).standard_normal((32, *env.observation_space.shape)).astype(np.float32)


def actions(model, observations):
    return model.predict(observations, deterministic=True)[0]


def test_atomic_write_replaces_the_whole_file_readable_by_all(tmp_path):
    path = tmp_path / "deep" / "data.bin"
    atomic_write(path, lambda file: file.write(b"old"))
    assert atomic_write(path, lambda file: file.write(b"new")) == path
    assert path.read_bytes() == b"new"
    assert os.listdir(path.parent) == ["data.bin"]
    assert os.stat(path).st_mode & 0o777 == 0o644


def test_a_writer_that_raises_midway_leaves_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "data.bin"
    path.write_bytes(b"old")

    def write(file):
        file.write(b"half of the n")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic_write(path, write)
    assert path.read_bytes() == b"old"
    assert os.listdir(tmp_path) == ["data.bin"]


def test_atomic_write_rejects_bad_arguments_before_writing(tmp_path):
    with pytest.raises(TypeError, match="path must be a str or an os.PathLike, got int 3"):
        atomic_write(3, lambda file: None)
    with pytest.raises(TypeError, match="write must be a callable"):
        atomic_write(tmp_path / "x", b"data")
    with pytest.raises(ValueError, match="suffix must be a file name ending"):
        atomic_write(tmp_path / "x", lambda file: None, suffix="/tmp")
    assert os.listdir(tmp_path) == []


def test_model_save_raising_midway_keeps_the_old_model_loadable(tmp_path, monkeypatch, env, observations):
    old = MADDPGK("MlpPolicy", env, seed=0, **TINY)
    new = MADDPGK("MlpPolicy", env, seed=1, **TINY)
    assert not np.array_equal(actions(old, observations), actions(new, observations))
    old.save(tmp_path / "model.zip")

    def fail(*args, **kwargs):
        raise RuntimeError("killed while writing the zip")

    # SB3 writes the system info after the networks: the temporary zip is half written when this raises.
    monkeypatch.setattr(sb3_save_util, "get_system_info", fail)
    with pytest.raises(RuntimeError, match="killed while writing"):
        new.save(tmp_path / "model.zip")
    assert os.listdir(tmp_path) == ["model.zip"]
    np.testing.assert_array_equal(
        actions(MADDPGK.load(tmp_path / "model.zip"), observations), actions(old, observations)
    )


def test_buffer_save_raising_midway_keeps_the_old_buffer(tmp_path, monkeypatch, env):
    model = MADDPGK("MlpPolicy", env, seed=0, **TINY)
    model.learn(20)
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    saved_size = model.replay_buffer.size()
    model.learn(10, reset_num_timesteps=False)
    assert model.replay_buffer.size() > saved_size
    savez = np.savez

    def half_savez(file, **arrays):
        savez(file, **arrays)
        file.seek(file.tell() // 2)
        file.truncate()
        raise MemoryError("out of memory halfway")

    monkeypatch.setattr(np, "savez", half_savez)
    with pytest.raises(MemoryError, match="halfway"):
        model.save_replay_buffer(tmp_path / "buffer.pkl")
    monkeypatch.undo()
    assert os.listdir(tmp_path) == ["buffer.pkl"]
    model.load_replay_buffer(tmp_path / "buffer.pkl")
    assert model.replay_buffer.size() == saved_size


@pytest.mark.parametrize("as_str", [False, True])
def test_save_names_files_as_sb3_does(tmp_path, as_str, env, observations):
    model = MADDPG("MlpPolicy", env, seed=0, **TINY)
    name = str if as_str else (lambda path: path)
    model.save(name(tmp_path / "model"))
    model.save(name(tmp_path / "other.zip"))
    model.save(name(tmp_path / "model.v2"))  # a suffix of its own: kept, as SB3 keeps it
    model.save_replay_buffer(name(tmp_path / "buffer"))
    model.save_replay_buffer(name(tmp_path / "other.pkl"))
    # a buffer is plain data (.npz) whatever its name; a name without a suffix gets .npz
    assert sorted(os.listdir(tmp_path)) == ["buffer.npz", "model.v2", "model.zip", "other.pkl", "other.zip"]
    for file in ("model", "model.zip", "other.zip", "model.v2"):
        np.testing.assert_array_equal(actions(MADDPG.load(tmp_path / file), observations), actions(model, observations))
    model.load_replay_buffer(tmp_path / "buffer")
    assert model.replay_buffer.size() == 0


def test_save_to_a_folder_goes_beside_it_as_sb3_does(tmp_path, env):
    (tmp_path / "model.zip").mkdir()
    model = MADDPGK("MlpPolicy", env, seed=0, **TINY)
    with pytest.warns(UserWarning, match="is a folder. Will save instead to"):
        model.save(tmp_path / "model")
    assert (tmp_path / "model.zip_2").is_file()
    with pytest.warns(UserWarning, match="is a folder"):
        assert sb3_save_path(tmp_path / "model", "zip") == tmp_path / "model.zip_2"


def test_file_objects_are_written_as_they_are(tmp_path, env, observations):
    model = MADDPGK("MlpPolicy", env, seed=0, **TINY)
    model.learn(20)
    zipped, pickled = io.BytesIO(), io.BytesIO()
    model.save(zipped)
    model.save_replay_buffer(pickled)
    assert not zipped.closed and zipped.tell() > 0 and pickled.tell() > 0
    zipped.seek(0)
    pickled.seek(0)
    loaded = MADDPGK.load(zipped)
    np.testing.assert_array_equal(actions(loaded, observations), actions(model, observations))
    loaded.load_replay_buffer(pickled)
    assert loaded.replay_buffer.size() == model.replay_buffer.size() > 0
    assert os.listdir(tmp_path) == []


def test_save_rejects_what_is_neither_a_path_nor_a_binary_file(tmp_path, env):
    model = MADDPGK("MlpPolicy", env, seed=0, **TINY)
    with pytest.raises(TypeError, match=r"path must be a str, an os.PathLike or a binary file .* got int"):
        model.save(42)
    with pytest.raises(TypeError, match="got StringIO"):
        model.save_replay_buffer(io.StringIO())
    model.replay_buffer = None
    with pytest.raises(ValueError, match="no replay buffer to save"):
        model.save_replay_buffer(tmp_path / "buffer.pkl")
    assert os.listdir(tmp_path) == []


def _temporary(folder, name, age_s):
    path = folder / f".{name}.abcd1234.tmp"
    path.write_bytes(b"part of a killed save")
    then = time.time() - age_s
    os.utime(path, (then, then))
    return path


def test_a_later_save_removes_stale_temporaries_only(tmp_path, env):
    stale = _temporary(tmp_path, "model.zip", 2 * STALE_AFTER_S)
    fresh = tmp_path / ".model.zip.fresh123.tmp"
    fresh.write_bytes(b"a save in progress elsewhere")
    held = tmp_path / ".model.zip.held1234.tmp"
    held.write_bytes(b"a slow save")
    os.utime(held, (time.time() - 2 * STALE_AFTER_S,) * 2)
    other = _temporary(tmp_path, "other.zip", 2 * STALE_AFTER_S)
    unlike = tmp_path / ".model.zip.keep.abcd1234.tmp"
    unlike.write_bytes(b"not ours")
    assert temporaries_of(tmp_path / "model.zip") == sorted([fresh, held, stale])
    with open(held, "r+b") as writer:
        fcntl.flock(writer.fileno(), fcntl.LOCK_EX)
        MADDPGK("MlpPolicy", env, seed=0, **TINY).save(tmp_path / "model.zip")
    assert not stale.exists()
    assert fresh.exists() and held.exists() and other.exists() and unlike.exists()
    assert remove_stale_temporaries(tmp_path / "model.zip", min_age_s=0) == sorted([fresh, held])
    with pytest.raises(ValueError, match="min_age_s must be a number of seconds >= 0, got -1"):
        remove_stale_temporaries(tmp_path / "model.zip", min_age_s=-1)


def test_newest_checkpoint_ignores_what_a_killed_save_left(tmp_path, env):
    model = MADDPGK("MlpPolicy", env, seed=0, **TINY)
    model.learn(20)
    path = save_checkpoint(model, tmp_path / "rl_model_20_steps.zip")
    _temporary(tmp_path, "rl_model_40_steps.zip", 0)
    _temporary(tmp_path, "rl_model_replay_buffer_40_steps.pkl", 0)
    assert newest_checkpoint(tmp_path) == path


def test_kill_save_checks_its_arguments_and_its_status_is_the_exit_status(monkeypatch, capsys):
    from zoo.benchmark import __main__ as entry
    from zoo.benchmark import kill_save

    with pytest.raises(SystemExit):
        entry.main(["kill_save", "--trials", "0"])
    assert "--trials must be >= 1, got 0" in capsys.readouterr().err
    monkeypatch.setattr(kill_save, "main", lambda argv: 1)
    assert entry.main(["kill_save"]) == 1


@pytest.mark.slow
def test_saves_killed_mid_write_leave_the_old_or_the_new_file(tmp_path):
    from zoo.benchmark.kill_save import run_trials, summarize

    rows, reference = run_trials(tmp_path, trials=5, seed=0, plain=False, buffer_size=20_000, timed_saves=1)
    assert [row["target"] for row in rows] == ["model", "buffer", "model", "buffer", "model"]
    assert all(row["loads"] and row["holds"] in ("before", "after") for row in rows), rows
    assert summarize(rows)[-1]["failures"] == 0
    assert reference["save_s"]["buffer"] > 0
    assert temporaries_of(tmp_path / "model.zip") == temporaries_of(tmp_path / "buffer.pkl") == []
