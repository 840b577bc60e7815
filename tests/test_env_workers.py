"""Subprocess env workers that fail: killed, exiting, hung, or raising in their env. Every failure raises
``EnvWorkerError`` naming the worker and its env within seconds, and leaves no worker running."""

import contextlib
import multiprocessing as mp
import os
import pickle
import signal
import time

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

from sb3_maddpgk import MADDPGK
from sb3_maddpgk.common.vec_env import EnvWorkerError, SubprocPettingZooVecEnv
from tests.toy_envs import BrokenLineWorld, LineWorld
from wrappers import make_mpe_env

STAY = np.ones((2, 2), dtype=np.int64)  # LineWorld's "stay put" action, for two copies of two agents


def _venv(timeout=None, **kwargs):
    fns = [lambda copy=copy: BrokenLineWorld(copy, **kwargs) for copy in range(2)]
    venv = SubprocPettingZooVecEnv(fns, timeout=timeout)
    venv.reset(seed=0)
    return venv


def _all_ended(venv):
    return not any(process.is_alive() for process in venv.processes)


@pytest.mark.parametrize("when", ["between calls", "during a step"])
def test_killed_worker_raises_within_seconds_naming_worker_env_and_signal(when):
    venv = _venv(sleep=1.0 if when == "during a step" else None)
    try:
        venv.step(STAY)
        if when == "during a step":
            venv.step_async(STAY)
        os.kill(venv.processes[1].pid, signal.SIGKILL)
        start = time.monotonic()
        with pytest.raises(EnvWorkerError, match=r"Env worker 1 \(line_world_v0\) was killed by signal SIGKILL"):
            venv.step_wait() if when == "during a step" else venv.step(STAY)
        assert time.monotonic() - start < 5
        assert _all_ended(venv)
    finally:
        venv.close()


def test_worker_whose_pipe_outlives_it_is_caught_by_its_exit_code(tmp_path):
    pid_file = tmp_path / "child.pid"
    venv = _venv(child_pid_file=str(pid_file))
    try:
        venv.step(STAY)
        start = time.monotonic()
        with pytest.raises(EnvWorkerError, match=r"Env worker 1 \(line_world_v0\) exited with code 3") as caught:
            venv.step(STAY)
        assert time.monotonic() - start < 3  # the child keeps the pipe open for 4 s: no EOF before that
        assert caught.value.index == 1 and caught.value.command == "step"
    finally:
        venv.close()
        if pid_file.exists():
            with contextlib.suppress(ProcessLookupError):
                os.kill(int(pid_file.read_text()), signal.SIGKILL)


@pytest.mark.parametrize("fail_in", ["step", "reset"])
def test_env_error_names_worker_env_command_and_carries_the_traceback(fail_in):
    venv = _venv(fail_in=fail_in)  # its first reset succeeds
    try:
        if fail_in == "step":
            venv.step(STAY)
        with pytest.raises(EnvWorkerError) as caught:
            venv.step(STAY) if fail_in == "step" else venv.reset()
        error = caught.value
        assert (error.index, error.env_name, error.command) == (1, "line_world_v0", fail_in)
        assert str(error).startswith(f"Env worker 1 (line_world_v0) raised ValueError in {fail_in!r}: the wheel")
        assert error.exception_type == "ValueError"
        assert "in _maybe_fail" in error.worker_traceback and "in _maybe_fail" in str(error)
        assert isinstance(error.__cause__, ValueError) and str(error.__cause__) == "the wheel came off"
        assert _all_ended(venv)
    finally:
        venv.close()


@pytest.mark.parametrize("error, message", [("locked", "the wheel came off"), ("two_part", "the wheel came off of")])
def test_exception_that_does_not_round_trip_keeps_its_type_message_and_traceback(error, message):
    venv = _venv(error=error)
    try:
        venv.step(STAY)
        with pytest.raises(EnvWorkerError) as caught:
            venv.step(STAY)
        type_name = {"locked": "LockedError", "two_part": "TwoPartError"}[error]
        assert str(caught.value).startswith(f"Env worker 1 (line_world_v0) raised {type_name} in 'step': {message}")
        assert caught.value.exception_type == type_name
        assert f"{type_name}: {message}" in caught.value.worker_traceback
        assert caught.value.__cause__ is None
    finally:
        venv.close()


def test_env_error_while_making_the_env_leaves_no_worker():
    before = set(mp.active_children())

    def make(copy):
        if copy == 1:
            raise ValueError("no such map")
        return LineWorld()

    with pytest.raises(EnvWorkerError, match=r"Env worker 1 \(its env not made yet\) raised ValueError while making"):
        SubprocPettingZooVecEnv([lambda copy=copy: make(copy) for copy in range(2)])
    assert set(mp.active_children()) <= before


def test_hung_worker_raises_after_the_timeout_and_is_terminated():
    venv = _venv(timeout=0.5, sleep=60)
    try:
        venv.step(STAY)
        start = time.monotonic()
        with pytest.raises(EnvWorkerError, match=r"Env worker 1 \(line_world_v0\) did not answer 'step' within"):
            venv.step(STAY)
        assert time.monotonic() - start < 4
        assert _all_ended(venv)
    finally:
        venv.close()


@pytest.mark.parametrize("timeout", [0, -1.0, float("nan"), float("inf"), True, "5"])
def test_bad_timeout_is_rejected_before_any_worker_starts(timeout):
    before = set(mp.active_children())
    with pytest.raises(ValueError, match=r"timeout must be a positive number of seconds or None .* got "):
        SubprocPettingZooVecEnv([LineWorld], timeout=timeout)
    assert set(mp.active_children()) <= before


def test_close_after_an_error_is_prompt_and_repeatable_and_later_calls_say_why():
    venv = _venv()
    venv.step(STAY)
    with pytest.raises(EnvWorkerError):
        venv.step(STAY)
    start = time.monotonic()
    venv.close()
    venv.close()
    assert time.monotonic() - start < 1
    assert _all_ended(venv)
    for call in (venv.reset, lambda: venv.step(STAY), lambda: venv.get_attr("max_cycles"), venv.positions):
        with pytest.raises(EnvWorkerError, match=r"was shut down when Env worker 1 \(line_world_v0\) failed in 'step'"):
            call()


def test_calls_after_close_say_it_is_closed():
    venv = _venv()
    venv.close()
    venv.close()
    assert _all_ended(venv)
    with pytest.raises(RuntimeError, match="SubprocPettingZooVecEnv is closed"):
        venv.step(STAY)


def test_env_method_error_is_named_and_the_env_goes_on():
    venv = _venv(fail_in="never")
    try:
        with pytest.raises(EnvWorkerError, match=r"Env worker 0 \(line_world_v0\) raised ValueError in 'env_method'"):
            venv.env_method("explode")
        with pytest.raises(AttributeError, match=r"Env worker 0 \(line_world_v0\): .*no_such_attribute"):
            venv.get_attr("no_such_attribute")
        assert not venv.has_attr("no_such_attribute") and venv.has_attr("max_cycles")
        obs, rewards, dones, infos = venv.step(STAY)
        assert obs.shape == (2, 2, 1) and venv.get_attr("max_cycles") == [50, 50]
    finally:
        venv.close()


class KillWorker(BaseCallback):
    """Kill env worker 1 with SIGKILL once ``at`` timesteps have been collected."""

    def __init__(self, venv, at):
        super().__init__()
        self.venv, self.at, self.killed_at = venv, at, None

    def _on_step(self) -> bool:
        if self.killed_at is None and self.num_timesteps >= self.at:
            os.kill(self.venv.processes[1].pid, signal.SIGKILL)
            self.killed_at = time.monotonic()
        return True


def test_model_whose_worker_dies_mid_learn_raises_and_still_saves(tmp_path):
    env = make_mpe_env("simple_spread_v4", N=2, n_envs=2, vec="subproc", seed=0, max_cycles=10)
    try:
        model = MADDPGK(
            "MlpPolicy", env, seed=0, learning_starts=10, train_freq=4, batch_size=8, policy_kwargs=dict(net_arch=[8])
        )
        kill = KillWorker(env, at=30)
        with pytest.raises(EnvWorkerError, match=r"Env worker 1 \(simple_spread_v4\) was killed by signal SIGKILL"):
            model.learn(100_000, callback=kill)
        assert time.monotonic() - kill.killed_at < 5
        assert model._n_updates > 0 and _all_ended(env)
    finally:
        env.close()
    model.save(tmp_path / "model")
    model.save_replay_buffer(tmp_path / "buffer")
    loaded = MADDPGK.load(tmp_path / "model")
    for a, b in zip(model.policy.state_dict().values(), loaded.policy.state_dict().values(), strict=True):
        th.testing.assert_close(a, b, rtol=0, atol=0)
    loaded.load_replay_buffer(tmp_path / "buffer")
    assert loaded.replay_buffer.size() == model.replay_buffer.size() >= 15  # rows of n_envs transitions
    for name, stored in model.replay_buffer.storage.items():
        np.testing.assert_array_equal(loaded.replay_buffer.storage[name], stored, err_msg=name)


def test_env_worker_error_pickles_with_its_fields():
    error = EnvWorkerError("Env worker 3 (line_world_v0) raised ValueError in 'step': x", 3, "line_world_v0", "step")
    error.exception_type, error.worker_traceback = "ValueError", "Traceback ...\nValueError: x\n"
    copy = pickle.loads(pickle.dumps(error))
    assert type(copy) is EnvWorkerError and str(copy) == str(error)
    fields = ("index", "env_name", "command", "exception_type", "worker_traceback")
    assert [getattr(copy, f) for f in fields] == [3, "line_world_v0", "step", "ValueError", error.worker_traceback]
