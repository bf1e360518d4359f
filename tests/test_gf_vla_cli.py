"""The real CLIs with gf_vla: lerobot-train (from scratch and from a pi0.5 checkpoint), then lerobot-eval."""

import json

import pytest
from conftest import BIN, MW_HEIGHT, MW_TASK, MW_WIDTH, run_cli

TINY_FLAGS = [
    "--policy.paligemma_variant=gemma_tiny",
    "--policy.action_expert_variant=gemma_tiny_expert",
    "--policy.vision_variant=siglip_tiny",
    "--policy.tokenizer_name=lerobot_vla_ext/byte-tokenizer",
    "--policy.image_resolution=[32,32]",
    "--policy.dtype=float32",
    "--policy.tokenizer_max_length=64",
    "--policy.chunk_size=5",
    "--policy.n_action_steps=5",
    "--policy.num_inference_steps=2",
    "--policy.device=cpu",
    "--policy.push_to_hub=false",
]


def _train(dataset, output_dir, policy_type: str, steps: int, *flags: str) -> str:
    return run_cli(
        [
            str(BIN / "lerobot-train"),
            f"--policy.type={policy_type}",
            *TINY_FLAGS,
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
            "--wandb.enable=false",
            f"--output_dir={output_dir}",
        ],
        cwd=output_dir.parent,
    )


@pytest.mark.slow
def test_train_gf_vla_then_eval_in_our_metaworld_env(metaworld_dataset, tmp_path):
    output = _train(metaworld_dataset, tmp_path / "train", "gf_vla", 3, "--policy.transport_dim=16")
    for name in ("gateflow/wasserstein", "gateflow/gate_mean", "gateflow/gate_min", "gateflow/enhancement_norm"):
        assert f"{name}:" in output  # the output dict reaches lerobot-train's log
    checkpoint = tmp_path / "train" / "checkpoints" / "last" / "pretrained_model"
    config = json.loads((checkpoint / "config.json").read_text())
    assert config["type"] == "gf_vla" and config["transport_dim"] == 16
    tokenizer_step = next(
        s for s in json.loads((checkpoint / "policy_preprocessor.json").read_text())["steps"]
        if s["registry_name"] == "lerobot_vla_ext_tokenizer"
    )  # fmt: skip
    assert tokenizer_step["config"]["tokenizer_name"] == "lerobot_vla_ext/byte-tokenizer"
    run_cli(
        [
            str(BIN / "lerobot-eval"),
            f"--policy.path={checkpoint}",
            "--env.type=vla_ext_metaworld",
            f"--env.task={MW_TASK}",
            f"--env.observation_height={MW_HEIGHT}",
            f"--env.observation_width={MW_WIDTH}",
            "--env.episode_length=6",
            "--eval.n_episodes=2",
            "--eval.batch_size=2",
            f"--output_dir={tmp_path / 'eval'}",
        ],
        cwd=tmp_path,
    )
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 2


@pytest.mark.slow
def test_gf_vla_starts_from_a_pi05_checkpoint(metaworld_dataset, tmp_path):
    _train(metaworld_dataset, tmp_path / "pi05", "vla_ext_pi05", 1)
    base = tmp_path / "pi05" / "checkpoints" / "last" / "pretrained_model"
    output = _train(
        metaworld_dataset, tmp_path / "gf", "gf_vla", 1, "--policy.transport_dim=16", f"--policy.pretrained_path={base}"
    )
    assert "Initialized 10 tensors new to the checkpoint: model.gateflow.directions" in output
