"""An env rendering otherwise than a checkpoint's training data is refused at lerobot-eval (envs/render.py): the
env's processor writes what it renders into the batch's info, our policies' preprocessor compares it with what
it recorded from the dataset's maker record. The real CLIs: test_gf_vla_cli.py."""

from types import SimpleNamespace

import pytest
import torch
from lerobot.processor import PolicyProcessorPipeline

from lerobot_vla_ext.checks import ConfigError
from lerobot_vla_ext.envs.metaworld import VlaExtMetaworldEnvConfig
from lerobot_vla_ext.envs.render import RenderCheckStep, render_options_of_the_data, with_render_check
from lerobot_vla_ext.maker_record import write_maker_record


def _batch() -> dict:
    return {"observation.image": torch.zeros(1, 3, 8, 8), "task": ["press the button"]}


def test_the_env_s_render_reaches_the_policy_s_check_through_lerobots_pipelines(tmp_path):
    made = {"camera_name": "corner", "image_height": 64, "image_width": 64, "fast_render": True}
    write_maker_record(tmp_path, {"maker": "metaworld", "options": {**made, "tasks": "push-v3", "seed": 0}})
    config = SimpleNamespace(_runtime_dataset_meta=SimpleNamespace(root=tmp_path))
    assert render_options_of_the_data(config) == made  # only the render options, by the maker's names
    (check,) = with_render_check(config, [])
    policy_side = PolicyProcessorPipeline(steps=[check])

    same, _ = VlaExtMetaworldEnvConfig(camera_name="corner").get_env_processors()
    assert policy_side(same(_batch()))["task"] == ["press the button"]  # the batch goes on unchanged
    assert policy_side(_batch())["task"] == ["press the button"]  # training batches carry no render info

    other, _ = VlaExtMetaworldEnvConfig(observation_height=32, observation_width=32).get_env_processors()
    with pytest.raises(ConfigError) as refused:
        policy_side(other(_batch()))
    message = str(refused.value)
    assert "\n" not in message
    assert ("--env.camera_name=corner2 (data: corner), --env.observation_height=32 (data: 64), "
            "--env.observation_width=32 (data: 64)") in message  # fmt: skip
    assert message.endswith("Evaluate with --env.camera_name=corner --env.observation_height=64 "
                            "--env.observation_width=64.")  # fmt: skip


def test_data_without_a_metaworld_record_is_not_checked(tmp_path):
    assert render_options_of_the_data(SimpleNamespace()) == {}  # outside lerobot-train
    assert render_options_of_the_data(SimpleNamespace(_runtime_dataset_meta=SimpleNamespace(root=tmp_path))) == {}
    write_maker_record(tmp_path, {"maker": "memory_cue", "options": {"image_size": 32}})
    assert render_options_of_the_data(SimpleNamespace(_runtime_dataset_meta=SimpleNamespace(root=tmp_path))) == {}
    env_side, _ = VlaExtMetaworldEnvConfig().get_env_processors()
    assert PolicyProcessorPipeline(steps=[RenderCheckStep()])(env_side(_batch()))["task"] == ["press the button"]
