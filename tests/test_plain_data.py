"""Files that load without pickle: the plain-data codec, and a crafted pickle refused, never run, in each file type."""

import base64
import contextlib
import json
import pickle
import zipfile
from collections import deque

import numpy as np
import pytest
from stable_baselines3.common.save_util import save_to_pkl
from stable_baselines3.common.type_aliases import TrainFreq, TrainFrequencyUnit

from sb3_maddpgk import MADDPGK
from sb3_maddpgk.common import plain_data
from sb3_maddpgk.common.buffers import NeighborReplayBuffer
from sb3_maddpgk.common.plain_data import PlainDataError, decode, encode
from wrappers import make_mpe_env

TINY = dict(learning_starts=10, batch_size=8, buffer_size=200, train_freq=10, policy_kwargs=dict(net_arch=[8]))


class RunsCode:
    """Unpickled, it creates ``path``: the file exists only if something unpickled it."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return open, (self.path, "w")


@pytest.fixture
def marker(tmp_path):
    return tmp_path / "unpickled"


@pytest.fixture
def model():
    model = MADDPGK("MlpPolicy", make_mpe_env("simple_spread_v4", N=3, seed=0), seed=0, **TINY)
    model.learn(40)
    return model


def with_data(source, target, edit):
    """A copy of the model zip ``source`` at ``target`` whose ``data`` (as JSON) ``edit`` changed in place."""
    with zipfile.ZipFile(source) as original, zipfile.ZipFile(target, "w") as copy:
        for item in original.infolist():
            content = original.read(item.filename)
            if item.filename == "data":
                data = json.loads(content)
                edit(data)
                content = json.dumps(data).encode()
            copy.writestr(item, content)
    return target


def pickled(value):
    return base64.b64encode(pickle.dumps(value)).decode()


def roundtrip(value, arrays=None):
    return decode(json.loads(json.dumps(encode(value, arrays))), arrays)


def test_values_come_back_equal_and_of_their_types():
    value = {
        "array": np.arange(6, dtype=np.float32).reshape(2, 3),
        "tuple": (1, 2.5, None),
        "deque": deque([1, 2], maxlen=3),
        "keys": {1: "int key", "__x": "a reserved-looking key"},
        "freq": TrainFreq(4, TrainFrequencyUnit.EPISODE),
        "dtype": np.dtype("int16"),
        "scalar": np.float32(1.5),
        "set": {3, 4},
    }
    for arrays in (None, {}):
        back = roundtrip(value, arrays)
        np.testing.assert_array_equal(back["array"], value["array"])
        assert back["array"].dtype == np.float32
        assert back["tuple"] == (1, 2.5, None) and back["deque"] == value["deque"] and back["deque"].maxlen == 3
        assert back["keys"] == value["keys"] and back["set"] == {3, 4} and back["dtype"] == np.dtype("int16")
        assert back["freq"] == value["freq"] and back["freq"].unit is TrainFrequencyUnit.EPISODE
        assert back["scalar"] == np.float32(1.5) and back["scalar"].dtype == np.float32


def test_a_random_generator_continues_its_stream():
    generator = np.random.default_rng(3)
    generator.random(5)
    copy = roundtrip(generator)
    np.testing.assert_array_equal(copy.random(4), generator.random(4))


def test_an_object_reached_twice_stays_one_object():
    shared = NeighborReplayBuffer.__new__(NeighborReplayBuffer)
    vars(shared).update(pos=3)
    back = roundtrip({"a": [shared], "b": {"again": shared}})
    assert back["a"][0] is back["b"]["again"] and back["a"][0].pos == 3
    looped = []
    looped.append(looped)
    back = roundtrip(looped)
    assert back[0] is back


@pytest.mark.parametrize(
    "node",
    [
        {"__global__": "os:system"},
        {"__global__": "builtins:eval"},
        {"__global__": "numpy:load"},  # a trusted package's function outside the modules whose functions may be named
        {"__object__": "subprocess:Popen", "attributes": {}},
        {"__namedtuple__": "os:stat_result", "items": []},
    ],
)
def test_decoding_refuses_a_name_outside_the_trusted_modules(node):
    with pytest.raises(PlainDataError, match="not one of|may not name|not a named tuple"):
        decode(node)


def test_encoding_refuses_what_cannot_be_named_again():
    with pytest.raises(PlainDataError, match="not plain data"):
        encode(lambda x: x)

    class Local:
        pass

    with pytest.raises(PlainDataError, match="not plain data"):
        encode(Local())


def test_a_model_loads_without_unpickling_and_predicts_the_same(model, tmp_path, marker):
    model.save(tmp_path / "model.zip")
    # every cloudpickled entry is replaced by a pickle that would create the marker if run

    def every_pickle_runs_code(data):
        for entry in data.values():
            if isinstance(entry, dict) and ":serialized:" in entry:
                entry[":serialized:"] = pickled(RunsCode(marker))

    crafted = with_data(tmp_path / "model.zip", tmp_path / "crafted.zip", every_pickle_runs_code)
    loaded = MADDPGK.load(crafted, allow_pickle=False)
    assert not marker.exists()
    obs = make_mpe_env("simple_spread_v4", N=3, seed=5).reset()
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    assert loaded.observation_space == model.observation_space and loaded.lr_schedule(1.0) == model.lr_schedule(1.0)
    assert not hasattr(loaded, "sb3_maddpgk_plain_data")
    # SB3's own loader runs them (the check above can fail); what they return is not a model's data
    with contextlib.suppress(Exception):
        MADDPGK.load(crafted)
    assert marker.exists()


def test_a_model_without_plain_copies_is_refused_by_name_before_anything_runs(model, tmp_path, marker):
    model.save(tmp_path / "model.zip")

    def as_before_plain_copies(data):
        del data["sb3_maddpgk_plain_data"]
        data["policy_class"][":serialized:"] = pickled(RunsCode(marker))

    crafted = with_data(tmp_path / "model.zip", tmp_path / "old.zip", as_before_plain_copies)
    with pytest.raises(ValueError, match=r"allow_pickle=False.*policy_class \(no plain-data copy\).*observation_space"):
        MADDPGK.load(crafted, allow_pickle=False)
    assert not marker.exists()


def test_a_plain_copy_naming_an_untrusted_function_is_refused(model, tmp_path):
    model.save(tmp_path / "model.zip")

    def schedule_names_os_system(data):
        data["sb3_maddpgk_plain_data"]["lr_schedule"] = {"__global__": "os:system"}

    crafted = with_data(tmp_path / "model.zip", tmp_path / "crafted.zip", schedule_names_os_system)
    with pytest.raises(ValueError, match=r"lr_schedule \(name 'os:system' is from module 'os'"):
        MADDPGK.load(crafted, allow_pickle=False)


def test_a_replay_buffer_is_plain_data_and_a_pickle_is_refused_unrun(model, tmp_path, marker):
    model.save_replay_buffer(tmp_path / "buffer")
    assert plain_data.is_npz(tmp_path / "buffer.npz")
    with np.load(tmp_path / "buffer.npz", allow_pickle=False) as archive:
        assert "storage_observations" in archive.files
    other = MADDPGK("MlpPolicy", make_mpe_env("simple_spread_v4", N=3, seed=0), seed=1, **TINY)
    other.load_replay_buffer(tmp_path / "buffer")
    for name, array in model.replay_buffer.storage.items():
        np.testing.assert_array_equal(other.replay_buffer.storage[name], array)
    assert (other.replay_buffer.pos, other.replay_buffer.full) == (model.replay_buffer.pos, model.replay_buffer.full)

    with open(tmp_path / "crafted.pkl", "wb") as file:
        pickle.dump(RunsCode(marker), file)
    with pytest.raises(ValueError, match=r"holds no replay buffer in plain data.*allow_pickle=True"):
        other.load_replay_buffer(tmp_path / "crafted.pkl")
    assert not marker.exists()
    save_to_pkl(tmp_path / "old.pkl", model.replay_buffer)  # the older format: SB3's pickle of the buffer
    with pytest.warns(UserWarning, match="read as a pickle"):
        other.load_replay_buffer(tmp_path / "old.pkl", allow_pickle=True)
    assert other.replay_buffer.size() == model.replay_buffer.size()


def test_a_buffer_archive_naming_an_untrusted_class_is_refused(model, tmp_path):
    model.save_replay_buffer(tmp_path / "buffer.npz")
    tree, arrays = plain_data.load_npz(tmp_path / "buffer.npz")
    tree["class"] = {"__global__": "subprocess:Popen"}
    plain_data.save_npz(tmp_path / "crafted.npz", tree, arrays)
    with pytest.raises(ValueError, match=r"holds no replay buffer: .*'subprocess:Popen'"):
        model.load_replay_buffer(tmp_path / "crafted.npz")


def test_a_training_state_is_plain_data_and_a_pickle_is_refused_unrun(model, tmp_path, marker):
    model.save_training_state(tmp_path / "state.npz")
    tree, arrays = plain_data.load_npz(tmp_path / "state.npz")
    assert tree["num_timesteps"] == 40 and arrays
    model.load_training_state(tmp_path / "state.npz")
    with open(tmp_path / "crafted.pkl", "wb") as file:
        pickle.dump(RunsCode(marker), file)
    with pytest.raises(ValueError, match=r"holds no training state in plain data.*allow_pickle=True"):
        model.load_training_state(tmp_path / "crafted.pkl")
    assert not marker.exists()
