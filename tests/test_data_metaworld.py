import numpy as np
import pytest
from conftest import MW_EPISODES, MW_HEIGHT, MW_TASK, MW_WIDTH, make_metaworld_config
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_vla_ext.checks import ConfigError
from lerobot_vla_ext.data import make_metaworld_dataset
from lerobot_vla_ext.data.cli import main as data_cli
from lerobot_vla_ext.data.metaworld import MetaworldMakerConfig
from lerobot_vla_ext.envs.metaworld import resolve_tasks
from lerobot_vla_ext.maker_record import read_maker_record


def test_loads_with_declared_features(metaworld_dataset):
    loaded = LeRobotDataset("local/metaworld", root=metaworld_dataset.root)
    assert loaded.fps == 80
    assert loaded.num_episodes == MW_EPISODES
    assert list(loaded.meta.tasks.index) == ["Reach a goal position"]
    assert loaded.features["observation.image"]["shape"] == (MW_HEIGHT, MW_WIDTH, 3)
    assert loaded.features["observation.image"]["dtype"] == "image"
    assert loaded.features["action"]["names"] == ["dx", "dy", "dz", "gripper"]
    frame = loaded[0]
    assert frame["observation.image"].shape == (3, MW_HEIGHT, MW_WIDTH)
    assert frame["observation.state"].shape == (4,) and frame["action"].shape == (4,)
    assert frame["task"] == "Reach a goal position"


def test_record_has_per_episode_seeds_and_only_successes(metaworld_dataset):
    record = read_maker_record(metaworld_dataset.root)
    episodes = record["episodes"]
    assert [e["episode_index"] for e in episodes] == list(range(MW_EPISODES))
    assert all(e["success"] and e["task"] == MW_TASK for e in episodes)
    assert len({e["seed"] for e in episodes}) == MW_EPISODES
    assert sum(e["length"] for e in episodes) == metaworld_dataset.num_frames


@pytest.mark.slow
def test_experts_succeed_on_five_tasks(tmp_path):
    tasks = "reach-v3,push-v3,button-press-v3,drawer-close-v3,door-open-v3"
    dataset = make_metaworld_dataset(
        make_metaworld_config(tmp_path / "ds", tasks=tasks, episodes_per_task=1, max_attempts_per_episode=2)
    )
    record = read_maker_record(dataset.root)
    assert list(record["tasks"]) == tasks.split(",")
    assert dataset.num_episodes == 5
    for task, stats in record["tasks"].items():
        assert stats["successes"] >= 1, (task, stats)


def test_keep_failures_records_unsuccessful_episodes(tmp_path):
    # 5 steps are too few for any expert: without keep_failures nothing succeeds and the maker says so.
    with pytest.raises(RuntimeError, match=r"reach-v3 expert succeeded in 0 of 1 attempts"):
        make_metaworld_dataset(
            make_metaworld_config(tmp_path / "a", episodes_per_task=1, max_episode_steps=5, max_attempts_per_episode=1)
        )
    assert not (tmp_path / "a").exists()
    dataset = make_metaworld_dataset(
        make_metaworld_config(tmp_path / "b", episodes_per_task=1, max_episode_steps=5, keep_failures=True)
    )
    assert dataset.num_frames == 5
    assert read_maker_record(dataset.root)["episodes"][0]["success"] is False


def test_task_groups_resolve():
    assert len(resolve_tasks("MT10")) == 10
    assert len(resolve_tasks("easy")) == 28
    assert resolve_tasks("push-v3, metaworld-reach-v3,push-v3") == ["push-v3", "reach-v3"]


@pytest.mark.parametrize(
    "overrides, match",
    [
        ({"tasks": "push-v9"}, r"Unknown MetaWorld task or group 'push-v9'.*Valid groups: \['MT10'"),
        ({"tasks": " , "}, r"names no MetaWorld task"),
        ({"episodes_per_task": 0}, r"`--episodes-per-task` must be an integer >= 1. Got 0"),
        ({"image_height": 4}, r"`--image-height \(pixels\)` must be an integer >= 8. Got 4"),
        ({"camera_name": "front"}, r"`--camera-name` must be one of \['behindGripper', .*Got 'front'"),
    ],
)
def test_bad_options_are_rejected(tmp_path, overrides, match):
    with pytest.raises((ConfigError, ValueError), match=match):
        make_metaworld_config(tmp_path / "ds", **overrides)


def test_cli_help_documents_every_option(capsys):
    with pytest.raises(SystemExit):
        data_cli(["metaworld", "--help"])
    text = capsys.readouterr().out
    for name in MetaworldMakerConfig.__dataclass_fields__:
        assert "--" + name.replace("_", "-") in text
    assert data_cli(["metaworld", "--root", "/nonexistent/x", "--tasks", "nope"]) == 2
    assert "Unknown MetaWorld task or group 'nope'" in capsys.readouterr().err


def test_images_are_not_blank(metaworld_dataset):
    image = metaworld_dataset[0]["observation.image"].numpy()
    assert image.std() > 0.05 and np.isfinite(image).all()


def test_paraphrased_instructions_cycle_per_task_and_are_recorded(tmp_path):
    from lerobot_vla_ext.data.instructions import PARAPHRASES

    dataset = make_metaworld_dataset(make_metaworld_config(tmp_path / "ds", instructions_per_task=2))
    record = read_maker_record(dataset.root)
    assert [e["instruction"] for e in record["episodes"]] == [0, 1][: len(record["episodes"])]
    loaded = LeRobotDataset("local/metaworld", root=dataset.root)
    assert set(loaded.meta.tasks.index) == set(PARAPHRASES[MW_TASK][:2])
    with pytest.raises(ValueError, match="`--instructions-per-task` 9: task 'reach-v3' has 4 paraphrases"):
        make_metaworld_config(tmp_path / "x", instructions_per_task=9)
