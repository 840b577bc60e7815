"""Fuzzing the zoo's configuration and command line: every input either runs, or fails before training with
a one-line error that names the key or flag at fault.

Inputs are YAML hyperparameter files (``--conf-file``), ``--hyperparams`` and ``--env-kwargs`` strings and the
other flags of ``python -m zoo.train``; :func:`zoo.train.prepare` checks them, and what it accepts must build a
model (and, for a sample, train a few steps) or be refused the same way.
"""

import contextlib
import io
import math

import pytest
from hypothesis import HealthCheck, assume, event, given, settings
from hypothesis import strategies as st

from sb3_maddpgk import MADDPGK
from sb3_maddpgk.common.action_heads import ACTION_MODES
from sb3_maddpgk.common.neighbors import STRATEGIES
from tests.zoo_fast import tiny_hyperparams
from wrappers.registry import resolve_env
from zoo import train
from zoo.config import ACTIVATIONS, ALGO_KEYS, NOISE_TYPES, OPTIMIZERS, POLICY_KWARGS, ZOO_KEYS, format_kv
from zoo.experiment import ExperimentManager
from zoo.yaml_io import to_yaml

# Deterministic for CI: the same examples every run, none replayed from a local database.
FUZZ = settings(deadline=None, derandomize=True, database=None)

ENV = "simple_spread_v4"
KEYS = (*ZOO_KEYS, *ALGO_KEYS["maddpgk"])
ENV_ARGUMENTS = tuple(resolve_env(ENV).arguments())
# Learn after 20 steps of small batches; three agents of width-8 networks.
# Its own values: which fuzzed inputs are accepted, and how long each trains, depend on them.
TINY = tiny_hyperparams(
    learning_starts=20, batch_size=8, train_freq=10, buffer_size=500, policy_kwargs={"net_arch": [8]}
)

# ------------------------------------------------------------------------------------------------ values

EDGE_NUMBERS = [0, -1, 1, 2**31, 2**32, 2**63, 10**30, -(10**30), 0.0, -0.0, 0.5, 1e-320, 1e-30, 1e30, 1e300]
EDGE_NUMBERS += [math.inf, -math.inf, math.nan]
scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(),
    st.sampled_from(EDGE_NUMBERS),
    st.floats(),
    st.text(max_size=12),
)
yaml_values = st.recursive(
    scalars,
    lambda children: (
        st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8) | st.integers(-3, 3), children, max_size=4)
    ),
    max_leaves=10,
)
"""Values of every YAML type, nested: None, bools, ints (huge, negative, 0), floats (nan, inf, -0.0),
strings, lists and maps."""


def numbers(small: bool) -> st.SearchStrategy:
    if small:  # mostly in range, some at its edges or just past them
        return st.one_of(st.integers(1, 40), st.floats(1e-3, 1.0), st.sampled_from([0, -1, 0.0, -0.0, 1.5, 2]))
    return st.one_of(st.integers(), st.sampled_from(EDGE_NUMBERS), st.floats())


def text_or(options, often: bool = False) -> st.SearchStrategy:
    """One of ``options`` or any text; with ``often``, an option three times in four."""
    option, text = st.sampled_from(list(options)), st.text(max_size=10)
    if often:
        return st.integers(0, 3).flatmap(lambda i: option if i else text)
    return option | text


def near_values(key: str, small: bool = False) -> st.SearchStrategy:
    """Values close to valid ones for ``key``: the right kind, at the edges of its range or past them; with
    ``small``, magnitudes at which a model builds and trains in a second (huge counts are left to the
    checks alone: an environment of 10**9 agents takes hours to make)."""
    number = numbers(small)

    def choice(options):
        return text_or(options, often=small)

    width = st.integers(1, 16) if small else st.integers(-2, 10**9)
    widths = st.lists(width, max_size=3)
    mode = st.none() | choice(ACTION_MODES)
    per_group = {
        "net_arch": widths | st.fixed_dictionaries({"pi": widths, "qf": widths}),
        "activation_fn": choice(ACTIVATIONS),
        "share_parameters": st.booleans() | st.dictionaries(choice(["agent", "adversary"]), st.booleans()),
        "agent_id": st.booleans(),
        "action_mode": mode | st.dictionaries(choice(["agent", "adversary"]), mode, max_size=2),
        "gumbel_hard": st.booleans(),
        "gumbel_temperature": number,
        "optimizer_class": choice(OPTIMIZERS),
        "optimizer_kwargs": st.dictionaries(
            choice(["eps", "betas", "weight_decay", "amsgrad", "momentum", "lr", "capturable", "foreach"]),
            number | st.booleans() | st.lists(number, max_size=3),
            max_size=2,
        ),
    }
    env_kwargs = st.dictionaries(
        choice(ENV_ARGUMENTS),
        (st.integers(1, 6) if small else number) | st.booleans() | st.none() | choice(["compact", "masked"]),
        max_size=3,
    )
    plausible = {
        "n_timesteps": st.integers(20, 80) if small else number,
        "n_envs": st.integers(1, 3) if small else number,
        "env_kwargs": env_kwargs,
        "policy": choice(["MlpPolicy"]),
        "buffer_size": st.integers(1, 2000) if small else number,
        "learning_starts": st.integers(0, 60) if small else number,
        "batch_size": st.integers(1, 64) if small else number,
        "train_freq": number | st.tuples(number, choice(["step", "episode"])).map(list),
        "gradient_steps": st.integers(-1, 3) if small else number,
        "stats_window_size": number,
        "action_noise": st.none()
        | st.dictionaries(choice(["sigma", "theta", "dt"]), number, max_size=3).flatmap(
            lambda noise: choice(NOISE_TYPES).map(lambda kind: {"type": kind, **noise})
        ),
        "replay_buffer_class": st.none()
        | choice(["sb3_maddpgk.common.buffers.NeighborReplayBuffer", "builtins.int", "os.path", "no.such.Class"]),
        "replay_buffer_kwargs": st.none()
        | st.dictionaries(
            choice(["optimize_memory_usage", "handle_timeout_termination", "device", "n_envs"]),
            st.booleans() | number,
            max_size=2,
        ),
        "policy_kwargs": st.none()
        | st.lists(st.sampled_from(sorted(POLICY_KWARGS)), max_size=3, unique=True).flatmap(
            lambda keys: st.fixed_dictionaries({key: per_group[key] for key in keys})
        ),
        "k": st.none() | number | st.dictionaries(choice(["agent", "adversary"]), number, min_size=1, max_size=2),
        "neighbor_search": choice(STRATEGIES),
        "metric": choice(["euclidean", "lookahead"]),
        "lookahead_horizon": number,
    }
    strategy = plausible.get(key, number)
    return strategy if small else strategy | yaml_values


def overrides(small: bool = False) -> st.SearchStrategy:
    """One to three ``(key, value)`` pairs, every key a valid one."""
    pair = st.sampled_from(KEYS).flatmap(lambda key: st.tuples(st.just(key), near_values(key, small)))
    return st.lists(pair, min_size=1, max_size=3, unique_by=lambda p: p[0])


# ------------------------------------------------------------------------------------------------ the contract


def base_argv(log_folder, *extra, algo="maddpgk", env=ENV) -> list[str]:
    return ["--algo", algo, "--env", env, "-f", str(log_folder), "--verbose", "0", *extra]


def names(value) -> set[str]:
    """The keys a value holds, nested ones included, as strings."""
    if isinstance(value, dict):
        return {str(key) for key in value} | {name for v in value.values() for name in names(v)}
    if isinstance(value, list):
        return {name for v in value for name in names(v)}
    return set()


def prepare_or_refusal(argv):
    """:func:`zoo.train.prepare`'s result, or the one-line message of its refusal (argparse's included)."""
    stderr = io.StringIO()
    try:
        with contextlib.redirect_stderr(stderr):
            result = train.prepare(argv)
        event("accepted")
        return result, None
    except (ValueError, TypeError) as error:
        message = str(error)
    except SystemExit as error:  # argparse's own usage error
        assert error.code == 2
        message = stderr.getvalue().splitlines()[-1]
    assert len(message.splitlines()) == 1, message  # no line break of any kind
    event("refused")  # --hypothesis-show-statistics tells how many of each
    return None, message


def assert_names_one_of(message: str, candidates) -> None:
    # parse_kv strips the whitespace around a key
    spellings = {spelling for c in candidates for spelling in (str(c), str(c).strip())}
    assert any((s and s in message) or repr(s) in message for s in spellings), (message, candidates)


# ------------------------------------------------------------------------------------------------ fast: prepare


@settings(FUZZ, max_examples=300)
@given(pairs=overrides())
def test_hyperparams_run_or_name_their_key(tmp_path_factory, pairs):
    folder = tmp_path_factory.getbasetemp()
    argv = base_argv(folder, "--hyperparams", *(format_kv(key, value) for key, value in pairs))
    result, message = prepare_or_refusal(argv)
    if message is not None:
        assert_names_one_of(message, {key for key, _ in pairs} | names(dict(pairs)))
        return
    _, hyperparams = result
    assert {key for key, _ in pairs} <= set(hyperparams)


kv_items = st.text(max_size=20) | st.tuples(
    text_or([*KEYS, *ENV_ARGUMENTS]), st.sampled_from([":", ": ", "", "::"]), st.text(max_size=12)
).map("".join)
"""``KEY:VALUE`` strings and others; none starting with '-', which argparse takes for an option."""
kv_items = kv_items.filter(lambda item: not item.startswith("-"))


@settings(FUZZ, max_examples=200)
@given(flag=st.sampled_from(["--hyperparams", "--env-kwargs"]), items=st.lists(kv_items, min_size=1, max_size=3))
def test_kv_strings_run_or_name_their_key_or_flag(tmp_path_factory, flag, items):
    argv = base_argv(tmp_path_factory.getbasetemp(), flag, *items)
    result, message = prepare_or_refusal(argv)
    if message is not None:
        keys = {item.partition(":")[0].strip() for item in items} - {""}
        assert_names_one_of(message, {flag, *keys, *items})
        return
    _, hyperparams = result
    given_keys = {item.partition(":")[0].strip() for item in items}
    assert given_keys <= set(hyperparams) | set(hyperparams.get("env_kwargs") or {})


entry_names = st.sampled_from(
    ["default", ENV, f"mpe/{ENV.replace('_v', '-v')}", f"{ENV}_N5", "simple_tag_v4"]
) | st.text(max_size=12)
entries = st.one_of(
    yaml_values,
    st.dictionaries(st.sampled_from(KEYS) | st.text(max_size=8), yaml_values, max_size=3),
    overrides().map(dict),
)
documents = st.one_of(yaml_values, st.dictionaries(entry_names, entries, max_size=3))
yaml_texts = st.text(alphabet="[]{}:,-?!&*#|>'\"%@` \n\tab01._", max_size=40)


@settings(FUZZ, max_examples=200)
@given(document=documents | yaml_texts.map(lambda text: ("text", text)))
def test_conf_files_run_or_name_the_file_or_key(tmp_path_factory, document):
    path = tmp_path_factory.mktemp("conf") / "hyperparams.yml"
    if isinstance(document, tuple) and document[0] == "text":
        path.write_text(document[1])
    else:
        path.write_text(to_yaml(document))
    result, message = prepare_or_refusal(base_argv(path.parent, "--conf-file", str(path)))
    if message is not None:
        assert_names_one_of(message, {str(path), path.name} | names(document if isinstance(document, dict) else {}))
        return
    _, hyperparams = result
    assert set(hyperparams) <= set(KEYS)


def flag_values():
    integers = st.integers() | st.sampled_from([0, -1, 2**32 - 1, 2**32, 2**63, -(2**63) - 1]) | st.integers(-3, 5)
    return {
        "--seed": integers,
        "--n-timesteps": integers,
        "--n-envs": integers,
        "--eval-freq": integers,
        "--eval-episodes": integers,
        "--save-freq": integers,
        "--threads": integers,
        "--verbose": integers,
        "--vec": text_or(["dummy", "subproc"]),
        "--device": text_or(["auto", "cpu", "cuda", "cuda:0", "cuda:99", "cuda:-1", "mps", "meta", "bogus", ""]),
        "--run-name": text_or(["run_0", "../up", "a/b", ".hidden", "x" * 300]),
        "--log-folder": text_or(["logs", "/dev/null/logs", "/proc/version"]),
        "--tensorboard-log": text_or(["tb", "/proc/version/tb"]),
        "--conf-file": text_or(["/nonexistent.yml", "/proc", "zoo/hyperparams/maddpgk.yml"]),
        "--n-trials": integers,
        "--max-total-trials": integers,
        "--optimization-timeout": text_or(["0", "-1", "nan", "inf", "0.5", "60"]),
        "--max-updates-per-step": text_or(["0", "-0.1", "nan", "inf", "0.4", "1"]),
        "--n-jobs": integers,
        "--n-startup-trials": integers,
        "--n-evaluations": integers,
        "--sampler": text_or(["random", "tpe"]),
        "--pruner": text_or(["median", "halving", "none"]),
        "--storage": text_or(["sqlite:///x.db", "not a url", "x://y"]),
        "--study-name": text_or(["study", "../study"]),
    }


FLAG_VALUES = flag_values()
switches = st.lists(st.sampled_from(["--resume", "--optimize", "--progress"]), unique=True, max_size=2)
flags = st.lists(st.sampled_from(sorted(FLAG_VALUES)), min_size=1, max_size=3, unique=True).flatmap(
    lambda chosen: st.fixed_dictionaries({flag: FLAG_VALUES[flag] for flag in chosen})
)


@settings(FUZZ, max_examples=300)
@given(chosen=flags, switched=switches)
def test_flags_run_or_name_the_flag(tmp_path_factory, chosen, switched):
    folder = tmp_path_factory.getbasetemp()
    # FLAG=VALUE: a value starting with '-' is the flag's, not another option
    argv = base_argv(folder, *(f"{flag}={value}" for flag, value in chosen.items()), *switched)
    result, message = prepare_or_refusal(argv)
    if message is not None:
        # -n and --n-envs set hyperparameters, which may be refused with the others: train_freq 100 and -n 50
        overridden = {"n_timesteps", "train_freq"} if "--n-timesteps" in chosen else set()
        overridden |= {"n_envs", "train_freq"} if "--n-envs" in chosen else set()
        assert_names_one_of(message, {*chosen, *switched, *overridden})
        return
    args, _ = result
    for flag, value in chosen.items():
        if isinstance(value, int):
            assert getattr(args, flag[2:].replace("-", "_")) == value


# ------------------------------------------------------------------------------------------------ slow: models


def build_or_refusal(argv):
    """prepare, then the run's envs and model; the model, or the one-line message of a refusal."""
    result, message = prepare_or_refusal(argv)
    if message is not None:
        return None, None, message
    args, hyperparams = result
    experiment = ExperimentManager(args, hyperparams, "python -m zoo.train (fuzz)")
    try:
        model = experiment.setup_experiment()
    except (ValueError, TypeError) as error:
        assert len(str(error).splitlines()) == 1, str(error)
        event("refused by the model")
        return None, None, str(error)
    event("built")
    return experiment, model, None


SMALL_ENVS = ("simple_spread_v4", "simple_tag_v4", "simple_adversary_v3")
"""One group, two groups (adversaries and good agents), two groups of different observation widths."""


def small_inputs():
    """An algorithm, an environment, ``--hyperparams`` and ``--env-kwargs`` of sizes that build and train in
    about a second."""
    flag = st.booleans() | st.integers(0, 1)
    count = st.integers(0, 3)
    values = {
        "N": st.integers(0, 5),
        "num_good": count,
        "num_adversaries": count,
        "num_obstacles": count,
        "max_cycles": st.integers(0, 30),
        "local_ratio": st.floats(-0.5, 1.5),
        "num_agent_neighbors": st.integers(0, 5),
        "num_landmark_neighbors": st.integers(0, 5),
        "radius": st.none() | st.floats(-1.0, 3.0),
        "knn_mode": text_or(["compact", "masked"], often=True),
        **{name: flag for name in ("continuous_actions", "dynamic_rescaling", "benchmark_data", "curriculum")},
        "terminate_on_success": flag,
    }  # render_mode left out: "human" opens a window

    def env_kwargs(env_id):
        takes = sorted(set(values) & set(resolve_env(env_id).arguments()))
        return st.lists(st.sampled_from(takes), max_size=3, unique=True).flatmap(
            lambda keys: st.fixed_dictionaries({key: values[key] for key in keys})
        )

    return st.tuples(st.sampled_from(sorted(ALGO_KEYS)), st.sampled_from(SMALL_ENVS)).flatmap(
        lambda chosen: st.tuples(st.just(chosen[0]), st.just(chosen[1]), overrides(small=True), env_kwargs(chosen[1]))
    )


def small_argv(folder, pairs, env_kwargs, extra=(), algo="maddpgk", env=ENV):
    argv = base_argv(folder, "-n", "60", "--eval-freq", "0", *extra, algo=algo, env=env)
    argv += [*TINY, *(format_kv(key, value) for key, value in pairs)]
    if env_kwargs:
        argv += ["--env-kwargs", *(format_kv(key, value) for key, value in env_kwargs.items())]
    return argv


@pytest.mark.slow
@settings(FUZZ, max_examples=200)
@given(
    inputs=small_inputs(),
    extra=st.lists(
        st.sampled_from(["--eval-freq=20", "--eval-episodes=1", "--seed=4294967295", "--device=cpu", "--n-envs=2"]),
        unique=True,
        max_size=2,
    ),
)
def test_accepted_inputs_build_a_model_or_name_their_key(tmp_path_factory, inputs, extra):
    algo, env, pairs, env_kwargs = inputs
    folder = tmp_path_factory.mktemp("build")
    experiment, model, message = build_or_refusal(small_argv(folder, pairs, env_kwargs, extra, algo, env))
    if message is not None:
        given = {key for key, _ in pairs} | names(dict(pairs)) | set(env_kwargs)
        assert_names_one_of(message, {*given, "--hyperparams", "--env-kwargs"})
        assert not (folder / "maddpgk").exists()  # refused before any file is written
        return
    experiment.close()
    assert isinstance(model, MADDPGK) and model.num_timesteps == 0
    assert (experiment.path / "config.yml").is_file()


@pytest.mark.slow
@settings(FUZZ, max_examples=60)
@given(inputs=small_inputs())
def test_a_sample_of_accepted_inputs_trains(tmp_path_factory, inputs):
    algo, env, pairs, env_kwargs = inputs
    folder = tmp_path_factory.mktemp("train")
    experiment, model, message = build_or_refusal(small_argv(folder, pairs, env_kwargs, (), algo, env))
    if message is not None:
        return  # the build test checks refusals
    assert experiment.learn(model)
    assert model.num_timesteps >= experiment.n_timesteps
    experiment.save_trained_model(model)
    assert (experiment.path / f"{env}.zip").is_file()


# Flags main may be given with a refused input: none that writes outside the run's folder or lengthens the run.
MAIN_FLAGS = (
    "--seed",
    "--threads",
    "--device",
    "--run-name",
    "--verbose",
    "--n-trials",
    "--storage",
    "--eval-episodes",
)


@settings(FUZZ, max_examples=30, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    pairs=overrides(),
    flag_pairs=st.lists(st.sampled_from(MAIN_FLAGS), max_size=2, unique=True).flatmap(
        lambda chosen: st.fixed_dictionaries({flag: FLAG_VALUES[flag] for flag in chosen})
    ),
)
def test_main_exits_with_one_line_of_usage_error(tmp_path_factory, capsys, pairs, flag_pairs):
    folder = tmp_path_factory.getbasetemp()
    argv = small_argv(folder, pairs, {}, extra=[f"{flag}={value}" for flag, value in flag_pairs.items()])
    # Only refused inputs: an accepted one would train, for as long as its values ask.
    assume(prepare_or_refusal(argv)[1] is not None)
    # capsys is function-scoped, so shared by the examples: each reads (and so clears) it around its own run.
    capsys.readouterr()
    with pytest.raises(SystemExit) as error:
        train.main(argv)
    err = capsys.readouterr().err
    assert error.value.code == 2 and "Traceback" not in err
    lines = err.splitlines()
    assert lines[-1].startswith("python -m zoo.train: error: ") and sum("error:" in line for line in lines) == 1
    assert not (folder / "maddpgk").exists()
