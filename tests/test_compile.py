"""The compiled update (``compile=...``): whole graphs, no recompiles in steady state, the eager update's numbers.

The by-hand and other core training tests run on the compiled path too (``tests/test_training_core.py`` and
``tests/test_multi_group.py``, with :data:`tests.by_hand.COMPILED`: dynamo's and AOT autograd's graphs, run
without inductor's code generation, which costs tens of seconds per model). The tests here compile with inductor
itself, as a user's ``compile=True`` does.
"""

import numpy as np
import pytest
import torch as th
from torch._dynamo.utils import counters

from sb3_maddpgk import IDDPG, MADDPG, MADDPGK
from sb3_maddpgk.common.torch_layers import BatchedLinear
from tests.by_hand import COMPILED
from tests.conftest import spread, tiny
from wrappers import make_mpe_env


def _spread(**kwargs):
    settings = tiny(learning_starts=40, train_freq=20, policy_kwargs=dict(net_arch=[16, 16]))
    return MADDPGK("MlpPolicy", spread(n_envs=2), **{"seed": 0, **settings, **kwargs})


def test_compile_is_checked_before_any_work():
    with pytest.raises(TypeError, match=r"compile must be a bool or a dict .*'yes'"):
        _spread(compile="yes")
    with pytest.raises(ValueError, match=r"\['fullgraph'\] are not torch.compile arguments"):
        _spread(compile={"fullgraph": False})


@pytest.mark.slow
def test_steady_state_compiles_nothing_and_breaks_no_graph():
    # A learning-rate schedule changes every optimiser's rate at each update: it must not recompile.
    model = _spread(compile=True, learning_rate=lambda remaining: 1e-3 * (1 + remaining))
    model.learn(120)  # warm-up: two updates, every graph made
    assert model._n_updates == 2
    made = counters["stats"]["unique_graphs"]
    assert made >= 4, "the update's functions must run compiled"
    counters["graph_break"].clear()
    model.learn(200, reset_num_timesteps=False)
    assert model._n_updates == 7
    assert counters["stats"]["unique_graphs"] == made, "a graph was made (a recompile) after the warm-up"
    assert dict(counters["graph_break"]) == {}


@pytest.mark.slow
@pytest.mark.parametrize("algo", [MADDPGK, MADDPG])
def test_compiled_update_computes_the_eager_update(algo):
    # Tanh actions draw no noise in training, so both paths must reach the same weights (to float rounding).
    env_kwargs = dict(N=3, n_envs=2, seed=0, continuous_actions=True)
    models = [
        algo(
            "MlpPolicy",
            make_mpe_env("simple_spread_v4", **env_kwargs),
            seed=0,
            learning_starts=10_000,
            train_freq=20,
            batch_size=32,
            policy_kwargs=dict(net_arch=[16, 16]),
            compile=compile,
        )
        for compile in (False, True)
    ]
    for model in models:
        model.learn(40)  # the same transitions in both buffers (random actions before learning_starts)
    np.testing.assert_array_equal(*(m.replay_buffer.storage["observations"] for m in models))
    initial = {name: value.clone() for name, value in models[0].policy.state_dict().items()}
    for seed in range(3):
        for model in models:
            np.random.seed(seed)  # the same batch
            model.train(gradient_steps=1, batch_size=32)
    eager, compiled = (dict(m.policy.state_dict()) for m in models)
    assert not th.equal(eager["actors.agent.mlp.net.0.weight"], initial["actors.agent.mlp.net.0.weight"])
    for name, value in eager.items():
        th.testing.assert_close(compiled[name], value, rtol=1e-4, atol=1e-5, msg=name)


def test_a_loaded_model_compiles_its_own_update(tmp_path):
    model = _spread(compile=COMPILED)
    model.learn(80)
    model.save(tmp_path / "model.zip")
    loaded = MADDPGK.load(tmp_path / "model.zip", env=make_mpe_env("simple_spread_v4", N=3, n_envs=2, seed=1))
    assert loaded.compile == COMPILED
    loaded.learn(40, reset_num_timesteps=False)
    assert loaded._compiled_for == (loaded.policy, COMPILED) and loaded._n_updates > model._n_updates
    eager = MADDPGK.load(tmp_path / "model.zip", env=make_mpe_env("simple_spread_v4", N=3, n_envs=2), compile=False)
    eager.learn(40, reset_num_timesteps=False)
    assert eager._update_fns[("critic_loss", "agent")] == eager._critic_loss  # the plain method, not compiled


def test_fused_adam_unless_the_kwargs_choose():
    fused = _spread()
    assert all(o.param_groups[0]["fused"] for o in fused.policy.optimizers)
    chosen = _spread(policy_kwargs=dict(net_arch=[16], optimizer_kwargs=dict(foreach=False)))
    assert not any(o.param_groups[0]["fused"] for o in chosen.policy.optimizers)
    sgd = _spread(policy_kwargs=dict(net_arch=[16], optimizer_class=th.optim.SGD))
    assert "fused" not in sgd.policy._optimizer_settings()


@pytest.mark.parametrize("out_features", [1, 5])
@pytest.mark.parametrize("bias", [True, False])
def test_a_narrow_layer_computes_the_plain_product_and_its_gradients(out_features, bias):
    assert out_features < BatchedLinear.NARROW
    layer = BatchedLinear(3, 7, out_features, bias=bias).double()
    x = th.randn(3, 11, 7, dtype=th.float64, requires_grad=True)
    th.autograd.gradcheck(layer, (x,))
    expected = th.bmm(x, layer.weight) + (layer.bias if bias else 0)
    th.testing.assert_close(layer(x), expected)
    assert layer(x).is_contiguous()


def test_more_models_than_dynamos_recompile_limit_each_compile_their_own_update():
    # dynamo keeps at most recompile_limit graphs per code object; every model's functions run their own copy
    limit = th._dynamo.config.recompile_limit
    models = [_spread(compile={"backend": "eager"}, seed=seed) for seed in range(limit + 1)]
    for model in models:
        model.learn(80)
        assert model._n_updates == 1
    assert len({id(model._update_fns[("critic_loss", "agent")]) for model in models}) == limit + 1


@pytest.mark.parametrize(
    "algo, env_id, env_kwargs, kwargs",
    [
        (MADDPGK, "simple_tag_v4", {}, dict(k={"adversary": 1, "agent": 0})),
        (MADDPGK, "simple_tag_v4", {}, dict(k=2, max_grad_norm=None)),  # padded slots with group one-hots
        (MADDPGK, "simple_world_comm_v3", {}, dict(k={"leadadversary": 1, "adversary": 2, "agent": 1})),
        (MADDPGK, "simple_spread_v4", {"N": 3}, dict(policy_kwargs=dict(share_parameters=True, agent_id=True))),
        (
            MADDPGK,
            "simple_spread_v4",
            {"N": 3, "continuous_actions": True},
            dict(policy_kwargs={"action_mode": "softmax"}),
        ),
        (MADDPGK, "simple_spread_v4", {"N": 3}, dict(policy_kwargs=dict(gumbel_hard=False))),
        (MADDPG, "simple_tag_v4", {}, {}),
        (IDDPG, "simple_spread_v4", {"N": 3}, {}),
    ],
    ids=["tag-k-dict", "tag-padded", "world-comm", "shared-agent-id", "softmax", "soft-gumbel", "maddpg", "iddpg"],
)
def test_every_kind_of_model_compiles_whole_graphs_once(algo, env_id, env_kwargs, kwargs):
    # dynamo alone (backend "eager"): graph breaks and recompiles are its decisions, whatever the backend
    kwargs["policy_kwargs"] = {"net_arch": [16], **kwargs.get("policy_kwargs", {})}
    env = make_mpe_env(env_id, n_envs=2, seed=0, max_cycles=10, **env_kwargs)
    settings = dict(seed=0, learning_starts=20, train_freq=10, batch_size=16, buffer_size=500)
    model = algo("MlpPolicy", env, compile={"backend": "eager"}, **settings, **kwargs)
    model.learn(60)
    made = counters["stats"]["unique_graphs"]
    counters["graph_break"].clear()
    model.learn(60, reset_num_timesteps=False)
    assert model._n_updates == 5
    assert counters["stats"]["unique_graphs"] == made and dict(counters["graph_break"]) == {}
