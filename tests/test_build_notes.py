"""A paper-size model about to be built on a CPU is announced with the CPU preset to use instead; every build
logs its parameter count and device."""

from __future__ import annotations

import logging

import pytest
from conftest import make_pi_config
from torch import nn

from lerobot_vla_ext.build_notes import CPU_PRESETS, after_build, before_build


@pytest.mark.parametrize(
    ("policy_type", "options", "warned"),
    [
        ("gf_vla", {}, True),  # LeRobot's pi0.5 size (gemma_2b + gemma_300m)
        ("gf_vla", {"paligemma_size": "gemma_tiny", "action_expert_size": "gemma_tiny_expert"}, False),
        ("mvp", {}, True),  # Llama-2-7B
        ("mvp", {"language_model": "llama_tiny", "vision_backbones": ["cnn_tiny"]}, False),
        ("vla_ext_oft", {}, True),
    ],
)
def test_a_paper_size_build_on_a_cpu_names_the_preset(policy_type, options, warned, caplog):
    import lerobot_policy_vla_ext  # noqa: F401
    from lerobot.policies.factory import make_policy_config

    config = make_policy_config(policy_type, device="cpu", **options)
    with caplog.at_level(logging.WARNING):
        before_build(config)
    assert (f"--config_path=$(lerobot-vla-configs {CPU_PRESETS[policy_type]})" in caplog.text) == warned


def test_every_type_has_a_cpu_preset_that_ships():
    from lerobot_vla_ext.tools.train_configs import config_path

    for name in CPU_PRESETS.values():
        assert config_path(name).is_file(), name


def test_the_build_logs_its_size_and_device(caplog):
    config = make_pi_config("gf_vla")
    with caplog.at_level(logging.INFO):
        after_build(config, nn.Linear(1000, 1000))
    assert "gf_vla: 1,001,000 parameters (0.00 B) on cpu" in caplog.text


def test_loading_our_checkpoint_prints_no_patch_embedding_notes(tmp_path, caplog):
    """LeRobot's key fixer warns about the patch embedding of every pi checkpoint; our loader drops that line
    (and only it: a key that does not fit is still refused by the strict loader)."""
    from lerobot_policy_vla_ext.pi.modeling_vla_ext_pi05 import VLAExtPI05Policy

    VLAExtPI05Policy(make_pi_config("vla_ext_pi05")).save_pretrained(tmp_path)
    with caplog.at_level(logging.WARNING):
        VLAExtPI05Policy.from_pretrained(tmp_path)
        logging.warning("Vision embedding key might need handling: elsewhere")  # outside the loader: kept
    assert caplog.text.count("Vision embedding key might need handling") == 1
