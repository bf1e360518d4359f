"""Shared tiny constants and dataset factories. Everything runs on CPU, offline."""

from __future__ import annotations

import contextlib
import os

# Before anything imports MuJoCo or the hub client: off-screen rendering, and no hub access.
os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("WANDB_MODE", "disabled")

import subprocess  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402
import torch  # noqa: E402

from lerobot_vla_ext.data import (  # noqa: E402
    MetaworldMakerConfig,
    SyntheticMakerConfig,
    make_metaworld_dataset,
    make_synthetic_dataset,
)

BIN = Path(sys.executable).parent  # the venv's console scripts (lerobot-train, lerobot-eval, ...)


def run_cli(command: list[str], cwd: Path) -> str:
    """Run a CLI offline; fail with the tail of its output unless it exits 0. Returns stdout + stderr."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
    result = subprocess.run(command, cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
    output = result.stdout + result.stderr
    assert result.returncode == 0, f"{command[0]} failed:\n{output[-4000:]}"
    return output


# A non-square image catches height/width swaps.
MW_TASK = "reach-v3"
MW_HEIGHT, MW_WIDTH = 32, 48
MW_EPISODES = 2


HOLDER = """import sys, time
from lerobot_vla_ext.io import exclusive
with exclusive(sys.argv[1], sys.argv[2], "--flag"):
    print("held", flush=True)
    time.sleep(300)
"""


@contextlib.contextmanager
def writer_running(target: Path, owner: str):
    """Another process writing `target` as `owner` does (holding `lerobot_vla_ext.io.exclusive` on it); yields its
    pid, and kills it afterwards."""
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(target), owner], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        yield holder.pid
    finally:
        holder.kill()
        holder.wait()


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


PI_TINY_FLAGS = [
    "--policy.paligemma_size=gemma_tiny",
    "--policy.action_expert_size=gemma_tiny_expert",
    "--policy.vision_variant=siglip_tiny",
    "--policy.text_tokenizer_name=lerobot_vla_ext/byte-tokenizer",
    "--policy.image_resolution=[32,32]",
    "--policy.dtype=float32",
    "--policy.tokenizer_max_length=64",
    "--policy.chunk_size=5",
    "--policy.n_action_steps=5",
    "--policy.num_inference_steps=2",
    "--policy.device=cpu",
    "--policy.push_to_hub=false",
]


# tiny MVP flags for lerobot-train ("--policy.type=mvp" included)
MVP_TINY_OPTIONS = dict(  # tiny MVP as config options (MVP_TINY: as flags)
    vision_backbones=("cnn_tiny",), language_model="llama_tiny", vision_image_size=None,
    tokenizer_name="lerobot_vla_ext/byte-tokenizer", tokenizer_max_length=12, pool_size=(2, 2), dit_width=32,
    dit_depth=1, dit_heads=4, chunk_size=4, n_action_steps=2, history_length=2, repeated_diffusion_steps=2,
    num_inference_steps=2, device="cpu", push_to_hub=False)  # fmt: skip
MVP_TINY = [
    "--policy.type=mvp", "--policy.vision_backbones=[cnn_tiny]", "--policy.language_model=llama_tiny",
    "--policy.vision_image_size=null",
    "--policy.tokenizer_name=lerobot_vla_ext/byte-tokenizer", "--policy.pool_size=[2,2]", "--policy.dit_width=32",
    "--policy.dit_depth=1", "--policy.dit_heads=4", "--policy.chunk_size=4", "--policy.n_action_steps=2",
    "--policy.action_layout=xyz_gripper", "--policy.history_length=4", "--policy.repeated_diffusion_steps=2",
    "--policy.device=cpu", "--policy.push_to_hub=false",
]  # fmt: skip


def train_cli(dataset, output_dir, policy_type: str, steps: int, *flags: str) -> str:
    """lerobot-train of a tiny pi-family policy on a made MetaWorld dataset; its output."""
    return run_cli(
        [
            str(BIN / "lerobot-train"),
            f"--policy.type={policy_type}",
            *PI_TINY_FLAGS,
            *flags,
            "--dataset.repo_id=local/metaworld",
            f"--dataset.root={dataset.root}",
            "--env.type=vla_ext_metaworld",
            f"--env.task={MW_TASK}",
            "--env_eval_freq=0",
            f"--steps={steps}",
            "--batch_size=2",
            "--num_workers=0",
            f"--save_freq={steps}",
            "--log_freq=1",
            "--trackio.enable=false",
            f"--output_dir={output_dir}",
        ],
        cwd=output_dir.parent,
    )


def eval_metaworld_cli(checkpoint, output_dir, *flags: str, episode_length: int = 6) -> tuple[dict, str]:
    """lerobot-eval of a checkpoint in our MetaWorld env (2 short episodes); its eval_info.json and output."""
    import json

    output = run_cli(
        [
            str(BIN / "lerobot-eval"),
            f"--policy.path={checkpoint}",
            "--env.type=vla_ext_metaworld",
            f"--env.task={MW_TASK}",
            f"--env.observation_height={MW_HEIGHT}",
            f"--env.observation_width={MW_WIDTH}",
            f"--env.episode_length={episode_length}",
            "--eval.n_episodes=2",
            "--eval.batch_size=2",
            f"--output_dir={output_dir}",
            *flags,
        ],
        cwd=output_dir.parent,
    )
    return json.loads((output_dir / "eval_info.json").read_text()), output


# --- tiny pi0.5-architecture policies (vla_ext_pi05, gf_vla) ----------------------------------------------
PI_IMAGE = 32  # px, square (PaliGemma); 8 px patches -> 16 image tokens
PI_TOKENS = 48  # tokenizer_max_length
PI_CHUNK = 5
PI_STATE, PI_ACTION = 4, 4
TINY_PI05 = dict(
    paligemma_size="gemma_tiny",
    action_expert_size="gemma_tiny_expert",
    vision_variant="siglip_tiny",
    text_tokenizer_name="lerobot_vla_ext/byte-tokenizer",
    image_resolution=(PI_IMAGE, PI_IMAGE),
    dtype=torch.float32,
    tokenizer_max_length=PI_TOKENS,
    chunk_size=PI_CHUNK,
    n_action_steps=PI_CHUNK,
    num_inference_steps=3,
    device="cpu",
)
TINY_GF_VLA = dict(TINY_PI05, transport_dim=16, num_projections=8)
TINY_SWOL = dict(TINY_PI05, swol_target_layer=1)  # the paper's layer 9 of 18 does not exist in 2 layers
# pi0-FAST has no action expert, and its text tokenizer needs room for the FAST tokens
TINY_PI0FAST = dict(paligemma_size="gemma_tiny", vision_variant="siglip_tiny", image_resolution=(PI_IMAGE, PI_IMAGE),
                    text_tokenizer_name="lerobot_vla_ext/byte-tokenizer-fast", dtype=torch.float32,
                    tokenizer_max_length=64, max_action_tokens=40, max_decoding_steps=30, device="cpu",
                    push_to_hub=False)  # fmt: skip


def pi_features() -> dict:
    from lerobot.configs import FeatureType, PolicyFeature

    return dict(
        input_features={
            "observation.images.front": PolicyFeature(FeatureType.VISUAL, (3, PI_IMAGE, PI_IMAGE)),
            "observation.state": PolicyFeature(FeatureType.STATE, (PI_STATE,)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (PI_ACTION,))},
    )


def make_pi_config(policy_type: str = "gf_vla", **overrides):
    """A tiny config of one of our pi types (vla_ext_pi0/pi05/pi0fast, gf_vla, swol_pi0/pi05/pi0fast) with
    `pi_features()` (pi0-FAST's also needs an `action_tokenizer_name` to build a policy)."""
    import lerobot_policy_vla_ext  # noqa: F401  (registers the types)
    from lerobot.policies.factory import make_policy_config

    tiny = {"gf_vla": TINY_GF_VLA, "swol_pi0": TINY_SWOL, "swol_pi05": TINY_SWOL, "vla_ext_pi0fast": TINY_PI0FAST,
            "swol_pi0fast": dict(TINY_PI0FAST, swol_target_layer=1)}.get(policy_type, TINY_PI05)  # fmt: skip
    options = dict(tiny, **pi_features())
    options.update(overrides)
    return make_policy_config(policy_type, **options)


def save_pi_checkpoint(policy_type: str, dataset, path: Path, seed: int = 0) -> Path:
    """An untrained tiny checkpoint of `policy_type` for `dataset` (features and normalization stats from it),
    saved as training saves one: a pretrained_model folder with the policy and its processors."""
    return save_checkpoint(make_pi_config(policy_type, input_features={}, output_features={}), dataset, path, seed)


def save_checkpoint(config, dataset, path: Path, seed: int = 0) -> Path:
    """`config` (features left empty: they come from `dataset`) as an untrained pretrained_model folder."""
    import torch
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    torch.manual_seed(seed)
    policy = make_policy(config, ds_meta=dataset.meta)
    pre, post = make_pre_post_processors(config, dataset_stats=dataset.meta.stats)
    for part in (policy, pre, post):
        part.save_pretrained(path)
    return path


def make_pi_batch(batch_size: int = 3, seed: int = 0) -> dict:
    """A preprocessed batch (what the policies' forward / predict_action_chunk receive), 2 padded tokens."""
    import torch

    generator = torch.Generator().manual_seed(seed)
    mask = torch.ones(batch_size, PI_TOKENS, dtype=torch.bool)
    mask[:, PI_TOKENS - 12 :] = False  # right padding
    return {
        "observation.images.front": torch.rand(batch_size, 3, PI_IMAGE, PI_IMAGE, generator=generator),
        "observation.state": torch.rand(batch_size, PI_STATE, generator=generator) * 2 - 1,
        "observation.language.tokens": torch.randint(4, 260, (batch_size, PI_TOKENS), generator=generator),
        "observation.language.attention_mask": mask,
        "action": torch.randn(batch_size, PI_CHUNK, PI_ACTION, generator=generator),
        "action_is_pad": torch.zeros(batch_size, PI_CHUNK, dtype=torch.bool),
    }


def observation_frame(dataset) -> dict:
    """One frame of `dataset` as lerobot-eval hands a policy an observation (batch of one, no action)."""
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    frame = LeRobotDataset(dataset.repo_id, root=dataset.root)[0]
    return {key: value.unsqueeze(0) if isinstance(value, torch.Tensor) else [value] for key, value in frame.items()
            if key.startswith("observation.") or key == "task"}  # fmt: skip
