"""Local dataset makers writing LeRobotDataset v3 folders (`lerobot-vla-data <maker> --help`)."""

from lerobot_vla_ext.data.metaworld import MetaworldMakerConfig, make_metaworld_dataset
from lerobot_vla_ext.data.synthetic import ACTION_LAYOUTS, SyntheticMakerConfig, make_synthetic_dataset

__all__ = [
    "ACTION_LAYOUTS",
    "MetaworldMakerConfig",
    "SyntheticMakerConfig",
    "make_metaworld_dataset",
    "make_synthetic_dataset",
]
