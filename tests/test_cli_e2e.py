"""The real CLIs as subprocesses: lerobot-train on a made dataset, then lerobot-eval in our env type."""

import json
from pathlib import Path

import pytest
from conftest import BIN, MW_TASK, eval_metaworld_cli, run_cli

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


@pytest.fixture(scope="module")
def tiny_act_checkpoint(metaworld_dataset, tmp_path_factory):
    """lerobot-train for 2 steps of a tiny ACT on the made MetaWorld data; its last checkpoint."""
    train_dir = tmp_path_factory.mktemp("cli") / "train"
    # --env.type of ours only parses if lerobot-train's plugin discovery imported the project.
    run_cli(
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
            "--trackio.enable=false",
            f"--output_dir={train_dir}",
        ],
        cwd=train_dir.parent,
    )
    return train_dir / "checkpoints" / "last" / "pretrained_model"


def _eval(checkpoint: Path, output_dir: Path, *flags: str) -> tuple[dict, str]:
    # ACT queries at t = 0 and 5 of 8 steps: sine is 0 at t = 0
    return eval_metaworld_cli(checkpoint, output_dir, *flags, episode_length=8)


def _sum_rewards(info: dict) -> list[float]:
    (task,) = info["per_task"]
    return task["metrics"]["sum_rewards"]


@pytest.fixture(scope="module")
def clean_eval(tiny_act_checkpoint, tmp_path_factory) -> dict:
    info, _ = _eval(tiny_act_checkpoint, tmp_path_factory.mktemp("eval") / "clean")
    return info


@pytest.mark.slow
def test_lerobot_train_then_lerobot_eval(tiny_act_checkpoint, clean_eval, tmp_path):
    checkpoint = tiny_act_checkpoint
    assert {"config.json", "model.safetensors", "policy_preprocessor.json"} <= {p.name for p in checkpoint.iterdir()}
    assert json.loads((checkpoint / "train_config.json").read_text())["env"]["type"] == "vla_ext_metaworld"
    assert clean_eval["overall"]["n_episodes"] == 2
    assert 0.0 <= clean_eval["overall"]["pc_success"] <= 100.0
    # Same checkpoint, same env seeds: lerobot-eval is deterministic (the perturbation test relies on it).
    again, _ = _eval(checkpoint, tmp_path / "again")
    assert _sum_rewards(again) == _sum_rewards(clean_eval)


@pytest.mark.slow
@pytest.mark.parametrize(
    "flags, logged",
    [
        (["--env.perturbation.kind=cosine"], ["'kind': 'cosine'"]),
        (
            ["--env.perturbation.kind=sine", "--env.perturbation.modalities=[state]"],
            ["'kind': 'sine'", "'modalities': ['state']"],
        ),
        (
            ["--env.perturbation.kind=cosine_sine", "--env.perturbation.per_dim=true", "--env.perturbation.seed=3"],
            ["'kind': 'cosine_sine'", "'per_dim': True", "'seed': 3"],
        ),
        (["--env.action_rotation.mode=z", "--env.action_rotation.max_angle_deg=45"], ["'mode': 'z'"]),
    ],
    ids=["cosine", "sine-state", "cosine_sine-per_dim", "action_rotation"],
)
def test_lerobot_eval_with_each_perturbation_flag(tiny_act_checkpoint, clean_eval, tmp_path, flags, logged):
    info, output = _eval(tiny_act_checkpoint, tmp_path / "eval", *flags)
    assert info["overall"]["n_episodes"] == 2
    for text in logged:  # lerobot-eval logs its parsed config
        assert text in output
    # The perturbation reached the rollout: same seeds as the clean run, different rewards.
    assert _sum_rewards(info) != _sum_rewards(clean_eval)
