"""The real CLIs with gf_vla: lerobot-train from scratch, then lerobot-eval (from pi0.5: test_real_path.py)."""

import json

import pytest
from conftest import eval_metaworld_cli, train_cli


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


