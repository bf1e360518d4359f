"""Shared tiny constants and dataset factories. Everything runs on CPU, offline."""

from __future__ import annotations

import os

# Before anything imports MuJoCo or the hub client: off-screen rendering, and no hub access.
os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("WANDB_MODE", "disabled")

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

from lerobot_vla_ext.data import (  # noqa: E402
    MetaworldMakerConfig,
    SyntheticMakerConfig,
    make_metaworld_dataset,
    make_synthetic_dataset,
)

# A non-square image catches height/width swaps.
MW_TASK = "reach-v3"
MW_HEIGHT, MW_WIDTH = 32, 48
MW_EPISODES = 2


def make_synthetic_config(root: Path, **overrides) -> SyntheticMakerConfig:
    options = dict(root=root, num_episodes=3, min_length=5, max_length=8, image_height=16, image_width=24)
    options.update(overrides)
    return SyntheticMakerConfig(**options)


def make_metaworld_config(root: Path, **overrides) -> MetaworldMakerConfig:
    options = dict(
        root=root, tasks=MW_TASK, episodes_per_task=MW_EPISODES, image_height=MW_HEIGHT, image_width=MW_WIDTH
    )
    options.update(overrides)
    return MetaworldMakerConfig(**options)


@pytest.fixture(scope="session")
def synthetic_dataset(tmp_path_factory):
    return make_synthetic_dataset(make_synthetic_config(tmp_path_factory.mktemp("data") / "synthetic"))


@pytest.fixture(scope="session")
def metaworld_dataset(tmp_path_factory):
    return make_metaworld_dataset(make_metaworld_config(tmp_path_factory.mktemp("data") / "metaworld"))
