"""Train any LeRobot policy (here ACT) with SO(3) feedback-learning augmentation, from Python.

The step goes into the policy's own preprocessor, right before normalization; it rotates each training
sample's action chunk by one random R and stays off at inference. The saved preprocessor records it.

python examples/so3_augmentation_training.py --root data/syn-rotvec --output outputs/so3_example
"""

import argparse
from pathlib import Path

import torch
from lerobot.configs import FeatureType
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.act.configuration_act import ACTConfig
from lerobot.policies.act.modeling_act import ACTPolicy
from lerobot.policies.factory import make_pre_post_processors
from lerobot.utils.feature_utils import dataset_to_policy_features

from lerobot_vla_ext.data import SyntheticMakerConfig, make_synthetic_dataset
from lerobot_vla_ext.transforms.so3_augmentation import SO3AugmentationStep, insert_so3_augmentation

parser = argparse.ArgumentParser(description=__doc__)
parser.add_argument("--root", type=Path, default=Path("data/syn-rotvec"))
parser.add_argument("--output", type=Path, default=Path("outputs/so3_example"))
parser.add_argument("--steps", type=int, default=20)
args = parser.parse_args()

if not args.root.exists():
    make_synthetic_dataset(SyntheticMakerConfig(root=args.root, action_layout="xyz_rotvec_gripper"))
meta = LeRobotDataset(repo_id="local/synthetic", root=args.root).meta
features = dataset_to_policy_features(meta.features)
config = ACTConfig(
    device="cpu",
    chunk_size=8,
    n_action_steps=8,
    dim_model=64,
    pretrained_backbone_weights=None,
    input_features={k: f for k, f in features.items() if f.type is not FeatureType.ACTION},
    output_features={k: f for k, f in features.items() if f.type is FeatureType.ACTION},
)
policy = ACTPolicy(config)
preprocessor, postprocessor = make_pre_post_processors(config, dataset_stats=meta.stats)
insert_so3_augmentation(
    preprocessor, SO3AugmentationStep(mode="z", max_angle_deg=45.0, action_layout="xyz_rotvec_gripper")
)

dataset = LeRobotDataset(
    "local/synthetic", root=args.root, delta_timestamps={"action": [i / meta.fps for i in range(config.chunk_size)]}
)
loader = torch.utils.data.DataLoader(dataset, batch_size=8, shuffle=True)
optimizer = torch.optim.AdamW(policy.parameters(), lr=1e-4)
policy.train()
batches = iter(loader)
for step in range(args.steps):
    try:
        batch = next(batches)
    except StopIteration:
        batches = iter(loader)
        batch = next(batches)
    loss, _ = policy.forward(preprocessor(batch))  # the step rotates batch["action"] here
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()
    if step % 5 == 0:
        print(f"step {step}: loss {loss.item():.3f}")

policy.save_pretrained(args.output)
preprocessor.save_pretrained(args.output)
postprocessor.save_pretrained(args.output)
print(f"saved to {args.output}; preprocessor steps: {[type(s).__name__ for s in preprocessor.steps]}")
