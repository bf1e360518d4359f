"""Backbone configs beyond LeRobot's variants, the offline tokenizer and the vla_ext_pi05 processors."""

import pytest
import torch
from conftest import PI_IMAGE, PI_TOKENS, make_pi_config
from lerobot.lerobot_types import TransitionKey
from lerobot.policies.factory import make_policy, make_pre_post_processors
from lerobot.policies.pi05.modeling_pi05 import PaliGemmaWithExpertModel, get_gemma_config
from lerobot.processor import PolicyProcessorPipeline
from lerobot_policy_vla_ext.pi.processor_vla_ext_pi05 import TextPromptProcessorStep

from lerobot_vla_ext.backbones.pi_sizes import ConfigurablePaliGemmaWithExpert, check_architecture, gemma_config
from lerobot_vla_ext.backbones.tokenizers import (
    BYTE_TOKENIZER,
    OfflineTokenizerProcessorStep,
    make_byte_tokenizer,
    make_tokenizer_step,
)
from lerobot_vla_ext.checks import ConfigError


def test_lerobot_sizes_give_lerobot_configs_field_by_field():
    with torch.device("meta"):
        reference = PaliGemmaWithExpertModel(
            get_gemma_config("gemma_2b"),
            get_gemma_config("gemma_300m"),
            use_adarms=[False, True],
            precision=torch.float32,
        )
        ours = ConfigurablePaliGemmaWithExpert(
            gemma_config("gemma_2b"), gemma_config("gemma_300m"), precision=torch.float32
        )
    assert ours.paligemma.config.to_dict() == reference.paligemma.config.to_dict()
    assert ours.gemma_expert.config.to_dict() == reference.gemma_expert.config.to_dict()


def test_tiny_vision_tower_sizes():
    model = ConfigurablePaliGemmaWithExpert(
        gemma_config("gemma_tiny"), gemma_config("gemma_tiny_expert"), "siglip_tiny", 260, precision=torch.float32,
        image_size=PI_IMAGE,
    )  # fmt: skip
    features = model.embed_image(torch.zeros(2, 3, PI_IMAGE, PI_IMAGE))
    assert features.shape == (2, (PI_IMAGE // 8) ** 2, gemma_config("gemma_tiny").width)  # 8 px patches
    assert model.paligemma.model.language_model.embed_tokens.weight.shape == (260, 64)


def test_check_architecture_names_the_mismatch():
    check_architecture("gemma_small", "gemma_small_expert", "siglip_small")
    with pytest.raises(ConfigError, match=r"must share depth .*: 2 != 4"):
        check_architecture("gemma_tiny", "gemma_small_expert", "siglip_tiny")


def test_byte_tokenizer_round_trips_any_text():
    tokenizer = make_byte_tokenizer()
    text = "Task: pick up the mug, State: 12 250;\nAction: é✓"
    encoded = tokenizer(text)["input_ids"]
    assert encoded[0] == tokenizer.bos_token_id == 2
    assert len(encoded) == 1 + len(text.encode())
    assert tokenizer.decode(encoded, skip_special_tokens=True) == text
    assert len(tokenizer) == 260 and tokenizer.pad_token_id == 0


def test_offline_tokenizer_step_saves_its_name_and_rebuilds(tmp_path):
    step = make_tokenizer_step(BYTE_TOKENIZER, max_length=16)
    assert isinstance(step, OfflineTokenizerProcessorStep) and step.get_config()["tokenizer_name"] == BYTE_TOKENIZER
    pipeline = PolicyProcessorPipeline(steps=[step], name="tok")
    pipeline.save_pretrained(tmp_path)
    loaded = PolicyProcessorPipeline.from_pretrained(tmp_path, config_filename="tok.json")
    (rebuilt,) = loaded.steps
    assert isinstance(rebuilt, OfflineTokenizerProcessorStep) and rebuilt.max_length == 16
    with pytest.raises(ConfigError, match=r"`tokenizer_name` must be one of"):
        OfflineTokenizerProcessorStep(tokenizer_name="lerobot_vla_ext/words")


def test_text_prompt_without_state():
    out = TextPromptProcessorStep()({TransitionKey.COMPLEMENTARY_DATA: {"task": ["pick_up the\nmug "]}})
    assert out[TransitionKey.COMPLEMENTARY_DATA]["task"] == ["pick up the mug\n"]


@pytest.mark.parametrize("policy_type, discrete_state", [("vla_ext_pi05", True), ("gf_vla", False)])
def test_processors_round_trip_on_a_made_dataset(synthetic_dataset, tmp_path, policy_type, discrete_state):
    """make_policy + make_pre_post_processors as lerobot-train calls them; saved, reloaded, same outputs."""
    config = make_pi_config(policy_type, input_features={}, output_features={}, discrete_state_input=discrete_state)
    policy = make_policy(config, ds_meta=synthetic_dataset.meta)
    pre, post = make_pre_post_processors(config, dataset_stats=synthetic_dataset.meta.stats)
    pre.save_pretrained(tmp_path), post.save_pretrained(tmp_path)
    pre2, post2 = make_pre_post_processors(config, pretrained_path=str(tmp_path))
    frame = {k: v for k, v in synthetic_dataset[0].items() if isinstance(v, torch.Tensor | str)}
    batch, batch2 = pre(dict(frame)), pre2(dict(frame))
    tokens = batch["observation.language.tokens"]
    assert tokens.shape == (1, PI_TOKENS) and torch.equal(tokens, batch2["observation.language.tokens"])
    prompt = make_byte_tokenizer().decode(tokens[0], skip_special_tokens=True)
    assert prompt.startswith("Task: " if discrete_state else frame["task"]) and ("State: " in prompt) == discrete_state
    policy.eval()
    torch.manual_seed(0)
    actions = policy.predict_action_chunk(batch)
    assert actions.shape == (1, config.chunk_size, synthetic_dataset.meta.features["action"]["shape"][0])
    assert torch.equal(post(actions), post2(actions))
