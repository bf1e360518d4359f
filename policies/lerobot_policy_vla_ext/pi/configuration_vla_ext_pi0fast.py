"""`vla_ext_pi0fast`: LeRobot's pi0-FAST with configurable backbone sizes and tokenizers that need no remote code.

With LeRobot's sizes (gemma_2b + SigLIP so400m, the PaliGemma tokenizer: the defaults) it builds the module
tree of `--policy.type=pi0_fast`, parameter names included, so `lerobot/pi0fast_base`-style checkpoints load
into it. Two things differ from LeRobot's type, both because LeRobot loads its tokenizers from the hub with
`trust_remote_code=True`:

- the FAST action tokenizer is read by our code (lerobot_vla_ext/backbones/fast_tokenizer.py: the FAST
  paper's DCT + rounding + BPE): Physical Intelligence's universal tokenizer (`physical-intelligence/fast`,
  the one `lerobot/pi0fast_base` was trained with) from its JSON files, never its Python, or one fitted on
  your dataset by `lerobot-vla-fast-tokenizer`; `action_tokenizer_name` is its folder or hub repo; the
  policy saves a copy in every checkpoint (`action_tokenizer/`) and a loaded checkpoint uses that copy;
- `text_tokenizer_name` may be "lerobot_vla_ext/byte-tokenizer-fast" (offline, 1,412 tokens with room for
  1,024 FAST tokens) instead of PaliGemma's; a hub name is loaded by transformers without remote code.
"""

from dataclasses import dataclass, field
from typing import ClassVar

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.policies.pi0_fast.configuration_pi0_fast import PI0FastConfig

from lerobot_vla_ext.backbones.pi_sizes import (
    GEMMA_VARIANTS,
    LEROBOT_GEMMA_VARIANTS,
    VISION_VARIANTS,
    GemmaConfig,
    gemma_config,
)
from lerobot_vla_ext.backbones.tokenizers import (
    BYTE_TOKENIZER_FAST,
    FAST_RESERVED_TOKENS,
    OFFLINE_TOKENIZERS,
    check_tokenizer_name,
)
from lerobot_vla_ext.checks import ConfigError, check_choice, check_number
from lerobot_vla_ext.schedules import ScheduleFields

PROMPT_STYLES = ("lerobot", "openpi")


@PreTrainedConfig.register_subclass("vla_ext_pi0fast")
@dataclass
class VLAExtPI0FastConfig(ScheduleFields, PI0FastConfig):
    # What the saved processors depend on (see VLAExtPI0Config.processor_fields).
    processor_fields: ClassVar[tuple[str, ...]] = (
        "text_tokenizer_name", "tokenizer_max_length", "action_tokenizer_name", "max_action_tokens",
        "fast_skip_tokens", "max_state_dim", "use_relative_actions", "relative_exclude_joints", "prompt_style",
    )  # fmt: skip

    # The token sequence around the prompt. "lerobot" (LeRobot 0.7.1's pi0-FAST): [BOS, "Task: <task>, State:
    # <bins>;\n", padding, BOS, "Action: ", FAST tokens, "|", EOS], the task as given. "openpi" (what
    # `lerobot/pi0fast_base` was trained with: openpi `src/openpi/models/tokenizer.py` `FASTTokenizer`): [BOS,
    # "Task: <task lower-cased>, State: <bins>;\n", "Action: ", FAST tokens, "|", EOS], one BOS and the postfix
    # right after the prompt, which the loss predicts from the prompt's last token on. Here the prompt is then
    # left-padded and its last token moved to the head of the action tokens, so that LeRobot's next-token loss
    # (over the action tokens) predicts "Action" from it; at inference the BOS LeRobot's sampler appends is left
    # out. Fine-tune `pi0fast_base` with "openpi".
    prompt_style: str = "lerobot"

    # The VLM size: None = that of LeRobot's `paligemma_variant` (gemma_2b / gemma_300m); or one of the
    # project's GEMMA_VARIANTS ("gemma_tiny", "gemma_small"; any width, 8 query heads).
    paligemma_size: str | None = None
    # SigLIP tower: "siglip_so400m" (LeRobot's) or "siglip_tiny" / "siglip_small" (8 px patches).
    vision_variant: str = "siglip_so400m"
    # The FAST tokenizer (required), a folder or hub repo id. Fine-tuning `lerobot/pi0fast_base`: Physical
    # Intelligence's universal tokenizer "physical-intelligence/fast" (openpi's; the paper config sets it), so each
    # action token means the DCT string the base learned; it loads from its JSON files, without its remote code.
    # Training from scratch (no pretrained action vocabulary): one fitted on your data by
    # `lerobot-vla-fast-tokenizer`, shorter sequences for your actions. LeRobot's default,
    # "lerobot/fast-action-tokenizer", is read the same way when it holds the same files.
    action_tokenizer_name: str | None = None
    # LeRobot checks that a decoded sequence starts with the PaliGemma tokens ["Action", ":"]; the offline byte
    # tokenizer spells "Action: " byte by byte, so the check is off by default here (the "Action: " prefix is
    # still removed before decoding, by LeRobot's code, token sequence by token sequence).
    validate_action_token_prefix: bool = False
    # ACTION: the FAST paper normalizes actions by their 1st / 99th quantiles to [-1, 1] before the DCT; the
    # tokenizer must be fitted with the same mode (its config records it; the universal one was fitted so).
    # STATE: quantiles as well, as openpi normalizes pi0-FAST's state: the prompt writes the state as one of
    # 256 bins of [-1, 1] (LeRobot's Pi0FastPrepareStateAndLanguageTokenizerProcessorStep), and under mean/std
    # about a third of the values would fall outside that range. LeRobot 0.7.1's PI0FastConfig sets MEAN_STD
    # for both (its comments say pi0-FAST uses quantiles).
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.QUANTILES,
            "ACTION": NormalizationMode.QUANTILES,
        }
    )

    def __post_init__(self):
        check_choice("--policy.prompt_style", self.prompt_style, PROMPT_STYLES)
        check_choice("--policy.paligemma_variant", self.paligemma_variant, LEROBOT_GEMMA_VARIANTS)
        if self.paligemma_size is not None:
            check_choice("--policy.paligemma_size", self.paligemma_size, GEMMA_VARIANTS)
        check_choice("--policy.vision_variant", self.vision_variant, VISION_VARIANTS)
        check_tokenizer_name(self.text_tokenizer_name)
        if self.text_tokenizer_name in OFFLINE_TOKENIZERS and self.text_tokenizer_name != BYTE_TOKENIZER_FAST:
            raise ConfigError(f"`--policy.text_tokenizer_name` {self.text_tokenizer_name!r} has no room for FAST "
                              f"action tokens; use {BYTE_TOKENIZER_FAST!r} or a hub tokenizer.")  # fmt: skip
        for name in ("chunk_size", "n_action_steps", "tokenizer_max_length", "max_state_dim", "max_action_dim",
                     "max_action_tokens", "max_decoding_steps"):  # fmt: skip
            check_number(f"--policy.{name}", getattr(self, name), 1, integer=True)
        check_number("--policy.fast_skip_tokens", self.fast_skip_tokens, 0, integer=True)
        if self.text_tokenizer_name == BYTE_TOKENIZER_FAST and self.fast_skip_tokens > FAST_RESERVED_TOKENS - 1:
            raise ConfigError(f"`--policy.fast_skip_tokens` {self.fast_skip_tokens} leaves no reserved token of "
                              f"{BYTE_TOKENIZER_FAST!r} ({FAST_RESERVED_TOKENS}) for FAST tokens.")  # fmt: skip
        check_number("--policy.temperature", self.temperature, 0)
        check_number("--policy.optimizer_grad_clip_norm (0 = no clipping)", self.optimizer_grad_clip_norm, 0)
        if len(self.image_resolution) != 2 or self.image_resolution[0] != self.image_resolution[1]:
            raise ConfigError(f"`--policy.image_resolution` must be square [n, n]. Got {self.image_resolution}.")
        self.check_schedule()
        super().__post_init__()  # PI0FastConfig's own

    @property
    def vlm_size(self) -> str:
        return self.paligemma_size or self.paligemma_variant

    @property
    def vlm_gemma(self) -> GemmaConfig:
        return gemma_config(self.vlm_size)

    def sizes_description(self) -> str:
        return f"{self.vlm_size}, {self.vision_variant}, tokenizer {self.text_tokenizer_name}"
