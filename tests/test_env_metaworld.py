import numpy as np
import pytest
import torch
from conftest import MW_HEIGHT, MW_TASK, MW_WIDTH
from lerobot.envs.factory import make_env, make_env_config
from lerobot.envs.utils import env_to_policy_features, prepare_canonical_observation

from lerobot_vla_ext.checks import ConfigError
from lerobot_vla_ext.envs import METAWORLD_ENV_TYPE
from lerobot_vla_ext.maker_record import read_maker_record


def _config(**overrides):
    options = dict(task=MW_TASK, observation_height=MW_HEIGHT, observation_width=MW_WIDTH)
    options.update(overrides)
    return make_env_config(METAWORLD_ENV_TYPE, **options)


def test_reset_and_step_match_dataset_features(metaworld_dataset):
    cfg = _config()
    vec = make_env(cfg, n_envs=2)[MW_TASK][0]
    try:
        raw, _ = vec.reset(seed=[0, 1])
        observation = prepare_canonical_observation(raw)
        raw, reward, terminated, truncated, _ = vec.step(np.zeros((2, 4), dtype=np.float32))
        stepped = prepare_canonical_observation(raw)
        assert list(vec.call("task_description")) == ["Reach a goal position"] * 2
    finally:
        vec.close()
    features = metaworld_dataset.features
    for obs in (observation, stepped):
        assert obs["observation.image"].shape == (2, 3, *features["observation.image"]["shape"][:2])
        assert obs["observation.state"].shape == (2, *features["observation.state"]["shape"])
    assert reward.shape == terminated.shape == truncated.shape == (2,)
    # The policy features LeRobot derives from the env config equal the dataset's.
    policy_features = env_to_policy_features(cfg)
    assert policy_features["observation.image"].shape == (3, MW_HEIGHT, MW_WIDTH)
    assert policy_features["observation.state"].shape == (4,)
    assert policy_features["action"].shape == (4,)


def test_first_frame_equals_the_dataset_frame_for_the_same_seed(metaworld_dataset):
    # The maker and the env are the same gym env: a recorded episode's first frame is what eval shows.
    seed = read_maker_record(metaworld_dataset.root)["episodes"][0]["seed"]
    vec = make_env(_config(), n_envs=1)[MW_TASK][0]
    try:
        observation = prepare_canonical_observation(vec.reset(seed=[seed])[0])
    finally:
        vec.close()
    frame = metaworld_dataset[0]
    torch.testing.assert_close(observation["observation.image"][0], frame["observation.image"], atol=1 / 255, rtol=0)
    torch.testing.assert_close(observation["observation.state"][0], frame["observation.state"], atol=1e-5, rtol=0)


def test_episode_length_truncates():
    vec = make_env(_config(episode_length=3), n_envs=1)[MW_TASK][0]
    try:
        vec.reset(seed=[0])
        truncations = [bool(vec.step(np.zeros((1, 4), dtype=np.float32))[3][0]) for _ in range(3)]
        assert vec.call("_max_episode_steps") == (3,)
    finally:
        vec.close()
    assert truncations == [False, False, True]


def test_a_task_list_or_group_is_refused_naming_the_flag():
    # LeRobot 0.7 runs a plugin env through its gym integration, one suite of one task: one lerobot-eval per task.
    for task, count in (("reach-v3,push-v3", 2), ("easy", 28)):
        message = rf"`--env.task`='{task}' names {count} MetaWorld tasks.*one lerobot-eval"
        with pytest.raises(ConfigError, match=message):
            make_env(_config(task=task), n_envs=1)


def test_the_env_runs_as_lerobots_gym_sim_with_the_prompt_and_names():
    vec = make_env(_config(task="metaworld-push-v3"), n_envs=1)["metaworld-push-v3"][0]  # LeRobot's prefix too
    try:
        vec.reset(seed=[0])
        assert vec.call("task_description") == ("Push the puck to a goal",)
        descriptor = vec.descriptor
    finally:
        vec.close()
    assert descriptor.sim_type == "gym" and descriptor.control_mode == "delta" and descriptor.fps == 80
    assert descriptor.action_feature.names == ("eef.delta.x", "eef.delta.y", "eef.delta.z", "gripper.command")
    assert descriptor.config["kwargs"]["gym_kwargs"]["task"] == "push-v3"


@pytest.mark.parametrize(
    "overrides, match",
    [
        ({"camera_name": "front"}, r"`--env.camera_name` must be one of .*Got 'front'"),
        ({"observation_width": 2}, r"`--env.observation_width \(pixels\)` must be an integer >= 8. Got 2"),
        ({"episode_length": 0}, r"`--env.episode_length` must be an integer in \[1, 500\]. Got 0"),
        ({"obs_type": "state"}, r"`--env.obs_type` must be one of \['pixels', 'pixels_agent_pos'\]. Got 'state'"),
    ],
)
def test_bad_config_is_rejected(overrides, match):
    with pytest.raises(ConfigError, match=match):
        _config(**overrides)


def test_unknown_task_is_rejected_when_envs_are_made():
    with pytest.raises(ConfigError, match="Unknown MetaWorld task or group 'pusj-v3' in `--env.task`"):
        make_env(_config(task="pusj-v3"), n_envs=1)
