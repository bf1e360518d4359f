"""Tokenizers for the pi family without the hub: the offline byte tokenizers and the tokenizer step by name.

"lerobot_vla_ext/byte-tokenizer" maps each UTF-8 byte to one token, plus <pad>, <eos>, <bos>, <unk>: 260
tokens, built in code, so a saved processor re-creates it anywhere without files or the hub.
"lerobot_vla_ext/byte-tokenizer-fast" is the same with 1,152 reserved tokens after the bytes (1,412 in all),
for pi0-FAST: LeRobot's pi0-FAST writes FAST action token t as text token `vocab_size - 1 - 128 - t` (the
last 128 skipped, as in PaliGemma's vocabulary), so a FAST vocabulary of up to 1,024 tokens lands in the
reserved range, never on a byte. `OfflineTokenizerProcessorStep` is LeRobot's TokenizerProcessorStep with one
of these; any other name is a hub tokenizer loaded by LeRobot's own step.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

from lerobot.processor import ProcessorStepRegistry, TokenizerProcessorStep
from transformers import PreTrainedTokenizerFast

from lerobot_vla_ext.checks import check_choice, reading_from_hub

PALIGEMMA_VOCAB_SIZE = 257_152


PALIGEMMA_TOKENIZER = "google/paligemma-3b-pt-224"


BYTE_TOKENIZER = "lerobot_vla_ext/byte-tokenizer"


def check_tokenizer_name(tokenizer_name: str, flag: str = "--policy.tokenizer_name") -> None:
    """Names under "lerobot_vla_ext/" are the project's offline tokenizers; any other name is a hub tokenizer."""
    if tokenizer_name.startswith("lerobot_vla_ext/"):
        check_choice(flag, tokenizer_name, OFFLINE_TOKENIZERS)


BYTE_TOKENIZER_FAST = "lerobot_vla_ext/byte-tokenizer-fast"
FAST_RESERVED_TOKENS = 1024 + 128  # the FAST vocabulary LeRobot's pi0-FAST default allows, and its 128 skipped


@cache
def _byte_tokenizer_object(reserved: int = 0, add_bos: bool = True, add_eos: bool = False) -> str:
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors

    specials = ["<pad>", "<eos>", "<bos>", "<unk>"]
    alphabet = sorted(pre_tokenizers.ByteLevel.alphabet())  # the 256 byte symbols
    placeholders = [f"<reserved_{i}>" for i in range(reserved)]
    vocab = {token: index for index, token in enumerate(specials + alphabet + placeholders)}
    tokenizer = Tokenizer(models.BPE(vocab=vocab, merges=[], unk_token="<unk>"))  # no merges: one token per byte
    tokenizer.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False)
    tokenizer.decoder = decoders.ByteLevel()
    template = " ".join(["<bos>"] * add_bos + ["$A"] + ["<eos>"] * add_eos)
    tokenizer.post_processor = processors.TemplateProcessing(
        single=template, special_tokens=[("<eos>", 1), ("<bos>", 2)]
    )
    return tokenizer.to_str()


def make_byte_tokenizer(reserved: int = 0, *, add_bos: bool = True, add_eos: bool = False) -> PreTrainedTokenizerFast:
    """The byte tokenizer (<pad>=0, <eos>=1, <bos>=2, <unk>=3, bytes 4..259, then `reserved` placeholder
    tokens). Encoding prepends <bos> (PaliGemma's prompt tokenization) and, with `add_eos`, appends <eos>
    (how LeRobot's pi0-FAST loads PaliGemma's tokenizer for its action tokens: add_bos False, add_eos True)."""
    from tokenizers import Tokenizer

    return PreTrainedTokenizerFast(
        tokenizer_object=Tokenizer.from_str(_byte_tokenizer_object(reserved, add_bos, add_eos)),
        pad_token="<pad>",
        eos_token="<eos>",
        bos_token="<bos>",
        unk_token="<unk>",
    )


OFFLINE_TOKENIZERS = {
    BYTE_TOKENIZER: make_byte_tokenizer,
    BYTE_TOKENIZER_FAST: lambda: make_byte_tokenizer(FAST_RESERVED_TOKENS),
}


def action_side_tokenizer(tokenizer_name: str):
    """The text tokenizer as LeRobot's pi0-FAST loads it for action tokens (`add_bos_token=False,
    add_eos_token=True`): ours in code, a hub tokenizer through transformers (no remote code)."""
    if tokenizer_name == BYTE_TOKENIZER_FAST:
        return make_byte_tokenizer(FAST_RESERVED_TOKENS, add_bos=False, add_eos=True)
    if tokenizer_name in OFFLINE_TOKENIZERS:
        raise ValueError(f"`{tokenizer_name}` has no room for FAST action tokens; use {BYTE_TOKENIZER_FAST!r}.")
    from transformers import AutoTokenizer

    with reading_from_hub(tokenizer_name, "--policy.text_tokenizer_name"):
        return AutoTokenizer.from_pretrained(tokenizer_name, add_eos_token=True, add_bos_token=False)


def tokenizer_vocab_size(tokenizer_name: str) -> int:
    """Embedding rows a model needs for `tokenizer_name` (PaliGemma's 257,152 for hub tokenizers)."""
    return len(OFFLINE_TOKENIZERS[tokenizer_name]()) if tokenizer_name in OFFLINE_TOKENIZERS else PALIGEMMA_VOCAB_SIZE


@ProcessorStepRegistry.register(name="lerobot_vla_ext_tokenizer")
@dataclass
class OfflineTokenizerProcessorStep(TokenizerProcessorStep):
    """LeRobot's TokenizerProcessorStep with a tokenizer the project builds in code (`OFFLINE_TOKENIZERS`).

    The saved config keeps `tokenizer_name`, so a saved pipeline rebuilds the same tokenizer offline.
    """

    tokenizer_name: str | None = BYTE_TOKENIZER

    def __post_init__(self):
        check_choice("tokenizer_name", self.tokenizer_name, OFFLINE_TOKENIZERS)
        self.tokenizer = OFFLINE_TOKENIZERS[self.tokenizer_name]()
        super().__post_init__()

    def get_config(self) -> dict:
        return {**super().get_config(), "tokenizer_name": self.tokenizer_name}

    def save_artifacts(self, save_directory) -> dict[str, str]:
        """Nothing to save: the name rebuilds the tokenizer in code (LeRobot 0.7 saves a hub tokenizer's files with
        the pipeline and points `tokenizer_name` at them; ours keeps its name)."""
        return {}


PAD_FALLBACKS = ("unk_token", "eos_token")


@ProcessorStepRegistry.register(name="lerobot_vla_ext_padded_tokenizer")
@dataclass
class PaddedTokenizerProcessorStep(TokenizerProcessorStep):
    """LeRobot's TokenizerProcessorStep (hub tokenizer) for a tokenizer that may lack a pad token (Llama-2's).

    The step pads to `max_length`; without a pad token transformers refuses. `pad_fallback` names the special
    token that pads instead: "unk_token" (default; Llama-2's <unk>, id 0) or "eos_token". Padded positions are
    masked out of attention (the mask is 0 there), so which id pads never reaches the model. Prismatic /
    CogACT add a new <PAD> token and grow the embedding instead; reusing an existing token keeps the hub
    checkpoint's embedding table as it is.
    """

    pad_fallback: str = "unk_token"

    def __post_init__(self):
        check_choice("pad_fallback", self.pad_fallback, PAD_FALLBACKS)
        super().__post_init__()
        tokenizer = self.input_tokenizer
        if tokenizer.pad_token is None:
            token = getattr(tokenizer, self.pad_fallback, None)
            if token is None:
                raise ValueError(f"Tokenizer {self.tokenizer_name!r} has neither a pad token nor a "
                                 f"{self.pad_fallback}; choose another `pad_fallback` of {PAD_FALLBACKS}.")  # fmt: skip
            tokenizer.pad_token = token

    def get_config(self) -> dict:
        return {**super().get_config(), "pad_fallback": self.pad_fallback}


def make_tokenizer_step(tokenizer_name: str, pad_fallback: str | None = None, **kwargs) -> TokenizerProcessorStep:
    """Our offline step for our tokenizer names; for any other name LeRobot's own step (hub), or, with
    `pad_fallback`, `PaddedTokenizerProcessorStep` (tokenizers without a pad token)."""
    if tokenizer_name in OFFLINE_TOKENIZERS:
        return OfflineTokenizerProcessorStep(tokenizer_name=tokenizer_name, **kwargs)
    with reading_from_hub(tokenizer_name, "--policy.tokenizer_name / --policy.text_tokenizer_name"):
        if pad_fallback is not None:
            return PaddedTokenizerProcessorStep(tokenizer_name=tokenizer_name, pad_fallback=pad_fallback, **kwargs)
        return TokenizerProcessorStep(tokenizer_name=tokenizer_name, **kwargs)


def make_llama_prompt_step(tokenizer_name: str, max_length: int) -> TokenizerProcessorStep:
    """The prompt tokenizer of the Llama-LM types (`mvp`, `vla_ext_oft`): right-padded to `max_length`, with
    <unk> as padding where the tokenizer has no pad token (Llama-2's; PaddedTokenizerProcessorStep)."""
    return make_tokenizer_step(tokenizer_name, pad_fallback="unk_token", max_length=max_length,
                               padding_side="right", padding="max_length")  # fmt: skip
