"""What training does, pinned from outside the training loop.

First, one training step against the same step written out by hand (:mod:`tests.by_hand`): the
buffer is filled by real collection on two copies of a toy env, one whose episodes end by
termination and one whose episodes end by truncation, so every batch holds both kinds of end, and
neighbour sets that change between the current and the next state. The optimiser is plain SGD
without gradient clipping, so that one step of each network is predictable exactly. Then the
target networks' polyak averaging, gradient steps, learning-rate schedules, the default
exploration noise, and training on the subprocess vec env.
"""

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.noise import NormalActionNoise

from sb3_maddpgk import MADDPGK
from tests.by_hand import COMPILED, LR, check_one_train_step, collect, perturb_targets, two_copies
from wrappers import make_mpe_env

ONE_TEAM = (("agent", 4, 2, 1),)
TWO_TEAMS = (("red", 2, 3, 1), ("blue", 2, 2, 2))


EAGER_AND_COMPILED = pytest.mark.parametrize("compile", [False, COMPILED], ids=["eager", "compiled"])


@EAGER_AND_COMPILED
@pytest.mark.parametrize("k", [2, 1, 0, None])
def test_one_train_step_equals_the_step_by_hand(k, compile):
    model = collect(ONE_TEAM, k, compile=compile)
    perturb_targets(model)
    check_one_train_step(model, ONE_TEAM, k)


@EAGER_AND_COMPILED
def test_each_of_two_train_steps_equals_the_step_by_hand(compile):
    # the second step starts from the first one's weights with fresh gradients, not the first one's added to them
    model = collect(ONE_TEAM, 2, compile=compile)
    perturb_targets(model)
    check_one_train_step(model, ONE_TEAM, 2)
    check_one_train_step(model, ONE_TEAM, 2)


def _parameters(module):
    return [p.detach().clone() for p in module.parameters()]


@EAGER_AND_COMPILED
@pytest.mark.parametrize("tau", [0.3, 1.0])
def test_targets_follow_the_online_networks_by_polyak_averaging(tau, compile):
    model = collect(TWO_TEAMS, {"red": 1, "blue": 1}, tau=tau, compile=compile)
    perturb_targets(model)
    policy = model.policy
    old = {kind: _parameters(getattr(policy, kind)) for kind in ("actor_targets", "critic_targets")}
    model.train(gradient_steps=1, batch_size=8)
    for online, kind in (("actors", "actor_targets"), ("critics", "critic_targets")):
        new_online = _parameters(getattr(policy, online))
        new_target = _parameters(getattr(policy, kind))
        assert len(new_target) == len(old[kind]) == len(new_online) > 0
        for target, before, theirs in zip(new_target, old[kind], new_online, strict=True):
            th.testing.assert_close(target, tau * theirs + (1 - tau) * before)
            assert not th.equal(target, before)


@EAGER_AND_COMPILED
def test_gradient_steps_are_that_many_single_steps(compile):
    models = [collect(ONE_TEAM, 2, compile=compile) for _ in range(3)]
    for model in models:
        assert model._n_updates == 0
    np.random.seed(5)
    models[0].train(gradient_steps=3, batch_size=8)
    np.random.seed(5)
    for _ in range(3):
        models[1].train(gradient_steps=1, batch_size=8)
    np.random.seed(5)
    models[2].train(gradient_steps=1, batch_size=8)
    assert [m._n_updates for m in models] == [3, 3, 1]
    three, singles, one = (_parameters(m.policy) for m in models)
    for a, b in zip(three, singles, strict=True):
        th.testing.assert_close(a, b, rtol=0, atol=0)
    assert not all(th.equal(a, c) for a, c in zip(three, one, strict=True))


def test_learn_runs_gradient_steps_per_update():
    # 2 copies x train_freq 4 = 8 timesteps per rollout: 3 rollouts, each followed by 3 gradient steps.
    model = MADDPGK(
        "MlpPolicy",
        two_copies(TWO_TEAMS),
        k=1,
        seed=0,
        learning_starts=0,
        train_freq=4,
        gradient_steps=3,
        batch_size=8,
        buffer_size=100,
        policy_kwargs=dict(net_arch=[8]),
    )
    model.learn(24)
    assert model.num_timesteps == 24
    assert model._n_updates == 9
    for optimizer in model.policy.optimizers:
        steps = {float(state["step"]) for state in optimizer.state.values()}
        assert steps == {9.0}, "every Adam must have taken one step per gradient step"


@EAGER_AND_COMPILED
def test_learning_rate_schedule_sets_every_optimizer_from_the_progress(monkeypatch, compile):
    def schedule(progress_remaining):
        return 1e-3 * (1.0 + progress_remaining)

    model = MADDPGK(
        "MlpPolicy",
        two_copies(TWO_TEAMS),
        k=1,
        seed=0,
        learning_rate=schedule,
        learning_starts=0,
        train_freq=4,
        batch_size=8,
        buffer_size=100,
        policy_kwargs=dict(net_arch=[8]),
        compile=compile,
    )
    optimizers = model.policy.optimizers
    assert len(optimizers) == 4
    assert [o.param_groups[0]["lr"] for o in optimizers] == [schedule(1.0)] * 4
    seen = {i: [] for i in range(len(optimizers))}
    for i, optimizer in enumerate(optimizers):
        step = optimizer.step

        def recording_step(*args, i=i, optimizer=optimizer, step=step, **kwargs):
            seen[i].append([group["lr"] for group in optimizer.param_groups])
            return step(*args, **kwargs)

        monkeypatch.setattr(optimizer, "step", recording_step)
    model.learn(24)
    # Updates after 8, 16 and 24 of 24 timesteps: 2/3, 1/3 and 0 of the progress remain.
    expected = [schedule(2 / 3), schedule(1 / 3), schedule(0.0)]
    for i in seen:
        assert [lrs[0] for lrs in seen[i]] == pytest.approx(expected, rel=1e-12, abs=0)


def _constant_actor(actor, bias):
    """Make every agent of a group actor output ``bias`` (raw, before its action head)."""
    last = actor.mlp.net[-1]
    with th.no_grad():
        last.weight.zero_()
        last.bias.copy_(th.as_tensor(bias, dtype=th.float32).expand_as(last.bias))


def _tag(**kwargs):
    return make_mpe_env("simple_tag_v4", n_envs=2, seed=0, max_cycles=25, **kwargs)


def test_default_noise_is_gaussian_on_tanh_groups_only_and_actions_are_clamped():
    # simple_tag with Box(0, 1, (5,)) actions: the adversaries relaxed-softmax, the agent tanh.
    model = MADDPGK(
        "MlpPolicy",
        _tag(continuous_actions=True),
        k=1,
        seed=0,
        learning_starts=0,
        train_freq=100,
        buffer_size=1000,
        batch_size=8,
        policy_kwargs=dict(net_arch=[8], action_mode={"adversary": "softmax"}),
    )
    assert isinstance(model.action_noise, NormalActionNoise)
    assert model.action_noise().shape == (4, 5)
    # The agent's tanh output: 0 in columns 0-1 (noise alone), +-1 - 0.005 in columns 2-3 (noise
    # crosses the bounds about half the time), so clamping shows.
    _constant_actor(model.policy.actors["agent"], [0.0, 0.0, 3.0, -3.0, 0.0])
    model.learn(200)  # one rollout of 100 steps per copy, then the first update
    actions = model.replay_buffer.storage["actions"][:100].reshape(-1, 4, 5)
    softmax, tanh = actions[:, :3], actions[:, 3]
    # No Gaussian noise on the softmax group: its actions stay probability vectors.
    np.testing.assert_allclose(softmax.sum(-1), 1.0, rtol=0, atol=1e-5)
    assert softmax.min() >= 0.0
    # Gaussian noise of scale 0.1 on the tanh group, then clamped to [-1, 1].
    assert abs(tanh[:, :2].mean()) < 0.02 and 0.08 < tanh[:, :2].std() < 0.12
    assert tanh.max() == 1.0 and tanh.min() == -1.0
    assert 0.3 < (tanh[:, 2] == 1.0).mean() < 0.7 and 0.3 < (tanh[:, 3] == -1.0).mean() < 0.7
    assert (tanh[:, 2] < 1.0).any() and (tanh[:, 3] > -1.0).any()


@pytest.mark.parametrize(
    "env_kwargs, policy_kwargs",
    [({}, {}), ({"continuous_actions": True}, {"action_mode": "softmax"})],
    ids=["discrete", "softmax"],
)
def test_no_default_gaussian_noise_without_tanh_groups(env_kwargs, policy_kwargs):
    model = MADDPGK(
        "MlpPolicy",
        _tag(**env_kwargs),
        k=1,
        seed=0,
        learning_starts=0,
        train_freq=20,
        buffer_size=100,
        batch_size=8,
        policy_kwargs=dict(net_arch=[8], **policy_kwargs),
    )
    assert model.action_noise is None
    model.learn(40)
    actions = model.replay_buffer.storage["actions"][:20]
    # One-hot (Discrete) or probability vectors (softmax): nothing was added to them.
    np.testing.assert_allclose(actions.sum(-1), 1.0, rtol=0, atol=1e-5)
    assert actions.min() >= 0.0


@pytest.mark.slow
def test_learn_on_the_subprocess_env_equals_learn_in_process():
    # Rollouts of 2 x 10 timesteps; updates after those ending at 40, 60 and 80 (past learning_starts).
    models = []
    for vec in ("dummy", "subproc"):
        env = make_mpe_env("simple_spread_v4", N=3, n_envs=2, vec=vec, max_cycles=10)
        try:
            model = MADDPGK(
                "MlpPolicy",
                env,
                k=1,
                seed=7,
                learning_starts=30,
                train_freq=10,
                batch_size=16,
                buffer_size=200,
                policy_kwargs=dict(net_arch=[8]),
            )
            model.learn(80)
        finally:
            env.close()
        models.append(model)
    dummy, subproc = models
    assert subproc.num_timesteps == 80 and subproc.replay_buffer.size() == 40
    assert subproc._n_updates == dummy._n_updates == 3
    for name, stored in dummy.replay_buffer.storage.items():
        np.testing.assert_array_equal(subproc.replay_buffer.storage[name], stored, err_msg=name)
    assert subproc.replay_buffer.storage["dones"].sum() == 0  # simple_spread only truncates
    for a, b in zip(_parameters(dummy.policy), _parameters(subproc.policy), strict=True):
        th.testing.assert_close(a, b, rtol=0, atol=0)


@EAGER_AND_COMPILED
def test_each_agents_gradient_is_clipped_to_max_grad_norm_before_its_step(compile):
    # plain SGD: a member's step is -lr times its clipped gradient, so its norm is lr * min(|g|, max_grad_norm)
    max_grad_norm = 1e-3
    model = collect(ONE_TEAM, 2, max_grad_norm=max_grad_norm, compile=compile)
    modules = [*model.policy.critics.values(), *model.policy.actors.values()]
    before = [_parameters(module) for module in modules]
    model.train(1, model.batch_size)
    for module, old in zip(modules, before):
        steps = [(new.detach() - was).flatten(1) for new, was in zip(module.parameters(), old)]
        norms = th.cat(steps, dim=1).norm(dim=1)  # one per agent: its rows of every parameter
        assert len(norms) == 4
        np.testing.assert_allclose(norms.numpy(), LR * max_grad_norm, rtol=1e-3)
