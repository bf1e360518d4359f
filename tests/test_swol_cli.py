"""The real CLIs with SWOL types: lerobot-train on made data (two-frame observations), then lerobot-eval."""

import json

import pytest
from conftest import BIN, MW_HEIGHT, MW_TASK, MW_WIDTH, run_cli, train_cli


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
    assert json.loads((tmp_path / "eval" / "eval_info.json").read_text())["overall"]["n_episodes"] == 2
