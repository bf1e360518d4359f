"""lerobot_vla_ext: GF-VLA, SWOL and MVP for LeRobot, with SO(3) augmentation and perturbation transforms.

The core library (pure torch where possible). The LeRobot plugin module `lerobot_policy_vla_ext`, which
LeRobot imports by itself, registers the policies, env types and processor steps built from it.
"""

__version__ = "0.2.0"
