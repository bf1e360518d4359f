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
    # the env's default 64 x 64 px against the checkpoint's 32 x 48: refused, both shapes named
    wrong = subprocess.run([str(BIN / "lerobot-eval"), f"--policy.path={checkpoint}", "--env.type=vla_ext_metaworld",
                            f"--env.task={MW_TASK}", "--env.episode_length=4", "--eval.n_episodes=1",
                            "--eval.batch_size=1", f"--output_dir={tmp_path / 'eval64'}"],
                           capture_output=True, text=True, timeout=600)  # fmt: skip
    assert wrong.returncode != 0
    expected = f"is (3, 64, 64) from the env, (3, {MW_HEIGHT}, {MW_WIDTH}) in training"
    assert expected in wrong.stderr, wrong.stderr[-2000:]
