"""The real CLIs with gf_vla: lerobot-train from scratch, then lerobot-eval (from pi0.5: test_real_path.py)."""

import json
import subprocess

import pytest
from conftest import BIN, MW_HEIGHT, MW_TASK, MW_WIDTH, eval_metaworld_cli, train_cli


@pytest.mark.slow
def test_train_gf_vla_then_eval_in_our_metaworld_env(metaworld_dataset, tmp_path):
    output = train_cli(metaworld_dataset, tmp_path / "train", "gf_vla", 3, "--policy.transport_dim=16")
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
    info, _ = eval_metaworld_cli(checkpoint, tmp_path / "eval")
    assert info["overall"]["n_episodes"] == 2
    # the env's default 64 x 64 px against the data's 32 x 48: refused, both sizes named (the render check comes
    # before the policy's own shape check, which test_real_path tests, since it names the flags to pass)
    wrong = subprocess.run([str(BIN / "lerobot-eval"), f"--policy.path={checkpoint}", "--env.type=vla_ext_metaworld",
                            f"--env.task={MW_TASK}", "--env.episode_length=4", "--eval.n_episodes=1",
                            "--eval.batch_size=1", f"--output_dir={tmp_path / 'eval64'}"],
                           capture_output=True, text=True, timeout=600)  # fmt: skip
    assert wrong.returncode != 0
    expected = f"--env.observation_height=64 (data: {MW_HEIGHT}), --env.observation_width=64 (data: {MW_WIDTH})"
    assert expected in wrong.stderr, wrong.stderr[-2000:]
    # the data's camera (corner2) against another: refused at the first step, both named, in one line
    trained_on = next(s for s in json.loads((checkpoint / "policy_preprocessor.json").read_text())["steps"]
                      if s["registry_name"] == "lerobot_vla_ext_render_check")["config"]["trained_on"]  # fmt: skip
    assert trained_on == {"camera_name": "corner2", "image_height": MW_HEIGHT, "image_width": MW_WIDTH,
                          "fast_render": True}  # fmt: skip
    other = subprocess.run([str(BIN / "lerobot-eval"), f"--policy.path={checkpoint}", "--env.type=vla_ext_metaworld",
                            f"--env.task={MW_TASK}", f"--env.observation_height={MW_HEIGHT}",
                            f"--env.observation_width={MW_WIDTH}", "--env.camera_name=corner", "--env.episode_length=4",
                            "--eval.n_episodes=1", "--eval.batch_size=1", f"--output_dir={tmp_path / 'eval_corner'}"],
                           capture_output=True, text=True, timeout=600)  # fmt: skip
    assert other.returncode != 0
    last = other.stderr.strip().splitlines()[-1]
    assert "error: This env renders --env.camera_name=corner (data: corner2)" in last, other.stderr[-2000:]
    assert "Evaluate with --env.camera_name=corner2." in last
