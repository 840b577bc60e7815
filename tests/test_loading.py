"""Loading is safe (tensors only) and strict (the whole model, or an error and nothing)."""

import io
import json
import zipfile

import pytest
import torch as th

from sb3_maddpgk import IDDPG, MADDPGK
from wrappers.mpe import make_mpe_env


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    path = tmp_path_factory.mktemp("zips") / "model.zip"
    model = MADDPGK("MlpPolicy", make_mpe_env("simple_spread_v4"), batch_size=8, seed=0)
    model.save(path)
    return path


def _pth(obj) -> bytes:
    buffer = io.BytesIO()
    th.save(obj, buffer)
    return buffer.getvalue()


def _rewrite(source, target, edit):
    """Copy the zip ``source`` to ``target`` with ``edit(name, bytes) -> [(name, bytes), ...]`` on each entry."""
    with zipfile.ZipFile(source) as src, zipfile.ZipFile(target, "w") as out:
        for name in src.namelist():
            for new_name, data in edit(name, src.read(name)):
                out.writestr(new_name, data)
    return target


def _edit_policy(change):
    def edit(name, data):
        if name != "policy.pth":
            return [(name, data)]
        return change(th.load(io.BytesIO(data), weights_only=True))

    return edit


MARKER = []


def _mark():
    MARKER.append("ran")


class RunsCodeWhenUnpickled:
    def __reduce__(self):
        return (_mark, ())


def test_a_pickled_object_in_a_tensor_file_is_refused_without_running_it(saved, tmp_path):
    path = _rewrite(
        saved, tmp_path / "m.zip", _edit_policy(lambda state: [("policy.pth", _pth({"x": RunsCodeWhenUnpickled()}))])
    )
    with pytest.raises(ValueError, match=r"holds objects other than tensors, which torch.load\(weights_only=True\)"):
        MADDPGK.load(path)
    assert MARKER == []


@pytest.mark.parametrize(
    "change, message",
    [
        (
            lambda s: [("policy.pth", _pth(dict(list(s.items())[1:])))],
            r"saved policy does not fit the model: missing \['actors",
        ),
        (lambda s: [("policy.pth", _pth({**s, "extra.weight": th.zeros(2)}))], r"unknown \['extra.weight'\]"),
        (
            lambda s: [("policy.pth", _pth({k: v[..., :1] if i == 0 else v for i, (k, v) in enumerate(s.items())}))],
            r"other shapes: actors\.agent\.mlp\.net\.0\.weight \(3, 18, 1\) \(the model's \(3, 18, 64\)\)",
        ),
        (lambda s: [("policy.pth", _pth(s)), ("other.pth", _pth({"a": th.zeros(1)}))], r"unknown \['other'\]"),
        (lambda s: [], r"missing \['policy'\]"),
    ],
    ids=["missing tensor", "extra tensor", "other shape", "extra object", "no policy"],
)
def test_missing_extra_or_reshaped_tensors_are_refused(saved, tmp_path, change, message):
    path = _rewrite(saved, tmp_path / "m.zip", _edit_policy(change))
    with pytest.raises(ValueError, match=f"Could not load an sb3-maddpgk model from .*: .*{message}"):
        MADDPGK.load(path)


def test_an_optimiser_state_for_other_parameters_is_refused(saved, tmp_path):
    def edit(name, data):
        if name != "policy.actors.agent.optimizer.pth":
            return [(name, data)]
        state = th.load(io.BytesIO(data), weights_only=True)
        state["param_groups"][0]["params"] = state["param_groups"][0]["params"][:-1]
        return [(name, _pth(state))]

    with pytest.raises(ValueError, match=r"optimizer optimises parameter groups of sizes \[\d+\], this model's"):
        MADDPGK.load(_rewrite(saved, tmp_path / "m.zip", edit))


def _with_data(saved, target, **changes):
    def edit(name, data):
        if name != "data":
            return [(name, data)]
        return [(name, json.dumps({**json.loads(data), **changes}).encode())]

    return _rewrite(saved, target, edit)


def test_a_zip_of_another_save_format_is_refused_naming_the_version_to_use(saved, tmp_path):
    path = _with_data(saved, tmp_path / "m.zip", sb3_maddpgk_version="2.0.0", sb3_maddpgk_save_format=2)
    with pytest.raises(
        ValueError,
        match=r"saved by sb3-maddpgk 2\.0\.0 in save format 2; .* reads format 1: load it "
        r"with sb3-maddpgk 2\.0\.0 \(pip install sb3-maddpgk==2\.0\.0\)",
    ):
        MADDPGK.load(path)


def test_a_zip_of_another_version_in_the_same_format_loads_with_a_warning(saved, tmp_path):
    path = _with_data(saved, tmp_path / "m.zip", sb3_maddpgk_version="0.0.9")
    with pytest.warns(UserWarning, match="saved by sb3-maddpgk 0.0.9"):
        assert MADDPGK.load(path).num_timesteps == 0


def test_a_zip_not_saved_by_sb3_maddpgk_is_refused(saved, tmp_path):
    data = json.loads(zipfile.ZipFile(saved).read("data"))
    del data["sb3_maddpgk_version"]

    def edit(name, content):
        return [(name, json.dumps(data).encode() if name == "data" else content)]

    with pytest.raises(ValueError, match=r"was not saved by sb3-maddpgk .* stable_baselines3.DDPG.load"):
        MADDPGK.load(_rewrite(saved, tmp_path / "m.zip", edit))
    (tmp_path / "junk.zip").write_bytes(b"no zip")
    with pytest.raises(ValueError, match="is not a model zip"):
        MADDPGK.load(tmp_path / "junk.zip")


def test_set_parameters_is_all_or_nothing(saved):
    model = MADDPGK("MlpPolicy", make_mpe_env("simple_spread_v4"), batch_size=8, seed=1)
    other = MADDPGK.load(saved)
    params = other.get_parameters()
    params["policy.critics.agent.optimizer"]["param_groups"][0]["params"].pop()
    before = {k: v.clone() for k, v in model.policy.state_dict().items()}
    # "policy" comes first and would be loaded before the optimiser's error without the check.
    with pytest.raises(RuntimeError, match="policy.critics.agent.optimizer optimises parameter groups"):
        model.set_parameters(params)
    assert all(th.equal(before[k], v) for k, v in model.policy.state_dict().items())
    model.set_parameters(other.get_parameters())
    assert all(th.equal(v, other.policy.state_dict()[k]) for k, v in model.policy.state_dict().items())


def test_a_model_of_another_algorithm_layout_is_refused(saved, tmp_path):
    # With N=3 and k=2 MADDPG-K's critics are MADDPG's; IDDPG's (k=0) see the agent alone.
    IDDPG("MlpPolicy", make_mpe_env("simple_spread_v4"), batch_size=8).save(tmp_path / "iddpg.zip")
    model = MADDPGK.load(saved)
    before = {k: v.clone() for k, v in model.policy.state_dict().items()}
    with pytest.raises(RuntimeError, match=r"does not fit the model: other shapes: critics\.agent"):
        model.set_parameters(str(tmp_path / "iddpg.zip"))
    assert all(th.equal(before[k], v) for k, v in model.policy.state_dict().items())
