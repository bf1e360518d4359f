"""Overhead of the transforms, as ratios measured side by side in one run.

1. MetaWorld env steps per second without wrappers and with each perturbation wrapper
   (``--env.perturbation.kind=...``, ``--env.action_rotation.mode=z``), rendering at 64x64 as in training.
2. Training data throughput: samples per second of a LeRobot DataLoader over a made dataset (action chunks of
   16), without and with the SO(3) augmentation step applied to each batch as lerobot-train's loop would.

Configurations are interleaved over several rounds, in a new random order each round, and the median is
reported, so slow drift of the machine affects all sides alike. Writes a Markdown table (``--output``)
with the machine it ran on.

    python benchmarks/transforms_overhead.py --output benchmarks/results/transforms_overhead.md
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from _common import interleaved, machine_line, publish, ratio_cell, rounds_table, value_cell  # noqa: E402

ENV_CASES = {
    "no wrapper": {},
    "cosine": {"perturbation": {"kind": "cosine"}},
    "sine": {"perturbation": {"kind": "sine"}},
    "cosine_sine": {"perturbation": {"kind": "cosine_sine", "per_dim": True}},
    "action rotation (z)": {"action_rotation": {"mode": "z"}},
    "cosine_sine + action rotation": {"perturbation": {"kind": "cosine_sine"}, "action_rotation": {"mode": "z"}},
}


def env_steps_per_second(case: dict, steps: int, size: int) -> float:
    from lerobot.envs.factory import make_env

    from lerobot_vla_ext.envs import VlaExtMetaworldEnvConfig
    from lerobot_vla_ext.methods.perturbation import ActionRotationConfig, PerturbationConfig

    config = VlaExtMetaworldEnvConfig(
        task="reach-v3",
        observation_height=size,
        observation_width=size,
        perturbation=PerturbationConfig(**case.get("perturbation", {})),
        action_rotation=ActionRotationConfig(**case.get("action_rotation", {})),
    )
    (envs,) = make_env(config, n_envs=1).values()  # LeRobot's factory: {task group: {task id: vector env}}
    (env,) = envs.values()
    actions = np.random.default_rng(0).uniform(-1, 1, size=(steps, 1, 4)).astype(np.float32)
    try:
        env.reset(seed=0)
        start = time.perf_counter()
        for action in actions:
            env.step(action)
        return steps / (time.perf_counter() - start)
    finally:
        env.close()


class RecordedEnv(gym.Env):
    """A MetaWorld-shaped env that returns one recorded observation: what is left of a step is the wrappers."""

    def __init__(self, size: int):
        self.observation = {"pixels": np.zeros((size, size, 3), np.uint8), "agent_pos": np.zeros(4)}
        self.action_space = gym.spaces.Box(-1.0, 1.0, (4,), np.float32)

    def reset(self, *, seed=None, options=None):
        return self.observation, {}

    def step(self, action):
        return self.observation, 0.0, False, False, {}


def wrapper_own_seconds(case: dict, calls: int, size: int) -> float:
    """Seconds per step spent in the wrappers themselves: the case's wrappers (as the env applies them) around
    `RecordedEnv`, less the bare `RecordedEnv` step."""
    from lerobot_vla_ext.envs.wrappers import ActionFrameRotation, NonStationaryObservation
    from lerobot_vla_ext.methods.action_layout import ACTION_LAYOUTS
    from lerobot_vla_ext.methods.perturbation import ActionRotationConfig, PerturbationConfig

    perturbation = PerturbationConfig(**case.get("perturbation", {}))
    rotation = ActionRotationConfig(**case.get("action_rotation", {}))
    action = np.zeros(4, np.float32)

    def per_step(env: gym.Env) -> float:
        env.reset(seed=0)
        start = time.perf_counter()
        for _ in range(calls):
            env.step(action)
        return (time.perf_counter() - start) / calls

    bare = env = RecordedEnv(size)
    if perturbation.active:
        env = NonStationaryObservation(env, perturbation, fps=80)
    if rotation.active:
        env = ActionFrameRotation(env, rotation, ACTION_LAYOUTS["xyz_gripper"])
    return 0.0 if env is bare else max(0.0, per_step(env) - per_step(bare))


def throughput_cells(results: dict[str, list[float]], reference: str):
    """(name, "rate | ratio to the reference | overhead") per case of a higher-is-faster measurement."""
    base = statistics.median(results[reference])
    for name, values in results.items():
        overhead = 100 * (1 - statistics.median(values) / base)
        yield name, f"{value_cell(values, 1, '')} | {ratio_cell(values, results[reference])} | {overhead:+.1f} %"


def make_dataset(root: Path):
    from lerobot_vla_ext.data import SyntheticMakerConfig, make_synthetic_dataset

    return make_synthetic_dataset(
        SyntheticMakerConfig(root=root, num_episodes=20, min_length=40, max_length=60, image_height=64, image_width=64)
    )


def loader_samples_per_second(dataset, step, batches: int, batch_size: int, num_workers: int) -> float:
    from lerobot.processor import TransitionKey, create_transition

    generator = torch.Generator().manual_seed(0)
    loader = torch.utils.data.DataLoader(
        dataset, batch_size=batch_size, shuffle=True, num_workers=num_workers, generator=generator
    )
    iterator = iter(loader)
    next(iterator)  # worker start-up is not throughput
    start = time.perf_counter()
    for _ in range(batches):
        batch = next(iterator)
        if step is not None:
            transition = create_transition(observation={}, action=batch["action"])
            batch["action"] = step(transition)[TransitionKey.ACTION]
    return batches * batch_size / (time.perf_counter() - start)


def step_own_seconds(batch_size: int, calls: int) -> float:
    """Seconds per batch spent in the SO(3) step alone (action chunk of 16, 7-D)."""
    from lerobot.processor import create_transition

    from lerobot_vla_ext.transforms.so3_augmentation import SO3AugmentationStep

    step = SO3AugmentationStep(mode="z")
    transition = create_transition(observation={}, action=torch.randn(batch_size, 16, 7))
    start = time.perf_counter()
    for _ in range(calls):
        step(transition)
    return (time.perf_counter() - start) / calls


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--env-steps", type=int, default=300)
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--batches", type=int, default=30)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--num-workers", type=int, default=0)
    parser.add_argument("--output", type=Path, default=None)
    args = parser.parse_args()

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_vla_ext.transforms.so3_augmentation import SO3AugmentationStep

    env = interleaved(ENV_CASES, lambda case: env_steps_per_second(case, args.env_steps, args.image_size), args.rounds)
    own = {name: wrapper_own_seconds(case, 2000, args.image_size) for name, case in ENV_CASES.items()}

    with tempfile.TemporaryDirectory() as tmp:
        made = make_dataset(Path(tmp) / "synthetic")
        chunk = {"action": [i / made.meta.fps for i in range(16)]}
        dataset = LeRobotDataset(made.meta.repo_id, root=made.meta.root, delta_timestamps=chunk)
        steps = {"without SO(3) step": None, "with SO(3) step (z, 45 deg)": SO3AugmentationStep(mode="z")}
        loader = interleaved(
            steps,
            lambda step: loader_samples_per_second(dataset, step, args.batches, args.batch_size, args.num_workers),
            args.rounds,
        )

    lines = [
        "# Transform overhead",
        "",
        machine_line(args.rounds),
        "",
        f"## MetaWorld env steps/s (reach-v3, {args.image_size}x{args.image_size}, 1 env, "
        f"{args.env_steps} steps/round)",
        "",
        "| wrapper | steps/s | ratio to no wrapper | overhead | wrapper's own time per step | own / env step |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    base = statistics.median(env["no wrapper"])
    for name, cells in throughput_cells(env, "no wrapper"):
        lines.append(f"| {name} | {cells} | {1e6 * own[name]:.0f} us | {100 * own[name] * base:.2f} % |")
    lines += [
        "",
        f"## DataLoader samples/s (synthetic 64x64, action chunk 16, batch {args.batch_size}, "
        f"{args.num_workers} workers, {args.batches} batches/round)",
        "",
        "| pipeline | samples/s | ratio | overhead |",
        "|---|---:|---:|---:|",
    ]
    step_seconds = step_own_seconds(args.batch_size, 200)
    base = statistics.median(loader["without SO(3) step"])
    lines += [f"| {name} | {cells} |" for name, cells in throughput_cells(loader, "without SO(3) step")]
    lines += [
        "",
        f"The SO(3) step's own time: {1e6 * step_seconds:.0f} us per batch of {args.batch_size} "
        f"(= {100 * step_seconds * base / args.batch_size:.2f} % of the loader's time per batch).",
        "The wrappers' and the step's own times, measured alone, bound the true overhead where the ratios are",
        "within noise.",
        "",
        *rounds_table("Env steps/s, every round", env, 1, "steps/s"),
        *rounds_table("DataLoader samples/s, every round", loader, 1, "samples/s"),
    ]
    publish(lines, args.output)


if __name__ == "__main__":
    main()
