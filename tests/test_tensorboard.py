import glob

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from sb3_maddpgk import MADDPGK
from wrappers import make_mpe_env


def test_tensorboard_event_file_has_sb3_and_per_group_keys(tmp_path):
    env = make_mpe_env("simple_tag_v4", seed=0, max_cycles=10, num_obstacles=1)
    model = MADDPGK(
        "MlpPolicy",
        env,
        k=1,
        seed=0,
        learning_starts=40,
        batch_size=32,
        train_freq=20,
        tensorboard_log=str(tmp_path),
        policy_kwargs=dict(net_arch=[16]),
    )
    model.learn(200, log_interval=1, tb_log_name="tag")
    files = glob.glob(str(tmp_path / "tag_1" / "events.out.tfevents.*"))
    assert len(files) == 1
    events = EventAccumulator(files[0])
    events.Reload()
    keys = set(events.Tags()["scalars"])
    expected = {
        "rollout/ep_rew_mean",
        "rollout/ep_len_mean",
        "time/fps",
        "train/actor_loss",
        "train/critic_loss",
        "train/n_updates",
        "rollout/ep_rew_mean_adversary",
        "rollout/ep_rew_mean_agent",
        "train/actor_loss_adversary",
        "train/critic_loss_agent",
    }
    assert expected <= keys, expected - keys
    lengths = [e.value for e in events.Scalars("rollout/ep_len_mean")]
    assert lengths and all(v == 10 for v in lengths)
