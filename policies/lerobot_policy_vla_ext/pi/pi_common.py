"""What `vla_ext_pi0` and `vla_ext_pi05` (and their subclasses) share: construction and strict loading.

LeRobot's PI0Policy / PI05Policy `__init__` name their model class directly, so `ConfigurableSizesPolicy`
re-states it with the class as an attribute (`model_class`). Their `from_pretrained` prints, rather than
raises, when keys do not match, and returns a model without weights; here every checkpoint key must load,
and the only tensors allowed to be missing are those a subclass adds (`new_parameter_prefixes`, e.g.
GateFlow's or SWOL's predictor), which are logged as newly initialized.
"""

from __future__ import annotations

import logging
import re
from contextlib import contextmanager
from pathlib import Path
from typing import ClassVar

from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import OBS_STATE
from lerobot.utils.import_utils import require_package
from safetensors.torch import load_file
from torch import nn

from lerobot_vla_ext.adapters import PeftDefaults
from lerobot_vla_ext.build_notes import after_build, before_build
from lerobot_vla_ext.cards import CardMixin
from lerobot_vla_ext.checkpoints import checkpoint_config, reading_checkpoint
from lerobot_vla_ext.checks import check_finite_loss, check_training_dataset
from lerobot_vla_ext.observations import check_inference_batch

logger = logging.getLogger(__name__)


def memory_frames(config) -> dict[str, int]:
    """The input keys LeRobot's pi0.5 stacks past frames of at inference (its MEM memory), with their count."""
    keys = [*(config.image_features if getattr(config, "use_visual_memory", False) else ()),
            *([OBS_STATE] if getattr(config, "use_proprioceptive_memory", False) else [])]  # fmt: skip
    return dict.fromkeys(keys, getattr(config, "memory_frames", 1))


# torch's load_state_dict error, one per tensor: name, shape in the checkpoint, shape in the model built here
SIZE_MISMATCH = re.compile(
    r"size mismatch for ([\w.]+): copying a param with shape torch.Size\((\[[\d, ]*\])\) from checkpoint, "
    r"the shape in current model is torch.Size\((\[[\d, ]*\])\)"
)


def build_pi_backbone(model: nn.Module, config, rtc_processor, use_adarms: tuple[bool, bool]):
    """The first half of PI0Pytorch / PI05Pytorch.__init__ with configurable sizes: config, RTC processor,
    `paligemma_with_expert` (from `model.paligemma_with_expert_class`) and the action in/out projections.
    Returns the action expert's GemmaConfig (its width sizes the base's remaining layers)."""
    from lerobot_vla_ext.backbones.tokenizers import tokenizer_vocab_size

    nn.Module.__init__(model)
    model.config, model.rtc_processor = config, rtc_processor
    expert = config.expert_gemma
    model.paligemma_with_expert = model.paligemma_with_expert_class(
        config.vlm_gemma,
        expert,
        vision_variant=config.vision_variant,
        vocab_size=tokenizer_vocab_size(config.text_tokenizer_name),
        use_adarms=use_adarms,
        precision=config.dtype,
        image_size=config.image_resolution[0],
        freeze_vision_encoder=config.freeze_vision_encoder,
        train_expert_only=config.train_expert_only,
    )
    if hasattr(model, "fp32_joint_attention"):  # pi0.5's (LeRobot 0.7), passed down as PI05Pytorch.__init__ does
        model.paligemma_with_expert.fp32_joint_attention = model.fp32_joint_attention
    model.action_in_proj = nn.Linear(config.max_action_dim, expert.width)
    model.action_out_proj = nn.Linear(expert.width, config.max_action_dim)
    return expert


def finish_pi_model(model: nn.Module, config) -> None:
    """The end of PI0Pytorch / PI05Pytorch.__init__: the checkpointing flag and optional torch.compile."""
    import torch

    model.gradient_checkpointing_enabled = False
    if config.compile_model:
        model.sample_actions = torch.compile(model.sample_actions, mode=config.compile_mode)
        model.forward = torch.compile(model.forward, mode=config.compile_mode)


class _PatchEmbeddingNote(logging.Filter):
    """LeRobot's key fixer warns "Vision embedding key might need handling" for the patch embedding of every
    pi checkpoint, whose keys it then loads unchanged: a line per load that says nothing (the strict loader
    below refuses any key that does not fit)."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith("Vision embedding key might need handling")


@contextmanager
def _without_patch_embedding_notes():
    root, note = logging.getLogger(), _PatchEmbeddingNote()
    root.addFilter(note)
    try:
        yield
    finally:
        root.removeFilter(note)


def freeze_never_trained(policy) -> None:
    """`requires_grad_(False)` on what `policy.never_trained()` names (its docstring says why), logged once."""
    frozen = policy.never_trained()
    for _, module in frozen:
        module.requires_grad_(False)
    if frozen:
        logger.info("%s: not trained (no loss reaches them): %s", policy.name, ", ".join(name for name, _ in frozen))


class ConfigurableSizesPolicy(PeftDefaults, CardMixin):
    """Mixin placed before LeRobot's PI0Policy / PI05Policy in the bases."""

    model_class: ClassVar[type[nn.Module]]
    # FSDP2 wrap units (LeRobot 0.7's `--parallelism.dp_shard`): each VLM / expert layer pair (`JointLayer`, whose
    # forward is the joint step that reads both layers' weights; backbones/joint_layers.py) and the SigLIP tower's
    # encoder layers. A PiGemma decoder layer cannot be a unit of its own: the joint step never calls its forward.
    _fsdp_wrap_modules: ClassVar[list[str]] = ["JointLayer", "SiglipEncoderLayer"]
    # State-dict key prefixes of tensors a base checkpoint lacks; loading initializes them fresh.
    new_parameter_prefixes: ClassVar[tuple[str, ...]] = ()
    # Prefixes of tensors an earlier release saved that this one does not have (skipped with a warning).
    retired_prefixes: ClassVar[tuple[str, ...]] = ()
    retired_note: ClassVar[str] = ""
    # Keys an earlier release saved under another name: {old: new}, renamed on loading.
    renamed_keys: ClassVar[dict[str, str]] = {}

    def __init__(self, config, **kwargs):
        require_package("transformers", extra="pi")
        PreTrainedPolicy.__init__(self, config)  # LeRobot's __init__ would build its own model class
        self.tag_for_the_hub(config)
        before_build(config)
        check_training_dataset(config, kwargs.get("dataset_meta"))
        config.validate_features()
        self.config = config
        self.init_rtc_processor()
        self.model = self.build_model(config)
        freeze_never_trained(self)
        if config.gradient_checkpointing:
            self.model.gradient_checkpointing_enable()
        self.model.to(config.device)
        self.reset()
        after_build(config, self)

    def build_model(self, config) -> nn.Module:
        return self.model_class(config, rtc_processor=self.rtc_processor)

    def forward(self, batch, *args, **kwargs):
        """The base's training loss, stopped at the first non-finite value (`check_finite_loss`)."""
        loss, loss_dict = super().forward(batch, *args, **kwargs)
        check_finite_loss(self, loss_dict)
        return loss, loss_dict

    def reads_final_prefix_stream(self) -> bool:
        """Whether a loss of this type reads the prefix stream leaving the last VLM layer (SWOL at layer L)."""
        return False

    def never_trained(self) -> list[tuple[str, nn.Module]]:
        """The modules no loss of pi0 / pi0.5 reaches, frozen at build (`freeze_never_trained`): they decode no
        text (both lm_heads), and the flow loss reads the suffix only, so the prefix stream leaving the last VLM
        layer is discarded: that layer's attention output projection, post-attention norm and MLP, and the VLM's
        final norm (its q / k / v stay: the suffix attends to its keys and values). LeRobot's PI0 / PI05 have the
        same tensors without gradients; left trainable, they sit in the optimizer without state, which a sharded
        run's DCP optimizer resume refuses, and need DDP's unused-parameter search."""
        pwe = self.model.paligemma_with_expert
        language_model = pwe.paligemma.model.language_model
        last = len(language_model.layers) - 1
        unused = [("paligemma.lm_head", pwe.paligemma.lm_head), ("gemma_expert.lm_head", pwe.gemma_expert.lm_head),
                  ("language_model.norm", language_model.norm)]  # fmt: skip
        if not self.reads_final_prefix_stream():
            layer = language_model.layers[last]
            unused += [(f"language_model.layers.{last}.{name}", getattr(layer, name))
                       for name in ("post_attention_layernorm", "mlp")]  # fmt: skip
            unused.append((f"language_model.layers.{last}.self_attn.o_proj", layer.self_attn.o_proj))
        return unused

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *, config=None, **kwargs):
        """PreTrainedPolicy's loading (local folder or hub repo) with the strict `_load_as_safetensor` below.

        `pretrained_name_or_path` may hold a checkpoint of the base or of any of our subclasses; `config`
        (e.g. from `--policy.type=gf_vla --policy.pretrained_path=...`) decides what is built. Its processors,
        when not ours, are rebuilt by our types' `make_<type>_pre_post_processors_from_pretrained`
        (lerobot_vla_ext.checkpoints).
        """
        with reading_checkpoint(pretrained_name_or_path):
            return PreTrainedPolicy.from_pretrained.__func__(cls, pretrained_name_or_path, config=config, **kwargs)

    def predict_action_chunk(self, batch, **kwargs):
        """The base's, after `check_inference_batch` (select_action plans through here too)."""
        check_inference_batch(batch, self.config.input_features, self.config.type, memory_frames(self.config))
        return super().predict_action_chunk(batch, **kwargs)

    @classmethod
    def _load_as_safetensor(cls, model, model_file: str, map_location: str, strict: bool):
        state_dict = load_file(model_file, device=str(map_location) if map_location else "cpu")
        with _without_patch_embedding_notes():  # openpi / older LeRobot names
            state_dict = model._fix_pytorch_state_dict_keys(state_dict, model.config)
        state_dict = {key if key.startswith("model.") else f"model.{key}": value for key, value in state_dict.items()}
        state_dict = {cls.renamed_keys.get(key, key): value for key, value in state_dict.items()}
        retired = sorted(key for key in state_dict if cls.retired_prefixes and key.startswith(cls.retired_prefixes))
        if retired:  # tensors an earlier release of ours saved and this one no longer has
            logger.warning("%s: %d tensors of an earlier lerobot_policy_vla_ext are not read (%s...): %s", model_file,
                           len(retired), retired[0], cls.retired_note)  # fmt: skip
            state_dict = {key: value for key, value in state_dict.items() if key not in retired}
        try:
            missing, unexpected = model.load_state_dict(state_dict, strict=False)
        except RuntimeError as error:  # shapes differ: torch lists every tensor, hundreds of lines for a VLM
            mismatched = SIZE_MISMATCH.findall(str(error))
            if not mismatched:
                raise
            name, saved, built = mismatched[0]
            raise ValueError(
                f"Checkpoint {model_file} does not match `{cls.name}` ({model.config.sizes_description()}): "
                f"{len(mismatched)} tensors have other shapes, e.g. {name} {saved} in the checkpoint, {built} here. "
                "Give the sizes it was trained with (its config.json)."
            ) from None
        new = [key for key in missing if cls.new_parameter_prefixes and key.startswith(cls.new_parameter_prefixes)]
        saved = checkpoint_config(Path(model_file).parent) or {}
        if saved.get("type") == cls.name:  # a checkpoint of this very type: its own tensors must all be there
            new = []
        absent = sorted(set(missing) - set(new))
        if absent or unexpected:
            raise ValueError(
                f"Checkpoint {model_file} does not match `{cls.name}` ({model.config.sizes_description()}): "
                f"{len(absent)} missing keys {absent[:5]}, {len(unexpected)} unexpected keys {sorted(unexpected)[:5]}."
            )
        if new:
            logger.info("Initialized %d tensors new to the checkpoint: %s", len(new), ", ".join(sorted(new)))
        return model
