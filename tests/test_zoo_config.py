import pytest
import torch as th

from sb3_maddpgk.common.neighbors import Embedding, Lookahead
from wrappers import mpe_positions_and_velocities
from zoo import algos
from zoo.config import (
    ALGO_KEYS,
    ALGOS,
    ZOO_KEYS,
    check_hyperparams_file,
    format_kv,
    load_hyperparams,
    merge_hyperparams,
    parse_kv,
    split_hyperparams,
)
from zoo.runs import load_run_config, save_run_config
from zoo.yaml_io import load_yaml

TOY = """
default:
  n_timesteps: 1000
  learning_rate: 0.1
  policy_kwargs: {net_arch: [64, 64], activation_fn: ReLU}
simple_spread_v4:
  learning_rate: 0.2
  env_kwargs: {N: 3}
  policy_kwargs: {activation_fn: Tanh}
simple_spread_v4_N5:
  learning_rate: 0.3
  env_kwargs: {N: 5}
simple_spread_v4_N5_max_cycles50:
  learning_rate: 0.5
  env_kwargs: {N: 5, max_cycles: 50}
"""


@pytest.fixture
def toy_file(tmp_path):
    path = tmp_path / "toy.yml"
    path.write_text(TOY)
    return path


@pytest.mark.parametrize("algo", ALGOS)
def test_every_shipped_entry_loads_and_validates(algo):
    checked = check_hyperparams_file(algo)
    assert {"default", "simple_spread_v4", "simple_adversary_v3", "simple_tag_v4"} <= set(checked)
    for name, hyperparams in checked.items():
        assert set(hyperparams) <= set(ZOO_KEYS) | set(ALGO_KEYS[algo]), name
        assert hyperparams["policy_kwargs"]["activation_fn"] is th.nn.ReLU
    assert checked["simple_spread_v4_N5"]["env_kwargs"]["N"] == 5


@pytest.mark.parametrize("algo", ALGOS)
def test_shipped_defaults_are_the_papers(algo):
    hyperparams = load_hyperparams(algo, "simple_spread_v4")
    expected = {
        "learning_rate": 0.01,
        "tau": 0.01,
        "gamma": 0.95,
        "buffer_size": 100_000,
        "train_freq": 100,
        "batch_size": 1024,
        "learning_starts": 25_600,
        "max_grad_norm": 0.5,
        "actor_regularization": 1e-3,
    }
    assert {key: hyperparams[key] for key in expected} == expected
    assert hyperparams["policy_kwargs"]["net_arch"] == [64, 64]
    assert ("k" in hyperparams) == (algo == "maddpgk")


def test_simple_tag_takes_k_per_group():
    hyperparams = load_hyperparams("maddpgk", "simple_tag_v4")
    assert hyperparams["k"] == {"adversary": 2, "agent": 1}
    assert hyperparams["env_kwargs"]["num_adversaries"] == 3


def test_environment_without_entry_uses_default():
    assert load_hyperparams("maddpgk", "simple_push_v3")["learning_rate"] == 0.01


@pytest.mark.parametrize("override", ["k:2", "neighbor_search:brute", "metric:euclidean", "lookahead_horizon:1.0"])
@pytest.mark.parametrize("algo", ["maddpg", "iddpg"])
def test_neighbour_keys_are_unknown_where_k_is_fixed(algo, override):
    key = override.partition(":")[0]
    with pytest.raises(ValueError, match=rf"Unknown hyperparameter '{key}' for {algo}"):
        load_hyperparams(algo, "simple_spread_v4", overrides=[override])


def test_unknown_key_is_named_with_the_valid_ones():
    with pytest.raises(ValueError, match=r"'learnin_rate'.*valid keys are \[.*'learning_rate'"):
        load_hyperparams("maddpgk", "simple_spread_v4", overrides=["learnin_rate:0.1"])
    with pytest.raises(ValueError, match=r"policy_kwargs.'net_arc'.*'net_arch'"):
        load_hyperparams("maddpgk", "simple_spread_v4", overrides=["policy_kwargs:{net_arc: [8]}"])


def test_unknown_key_in_a_file_names_the_entry(tmp_path):
    path = tmp_path / "bad.yml"
    path.write_text("default: {n_timesteps: 10}\nsimple_spread_v4: {lr: 0.1}\n")
    with pytest.raises(ValueError, match=r"'lr'.*bad.yml\[simple_spread_v4\]"):
        load_hyperparams("maddpgk", "simple_spread_v4", path=path)


@pytest.mark.parametrize(
    "override, message",
    [
        ("learning_rate:abc", r"learning_rate: expected a number > 0, got 'abc'"),
        ("learning_rate:0", r"learning_rate: expected a number > 0, got 0"),
        ("n_envs:0", r"n_envs: expected an integer >= 1, got 0"),
        ("batch_size:true", r"batch_size: expected an integer >= 1, got True"),
        ("tau:1.5", r"tau: expected a number in \(0, 1\], got 1.5"),
        ("policy_kwargs:{activation_fn: Foo}", r"policy_kwargs.activation_fn: expected one of \['ReLU'.*got 'Foo'"),
        ("policy_kwargs:{net_arch: [64, -1]}", r"policy_kwargs.net_arch: expected a list of positive"),
        ("policy_kwargs:{action_mode: linear}", r"policy_kwargs.action_mode: expected one of \['gumbel'"),
        ("train_freq:[1, month]", r"train_freq: expected an integer >= 1 or \[n, step \| episode\]"),
        ("k:-1", r"k: expected an integer >= 0"),
        ("k:{adversary: 2.5}", r"k\['adversary'\]: expected an integer >= 0, got 2.5"),
        ("action_noise:{type: normal}", r"action_noise: normal noise needs sigma"),
        ("action_noise:{type: pink, sigma: 0.1}", r"action_noise.type: expected one of"),
        ("action_noise:{type: normal, sigma: 0.1, theta: 0.2}", r"normal noise takes no 'theta'"),
        ("neighbor_search:octree", r"neighbor_search: expected one of \['auto', 'brute', 'kdtree', 'grid'\]"),
        ("metric:manhattan", r"metric: expected one of \['euclidean', 'lookahead'\], got 'manhattan'"),
        ("lookahead_horizon:0", r"lookahead_horizon: expected a number > 0, got 0"),
        ("lookahead_horizon:-1.5", r"lookahead_horizon: expected a number > 0, got -1.5"),
        ("lookahead_horizon:.inf", r"lookahead_horizon: expected a number > 0, finite"),
        ("lookahead_horizon:soon", r"lookahead_horizon: expected a number > 0, got 'soon'"),
        ("lookahead_horizon:2.0", r"lookahead_horizon: only used with metric: lookahead, but metric is 'euclidean'"),
        ("replay_buffer_class:NoSuch", r"replay_buffer_class: expected a dotted import path"),
        ("env_kwargs:{N: 0}", r"N must be an integer >= 1, got 0"),
        ("env_kwargs:{num_good: 2}", r"simple_spread_v4 takes no argument 'num_good'"),
    ],
)
def test_bad_value_names_key_value_and_expectation(override, message):
    with pytest.raises(ValueError, match=message):
        load_hyperparams("maddpgk", "simple_spread_v4", overrides=[override])


def test_values_are_converted_for_the_algorithm():
    hyperparams = load_hyperparams(
        "maddpgk",
        "simple_spread_v4",
        overrides={
            "n_timesteps": 2.5e5,
            "train_freq": [1, "episode"],
            "policy_kwargs": {"activation_fn": "tanh", "optimizer_class": "AdamW"},
            "replay_buffer_class": "sb3_maddpgk.common.buffers.NeighborReplayBuffer",
            "action_noise": {"type": "ornstein-uhlenbeck", "sigma": 0.2, "theta": 0.15},
        },
    )
    assert hyperparams["n_timesteps"] == 250_000 and isinstance(hyperparams["n_timesteps"], int)
    assert hyperparams["train_freq"] == (1, "episode")
    assert hyperparams["policy_kwargs"]["activation_fn"] is th.nn.Tanh
    assert hyperparams["policy_kwargs"]["optimizer_class"] is th.optim.AdamW
    assert hyperparams["policy_kwargs"]["net_arch"] == [64, 64]
    assert hyperparams["replay_buffer_class"].__name__ == "NeighborReplayBuffer"
    assert hyperparams["action_noise"] == {"type": "ornstein-uhlenbeck", "sigma": 0.2, "theta": 0.15}
    zoo, algo_kwargs = split_hyperparams(hyperparams)
    assert set(zoo) == {"n_timesteps", "n_envs", "env_kwargs", "policy"}
    assert "learning_rate" in algo_kwargs and not set(algo_kwargs) & set(zoo)


def test_lookahead_metric_and_its_horizon(tmp_path):
    hyperparams = load_hyperparams("maddpgk", "simple_spread_v4", overrides=["metric:lookahead"])
    assert hyperparams["metric"] == "lookahead" and "lookahead_horizon" not in hyperparams
    assert algos.make_metric(hyperparams) == Embedding(Lookahead(1.0))
    assert algos.env_position_fn(hyperparams) is mpe_positions_and_velocities
    hyperparams = load_hyperparams(
        "maddpgk", "simple_spread_v4", overrides=["metric:lookahead", "lookahead_horizon:0.25"]
    )
    assert hyperparams["lookahead_horizon"] == 0.25
    assert algos.make_metric(hyperparams) == Embedding(Lookahead(0.25))
    euclidean = load_hyperparams("maddpgk", "simple_spread_v4", overrides=["metric:euclidean"])
    assert algos.make_metric(euclidean) == "euclidean" and algos.env_position_fn(euclidean) is None
    assert algos.env_position_fn(load_hyperparams("maddpg", "simple_spread_v4")) is None
    # The two may come from different entries; the horizon without the lookahead metric is refused.
    path = tmp_path / "lookahead.yml"
    path.write_text("default: {metric: lookahead}\nsimple_spread_v4: {lookahead_horizon: 0.5}\n")
    assert load_hyperparams("maddpgk", "simple_spread_v4", path=path)["lookahead_horizon"] == 0.5
    with pytest.raises(ValueError, match=r"lookahead_horizon: only used with metric: lookahead, but metric is 'euc"):
        load_hyperparams("maddpgk", "simple_spread_v4", overrides=["metric:euclidean"], path=path)


def test_precedence_default_env_variant_overrides(toy_file):
    def lr(**kwargs):
        return load_hyperparams("maddpgk", "simple_spread_v4", path=toy_file, **kwargs)["learning_rate"]

    assert lr() == 0.2
    assert lr(env_kwargs={"N": 5}) == 0.3
    assert lr(env_kwargs={"N": 5}, overrides=["learning_rate:0.4"]) == 0.4
    assert load_hyperparams("maddpgk", "simple_adversary_v3", path=toy_file)["learning_rate"] == 0.1


def test_mappings_merge_key_by_key(toy_file):
    hyperparams = load_hyperparams(
        "maddpgk", "simple_spread_v4", {"max_cycles": 40}, ["policy_kwargs:{net_arch: [32, 32]}"], toy_file
    )
    assert hyperparams["policy_kwargs"] == {"net_arch": [32, 32], "activation_fn": th.nn.Tanh}
    assert hyperparams["env_kwargs"] == {"N": 3, "max_cycles": 40}


def test_variant_is_chosen_by_env_kwargs_most_specific_first(toy_file):
    _, used = merge_hyperparams("maddpgk", "simple_spread_v4", {"N": 5}, path=toy_file)
    assert used == ["default", "simple_spread_v4", "simple_spread_v4_N5"]
    _, used = merge_hyperparams("maddpgk", "simple_spread_v4", {"N": 5, "max_cycles": 50}, path=toy_file)
    assert used[-1] == "simple_spread_v4_N5_max_cycles50"
    _, used = merge_hyperparams("maddpgk", "simple_spread_v4", {"N": 7}, path=toy_file)
    assert used == ["default", "simple_spread_v4"]
    # the overrides' env_kwargs are the run's too
    _, used = merge_hyperparams("maddpgk", "simple_spread_v4", overrides=["env_kwargs:{N: 5}"], path=toy_file)
    assert used[-1] == "simple_spread_v4_N5"


def test_equally_specific_variants_are_ambiguous(tmp_path):
    path = tmp_path / "two.yml"
    path.write_text(
        "simple_spread_v4_N5: {env_kwargs: {N: 5}}\nsimple_spread_v4_max_cycles50: {env_kwargs: {max_cycles: 50}}\n"
    )
    with pytest.raises(ValueError, match="match the variants"):
        load_hyperparams("maddpgk", "simple_spread_v4", {"N": 5, "max_cycles": 50}, path=path)


@pytest.mark.parametrize(
    "text, message",
    [
        ("simple_spread_v4_big: {env_kwargs: {N: 5}}", r"must be named 'simple_spread_v4_N5'"),
        ("simple_spread_v4_N5: {learning_rate: 0.1}", r"needs a non-empty env_kwargs"),
        ("simple_spraed_v3: {}", r"neither 'default', an environment id"),
        ("default: [1, 2]", r"must be a mapping"),
    ],
)
def test_entry_names_follow_the_rule(tmp_path, text, message):
    path = tmp_path / "names.yml"
    path.write_text(text)
    with pytest.raises(ValueError, match=message):
        load_hyperparams("maddpgk", "simple_spread_v4", path=path)


def test_registry_ids_name_the_same_entries(tmp_path):
    path = tmp_path / "registry.yml"
    path.write_text(
        "mpe/simple_spread-v4: {learning_rate: 0.2, env_kwargs: {N: 3}}\n"
        "mpe/simple_spread-v4_N5: {learning_rate: 0.3, env_kwargs: {N: 5}}\n"
    )
    assert load_hyperparams("maddpgk", "simple_spread_v4", path=path)["learning_rate"] == 0.2
    assert load_hyperparams("maddpgk", "mpe/simple_spread-v4", {"N": 5}, path=path)["learning_rate"] == 0.3
    _, used = merge_hyperparams("maddpgk", "mpe/simple_spread_v4", {"N": 5}, path=path)
    assert used == ["simple_spread_v4", "simple_spread_v4_N5"]
    assert set(check_hyperparams_file("maddpgk", path)) == {"simple_spread_v4", "simple_spread_v4_N5"}


@pytest.mark.parametrize(
    "text, message",
    [
        (
            "simple_spread_v3: {k: 2}",
            r"entry 'simple_spread_v3': 'simple_spread_v3' is not in the installed mpe2 .*'simple_spread_v4'",
        ),
        (
            "simple_tag_v3_num_good2: {env_kwargs: {num_good: 2}}",
            r"entry 'simple_tag_v3_num_good2': 'simple_tag_v3' is not in",
        ),
        ("simple_spread_v4: {k: 1}\nmpe/simple_spread-v4: {k: 2}", r"both name 'simple_spread_v4'"),
    ],
)
def test_retired_and_duplicate_entry_names_are_errors(tmp_path, text, message):
    path = tmp_path / "retired.yml"
    path.write_text(text)
    with pytest.raises(ValueError, match=message):
        load_hyperparams("maddpgk", "simple_spread_v4", path=path)


def test_the_zoo_names_environments_outside_mpe2_as_unsupported():
    with pytest.raises(ValueError, match=r"the zoo runs mpe2 environments, not 'butterfly/pistonball-v6'.*position_fn"):
        load_hyperparams("maddpgk", "butterfly/pistonball-v6")


def test_unknown_algorithm_and_environment():
    with pytest.raises(ValueError, match=r"Unknown algorithm 'td3'; expected one of \['maddpgk'"):
        load_hyperparams("td3", "simple_spread_v4")
    with pytest.raises(ValueError, match=r"Unknown environment 'simple_spraed_v3'"):
        load_hyperparams("maddpgk", "simple_spraed_v3")
    with pytest.raises(TypeError, match="env_kwargs must be a mapping"):
        load_hyperparams("maddpgk", "simple_spread_v4", env_kwargs=["N:5"])


def test_parse_kv_reads_values_as_yaml():
    parsed = parse_kv(["learning_rate:1e-3", "N:5", "policy_kwargs:{net_arch: [32, 32]}", "k:", "flag:true", "s:abc"])
    assert parsed == {
        "learning_rate": 0.001,
        "N": 5,
        "policy_kwargs": {"net_arch": [32, 32]},
        "k": None,
        "flag": True,
        "s": "abc",
    }
    with pytest.raises(ValueError, match=r"expected KEY:VALUE .*got 'learning_rate=0.1'"):
        parse_kv(["learning_rate=0.1"])
    with pytest.raises(ValueError, match=r"net_arch: cannot read"):
        parse_kv(["net_arch:[1, 2"])
    with pytest.raises(TypeError, match="list of 'KEY:VALUE' strings"):
        parse_kv("N:5")


@pytest.mark.parametrize("value", [5, 0.001, True, None, "1e-3", "abc", [32, 32], {"net_arch": [8], "agent_id": False}])
def test_format_kv_round_trips_through_parse_kv(value):
    assert parse_kv([format_kv("key", value)]) == {"key": value}


def test_yaml_reads_scientific_notation_as_numbers():
    assert load_yaml("a: 1e-3\nb: 2.5e5\nc: 1_000\nd: '1e-3'") == {"a": 0.001, "b": 250000.0, "c": 1000, "d": "1e-3"}


def test_saved_run_config_loads_back_to_the_same_hyperparameters(tmp_path):
    overrides = {
        "train_freq": [1, "episode"],
        "replay_buffer_class": "sb3_maddpgk.common.buffers.NeighborReplayBuffer",
        "policy_kwargs": {"optimizer_class": "AdamW"},
    }
    hyperparams = load_hyperparams("maddpgk", "simple_tag_v4", overrides=overrides)
    save_run_config(tmp_path, "maddpgk", "simple_tag_v4", 3, {"num_good": 1}, hyperparams)
    config = load_run_config(tmp_path)
    assert (config["algo"], config["env"], config["seed"], config["env_kwargs"]) == (
        "maddpgk",
        "simple_tag_v4",
        3,
        {"num_good": 1},
    )
    assert config["hyperparams"]["policy_kwargs"]["activation_fn"] == "ReLU"
    assert load_hyperparams("maddpgk", "simple_tag_v4", overrides=config["hyperparams"]) == hyperparams


@pytest.mark.parametrize(
    "item, message",
    [
        # a tag's own constructor fails: int("x"), datetime(2020, 13, 45)
        ("batch_size:!!int x", r"^batch_size: cannot read '!!int x' as a YAML value: .*invalid literal for int"),
        ("n_envs:2020-13-45", r"^n_envs: cannot read '2020-13-45' as a YAML value: .*month must be in 1..12"),
        ("net_arch:" + "[" * 2000 + "]" * 2000, r"^net_arch: cannot read .* nested too deeply"),
        (
            "policy_kwargs:{net_arch: [8], net_arch: [16]}",
            r"^policy_kwargs: cannot read .*found the key 'net_arch' twice",
        ),
        ("net_arch:[1, 2", r"^net_arch: cannot read '\[1, 2' as a YAML value: .*line 1, column 6"),
    ],
)
def test_parse_kv_names_the_key_of_an_unreadable_value_in_one_line(item, message):
    with pytest.raises(ValueError, match=message) as error:
        parse_kv([item])
    assert "\n" not in str(error.value)


@pytest.mark.parametrize(
    "text, message",
    [
        ("default: {batch_size: !!int x}\n", r"invalid literal for int"),
        ("default: {learning_rate: 0.1, learning_rate: 0.2}\n", r"found the key 'learning_rate' twice .*line 1"),
        ("default: {}\ndefault: {}\n", r"found the key 'default' twice .*line 2, column 1"),
        ("--- {}\n--- {}\n", r"expected a single document in the stream"),
        ("default: " + "[" * 2000 + "]" * 2000, r"nested too deeply"),
        ("\x00", r"unacceptable character"),
    ],
)
def test_unreadable_file_names_the_file_in_one_line(tmp_path, text, message):
    path = tmp_path / "bad.yml"
    path.write_text(text)
    with pytest.raises(ValueError, match=message) as error:
        load_hyperparams("maddpgk", "simple_spread_v4", path=path)
    assert str(error.value).startswith(f"{path} is not valid YAML: ") and "\n" not in str(error.value)


@pytest.mark.parametrize(
    "override, message",
    [
        # inf and numbers beyond float32 become inf in the networks' float32 arithmetic
        ("learning_rate:.inf", r"^learning_rate: expected a number > 0, finite and at most 3.4e\+38 .*got inf"),
        ("learning_rate:1e300", r"^learning_rate: expected a number > 0, finite and at most 3.4e\+38 .*got 1e\+300"),
        ("actor_regularization:1e308", r"^actor_regularization: expected a number >= 0, finite and at most 3.4e\+38"),
        ("action_noise:{type: normal, sigma: .inf}", r"^action_noise.sigma: expected a number >= 0, finite"),
        ("max_grad_norm:.inf", r"^max_grad_norm: expected a number > 0, finite"),
        # a positive number float32 rounds to 0: a Gumbel-softmax temperature of 1e-300 divides by zero
        (
            "policy_kwargs:{gumbel_temperature: 1e-300}",
            r"^policy_kwargs.gumbel_temperature: expected .*at least 1.2e-38",
        ),
        # the algorithm takes tau in (0, 1]: tau 0 would never move the targets
        ("tau:0", r"^tau: expected a number in \(0, 1\], got 0"),
        # integers beyond int64 overflow the deques and arrays they size
        (
            "stats_window_size:" + str(10**30),
            r"^stats_window_size: expected an integer >= 1 and at most 2\*\*63 - 1, got 10{30}$",
        ),
        ("buffer_size:" + str(2**63), r"^buffer_size: expected an integer >= 1 and at most 2\*\*63 - 1"),
    ],
)
def test_numbers_the_networks_cannot_hold_are_refused(override, message):
    with pytest.raises(ValueError, match=message):
        load_hyperparams("maddpgk", "simple_spread_v4", overrides=[override])


def test_largest_numbers_the_networks_hold_are_taken():
    hyperparams = load_hyperparams(
        "maddpgk",
        "simple_spread_v4",
        overrides=["learning_rate:3e38", "tau:1", f"stats_window_size:{2**63 - 1}", "actor_regularization:0"],
    )
    assert (hyperparams["learning_rate"], hyperparams["tau"]) == (3e38, 1.0)
    assert (hyperparams["stats_window_size"], hyperparams["actor_regularization"]) == (2**63 - 1, 0.0)


@pytest.mark.parametrize(
    "override, message",
    [
        (
            "action_noise:{type: [normal], sigma: 0.1}",
            r"^action_noise.type: expected one of \['normal', .*got \['normal'\]",
        ),
        ("action_noise:{type: {a: 1}, sigma: 0.1}", r"^action_noise.type: expected one of .*got \{'a': 1\}"),
        ("replay_buffer_class:..", r"^replay_buffer_class: cannot import '..'"),
        ("replay_buffer_class:.buffers.NeighborReplayBuffer", r"^replay_buffer_class: cannot import '.buffers"),
    ],
)
def test_values_of_the_wrong_kind_are_named_not_crashed_on(override, message):
    with pytest.raises(ValueError, match=message):
        load_hyperparams("maddpgk", "simple_spread_v4", overrides=[override])


@pytest.mark.parametrize(
    "text, message",
    [
        ("default: {env_kwargs: 5}\n", r"^env_kwargs in bad.yml: expected a mapping, got 5$"),
        ("simple_spread_v4: {env_kwargs: [N, 3]}\n", r"^env_kwargs in bad.yml: expected a mapping, got \['N', 3\]$"),
        # an env id and '_' with no label after it names no variant (it was reported as 'None_N5')
        ("simple_spread_v4_: {env_kwargs: {N: 5}}\n", r"entry 'simple_spread_v4_' is neither 'default', an env"),
        (
            "simple_spread_v4_11: {env_kwargs: {1: 1}}\n",
            r"variant 'simple_spread_v4_11' env_kwargs: expected a map.*str",
        ),
        (
            "simple_spread_v4_N: {env_kwargs: {N: [1, 2]}}\n",
            r"bad.yml: variant 'simple_spread_v4_N': env_kwargs\['N'\]",
        ),
    ],
)
def test_misshapen_env_kwargs_in_a_file_are_named(tmp_path, text, message):
    path = tmp_path / "bad.yml"
    path.write_text(text)
    with pytest.raises(ValueError, match=message):
        load_hyperparams("maddpgk", "simple_spread_v4", path=path)


@pytest.mark.parametrize(
    "override, message",
    [
        ("replay_buffer_class:builtins.int", r"^replay_buffer_class: expected NeighborReplayBuffer or a subclass"),
        ("replay_buffer_kwargs:{foo: 1}", r"^Unknown key replay_buffer_kwargs.'foo'; NeighborReplayBuffer takes \["),
        ("replay_buffer_kwargs:{agent_groups: 1}", r"^replay_buffer_kwargs.agent_groups: set by the algorithm"),
        ("replay_buffer_kwargs:{buffer_size: 10}", r"^replay_buffer_kwargs.buffer_size: set by the algorithm"),
        ("replay_buffer_kwargs:{handle_timeout_termination: [1]}", r"^replay_buffer_kwargs.handle_timeout_termina"),
    ],
)
def test_replay_buffer_kwargs_are_those_the_buffer_takes(override, message):
    with pytest.raises(ValueError, match=message):
        load_hyperparams("maddpgk", "simple_spread_v4", overrides=[override])


@pytest.mark.parametrize(
    "optimizer_kwargs, message",
    [
        ("{foo: 1}", r"Adam rejects \{'foo': 1\}: .*unexpected keyword argument 'foo'"),
        ("{lr: 0.1}", r"'lr' is set by the algorithm \(learning_rate\)"),
        ("{params: []}", r"'params' is set by the algorithm"),
        ("{eps: -1}", r"Adam rejects \{'eps': -1\}: Invalid epsilon value: -1"),
        ("{betas: x}", r"Adam rejects \{'betas': 'x'\}"),
        ("{betas: [0.9]}", r"Adam rejects \{'betas': \[0.9\]\}"),
        # torch accepts these when building the optimiser and fails at its first step
        ("{differentiable: true}", r"Adam rejects \{'differentiable': True\}"),
        ("{capturable: true}", r"Adam rejects \{'capturable': True\}: If capturable=True, params .* must be on"),
    ],
)
def test_optimizer_kwargs_are_tried_on_the_optimizer(optimizer_kwargs, message):
    with pytest.raises(ValueError, match=r"^policy_kwargs.optimizer_kwargs: " + message):
        load_hyperparams(
            "maddpgk", "simple_spread_v4", overrides=[f"policy_kwargs:{{optimizer_kwargs: {optimizer_kwargs}}}"]
        )


def test_optimizer_kwargs_are_tried_on_the_optimizer_class_given():
    overrides = ["policy_kwargs:{optimizer_class: SGD, optimizer_kwargs: {momentum: 0.9, nesterov: true}}"]
    hyperparams = load_hyperparams("maddpgk", "simple_spread_v4", overrides=overrides)
    assert hyperparams["policy_kwargs"]["optimizer_kwargs"] == {"momentum": 0.9, "nesterov": True}
    with pytest.raises(ValueError, match=r"SGD rejects \{'nesterov': True\}: Nesterov momentum requires a momentum"):
        load_hyperparams(
            "maddpgk",
            "simple_spread_v4",
            overrides=["policy_kwargs:{optimizer_class: SGD, optimizer_kwargs: {nesterov: true}}"],
        )


@pytest.mark.parametrize(
    "overrides, message",
    [
        # SB3 collects a whole rollout before it checks the budget: train_freq 1e12 would not end
        (["n_timesteps:60", f"train_freq:{10**12}"], rf"^train_freq: the first rollout takes {10**12} steps"),
        (["n_timesteps:60", "train_freq:[61, episode]"], r"^train_freq: the first rollout takes at least 61 steps"),
        (["n_timesteps:100", "train_freq:50", "n_envs:3"], r"takes 150 steps \(train_freq 50 x n_envs 3\), more than"),
    ],
)
def test_a_first_rollout_longer_than_the_run_is_refused(overrides, message):
    with pytest.raises(ValueError, match=message):
        load_hyperparams("maddpgk", "simple_spread_v4", overrides=overrides)


def test_a_first_rollout_as_long_as_the_run_is_taken():
    hyperparams = load_hyperparams(
        "maddpgk", "simple_spread_v4", overrides=["n_timesteps:150", "train_freq:50", "n_envs:3"]
    )
    assert (hyperparams["n_timesteps"], hyperparams["train_freq"], hyperparams["n_envs"]) == (150, 50, 3)
    hyperparams = load_hyperparams(
        "maddpgk", "simple_spread_v4", overrides=["n_timesteps:60", "train_freq:[60, episode]"]
    )
    assert hyperparams["train_freq"] == (60, "episode")


@pytest.mark.parametrize("item", ["0\n0:1", "learning rate:0.1", "!!python/object:os.system x", "a-b:1"])
def test_parse_kv_keys_are_names(item):
    # a key with a newline was written raw into the one-line error of its value
    with pytest.raises(
        ValueError, match=r"^--hyperparams: the key .* of .* is not a name such as 'learning_rate'$"
    ) as error:
        parse_kv([item], "--hyperparams")
    assert "\n" not in str(error.value)


@pytest.mark.parametrize(
    "override, message",
    [
        # torch and importlib quote the name raw: '\x1e' is a line break to str.splitlines
        ('policy_kwargs:{optimizer_kwargs: {"\\x1e": 1}}', r"unexpected keyword argument '\\x1e'$"),
        (
            'replay_buffer_class:"os.a\\nb"',
            r"^replay_buffer_class: cannot import 'os.a\\nb': module 'os' has no attribute 'a\\nb'$",
        ),
    ],
)
def test_messages_of_other_libraries_stay_on_one_line(override, message):
    with pytest.raises(ValueError, match=message) as error:
        load_hyperparams("maddpgk", "simple_spread_v4", overrides=[override])
    assert len(str(error.value).splitlines()) == 1


@pytest.mark.parametrize("flag", ["check_finite", "compile"])
def test_boolean_flags_are_hyperparameters(tmp_path, flag):
    from zoo import train

    argv = ["--algo", "maddpgk", "--env", "simple_spread_v4", "-n", "100", "-f", str(tmp_path)]
    _, hyperparams = train.prepare([*argv, "--hyperparams", f"{flag}:true"])
    assert hyperparams[flag] is True
    with pytest.raises(ValueError, match=flag):
        train.prepare([*argv, "--hyperparams", f"{flag}:3"])
