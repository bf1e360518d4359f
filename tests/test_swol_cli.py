"""The real CLIs with SWOL types: lerobot-train on made data (two-frame observations), then lerobot-eval."""

import json

import pytest
from conftest import eval_metaworld_cli, train_cli


@pytest.mark.slow
@pytest.mark.parametrize("base", ["pi0", "pi05"])
def test_train_swol_then_eval_in_our_metaworld_env(metaworld_dataset, tmp_path, base):
    flags = ["--policy.swol_target_layer=1"] + (["--policy.discrete_state_input=true"] if base == "pi05" else [])
    output = train_cli(metaworld_dataset, tmp_path / "train", f"swol_{base}", 3, *flags)
    assert "swol_loss:" in output and "base_loss:" in output  # both terms reach lerobot-train's log
    checkpoint = tmp_path / "train" / "checkpoints" / "last" / "pretrained_model"
    config = json.loads((checkpoint / "config.json").read_text())
    assert config["type"] == f"swol_{base}" and config["swol_target_layer"] == 1
    steps = [s["registry_name"] for s in json.loads((checkpoint / "policy_preprocessor.json").read_text())["steps"]]
    assert "lerobot_vla_ext_swol_split_future" in steps
    assert ("lerobot_vla_ext_swol_future_prompt" in steps) == (base == "pi05")
    info, _ = eval_metaworld_cli(checkpoint, tmp_path / "eval")
    assert info["overall"]["n_episodes"] == 2
