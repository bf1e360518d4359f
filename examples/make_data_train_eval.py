"""Make a small MetaWorld dataset from Python, then print the lerobot-train / lerobot-eval commands for it.

python examples/make_data_train_eval.py --root data/mw-reach
"""

import argparse
from pathlib import Path

from lerobot_vla_ext.data import MetaworldMakerConfig, make_metaworld_dataset

parser = argparse.ArgumentParser(description=__doc__)
parser.add_argument("--root", type=Path, default=Path("data/mw-reach"))
parser.add_argument("--task", default="reach-v3")
args = parser.parse_args()

dataset = make_metaworld_dataset(MetaworldMakerConfig(root=args.root, tasks=args.task, episodes_per_task=10))
print(f"{dataset.num_episodes} episodes, {dataset.num_frames} frames at {dataset.root}")
print(
    f"lerobot-train --config_path=configs/act_metaworld_cpu.json --dataset.repo_id=local/metaworld "
    f"--dataset.root={dataset.root} --steps=2000 --output_dir=outputs/example"
)
print(
    f"lerobot-eval --policy.path=outputs/example/checkpoints/last/pretrained_model --env.type=vla_ext_metaworld "
    f"--env.task={args.task} --env.observation_height=64 --env.observation_width=64 --eval.n_episodes=10"
)
