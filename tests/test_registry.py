"""Environment ids: mpe2 module names, PettingZoo registry ids, retired and unknown ids."""

import functools
import subprocess
import sys

import mpe2
import numpy as np
import pettingzoo
import pytest

from tests.toy_envs import LineWorld
from wrappers import (
    MPE_ENVS,
    RetiredEnvError,
    UnknownEnvError,
    canonical_env_id,
    make_mpe_env,
    make_mpe_parallel_env,
    registry,
    resolve_env,
)

RENAMED_IN_MPE2_1_2 = {
    "simple_spread_v3": "simple_spread_v4",
    "simple_tag_v3": "simple_tag_v4",
    "simple_line_v1": "simple_line_v2",
    "simple_formation_v1": "simple_formation_v2",
}


def _first_obs(env, seed=0):
    obs, _ = env.reset(seed=seed)
    return np.stack([obs[a] for a in env.possible_agents])


@pytest.mark.parametrize(
    "name",
    ["simple_spread_v4", "mpe/simple_spread-v4", "mpe/simple_spread_v4", "mpe/simple_spread", " simple_spread_v4 "],
)
def test_every_spelling_resolves_to_the_module_name(name):
    assert canonical_env_id(name) == "simple_spread_v4"
    assert resolve_env(name).registry_id == "mpe/simple_spread-v4"


def test_mpe_envs_are_what_the_installed_mpe2_has():
    assert "simple_spread_v4" in MPE_ENVS and "simple_tag_v4" in MPE_ENVS
    assert not set(RENAMED_IN_MPE2_1_2) & set(MPE_ENVS)
    for env_id, module in MPE_ENVS.items():
        assert module == f"mpe2.{env_id}"


def test_registry_id_builds_the_same_env_as_pettingzoo_make():
    ours = make_mpe_parallel_env("mpe/simple_spread-v4", N=5)
    theirs = pettingzoo.make("parallel", "mpe/simple_spread-v4", N=5)
    assert ours.possible_agents == theirs.possible_agents == [f"agent_{i}" for i in range(5)]
    np.testing.assert_array_equal(_first_obs(ours), _first_obs(theirs))
    _, infos = ours.reset(seed=3)
    np.testing.assert_array_equal(infos["agent_4"]["position"], ours.unwrapped.world.agents[4].state.p_pos)


def test_vec_env_from_a_registry_id_equals_one_from_the_module_name():
    a = make_mpe_env("mpe/simple_tag-v4", num_adversaries=2, n_envs=2, seed=7)
    b = make_mpe_env("simple_tag_v4", num_adversaries=2, n_envs=2, seed=7)
    np.testing.assert_array_equal(a.reset(), b.reset())
    np.testing.assert_array_equal(a.positions(), b.positions())


def test_without_a_registry_envs_come_from_the_modules(monkeypatch):
    with_registry = _first_obs(make_mpe_parallel_env("simple_spread_v4", N=4))
    monkeypatch.setattr(registry, "has_registry", lambda: False)
    creator = resolve_env("mpe/simple_spread-v4").creator()
    assert creator is mpe2.simple_spread_v4.parallel_env
    np.testing.assert_array_equal(_first_obs(make_mpe_parallel_env("simple_spread_v4", N=4)), with_registry)


@pytest.mark.parametrize("old, new", sorted(RENAMED_IN_MPE2_1_2.items()))
def test_a_retired_id_names_the_installed_mpe2_and_its_replacement(old, new):
    pattern = rf"'{old}' is not in the installed mpe2 {mpe2.__version__}: it has '{new}'"
    with pytest.raises(RetiredEnvError, match=pattern):
        make_mpe_env(old)
    with pytest.raises(RetiredEnvError, match=pattern):
        make_mpe_parallel_env(old)
    family, version = old.rsplit("_v", 1)
    with pytest.raises(RetiredEnvError, match=rf"'mpe/{family}-v{version}' is not in the installed mpe2"):
        resolve_env(f"mpe/{family}-v{version}")


def test_a_retired_id_is_a_value_error_not_a_module_not_found_error():
    with pytest.raises(ValueError, match="'simple_spread_v3' is not in the installed mpe2") as info:
        make_mpe_env("simple_spread_v3", N=3)
    assert not isinstance(info.value, ImportError)


def test_a_version_newer_than_installed_says_so():
    with pytest.raises(
        RetiredEnvError, match=r"'simple_spread_v9' is newer than the installed mpe2 .*'simple_spread_v4'"
    ):
        resolve_env("simple_spread_v9")


@pytest.mark.parametrize(
    "name, pattern",
    [
        ("simple_sprad_v4", r"Unknown environment 'simple_sprad_v4' \(did you mean 'simple_spread_v4'"),
        ("no_such_env_v1", r"Unknown environment 'no_such_env_v1'\. The installed mpe2 .* has \['collect_treasure_v1'"),
        ("nowhere/thing-v0", r"Unknown environment 'nowhere/thing-v0'"),
        ("", r"Unknown environment ''"),
    ],
)
def test_an_unknown_id_lists_the_known_ones(name, pattern):
    with pytest.raises(UnknownEnvError, match=pattern):
        make_mpe_env(name)


def test_an_id_must_be_a_string():
    with pytest.raises(TypeError, match=r"an environment id must be a string such as 'simple_spread_v4', got 3"):
        resolve_env(3)


def test_module_prefix_is_imported_first():
    assert canonical_env_id("mpe2:mpe/simple_tag-v4") == "simple_tag_v4"
    with pytest.raises(UnknownEnvError, match="cannot import 'no_such_package_xyz'"):
        resolve_env("no_such_package_xyz:ns/env-v0")
    # importlib's own ValueError and TypeError: no module name, a relative one
    with pytest.raises(UnknownEnvError, match=r"^cannot import '' to register ':': Empty module name"):
        resolve_env("::")
    with pytest.raises(UnknownEnvError, match=r"^cannot import '.wrappers' to register 'x': the 'package' argument"):
        resolve_env(".wrappers:x")


@pytest.fixture
def registered_line_world():
    """LineWorld (positions in its infos) and a copy without positions, in PettingZoo's registry."""
    ids = ("sb3test/line-v0", "sb3test/blind_line-v0")
    pettingzoo.register("parallel", ids[0], entry_point=LineWorld)
    pettingzoo.register("parallel", ids[1], entry_point=functools.partial(LineWorld, report_positions=False))
    yield ids
    for env_id in ids:
        pettingzoo.parallel_registry.pop(env_id, None)


def test_any_registered_env_that_reports_positions_builds(registered_line_world):
    assert canonical_env_id("sb3test/line") == "sb3test/line-v0"
    venv = make_mpe_env("sb3test/line-v0", n_envs=2, seed=0, n_agents=4)
    obs = venv.reset()
    assert obs.shape == (2, 4, 1)
    np.testing.assert_array_equal(venv.positions()[..., 0], obs[..., 0])
    _, rewards, _, _ = venv.step(np.full((2, 4), 2))
    np.testing.assert_array_equal(rewards, -np.abs(obs[..., 0] + 1))


def test_a_registered_env_with_a_position_fn_builds(registered_line_world):
    venv = make_mpe_env(
        "sb3test/blind_line-v0", position_fn=lambda env: {a: np.array([5.0]) for a in env.possible_agents}
    )
    venv.reset()
    np.testing.assert_array_equal(venv.positions(), np.full((1, 3, 1), 5.0))


def test_a_registered_env_without_positions_says_what_to_do(registered_line_world):
    venv = make_mpe_env("sb3test/blind_line-v0")
    venv.reset()
    with pytest.raises(ValueError, match="reports no position for agent 'agent_0'.*AgentPositions"):
        venv.positions()


def test_a_registered_env_at_a_missing_version_lists_the_registered_ones(registered_line_world):
    with pytest.raises(RetiredEnvError, match=r"has sb3test/line only as \['sb3test/line-v0'\]"):
        resolve_env("sb3test/line-v3")


def test_radius_and_knn_mode_pass_through():
    full = make_mpe_env("simple_spread_v4", N=5, seed=0).reset()
    masked = make_mpe_env("simple_spread_v4", N=5, seed=0, radius=0.3, knn_mode="masked").reset()
    assert masked.shape == full.shape  # masked keeps the full slots, zeroing what is out of range
    hidden = (masked == 0) & (full != 0)
    assert hidden.any()
    np.testing.assert_array_equal(masked[~hidden], full[~hidden])
    compact = make_mpe_env("simple_spread_v4", N=5, seed=0, radius=0.3, num_agent_neighbors=2).reset()
    assert compact.shape[-1] < full.shape[-1]


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"knn_mode": "sparse"}, r"simple_spread_v4: knn_mode must be one of \['compact', 'masked'\], got 'sparse'"),
        ({"radius": 0}, "simple_spread_v4: radius must be a positive finite number or None, got 0"),
        ({"radius": float("inf")}, "radius must be a positive finite number or None, got inf"),
        ({"radius": True}, "radius must be a positive finite number or None, got True"),
    ],
)
def test_bad_partial_observability_arguments_are_named(kwargs, message):
    with pytest.raises(ValueError, match=message):
        make_mpe_env("simple_spread_v4", **kwargs)


def test_terminate_on_success_passes_through_and_default_episodes_end_by_truncation():
    env = make_mpe_parallel_env("simple_spread_v4", N=3)
    env.reset(seed=0)
    for _ in range(25):
        _, _, terminations, truncations, _ = env.step({a: 0 for a in env.agents})
    assert not any(terminations.values()) and all(truncations.values())
    assert make_mpe_parallel_env("simple_spread_v4", terminate_on_success=True).unwrapped.scenario.terminate_on_success


def test_our_code_paths_raise_no_pettingzoo_deprecation_warning():
    # A fresh interpreter, so that imports run again; the old creation API's warning becomes an error.
    code = (
        "from wrappers import make_mpe_env\n"
        "import zoo.train, zoo.reproduce, zoo.enjoy\n"
        "for name in ('simple_spread_v4', 'mpe/simple_tag-v4', 'simple_adversary_v3'):\n"
        "    make_mpe_env(name, n_envs=1, seed=0).reset()\n"
    )
    result = subprocess.run(
        [sys.executable, "-W", "error:The old environment creation API:DeprecationWarning", "-c", code],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr
