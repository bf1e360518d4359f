"""What a user sees when one of our policies is built: its size and device, and a warning before a paper-size
model is built on a CPU (building one takes minutes and a training step far longer), naming the CPU preset."""

from __future__ import annotations

import logging

from torch import nn

logger = logging.getLogger(__name__)

CPU_PRESETS = {
    "gf_vla": "gf_vla_tiny_cpu.json", "vla_ext_pi05": "vla_ext_pi05_tiny_cpu.json",
    "vla_ext_pi0": "vla_ext_pi0_tiny_cpu.json", "vla_ext_pi0fast": "vla_ext_pi0fast_tiny_cpu.json",
    "swol_pi0": "swol_pi0_tiny_cpu.json", "swol_pi05": "swol_pi05_tiny_cpu.json",
    "swol_pi0fast": "swol_pi0fast_tiny_cpu.json", "vla_ext_oft": "vla_ext_oft_tiny_cpu.json",
    "swol_oft": "swol_oft_tiny_cpu.json", "mvp": "mvp_memory_cue_cpu.json",
}  # fmt: skip


def paper_size(config) -> str | None:
    """A description of `config`'s size when it is a multi-billion-parameter one, else None."""
    if hasattr(config, "vlm_size"):  # the pi family (pi0, pi0.5, pi0-FAST)
        return "PaliGemma gemma_2b (about 3 B parameters)" if config.vlm_size == "gemma_2b" else None
    language_model = getattr(config, "language_model", None)
    if language_model is None:
        return None
    from lerobot_vla_ext.backbones.mvp_encoders import LM_PRESETS

    if language_model in LM_PRESETS:
        return None
    saved = getattr(config, "backbone_configs", {}).get(language_model, {})
    width, depth = saved.get("hidden_size"), saved.get("num_hidden_layers")
    if width and depth and 12 * depth * width**2 < 1e9:  # a small LM from a local folder
        return None
    return f"the language model {language_model} (Llama-2-7B: about 7 B parameters)"


def before_build(config) -> None:
    """Warn when a paper-size model is about to be built for a CPU."""
    size = paper_size(config)
    if size is not None and str(config.device).startswith("cpu"):
        preset = CPU_PRESETS.get(config.type)
        logger.warning(
            "%s: building %s on the CPU takes minutes, and a training step far longer. For a CPU use the preset "
            "--config_path=$(lerobot-vla-configs %s), or smaller sizes (docs/gf_vla.md, docs/mvp.md).",
            config.type, size, preset,
        )  # fmt: skip


def after_build(config, model: nn.Module) -> None:
    """Log the parameter count and device of the policy just built."""
    total = sum(p.numel() for p in model.parameters())
    logger.info("%s: %s parameters (%.2f B) on %s", config.type, f"{total:,}", total / 1e9, config.device)
