"""`vla_ext_pi0fast`: LeRobot's PI0Fast model and policy with configurable sizes and offline tokenizers.

Only construction and tokenizer loading differ from LeRobot (configuration_vla_ext_pi0fast.py says why):
`PI0FastPytorch.__init__` names its PaliGemma class and Gemma variant directly and `PI0FastPolicy.__init__`
loads both tokenizers from the hub with remote code, so both are re-stated. Training (next-token
cross-entropy on "Action: <FAST tokens>|"), autoregressive decoding with the KV cache and detokenization are
LeRobot's. One LeRobot detail is corrected: its `predict_action_chunk` decodes the tokens as a chunk of
`n_action_steps` actions, while they encode `chunk_size` (the processor tokenizes the whole chunk); here
they are decoded as `chunk_size` actions and `select_action` executes the first `n_action_steps`, as in
pi0 / pi0.5. Loading is strict (pi_common.py).
"""


from pathlib import Path
from typing import ClassVar

import torch
from lerobot.policies.pi0_fast.modeling_pi0_fast import PI0FastPolicy, PI0FastPytorch
from torch import nn

from lerobot_vla_ext.backbones.fast_tokenizer import load_action_tokenizer
from lerobot_vla_ext.backbones.pi_sizes import ConfigurablePI0FastPaliGemma
from lerobot_vla_ext.backbones.tokenizers import (
    BYTE_TOKENIZER_FAST,
    FAST_RESERVED_TOKENS,
    action_side_tokenizer,
    tokenizer_vocab_size,
)
from lerobot_vla_ext.checks import ConfigError

from .configuration_vla_ext_pi0fast import VLAExtPI0FastConfig
from .pi_common import ConfigurableSizesPolicy

ACTION_TOKENIZER_DIR = "action_tokenizer"  # the FAST tokenizer's copy inside a saved checkpoint


def check_fast_vocabulary_fits(config: VLAExtPI0FastConfig, fast_tokens: int) -> None:
    """LeRobot writes FAST token t as text token `vocab - 1 - fast_skip_tokens - t`: with the offline byte
    tokenizer every t must land in its reserved range, or action tokens would be read as bytes ("|" ends the
    action). A hub text tokenizer's layout is its own (PaliGemma's: openpi writes 2,048 FAST tokens there)."""
    if config.text_tokenizer_name != BYTE_TOKENIZER_FAST:
        return
    room = FAST_RESERVED_TOKENS - config.fast_skip_tokens
    if fast_tokens > room:
        raise ConfigError(
            f"The FAST tokenizer `--policy.action_tokenizer_name` {config.action_tokenizer_name} has {fast_tokens} "
            f"tokens, but `--policy.text_tokenizer_name` {BYTE_TOKENIZER_FAST!r} has room for {room} after "
            f"`--policy.fast_skip_tokens` {config.fast_skip_tokens}: fit one with --vocab_size<={room} or use the "
            f"PaliGemma tokenizer (google/paligemma-3b-pt-224)."
        )


class VLAExtPI0FastPytorch(PI0FastPytorch):
    """PI0FastPytorch with sizes from the config (`paligemma_size`, `vision_variant`, `text_tokenizer_name`);
    the attributes set here are exactly those of `PI0FastPytorch.__init__`."""

    paligemma_class: ClassVar[type[ConfigurablePI0FastPaliGemma]] = ConfigurablePI0FastPaliGemma

    def __init__(self, config: VLAExtPI0FastConfig, rtc_processor=None, paligemma_tokenizer=None):
        nn.Module.__init__(self)
        self.config, self.rtc_processor, self._paligemma_tokenizer = config, rtc_processor, paligemma_tokenizer
        self.paligemma_with_expert = self.paligemma_class(
            config.vlm_gemma,
            vision_variant=config.vision_variant,
            vocab_size=tokenizer_vocab_size(config.text_tokenizer_name),
            use_adarms=(False, True),
            precision=config.dtype,
            image_size=config.image_resolution[0],
        )
        self.gradient_checkpointing_enabled = False
        if config.compile_model:
            torch.set_float32_matmul_precision("high")
            self.sample_actions_fast = torch.compile(self.sample_actions_fast, mode=config.compile_mode)
            self.forward = torch.compile(self.forward, mode=config.compile_mode)

    def embed_prefix_fast(self, images, img_masks, tokens, masks, fast_action_tokens=None, fast_action_masks=None):
        """LeRobot's; under `prompt_style="openpi"` without the BOS LeRobot's samplers append to the prompt before
        decoding (openpi's prompt is followed by "Action: " directly), so the first token is decoded from the
        prompt's last one, as training predicts it (configuration_vla_ext_pi0fast.py)."""
        if self.config.prompt_style == "openpi" and fast_action_tokens is None:
            bos = self._require_paligemma_tokenizer().bos_token_id
            if tokens.shape[1] > 1 and bool((tokens[:, -1] == bos).all()):
                tokens, masks = tokens[:, :-1], masks[:, :-1]
        return super().embed_prefix_fast(images, img_masks, tokens, masks, fast_action_tokens, fast_action_masks)


class VLAExtPI0FastPolicy(ConfigurableSizesPolicy, PI0FastPolicy):
    """LeRobot's PI0FastPolicy around `model_class`, with our FAST tokenizer and an offline text tokenizer."""

    config_class = VLAExtPI0FastConfig
    name = "vla_ext_pi0fast"
    model_class: ClassVar[type[PI0FastPytorch]] = VLAExtPI0FastPytorch
    # FSDP2 wrap units: pi0-FAST has no action expert, so its PaliGemma decoder layers run their own forward and
    # are units themselves (one PiGemma model: one `_PiGemmaDecoderLayerBase` class), beside the SigLIP layers.
    _fsdp_wrap_modules: ClassVar[list[str]] = ["_PiGemmaDecoderLayerBase", "SiglipEncoderLayer"]

    def never_trained(self) -> list:
        """None: pi0-FAST decodes its action tokens through the lm_head, from the last layer's output."""
        return []

    def adapter_targets(self) -> str:
        """`--peft` default (LeRobot's PI0Fast has none): adapters on the language model's attention and MLP
        projections, as openpi's pi0-FAST LoRA configs (`gemma_2b_lora`: attention and FFN); there is no expert,
        so the LM is what decodes the action tokens. SigLIP and the embeddings stay frozen."""
        language_model = r"model\.paligemma_with_expert\.paligemma\.model\.language_model"
        return rf"{language_model}\.layers\.\d+\.(self_attn\.[qkvo]_proj|mlp\.(gate|up|down)_proj)"

    def __init__(self, config: VLAExtPI0FastConfig, **kwargs):
        super().__init__(config, **kwargs)

    def build_model(self, config: VLAExtPI0FastConfig) -> nn.Module:
        """The tokenizers LeRobot's __init__ loads (`action_tokenizer`, `_paligemma_tokenizer`), then the model."""
        self.action_tokenizer = load_action_tokenizer(config.action_tokenizer_name)
        fitted = self.action_tokenizer.time_horizon
        if fitted is not None and fitted != config.chunk_size:
            raise ConfigError(
                f"The FAST tokenizer {config.action_tokenizer_name} was fitted on chunks of {fitted} actions, but "
                f"`--policy.chunk_size` is {config.chunk_size}: refit it with --chunk_size={config.chunk_size}."
            )
        action = config.output_features.get("action")
        dims = self.action_tokenizer.action_dim
        if dims is not None and action is not None and dims != action.shape[0]:
            raise ConfigError(
                f"The FAST tokenizer {config.action_tokenizer_name} was fitted on {dims}-D actions, but the dataset's "
                f"actions are {action.shape[0]}-D: refit it on this dataset (lerobot-vla-fast-tokenizer)."
            )
        mode = config.normalization_mapping["ACTION"]
        mode = getattr(mode, "value", mode)
        if self.action_tokenizer.normalization not in (None, mode):
            raise ConfigError(
                f"The FAST tokenizer {config.action_tokenizer_name} was fitted on {self.action_tokenizer.normalization}"
                f"-normalized actions, but the policy normalizes actions with {mode}: refit it with "
                f"--normalization={mode}."
            )
        check_fast_vocabulary_fits(config, len(self.action_tokenizer.bpe_tokenizer))
        self._paligemma_tokenizer = action_side_tokenizer(config.text_tokenizer_name)
        return self.model_class(config, rtc_processor=self.rtc_processor, paligemma_tokenizer=self._paligemma_tokenizer)

    def detokenize_actions(self, tokens: torch.Tensor, action_horizon: int, action_dim: int) -> torch.Tensor:
        """LeRobot's detokenization with the horizon the tokens encode (`chunk_size`, module docstring)."""
        return super().detokenize_actions(tokens, self.config.chunk_size, action_dim)

    def _save_pretrained(self, save_directory: Path) -> None:
        """LeRobot's files, plus the FAST tokenizer (`action_tokenizer/`) so the checkpoint carries what decodes
        its actions wherever it goes (another machine, the hub)."""
        from lerobot.distributed import is_main_process

        super()._save_pretrained(save_directory)  # every rank (a sharded save gathers), the main process writes
        if is_main_process():
            self.action_tokenizer.save_pretrained(Path(save_directory) / ACTION_TOKENIZER_DIR)

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *, config=None, **kwargs):
        """A checkpoint's own FAST tokenizer copy replaces `action_tokenizer_name` when it has one."""
        from lerobot.configs import PreTrainedConfig

        from lerobot_vla_ext.cli import resolve_checkpoint

        folder = resolve_checkpoint(str(pretrained_name_or_path), "--policy.pretrained_path", kwargs.get("revision"))
        if config is None:
            config = PreTrainedConfig.from_pretrained(folder)
        if (folder / ACTION_TOKENIZER_DIR).is_dir():
            config.action_tokenizer_name = str(folder / ACTION_TOKENIZER_DIR)
        return super().from_pretrained(folder, config=config, **kwargs)
