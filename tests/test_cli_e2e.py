"""The real CLIs as subprocesses: lerobot-train on a made dataset, then lerobot-eval in our env type."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import MW_HEIGHT, MW_TASK, MW_WIDTH

BIN = Path(sys.executable).parent
TINY_ACT = [
    "--policy.type=act",
    "--policy.device=cpu",
    "--policy.push_to_hub=false",
    "--policy.dim_model=32",
    "--policy.n_heads=2",
    "--policy.dim_feedforward=64",
    "--policy.n_encoder_layers=1",
    "--policy.n_decoder_layers=1",
    "--policy.chunk_size=5",
    "--policy.n_action_steps=5",
    "--policy.pretrained_backbone_weights=null",
]


def _run(command: list[str], cwd: Path) -> str:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
    result = subprocess.run(command, cwd=cwd, env=env, capture_output=True, text=True, timeout=600)
    output = result.stdout + result.stderr
    assert result.returncode == 0, f"{command[0]} failed:\n{output[-4000:]}"
    return output


@pytest.mark.slow
def test_lerobot_train_then_lerobot_eval(metaworld_dataset, tmp_path):
    train_dir = tmp_path / "train"
    # --env.type of ours only parses if lerobot-train's plugin discovery imported the project.
    _run(
        [
            str(BIN / "lerobot-train"),
            *TINY_ACT,
            "--dataset.repo_id=local/metaworld",
            f"--dataset.root={metaworld_dataset.root}",
            "--env.type=vla_ext_metaworld",
            f"--env.task={MW_TASK}",
            "--env_eval_freq=0",
            "--steps=2",
            "--batch_size=2",
            "--num_workers=0",
            "--save_freq=2",
            "--log_freq=1",
            "--wandb.enable=false",
            f"--output_dir={train_dir}",
        ],
        cwd=tmp_path,
    )
    checkpoint = train_dir / "checkpoints" / "last" / "pretrained_model"
    assert {"config.json", "model.safetensors", "policy_preprocessor.json"} <= {p.name for p in checkpoint.iterdir()}
    assert json.loads((checkpoint / "train_config.json").read_text())["env"]["type"] == "vla_ext_metaworld"

    eval_dir = tmp_path / "eval"
    _run(
        [
            str(BIN / "lerobot-eval"),
            f"--policy.path={checkpoint}",
            "--env.type=vla_ext_metaworld",
            f"--env.task={MW_TASK}",
            f"--env.observation_height={MW_HEIGHT}",
            f"--env.observation_width={MW_WIDTH}",
            "--env.episode_length=5",
            "--eval.n_episodes=1",
            "--eval.batch_size=1",
            f"--output_dir={eval_dir}",
        ],
        cwd=tmp_path,
    )
    info = json.loads((eval_dir / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1
    assert 0.0 <= info["overall"]["pc_success"] <= 100.0
    assert len(info["per_task"]) == 1
