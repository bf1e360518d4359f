"""Hub-shaped fixtures: local folders laid out as the real hub artifacts, at tiny sizes, made offline.

`pi_base_checkpoint(folder, "pi0" | "pi05", dataset)` is a `lerobot/pi0_base`- / `lerobot/pi05_base`-shaped
checkpoint: the file names LeRobot writes (config.json, model.safetensors, policy_preprocessor.json,
policy_postprocessor.json and their state files), the config written by LeRobot's own `PI0Config` /
`PI05Config` (`"type": "pi0"` / `"pi05"`), the processors built and saved by LeRobot's own
`make_pi0_pre_post_processors` / `make_pi05_pre_post_processors` (tokenizer name
"google/paligemma-3b-pt-224" recorded, as on the hub), and weights under LeRobot's parameter names.

What differs from the real artifact, and why that cannot hide a bug:
- The weights are tiny (gemma_tiny + gemma_tiny_expert + siglip_tiny, 32 px), while the config says what
  LeRobot's config always says (`paligemma_variant` gemma_2b, `action_expert_variant` gemma_300m, 224 px):
  LeRobot's config cannot hold other sizes. Our types never build from the checkpoint's config (the user's
  `--policy.type` config decides the sizes) and load its weights strictly by name, so every parameter name
  and shape our code reads is real; only the numbers of layers and widths are smaller.
- The tokenizer LeRobot's factory loads while saving the processors is our offline byte tokenizer (the hub
  is unreachable): the saved JSON records only the name, so the files are byte for byte what LeRobot writes.
- The real pi0_base / pi05_base hold normalization stats of their pretraining mix; these hold the test
  dataset's. lerobot-train replaces them by the training dataset's in both cases.
"""

from __future__ import annotations

import json
from pathlib import Path
from unittest import mock

import torch
from safetensors.torch import save_model
from torch import nn

PI_TINY_SIZES = dict(
    paligemma_size="gemma_tiny",
    action_expert_size="gemma_tiny_expert",
    vision_variant="siglip_tiny",
    text_tokenizer_name="lerobot_vla_ext/byte-tokenizer",
    image_resolution=(32, 32),
    dtype=torch.float32,
    tokenizer_max_length=64,
    chunk_size=5,
    n_action_steps=5,
    device="cpu",
)  # the sizes of conftest.PI_TINY_FLAGS


class _OfflineAutoTokenizer:
    """What LeRobot's TokenizerProcessorStep calls to load "google/paligemma-3b-pt-224": the byte tokenizer."""

    @staticmethod
    def from_pretrained(name, *args, **kwargs):
        from lerobot_vla_ext.backbones.tokenizers import make_byte_tokenizer

        return make_byte_tokenizer()


# pi0-FAST has no action expert, needs the byte tokenizer with room for FAST tokens, and keeps its chunk size
PI0FAST_TINY_SIZES = {k: v for k, v in PI_TINY_SIZES.items()
                      if k not in ("action_expert_size", "chunk_size", "n_action_steps")} | dict(
    text_tokenizer_name="lerobot_vla_ext/byte-tokenizer-fast")  # fmt: skip


def pi_base_checkpoint(folder: Path, kind: str, dataset, fast_tokenizer: Path | None = None) -> Path:
    """A `lerobot/{kind}_base`-shaped checkpoint for `dataset`'s features (module docstring); kind "pi0fast"
    (`lerobot/pi0fast_base`) needs `fast_tokenizer`, the universal tokenizer's folder (universal_fast_tokenizer),
    which LeRobot's processor factory is handed where it would load the hub's with remote code."""
    import lerobot_policy_vla_ext  # noqa: F401
    from lerobot.configs import FeatureType
    from lerobot.policies.factory import make_policy_config
    from lerobot.utils.feature_utils import dataset_to_policy_features

    sizes = PI_TINY_SIZES
    if kind == "pi0":
        from lerobot.policies.pi0.configuration_pi0 import PI0Config as LeRobotConfig
        from lerobot.policies.pi0.processor_pi0 import make_pi0_pre_post_processors as lerobot_processors
    elif kind == "pi0fast":
        from lerobot.policies.pi0_fast.configuration_pi0_fast import PI0FastConfig as LeRobotConfig
        from lerobot.policies.pi0_fast.processor_pi0_fast import (
            make_pi0_fast_pre_post_processors as lerobot_processors,
        )

        sizes = {**PI0FAST_TINY_SIZES, "action_tokenizer_name": str(fast_tokenizer)}
    else:
        from lerobot.policies.pi05.configuration_pi05 import PI05Config as LeRobotConfig
        from lerobot.policies.pi05.processor_pi05 import make_pi05_pre_post_processors as lerobot_processors
    features = dataset_to_policy_features(dataset.meta.features)
    split = dict(
        input_features={k: f for k, f in features.items() if f.type is not FeatureType.ACTION},
        output_features={k: f for k, f in features.items() if f.type is FeatureType.ACTION},
    )
    ours = make_policy_config(f"vla_ext_{kind}", **sizes, **split)
    from lerobot.policies.factory import get_policy_class

    policy = get_policy_class(ours.type)(ours)
    folder.mkdir(parents=True)
    save_model(policy, str(folder / "model.safetensors"))  # as PreTrainedPolicy._save_pretrained does
    config = LeRobotConfig(**split, device="cpu")
    config._save_pretrained(folder)
    universal = policy.action_tokenizer if kind == "pi0fast" else None
    with (
        mock.patch("lerobot.processor.tokenizer_processor.AutoTokenizer", _OfflineAutoTokenizer),
        mock.patch("lerobot.processor.tokenizer_processor.AutoProcessor.from_pretrained", lambda *_, **__: universal),
    ):
        preprocessor, postprocessor = lerobot_processors(config, dataset_stats=dataset.meta.stats)
    # The hub's pi bases predate LeRobot 0.7's processor artifacts: their JSON names the tokenizers
    # ("google/paligemma-3b-pt-224", the FAST one) instead of holding copies of them beside it.
    with (
        mock.patch("lerobot.processor.tokenizer_processor.TokenizerProcessorStep.save_artifacts", lambda *_: {}),
        mock.patch("lerobot.processor.tokenizer_processor.ActionTokenizerProcessorStep.save_artifacts", lambda *_: {}),
    ):
        preprocessor.save_pretrained(folder)
    postprocessor.save_pretrained(folder)
    assert json.loads((folder / "config.json").read_text())["type"] == config.type  # "pi0", "pi05", "pi0_fast"
    return folder


def pi_ext_checkpoint(folder: Path, kind: str, dataset) -> Path:
    """A checkpoint of our own `vla_ext_{kind}` (tiny sizes) for `dataset`: what `lerobot-train --policy.type=
    vla_ext_{kind}` saves as `pretrained_model` (config.json, model.safetensors, our processors with the
    dataset's statistics)."""
    import lerobot_policy_vla_ext  # noqa: F401
    from lerobot.configs import FeatureType
    from lerobot.policies.factory import get_policy_class, make_policy_config, make_pre_post_processors
    from lerobot.utils.feature_utils import dataset_to_policy_features

    features = dataset_to_policy_features(dataset.meta.features)
    config = make_policy_config(
        f"vla_ext_{kind}", **PI_TINY_SIZES,
        input_features={k: f for k, f in features.items() if f.type is not FeatureType.ACTION},
        output_features={k: f for k, f in features.items() if f.type is FeatureType.ACTION},
    )  # fmt: skip
    get_policy_class(config.type)(config).save_pretrained(folder)
    for pipeline in make_pre_post_processors(config, dataset_stats=dataset.meta.stats):
        pipeline.save_pretrained(folder)
    return folder


# --- MVP's paper backbones: facebook/dinov2-with-registers-large, google/siglip-so400m-patch14-224,
# meta-llama/Llama-2-7b-hf, at tiny widths and depths. Same model classes and `model_type`s, same file names
# (config.json, model.safetensors; tokenizer.json, tokenizer_config.json, special_tokens_map.json), the real
# image sizes and patch sizes (518 / 14, 224 / 14), DINOv2's 4 registers, SigLIP as the dual SiglipModel with
# its text tower, Llama saved as LlamaForCausalLM (its `model.` prefix and lm_head) with a tokenizer that has
# <unk>, <s>, </s> and no pad token. Differences: widths and depths (shapes our code derives from the
# config, so no code path changes), no image-processor files (our encoder normalizes pixels itself, by
# model type), and a character vocabulary without merges instead of Llama's 32,000 BPE pieces (transformers' own
# LlamaTokenizer, Metaspace and all; the special tokens' ids 0 / 1 / 2 are Llama's).
def dinov2_with_registers(folder: Path) -> Path:
    from transformers import Dinov2WithRegistersConfig, Dinov2WithRegistersModel

    config = Dinov2WithRegistersConfig(
        hidden_size=32, num_hidden_layers=2, num_attention_heads=2, intermediate_size=64, patch_size=14,
        image_size=518, num_register_tokens=4,
    )  # fmt: skip
    Dinov2WithRegistersModel(config).save_pretrained(folder)
    return folder


def siglip(folder: Path) -> Path:
    from transformers import SiglipConfig, SiglipModel

    config = SiglipConfig(
        text_config=dict(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64,
                         vocab_size=128, max_position_embeddings=16),
        vision_config=dict(hidden_size=48, num_hidden_layers=2, num_attention_heads=2, intermediate_size=64,
                           patch_size=14, image_size=224),
    )  # fmt: skip
    SiglipModel(config).save_pretrained(folder)
    return folder


def llama(folder: Path) -> Path:
    import string

    from transformers import LlamaConfig, LlamaForCausalLM, LlamaTokenizer

    characters = string.ascii_lowercase + string.digits + string.punctuation
    vocab = {"<unk>": 0, "<s>": 1, "</s>": 2, "\u2581": 3, **{c: i + 4 for i, c in enumerate(characters)}}
    tokenizer = LlamaTokenizer(vocab=vocab, merges=[], add_bos_token=True)  # Llama's BPE + Metaspace, no merges
    assert tokenizer.pad_token is None
    tokenizer.save_pretrained(folder)
    config = LlamaConfig(hidden_size=32, num_hidden_layers=1, num_attention_heads=4, num_key_value_heads=4,
                         intermediate_size=64, vocab_size=len(vocab), max_position_embeddings=2048)  # fmt: skip
    LlamaForCausalLM(config).save_pretrained(folder)
    return folder


def in_hub_cache(folder: Path, cache: Path, repo_id: str, repo_type: str = "model") -> Path:
    """`folder`'s files placed in a hub cache (HF_HUB_CACHE layout: `<type>s--owner--name/refs/main` naming a
    commit, `snapshots/<commit>/<files>`), as `snapshot_download(repo_id)` leaves them; with HF_HUB_OFFLINE=1,
    huggingface_hub then serves `repo_id` from there. Returns the snapshot folder."""
    import hashlib
    import shutil

    repo = cache / f"{repo_type}s--{repo_id.replace('/', '--')}"
    commit = hashlib.sha1(repo_id.encode()).hexdigest()
    snapshot = repo / "snapshots" / commit
    shutil.copytree(folder, snapshot)
    (repo / "refs").mkdir(parents=True)
    (repo / "refs" / "main").write_text(commit)
    return snapshot


# --- Physical Intelligence's universal FAST tokenizer (`physical-intelligence/fast`, what openpi and LeRobot's
# pi0-FAST load). The hub folder: processor_config.json (the keys and `auto_map` of the hub's file),
# tokenizer.json (a ByteLevel BPE model trained with `tokenizers`' BpeTrainer over an initial alphabet of
# chr(0) .. chr(range), as that processor's `fit` does), tokenizer_config.json and special_tokens_map.json
# (transformers' PreTrainedTokenizerFast files), and processing_action_tokenizer.py, the remote code, here a
# file that raises if anything runs it. Differences: a tiny vocabulary fitted on `chunks` (the hub's has 2,048
# tokens and min_token -354, fitted on a large robot-data mix), and the README.
def universal_fast_tokenizer(folder: Path, chunks, vocab_size: int = 300, scale: float = 10.0) -> Path:
    import numpy as np
    from scipy.fft import dct
    from tokenizers import ByteLevelBPETokenizer, trainers
    from transformers import PreTrainedTokenizerFast

    coefficients = np.around(dct(np.asarray(chunks, np.float64), axis=1, norm="ortho") * scale).astype(int)
    flat = coefficients.reshape(len(coefficients), -1)
    low, high = int(flat.min()), int(flat.max())
    bpe = ByteLevelBPETokenizer()
    alphabet = [chr(i) for i in range(high - low + 1)]
    trainer = trainers.BpeTrainer(vocab_size=vocab_size, min_frequency=2, show_progress=False, special_tokens=[],
                                  initial_alphabet=alphabet, max_token_length=10000)  # fmt: skip
    bpe._tokenizer.train_from_iterator(("".join(map(chr, row - low)) for row in flat), trainer=trainer)
    PreTrainedTokenizerFast(tokenizer_object=bpe, clean_up_tokenization_spaces=False).save_pretrained(folder)
    if not (folder / "special_tokens_map.json").exists():  # on the hub; transformers 5 no longer writes it
        (folder / "special_tokens_map.json").write_text("{}\n")
    config = {"action_dim": None, "auto_map": {"AutoProcessor": "processing_action_tokenizer.UniversalActionProcessor"},
              "min_token": low, "processor_class": "UniversalActionProcessor", "scale": scale, "time_horizon": None,
              "vocab_size": vocab_size}  # fmt: skip
    (folder / "processor_config.json").write_text(json.dumps(config, indent=2) + "\n")
    (folder / "processing_action_tokenizer.py").write_text('raise RuntimeError("remote code must never run")\n')
    return folder


# --- OpenVLA-7B (`openvla/openvla-7b`): the files its hub repo holds, at tiny sizes. config.json with the keys
# of Prismatic's OpenVLAConfig (model_type "openvla", its architectures and auto_map, timm_model_ids, image_sizes,
# text_config, norm_stats, ...), the weights in two shards with model.safetensors.index.json under OpenVLA's
# parameter names (its towers are timm's own models with the real timm ids, LayerScale `gamma` renamed
# `scale_factor` as OpenVLA renames it; its fused-GELU projector; a LlamaForCausalLM, vocabulary padded to a
# multiple of 64 with <PAD> at 32000's place), preprocessor_config.json, the Llama tokenizer files, and its
# three remote-code files, here files that raise if anything runs them. Differences: widths and depths, the
# character vocabulary of `llama` above, and norm_stats for one dataset.
def openvla_checkpoint(folder: Path, seed: int = 0) -> tuple[Path, dict]:
    """The folder, and the timm towers and projector it was written from (for reference computations)."""
    import timm
    from safetensors.torch import save_file
    from transformers import LlamaConfig, LlamaForCausalLM, LlamaTokenizer

    torch.manual_seed(seed)
    towers = {
        "featurizer": timm.create_model("vit_large_patch14_reg4_dinov2.lvd142m", pretrained=False, num_classes=0,
                                        img_size=224, embed_dim=128, depth=3, num_heads=2),
        "fused_featurizer": timm.create_model("vit_so400m_patch14_siglip_224", pretrained=False, num_classes=0,
                                              img_size=224, embed_dim=144, depth=3, num_heads=2),
    }  # fmt: skip
    for tower in towers.values():  # timm initializes LayerScale at 1e-5; a trained tower's differ
        for name, parameter in tower.named_parameters():
            if name.endswith("gamma"):
                parameter.data.uniform_(0.5, 1.5)
    fused, width = 128 + 144, 64
    projector = nn.ModuleDict({"fc1": nn.Linear(fused, 4 * fused), "fc2": nn.Linear(4 * fused, width),
                               "fc3": nn.Linear(width, width)})  # fmt: skip
    tokenizer_folder = llama(folder / "_llama")  # the character tokenizer of `llama`, plus OpenVLA's <PAD>
    tokenizer = LlamaTokenizer.from_pretrained(tokenizer_folder)
    tokenizer.add_special_tokens({"pad_token": "<PAD>"})
    vocab = -(-len(tokenizer) // 64) * 64
    text_config = dict(model_type="llama", hidden_size=width, intermediate_size=128, num_hidden_layers=2,
                       num_attention_heads=4, num_key_value_heads=4, vocab_size=vocab, pad_token_id=len(tokenizer) - 1,
                       max_position_embeddings=2048, torch_dtype="bfloat16")  # fmt: skip
    lm = LlamaForCausalLM(LlamaConfig(**{k: v for k, v in text_config.items() if k != "model_type"}))
    state = {f"vision_backbone.{name}.{key.replace('.gamma', '.scale_factor')}": value
             for name, tower in towers.items() for key, value in tower.state_dict().items()}  # fmt: skip
    state |= {f"projector.{key}": value for key, value in projector.state_dict().items()}
    state |= {f"language_model.{key}": value for key, value in lm.state_dict().items()}
    state = {key: value.contiguous() for key, value in state.items()}
    import shutil

    shutil.rmtree(tokenizer_folder)
    tokenizer.save_pretrained(folder)
    keys = sorted(state)
    shards = {"model-00001-of-00002.safetensors": keys[: len(keys) // 2],
              "model-00002-of-00002.safetensors": keys[len(keys) // 2 :]}  # fmt: skip
    for file, names in shards.items():
        save_file({k: state[k] for k in names}, str(folder / file), metadata={"format": "pt"})
    weight_map = {key: file for file, names in shards.items() for key in names}
    (folder / "model.safetensors.index.json").write_text(json.dumps({"metadata": {}, "weight_map": weight_map}))
    config = {
        "architectures": ["OpenVLAForActionPrediction"],
        "auto_map": {"AutoConfig": "configuration_prismatic.OpenVLAConfig",
                     "AutoModelForVision2Seq": "modeling_prismatic.OpenVLAForActionPrediction"},
        "model_type": "openvla", "arch_specifier": "no-align+fused-gelu-mlp", "hf_llm_id": "meta-llama/Llama-2-7b-hf",
        "image_resize_strategy": "resize-naive", "image_sizes": [224, 224], "llm_backbone_id": "llama2-7b-pure",
        "llm_max_length": 2048, "n_action_bins": 256, "output_projector_states": False, "pad_to_multiple_of": 64,
        "pad_token_id": len(tokenizer) - 1, "text_config": text_config,
        "timm_model_ids": ["vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224"],
        "timm_override_act_layers": [None, None], "torch_dtype": "bfloat16", "transformers_version": "4.40.1",
        "use_fused_vision_backbone": True, "vision_backbone_id": "dinosiglip-vit-so-224px",
        "norm_stats": {"bridge_orig": {"action": {"q01": [0.0] * 7, "q99": [1.0] * 7}}},
    }  # fmt: skip
    (folder / "config.json").write_text(json.dumps(config, indent=2))
    (folder / "preprocessor_config.json").write_text(json.dumps({
        "auto_map": {"AutoImageProcessor": "processing_prismatic.PrismaticImageProcessor",
                     "AutoProcessor": "processing_prismatic.PrismaticProcessor"},
        "image_processor_type": "PrismaticImageProcessor", "image_resize_strategy": "resize-naive",
        "input_sizes": [[3, 224, 224], [3, 224, 224]], "interpolations": ["bicubic", "bicubic"],
        "means": [[0.485, 0.456, 0.406], [0.5, 0.5, 0.5]], "stds": [[0.229, 0.224, 0.225], [0.5, 0.5, 0.5]],
        "processor_class": "PrismaticProcessor", "tvf_crop_params": [{"output_size": [224, 224]}] * 2,
        "tvf_do_letterbox": False, "tvf_letterbox_fill": None, "tvf_normalize_params": [
            {"mean": [0.484375, 0.455078125, 0.40625], "std": [0.228515625, 0.2236328125, 0.224609375]},
            {"mean": [0.5, 0.5, 0.5], "std": [0.5, 0.5, 0.5]}],
        "tvf_resize_params": [{"antialias": True, "interpolation": 3, "max_size": None, "size": [224, 224]}] * 2,
        "use_fused_vision_backbone": True,
    }, indent=2))  # fmt: skip
    for name in ("configuration_prismatic.py", "modeling_prismatic.py", "processing_prismatic.py"):
        (folder / name).write_text('raise RuntimeError("remote code must never run")\n')
    return folder, {"towers": towers, "projector": projector}
