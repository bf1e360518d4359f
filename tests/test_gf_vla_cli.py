"""The real CLIs with gf_vla: lerobot-train (from scratch and from a pi0.5 checkpoint), then lerobot-eval."""

import json
import re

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


@pytest.mark.slow
def test_gf_vla_starts_from_a_pi05_checkpoint(metaworld_dataset, tmp_path):
    train_cli(metaworld_dataset, tmp_path / "pi05", "vla_ext_pi05", 1)
    base = tmp_path / "pi05" / "checkpoints" / "last" / "pretrained_model"
    output = train_cli(
        metaworld_dataset, tmp_path / "gf", "gf_vla", 1, "--policy.transport_dim=16", f"--policy.pretrained_path={base}"
    )
    found = re.search(r"Initialized (\d+) tensors new to the checkpoint: (.*)", output)
    assert found, output[-3000:]
    new = found.group(2).split(", ")
    assert int(found.group(1)) == len(new)
    assert len([key for key in new if not key.startswith("model.ema.")]) == 10  # GateFlow's and train_steps
    assert "model.gateflow.directions" in new and "model.ema.updates" in new  # Table 4's EMA starts fresh too
