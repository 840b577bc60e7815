"""The JaxMARL backend (wrappers.make_jaxmarl_env) against mpe2: from the same state and the same actions, the same
observations, rewards, episode ends and positions; and the vec env's interface."""

import numpy as np
import pytest

from sb3_maddpgk.common.vec_env import QuietInfos

pytest.importorskip("jaxmarl")

from wrappers import make_jaxmarl_env, make_mpe_parallel_env  # noqa: E402

TOLERANCE = 1e-3
COPIES = 2
"""Copies of every env here: JAX compiles a step once per task, arguments and number of copies."""
STEPS = 25
"""mpe2's max_cycles: the steps compared, one whole episode."""


def _mpe2_from_state(env_id, kwargs, venv, e=0, seed=0):
    """An mpe2 parallel env of the same task, its world put in copy ``e``'s state of ``venv``."""
    par = make_mpe_parallel_env(env_id, **kwargs)
    par.reset(seed=seed)
    raw = par.unwrapped
    world = raw.world
    state = venv.state
    pos, vel, c = (np.asarray(x[e], dtype=np.float64) for x in (state.p_pos, state.p_vel, state.c))
    n = len(world.agents)
    for i, agent in enumerate(world.agents):
        agent.state.p_pos = pos[i].copy()
        agent.state.p_vel = vel[i].copy()
        agent.state.c = c[i].copy()
    for j, landmark in enumerate(world.landmarks):
        landmark.state.p_pos = pos[n + j].copy()
        landmark.state.p_vel = vel[n + j].copy()
    if state.goal is not None:  # simple_adversary: every agent's goal landmark
        goal = world.landmarks[int(np.asarray(state.goal)[e])]
        for agent in world.agents:
            agent.goal_a = goal
    return par, raw


def _mpe2_obs(raw):
    return [np.asarray(raw.scenario.observation(agent, raw.world)) for agent in raw.world.agents]


def _check_obs(ours, theirs, widths, what):
    for i, (row, expected) in enumerate(zip(ours, theirs)):
        assert len(expected) == widths[i], f"{what}: agent {i} width {widths[i]}, mpe2 {len(expected)}"
        np.testing.assert_allclose(row[: widths[i]], expected, atol=TOLERANCE, err_msg=f"{what}: agent {i}")
        assert not row[widths[i] :].any(), f"{what}: agent {i}'s padding is not zero"


def _actions(rng, venv):
    if venv.continuous_actions:
        return rng.uniform(0.0, 1.0, size=(venv.num_envs, venv.n_agents, 5)).astype(np.float32)
    return rng.integers(0, 5, size=(venv.num_envs, venv.n_agents))


def _compare(env_id, kwargs, seed=0):
    venv = make_jaxmarl_env(env_id, n_envs=COPIES, seed=seed, **kwargs)
    obs = venv.reset()
    par, raw = _mpe2_from_state(env_id, kwargs, venv)
    agents = list(par.possible_agents)
    assert agents == list(venv.possible_agents)
    widths = venv.model.obs_widths
    _check_obs(obs[0], _mpe2_obs(raw), widths, "reset")
    rng = np.random.default_rng(seed)
    for t in range(kwargs.get("max_cycles", STEPS)):
        actions = _actions(rng, venv)
        obs, rewards, dones, infos = venv.step(actions)
        their_obs, their_rewards, terminations, truncations, _ = par.step(
            {a: actions[0, i] for i, a in enumerate(agents)}
        )
        what = f"{env_id} {kwargs} step {t + 1}"
        last = infos[0]["terminal_observation"] if dones[0] else obs[0]
        _check_obs(last, [their_obs[a] for a in agents], widths, what)
        np.testing.assert_allclose(rewards[0], [their_rewards[a] for a in agents], atol=TOLERANCE, err_msg=what)
        positions = infos[0]["final_positions"] if dones[0] else venv.positions()[0]
        np.testing.assert_allclose(
            positions, [agent.state.p_pos for agent in raw.world.agents], atol=TOLERANCE, err_msg=what
        )
        ended = all(truncations.values()) or all(terminations.values())
        assert bool(dones[0]) == ended, what
        if ended:
            assert infos[0]["TimeLimit.truncated"] == all(truncations.values())
    assert dones[0], "the episode ends after max_cycles steps"


SPREAD_CASES = [
    {"N": 3},
    {"N": 5},
    {"N": 9},
    {"N": 3, "num_agent_neighbors": 4, "num_landmark_neighbors": 4},  # more slots than entities: zero-padded
    {"N": 5, "num_agent_neighbors": 2, "num_landmark_neighbors": 3},
    {"N": 9, "num_agent_neighbors": 3, "num_landmark_neighbors": 2},
    {"N": 5, "num_agent_neighbors": 2},  # landmarks unbounded, in world order
    {"N": 3, "continuous_actions": True},
    {"N": 5, "num_agent_neighbors": 2, "num_landmark_neighbors": 3, "continuous_actions": True},
    {"N": 4, "local_ratio": 0.2, "max_cycles": 10},
]


@pytest.mark.parametrize("kwargs", SPREAD_CASES, ids=lambda k: ",".join(f"{a}={b}" for a, b in k.items()))
def test_simple_spread_matches_mpe2(kwargs):
    _compare("simple_spread_v4", kwargs)


@pytest.mark.parametrize(
    "kwargs",
    [
        {},
        {"continuous_actions": True},
        {"num_good": 2, "num_adversaries": 3, "num_obstacles": 1},  # JaxMARL's own rewards hold for one good agent
        {"num_good": 2, "num_adversaries": 2, "num_agent_neighbors": 2, "num_landmark_neighbors": 1},
    ],
    ids=lambda k: ",".join(f"{a}={b}" for a, b in k.items()) or "default",
)
def test_simple_tag_matches_mpe2(kwargs):
    _compare("simple_tag_v4", kwargs, seed=3)


@pytest.mark.parametrize(
    "kwargs",
    [{}, {"N": 3, "continuous_actions": True}, {"N": 4, "num_agent_neighbors": 2, "num_landmark_neighbors": 2}],
    ids=lambda k: ",".join(f"{a}={b}" for a, b in k.items()) or "default",
)
def test_simple_adversary_matches_mpe2(kwargs):
    _compare("simple_adversary_v3", kwargs, seed=5)


def test_many_copies_one_call_and_sb3_infos():
    venv = make_jaxmarl_env("simple_spread_v4", n_envs=COPIES, seed=1, N=3)
    obs = venv.reset()
    assert obs.shape == (COPIES, 3, 18) and obs.dtype == np.float32
    assert venv.positions().shape == (COPIES, 3, 2)
    rng = np.random.default_rng(0)
    total = np.zeros(COPIES)
    for t in range(25):
        obs, rewards, dones, infos = venv.step(_actions(rng, venv))
        total += rewards.sum(axis=1)
        assert rewards.shape == (COPIES, 3) and dones.shape == (COPIES,)
        if t < 24:
            assert not dones.any()
            assert not infos[0]["terminated"].any() and not infos[0]["truncated"].any()
    assert dones.all()
    for e, info in enumerate(infos):
        assert info["TimeLimit.truncated"] is True
        assert info["truncated"].all() and not info["terminated"].any()
        assert info["terminal_observation"].shape == (3, 18)
        assert info["episode"]["l"] == 25
        np.testing.assert_allclose(info["episode"]["r"], total[e], rtol=1e-5)
        np.testing.assert_allclose(info["episode"]["group_returns"]["agent"], total[e], rtol=1e-5)
    # the copies were reset: the next observation is a new episode's, not the last one
    assert not np.allclose(obs, np.stack([info["terminal_observation"] for info in infos]))


def test_seeding_is_reproducible_and_copies_differ():
    a = make_jaxmarl_env("simple_spread_v4", n_envs=COPIES, seed=7, N=3)
    b = make_jaxmarl_env("simple_spread_v4", n_envs=COPIES, seed=7, N=3)
    c = make_jaxmarl_env("simple_spread_v4", n_envs=COPIES, seed=8, N=3)
    oa, ob, oc = a.reset(), b.reset(), c.reset()
    np.testing.assert_array_equal(oa, ob)
    assert not np.allclose(oa, oc)
    assert not np.allclose(oa[0], oa[1])
    actions = np.zeros((COPIES, 3), dtype=np.int64)
    for _ in range(30):  # past an auto-reset
        sa, sb = a.step(actions), b.step(actions)
    np.testing.assert_array_equal(sa[0], sb[0])
    np.testing.assert_array_equal(a.positions(), b.positions())
    # reset(seed) starts the same episodes again
    np.testing.assert_array_equal(a.reset(seed=7), oa)


def test_bad_arguments_are_refused_before_jax_runs():
    with pytest.raises(ValueError, match="no JaxMARL backend"):
        make_jaxmarl_env("simple_push_v3")
    with pytest.raises(ValueError, match="radius"):
        make_jaxmarl_env("simple_spread_v4", radius=0.5)
    with pytest.raises(ValueError, match="knn_mode"):
        make_jaxmarl_env("simple_spread_v4", knn_mode="masked")
    with pytest.raises(ValueError, match="takes no argument 'num_good'"):
        make_jaxmarl_env("simple_spread_v4", num_good=2)
    with pytest.raises(ValueError, match="N"):
        make_jaxmarl_env("simple_spread_v4", N=0)
    with pytest.raises(ValueError, match="n_envs"):
        make_jaxmarl_env("simple_spread_v4", n_envs=0)
    with pytest.raises(ValueError, match="device"):
        make_jaxmarl_env("simple_spread_v4", device="quantum")


def test_registry_id_and_cuda_device():
    venv = make_jaxmarl_env("mpe/simple_spread-v4", n_envs=COPIES, seed=0, N=3)
    assert venv.reset().shape == (COPIES, 3, 18)
    import jax

    if not any(d.platform == "gpu" for d in jax.devices()):
        with pytest.raises(ValueError, match="no gpu device"):
            make_jaxmarl_env("simple_spread_v4", device="cuda")


def test_quiet_steps_share_one_read_only_info_and_team_reward_still_adds_its_own():
    from sb3_maddpgk import TeamReward

    venv = make_jaxmarl_env("simple_spread_v4", n_envs=COPIES, seed=2, N=3)
    venv.reset()
    _, _, dones, infos = venv.step(np.zeros((COPIES, 3), dtype=np.int64))
    assert not dones.any()
    assert all(info is infos[0] for info in infos)  # no new dicts for the garbage collector on most steps
    assert type(infos) is QuietInfos  # and the algorithm skips SB3's pass over them
    with pytest.raises(TypeError):
        infos[0]["mine"] = 1
    team = TeamReward(venv)
    team.reset()
    _, rewards, _, team_infos = team.step(np.zeros((COPIES, 3), dtype=np.int64))
    assert rewards.shape == (COPIES,)
    np.testing.assert_allclose(team_infos[1]["agent_rewards"].sum(), rewards[1], rtol=1e-6)
    assert "agent_rewards" not in infos[0]


def test_the_algorithm_records_every_episode_and_reads_infos_only_where_one_ended(monkeypatch):
    from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

    from sb3_maddpgk import MADDPGK
    from tests.conftest import tiny

    read = []
    update = OffPolicyAlgorithm._update_info_buffer

    def reading(self, infos, dones=None):
        read.append(dones.copy())
        update(self, infos, dones)

    monkeypatch.setattr(OffPolicyAlgorithm, "_update_info_buffer", reading)
    venv = make_jaxmarl_env("simple_spread_v4", n_envs=COPIES, seed=2, N=3)
    model = MADDPGK("MlpPolicy", venv, seed=0, **tiny(learning_starts=10**6))
    model.learn(50 * COPIES)  # two episodes of each copy, all ending at the same steps
    assert read == []  # the vec env's infos say which copies ended: SB3's pass over every copy never runs
    assert len(model.ep_info_buffer) == 2 * COPIES
    assert all(info["l"] == 25 and np.isfinite(info["r"]) for info in model.ep_info_buffer)


def test_stacked_episode_ends_store_and_record_as_each_copys_info_does(monkeypatch):
    from sb3_maddpgk import MADDPGK
    from sb3_maddpgk.common.vec_env import EndedInfos
    from tests.conftest import tiny
    from wrappers.jaxmarl import JaxMarlVecEnv

    ended = JaxMarlVecEnv._ended_infos
    kinds = []

    def ended_infos(plain):
        def make(self, *args):
            infos = ended(self, *args)
            kinds.append(type(infos))
            return list(infos) if plain else infos

        return make

    models = []
    for plain in (False, True):
        with monkeypatch.context() as patch:
            patch.setattr(JaxMarlVecEnv, "_ended_infos", ended_infos(plain))
            venv = make_jaxmarl_env("simple_spread_v4", n_envs=COPIES, seed=8, N=3)
            model = MADDPGK("MlpPolicy", venv, k=1, seed=0, stats_window_size=3, **tiny(learning_starts=40))
            model.learn(75 * COPIES)  # three episode ends of both copies: the window keeps the last 3 episodes
        models.append(model)
    assert kinds == [EndedInfos] * 6
    stacked, plain = models
    assert len(stacked.ep_info_buffer) == len(plain.ep_info_buffer) == 3
    for ours, theirs in zip(stacked.ep_info_buffer, plain.ep_info_buffer):  # the same episodes ("t" is the clock's)
        assert ours.keys() == theirs.keys() and (ours["r"], ours["l"]) == (theirs["r"], theirs["l"])
        np.testing.assert_array_equal(ours["agent_returns"], theirs["agent_returns"])
        assert ours["group_returns"] == theirs["group_returns"]
    for name, rows in plain.replay_buffer.storage.items():
        np.testing.assert_array_equal(stacked.replay_buffer.storage[name], rows, err_msg=name)
    venv = make_jaxmarl_env("simple_spread_v4", n_envs=COPIES, seed=8, N=3)
    venv.reset()
    for _ in range(25):
        *_, infos = venv.step(np.zeros((COPIES, 3), dtype=np.int64))
    np.testing.assert_array_equal(infos.finished, np.arange(COPIES))
    for row, e in enumerate(infos.finished):
        np.testing.assert_array_equal(infos.terminal_observations[row], infos[e]["terminal_observation"])
        np.testing.assert_array_equal(infos.final_positions[row], infos[e]["final_positions"])
        assert infos.truncated[row].all() and not infos.terminated[row].any() and "is_success" not in infos[e]


def test_env_state_round_trip_goes_on_exactly(tmp_path):
    from sb3_maddpgk.common import plain_data

    a = make_jaxmarl_env("simple_spread_v4", n_envs=COPIES, seed=4, N=3)
    b = make_jaxmarl_env("simple_spread_v4", n_envs=COPIES, seed=99, N=3)
    a.reset()
    b.reset()
    rng = np.random.default_rng(1)
    for _ in range(10):
        a.step(_actions(rng, a))
    path = tmp_path / "state.npz"
    arrays: dict = {}
    plain_data.save_npz(path, plain_data.encode(a.get_env_state(), arrays), arrays)  # plain data: no pickle
    b.set_env_state(plain_data.decode(*plain_data.load_npz(path)))
    np.testing.assert_array_equal(b.current_observations(), a.current_observations())
    for _ in range(15):  # to the end of the episode, its reset in the same call
        actions = _actions(rng, a)
        out_a, out_b = a.step(actions), b.step(actions)
        for x, y in zip(out_a[:3], out_b[:3]):
            np.testing.assert_array_equal(x, y)
        np.testing.assert_array_equal(a.positions(), b.positions())
    assert out_a[2].all()
    np.testing.assert_array_equal(out_a[3][0]["terminal_observation"], out_b[3][0]["terminal_observation"])
    assert out_a[3][0]["episode"]["r"] == out_b[3][0]["episode"]["r"]
    with pytest.raises(ValueError, match="copies"):
        make_jaxmarl_env("simple_spread_v4", n_envs=COPIES + 1, seed=0, N=3).set_env_state(a.get_env_state())


def test_importing_jaxmarl_keeps_the_callers_streams_and_prints_nothing():
    import subprocess
    import sys

    code = (
        "import io, sys\n"
        "out, err = io.StringIO(), io.StringIO()\n"
        "sys.stdout, sys.stderr = out, err\n"
        "from wrappers.jaxmarl import _import_jax\n"
        "_import_jax(1)\n"
        "kept = sys.stdout is out and sys.stderr is err\n"
        "sys.stdout, sys.stderr = sys.__stdout__, sys.__stderr__\n"
        "print(kept, repr(out.getvalue()))\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert result.stdout.strip() == "True ''", result.stdout + result.stderr


def _buffer_rows(model):
    return model.replay_buffer.size(), model.replay_buffer.pos


def test_stores_run_while_the_next_step_computes_and_fill_the_buffer_as_writing_at_once(monkeypatch):
    from stable_baselines3.common.callbacks import BaseCallback

    from sb3_maddpgk import MADDPGK
    from sb3_maddpgk.maddpgk.maddpgk import MADDPGK as Algorithm
    from tests.conftest import tiny
    from wrappers.jaxmarl import JaxMarlVecEnv

    class Rows(BaseCallback):
        """The buffer's rows at every step, and what the step returned."""

        def _init_callback(self):
            self.seen, self.steps = [], []

        def _on_step(self):
            self.seen.append(_buffer_rows(self.model))
            step = {name: self.locals[name].copy() for name in ("new_obs", "rewards", "dones")}
            self.steps.append({**step, "positions": self.model.env.positions()})
            return True

    during_step = []
    write = Algorithm._write_pending_transition

    def recording(self):
        if self._pending_transition is not None:
            during_step.append(self.env._in_flight is not None)  # a step dispatched and not yet waited for
        write(self)

    monkeypatch.setattr(Algorithm, "_write_pending_transition", recording)
    models, rows = [], []
    for asynchronous in (True, False):
        venv = make_jaxmarl_env("simple_spread_v4", n_envs=COPIES, seed=5, N=3)
        model = MADDPGK("MlpPolicy", venv, k=1, seed=0, **tiny(learning_starts=30, train_freq=10))
        callback = Rows()
        with monkeypatch.context() as patch:
            # a synchronous backend: each step is written when it is stored
            patch.setattr(JaxMarlVecEnv, "steps_asynchronously", asynchronous)
            model.learn(70 * COPIES, callback=callback)  # random steps, the actors' steps, updates, episode ends
        models.append(model)
        rows.append(callback.seen)
        steps = callback.steps
    # 7 rollouts of 10 steps: each rollout's last step is written as it returns, the others during the next step
    assert during_step.count(True) == 63 and during_step.count(False) == 7
    overlapped, immediate = models
    assert rows[0] == rows[1]  # each callback saw the same transitions stored
    assert _buffer_rows(overlapped) == _buffer_rows(immediate) == (70, 70)
    stored = overlapped.replay_buffer.storage
    for t, step in enumerate(steps):  # each row holds its own step, from what the env returned
        np.testing.assert_array_equal(stored["rewards"][t], step["rewards"])
        if t + 1 < len(steps):
            np.testing.assert_array_equal(stored["observations"][t + 1], step["new_obs"])
            np.testing.assert_array_equal(stored["neighbors"][t + 1], overlapped.search(step["positions"]))
        if not step["dones"].any():
            np.testing.assert_array_equal(stored["next_observations"][t], step["new_obs"])
            np.testing.assert_array_equal(stored["next_neighbors"][t], overlapped.search(step["positions"]))
    for name, stored in immediate.replay_buffer.storage.items():
        np.testing.assert_array_equal(overlapped.replay_buffer.storage[name], stored, err_msg=name)
    np.testing.assert_array_equal(overlapped._last_neighbors, immediate._last_neighbors)
    for a, b in zip(overlapped.policy.parameters(), immediate.policy.parameters(), strict=True):
        np.testing.assert_array_equal(a.detach().numpy(), b.detach().numpy())
    assert overlapped._pending_transition is None and overlapped.env._while_stepping is None


def test_work_while_stepping_runs_once_and_a_failure_leaves_the_env_at_its_last_step():
    venv = make_jaxmarl_env("simple_spread_v4", n_envs=COPIES, seed=6, N=3)
    twin = make_jaxmarl_env("simple_spread_v4", n_envs=COPIES, seed=6, N=3)
    venv.reset()
    twin.reset()
    ran = []
    venv.while_stepping(lambda: ran.append(venv._in_flight is not None))
    actions = np.ones((COPIES, 3), dtype=np.int64)
    venv.step(actions)
    venv.step(actions)
    assert ran == [True]  # once, while the step was computing

    def fail():
        raise OSError("disk full")

    venv.while_stepping(fail)
    with pytest.raises(OSError, match="disk full"):
        venv.step(actions)
    twin.step(actions)
    twin.step(actions)
    for x, y in zip(venv.step(actions)[:3], twin.step(actions)[:3]):  # the failed step left no trace
        np.testing.assert_array_equal(x, y)
    venv.while_stepping(fail)
    venv.while_stepping(None)  # cancelled
    venv.step(actions)
    with pytest.raises(TypeError, match="callable or None, got int"):
        venv.while_stepping(3)
    with pytest.raises(RuntimeError, match="step_wait"):
        venv.step_wait()
