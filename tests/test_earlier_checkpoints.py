"""Checkpoints saved by 0.2.0 before the folder-per-family layout (tests/fixtures/checkpoints_0_2_0/README.md says
how they were made) load with today's code, every saved tensor where it belongs, and evaluate with lerobot-eval."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from conftest import eval_metaworld_cli, observation_frame
from safetensors.torch import load_file

SAVED = Path(__file__).parent / "fixtures" / "checkpoints_0_2_0"
FAMILIES = ["vla_ext_pi05", "gf_vla", "swol_pi0", "vla_ext_oft", "mvp"]  # pi/, gf_vla/, swol/, oft/, mvp/
MOVED = {"model.train_steps": "model.warmup.steps", "model.cognition": "model.cognition.embedding"}


@pytest.mark.parametrize("policy_type", FAMILIES)
def test_a_0_2_0_checkpoint_loads_every_tensor_and_its_processors(policy_type, metaworld_dataset):
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import make_policy, make_pre_post_processors
    from lerobot_policy_vla_ext._moved import MOVED as MODULES

    folder = SAVED / policy_type
    assert json.loads((folder / "config.json").read_text())["type"] == policy_type
    config = PreTrainedConfig.from_pretrained(folder)
    config.pretrained_path = folder
    policy = make_policy(config, ds_meta=metaworld_dataset.meta)
    assert type(policy).__module__.split(".")[1] == MODULES[f"modeling_{policy_type}"]  # from its family folder
    state = policy.state_dict()
    saved = load_file(folder / "model.safetensors")
    for name, tensor in saved.items():
        torch.testing.assert_close(state[MOVED.get(name, name)].cpu(), tensor, rtol=0, atol=0, msg=name)
    preprocessor, postprocessor = make_pre_post_processors(config, pretrained_path=str(folder))  # its saved JSON
    saved_steps = json.loads((folder / "policy_preprocessor.json").read_text())["steps"]
    assert len(preprocessor.steps) == len(saved_steps)
    batch = observation_frame(metaworld_dataset)
    policy.eval()
    actions = postprocessor(policy.select_action(preprocessor(batch)))
    assert actions.shape == (1, 4) and torch.isfinite(actions).all()


@pytest.mark.slow
@pytest.mark.parametrize("policy_type", FAMILIES)
def test_a_0_2_0_checkpoint_evaluates_with_lerobot_eval(policy_type, tmp_path):
    info, _ = eval_metaworld_cli(SAVED / policy_type, tmp_path / "eval")
    assert info["overall"]["n_episodes"] == 2
