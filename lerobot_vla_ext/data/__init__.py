"""Local dataset makers writing LeRobotDataset v3 folders (`lerobot-vla-data <maker> --help`)."""

from lerobot_vla_ext.data.metaworld import MetaworldMakerConfig, make_metaworld_dataset
from lerobot_vla_ext.data.synthetic import ACTION_FEATURE_NAMES, SyntheticMakerConfig, make_synthetic_dataset

__all__ = [
    "ACTION_FEATURE_NAMES",
    "MetaworldMakerConfig",
    "SyntheticMakerConfig",
    "make_metaworld_dataset",
    "make_synthetic_dataset",
]
