import json

import numpy as np
import pytest
import torch
from conftest import make_synthetic_config
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from scipy.spatial.transform import Rotation

from lerobot_vla_ext.checks import ConfigError
from lerobot_vla_ext.data import ACTION_FEATURE_NAMES, make_synthetic_dataset
from lerobot_vla_ext.data import synthetic as synthetic_module
from lerobot_vla_ext.data.cli import main as data_cli
from lerobot_vla_ext.maker_record import read_maker_record
from lerobot_vla_ext.methods.action_layout import ACTION_LAYOUTS


def _episode(dataset, episode_index):
    return [dataset[i] for i in range(len(dataset)) if int(dataset[i]["episode_index"]) == episode_index]


def test_loads_with_declared_features(synthetic_dataset):
    cfg = make_synthetic_config(synthetic_dataset.root)
    loaded = LeRobotDataset("local/synthetic", root=synthetic_dataset.root)
    assert loaded.fps == cfg.fps
    assert loaded.num_episodes == cfg.num_episodes
    assert list(loaded.meta.tasks.index) == list(cfg.tasks)
    assert loaded.features["action"]["names"] == ACTION_FEATURE_NAMES["xyz_rotvec_gripper"]
    frame = loaded[0]
    assert frame["observation.images.front"].shape == (3, 16, 24)
    assert frame["observation.state"].shape == (8,)
    assert frame["action"].shape == (7,)
    assert frame["task"] == cfg.tasks[0]
    lengths = [e["length"] for e in read_maker_record(synthetic_dataset.root)["episodes"]]
    assert all(cfg.min_length <= n <= cfg.max_length for n in lengths) and sum(lengths) == loaded.num_frames


@pytest.mark.parametrize("layout", sorted(ACTION_LAYOUTS))
def test_action_layouts_and_cameras(tmp_path, layout):
    cfg = make_synthetic_config(tmp_path / "ds", action_layout=layout, cameras=("top", "wrist"), state_dim=3)
    dataset = make_synthetic_dataset(cfg)
    assert dataset.features["action"]["names"] == ACTION_FEATURE_NAMES[layout]
    assert dataset[0]["action"].shape == (ACTION_LAYOUTS[layout].dim,)
    assert dataset[0]["observation.state"].shape == (3,)
    assert {"observation.images.top", "observation.images.wrist"} <= set(dataset.features)


def test_rotation_actions_are_real_rotations(synthetic_dataset):
    # Each rotvec action w_t is the world-frame rotation that takes the state's orientation R_t to R_{t+1}.
    frames = _episode(synthetic_dataset, 0)
    for now, nxt in zip(frames[:-1], frames[1:], strict=True):
        r_now = Rotation.from_rotvec(now["observation.state"][3:6].double().numpy())
        r_next = Rotation.from_rotvec(nxt["observation.state"][3:6].double().numpy())
        expected = (r_next * r_now.inv()).as_rotvec()
        np.testing.assert_allclose(now["action"][3:6].double().numpy(), expected, atol=1e-5)
    assert max(float(f["action"][3:6].norm()) for f in frames) > 0.05
    gripper = torch.stack([f["action"][6] for f in frames])
    assert gripper[0] == -1 and gripper[-1] == 1


def test_rpy_layout_is_extrinsic_xyz_of_the_same_rotation(tmp_path):
    frames = _episode(
        make_synthetic_dataset(make_synthetic_config(tmp_path / "ds", action_layout="xyz_rpy_gripper")), 0
    )
    r_now = Rotation.from_rotvec(frames[0]["observation.state"][3:6].double().numpy())
    r_next = Rotation.from_rotvec(frames[1]["observation.state"][3:6].double().numpy())
    np.testing.assert_allclose(
        frames[0]["action"][3:6].double().numpy(), (r_next * r_now.inv()).as_euler("xyz"), atol=1e-5
    )


def test_same_seed_same_data(tmp_path):
    a = make_synthetic_dataset(make_synthetic_config(tmp_path / "a"))
    b = make_synthetic_dataset(make_synthetic_config(tmp_path / "b"))
    c = make_synthetic_dataset(make_synthetic_config(tmp_path / "c", seed=1))
    assert len(a) == len(b)
    for key in ("action", "observation.state", "observation.images.front"):
        torch.testing.assert_close(a[len(a) - 1][key], b[len(b) - 1][key])
    assert not torch.equal(a[0]["action"], c[0]["action"])


@pytest.mark.parametrize(
    "overrides, match",
    [
        ({"num_episodes": 0}, r"`--num-episodes` must be an integer >= 1. Got 0"),
        ({"image_height": 4}, r"`--image-height` must be >= 8 pixels. Got 4"),
        ({"action_layout": "xyz"}, r"`action_layout` must be one of \['xyz_gripper', .*Got 'xyz'"),
        ({"min_length": 9, "max_length": 3}, r"`max_length` must be >= `min_length` \(9\). Got 3"),
        ({"cameras": ("a", "a")}, r"`cameras` must be one or more distinct names"),
    ],
)
def test_bad_options_are_rejected(tmp_path, overrides, match):
    with pytest.raises((ConfigError, ValueError), match=match):
        make_synthetic_config(tmp_path / "ds", **overrides)


def test_interrupted_run_leaves_nothing(tmp_path, monkeypatch):
    calls = []
    real_episode = synthetic_module.synthetic_episode

    def failing_episode(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real_episode(*args, **kwargs)

    monkeypatch.setattr(synthetic_module, "synthetic_episode", failing_episode)
    with pytest.raises(KeyboardInterrupt):
        make_synthetic_dataset(make_synthetic_config(tmp_path / "ds"))
    assert list(tmp_path.iterdir()) == []  # neither the dataset nor its staging folder


def test_existing_dataset_is_kept_unless_overwrite(tmp_path):
    root = tmp_path / "ds"
    make_synthetic_dataset(make_synthetic_config(root, num_episodes=2))
    with pytest.raises(FileExistsError, match="already exists. Pass overwrite=True"):
        make_synthetic_dataset(make_synthetic_config(root, num_episodes=3))
    assert LeRobotDataset("local/synthetic", root=root).num_episodes == 2
    make_synthetic_dataset(make_synthetic_config(root, num_episodes=3, overwrite=True))
    assert LeRobotDataset("local/synthetic", root=root).num_episodes == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def test_cli_help_documents_every_option(capsys):
    with pytest.raises(SystemExit) as exit_info:
        data_cli(["synthetic", "--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    for name in synthetic_module.SyntheticMakerConfig.__dataclass_fields__:
        assert "--" + name.replace("_", "-") in text


def test_cli_makes_dataset_and_reports_bad_options(tmp_path, capsys):
    root = tmp_path / "ds"
    assert data_cli(["synthetic", "--root", str(root), "--num-episodes", "2", "--tasks", "open it", "close it"]) == 0
    assert "2 episodes" in capsys.readouterr().out
    assert json.loads((root / "meta" / "vla_ext_maker.json").read_text())["options"]["tasks"] == ["open it", "close it"]
    assert data_cli(["synthetic", "--root", str(tmp_path / "bad"), "--image-width", "3"]) == 2
    assert "`--image-width` must be >= 8 pixels. Got 3" in capsys.readouterr().err
