"""MVP on its paper backbones, as hub-shaped local folders (tests/hub_fixtures.py): DINOv2 with registers, the
dual SiglipModel, Llama with a tokenizer that has no pad token; and an MVP checkpoint built without them.

Before: `dinov2_with_registers` kept its CLS and register tokens and failed its grid reshape
(`shape '[1, 16, 16, 32]' is invalid`), took SigLIP's pixel statistics; SiglipModel raised on
`config.image_size`; the Llama tokenizer refused to pad; DINOv2 ran at its config's 518 px (a 37 x 37 grid);
loading an MVP checkpoint called `from_pretrained(<hub name>)` for every backbone.
"""

from __future__ import annotations

import shutil

import pytest
import torch
from hub_fixtures import dinov2_with_registers, llama, siglip

from lerobot_vla_ext.backbones.mvp_encoders import IMAGENET, VisionEncoder, build_language_model


@pytest.fixture(scope="module")
def backbones(tmp_path_factory):
    root = tmp_path_factory.mktemp("hub_backbones")
    return {
        "dinov2": dinov2_with_registers(root / "dinov2-with-registers-large"),
        "siglip": siglip(root / "siglip-so400m-patch14-224"),
        "llama": llama(root / "Llama-2-7b-hf"),
    }


def test_dinov2_with_registers_drops_cls_and_registers_at_224_px(backbones):
    encoder = VisionEncoder(str(backbones["dinov2"]), feature_layer=-2, image_size=224)
    assert encoder.kind == "dinov2_with_registers" and encoder.model.config.image_size == 518
    assert torch.allclose(encoder.mean.flatten(), torch.tensor(IMAGENET[0]))
    images = torch.rand(2, 3, 40, 56)
    grid = encoder(images)
    assert grid.shape == (2, 16, 16, 32)  # CogACT's grid, not the config's 37 x 37
    pixels = (torch.nn.functional.interpolate(images, size=(224, 224), mode="bilinear") - encoder.mean) / encoder.std
    hidden = encoder.model(pixel_values=pixels, output_hidden_states=True).hidden_states[-2]
    assert hidden.shape[1] == 1 + 4 + 256  # CLS, 4 registers, patches
    assert torch.allclose(grid.flatten(1, 2), hidden[:, 5:], atol=1e-6)


def test_siglip_dual_model_gives_its_vision_tower_with_the_checkpoints_weights(backbones):
    from transformers import SiglipModel, SiglipVisionModel

    encoder = VisionEncoder(str(backbones["siglip"]), feature_layer=-2, image_size=224)
    assert isinstance(encoder.model, SiglipVisionModel) and encoder.out_dim == 48
    dual = SiglipModel.from_pretrained(str(backbones["siglip"]))
    ours = encoder.model.state_dict()
    for key, value in dual.vision_model.state_dict().items():  # transformers 5.22's tower has no `vision_model.`
        assert torch.equal(ours[key], value), key
    assert encoder(torch.rand(1, 3, 224, 224)).shape == (1, 16, 16, 48)


def test_an_encoder_of_unknown_layout_is_refused(tmp_path):
    from transformers import ViTConfig, ViTModel

    ViTModel(ViTConfig(hidden_size=16, num_hidden_layers=1, num_attention_heads=2, intermediate_size=32,
                       image_size=32, patch_size=8)).save_pretrained(tmp_path / "vit")  # fmt: skip
    with pytest.raises(ValueError, match="is a 'vit' model; the encoders known here are"):
        VisionEncoder(str(tmp_path / "vit"))


def test_llama_tokenizer_without_pad_token_pads_with_unk(backbones):
    from lerobot.lerobot_types import TransitionKey
    from lerobot.processor import TokenizerProcessorStep
    from lerobot.processor.converters import create_transition

    from lerobot_vla_ext.backbones.tokenizers import make_tokenizer_step

    transition = create_transition(observation={}, complementary_data={"task": ["up"]})
    options = dict(max_length=8, padding_side="right", padding="max_length")
    with pytest.raises(ValueError, match="pad"):  # LeRobot's own step: what MVP ran before
        TokenizerProcessorStep(tokenizer_name=str(backbones["llama"]), **options)(transition)
    step = make_tokenizer_step(str(backbones["llama"]), pad_fallback="unk_token", **options)
    observation = step(transition)[TransitionKey.OBSERVATION]
    tokens, mask = observation["observation.language.tokens"][0], observation["observation.language.attention_mask"][0]
    assert tokens.tolist()[:4] == [1, 3, 24, 19] and (tokens[4:] == 0).all()  # <s> ▁ u p, then <unk> padding
    assert mask.tolist() == [True] * 4 + [False] * 4
    assert step.get_config()["pad_fallback"] == "unk_token"


def test_llama_causal_lm_checkpoint_loads_into_the_base_model(backbones):
    from transformers import LlamaForCausalLM

    model = build_language_model(str(backbones["llama"]))
    full = LlamaForCausalLM.from_pretrained(str(backbones["llama"]))
    assert torch.equal(model.embed_tokens.weight, full.model.embed_tokens.weight)


def test_mvp_checkpoint_builds_its_backbones_without_them(backbones, tmp_path):
    """Saved with the backbones' configs; loaded after the backbone folders are gone (as offline, the hub
    unreachable): built from the configs, every weight from the checkpoint."""
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot_policy_vla_ext import MVPConfig
    from lerobot_policy_vla_ext.mvp.modeling_mvp import MVPPolicy

    names = [str(backbones["dinov2"]), str(backbones["siglip"])]
    features = dict(
        input_features={"observation.images.front": PolicyFeature(FeatureType.VISUAL, (3, 32, 32)),
                        "observation.state": PolicyFeature(FeatureType.STATE, (4,))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))},
    )  # fmt: skip
    options = dict(vision_backbones=names, language_model=str(backbones["llama"]),
                   tokenizer_name="lerobot_vla_ext/byte-tokenizer", dit_width=32, dit_depth=1, dit_heads=4,
                   chunk_size=4, n_action_steps=2, history_length=2, action_layout="xyz_gripper", device="cpu",
                   push_to_hub=False, **features)  # fmt: skip
    policy = MVPPolicy(MVPConfig(**options))
    assert sorted(policy.config.backbone_configs) == sorted([*names, str(backbones["llama"])])
    policy.save_pretrained(tmp_path / "ckpt")
    moved = tmp_path / "moved"
    shutil.move(str(backbones["dinov2"].parent), moved)
    try:
        loaded = MVPPolicy.from_pretrained(tmp_path / "ckpt")
        again = MVPPolicy.from_pretrained(tmp_path / "ckpt", config=MVPConfig(**options))  # a user's config
    finally:
        shutil.move(str(moved), str(backbones["dinov2"].parent))
    for other in (loaded, again):
        for key, value in policy.state_dict().items():
            assert torch.equal(other.state_dict()[key], value), key
