"""Every configs/*.json parses as lerobot-train's config and builds its policy (tiny sizes for GPU configs)."""

import dataclasses
import math
from pathlib import Path

import draccus
import lerobot_policy_vla_ext  # noqa: F401  (registers our policy and env types)
import pytest
import torch
from conftest import TINY_GF_VLA, TINY_PI05, TINY_SWOL, pi_features
from lerobot.configs.train import TrainPipelineConfig
from lerobot.policies.factory import get_policy_class

CONFIGS = sorted((Path(__file__).parents[1] / "configs").glob("*.json"))
TINY = {
    "gf_vla": TINY_GF_VLA,
    "vla_ext_pi05": TINY_PI05,
    "vla_ext_pi0": TINY_PI05,
    "swol_pi0": TINY_SWOL,
    "swol_pi05": TINY_SWOL,
    "swol_pi0fast": dict(
        paligemma_size="gemma_tiny",
        vision_variant="siglip_tiny",
        image_resolution=(32, 32),
        text_tokenizer_name="lerobot_vla_ext/byte-tokenizer-fast",
        dtype=torch.float32,
        swol_target_layer=1,
    ),  # fmt: skip
}


def parse(path: Path) -> TrainPipelineConfig:
    return draccus.parse(config_class=TrainPipelineConfig, config_path=str(path), args=["--dataset.repo_id=local/x"])


@pytest.mark.parametrize("path", CONFIGS, ids=[p.stem for p in CONFIGS])
def test_config_parses_and_builds_its_policy(path, tmp_path):
    policy_config = parse(path).policy
    if policy_config.type in ("vla_ext_pi0fast", "swol_pi0fast"):  # FAST is fitted per dataset: one for this chunk
        from test_fast_tokenizer import smooth_chunks

        from lerobot_vla_ext.backbones.fast_tokenizer import FASTActionTokenizer

        fitted = FASTActionTokenizer.fit(smooth_chunks(50, policy_config.chunk_size), normalization="QUANTILES")
        policy_config.action_tokenizer_name = str(fitted.save_pretrained(tmp_path / "fast"))
    if policy_config.type in TINY and policy_config.paligemma_size is None:  # a GPU config
        policy_config = dataclasses.replace(policy_config, **{**TINY[policy_config.type], "chunk_size": 10,
                                                              "n_action_steps": 10})  # fmt: skip
    if policy_config.type == "mvp" and "/" in policy_config.language_model:  # hub backbones: tiny presets instead
        policy_config = dataclasses.replace(policy_config, vision_backbones=("cnn_tiny",), language_model="llama_tiny",
                                            vision_image_size=None, tokenizer_name="lerobot_vla_ext/byte-tokenizer",
                                            dit_width=32, dit_depth=1,
                                            dit_heads=4, history_length=2, action_layout="xyz_gripper")  # fmt: skip
    if policy_config.type in ("vla_ext_oft", "swol_oft") and "/" in policy_config.language_model:  # hub backbones
        swol = {"swol_target_layer": 1} if policy_config.type == "swol_oft" else {}
        tiny = dict(
            vision_backbones=("dinov2_tiny",),
            language_model="llama_mini",
            vision_image_size=None,
            tokenizer_name="lerobot_vla_ext/byte-tokenizer",
            vision_feature_layer=-1,
            openvla_path=None,  # from OpenVLA: test_real_path's paper-config run on the OpenVLA-shaped folder
        )
        policy_config = dataclasses.replace(policy_config, **tiny, **swol)
    if hasattr(policy_config, "pretrained_backbone_weights"):
        policy_config.pretrained_backbone_weights = None  # no hub download
    features = pi_features()
    policy_config.input_features, policy_config.output_features = (
        features["input_features"],
        features["output_features"],
    )
    policy = get_policy_class(policy_config.type)(policy_config)
    assert sum(p.numel() for p in policy.parameters()) > 0 and isinstance(next(policy.parameters()), torch.Tensor)


def test_gf_vla_libero_is_the_papers_setting():
    """Table 4 of the GateFlow paper, its EMA 0.999 through LeRobot's `--ema`."""
    cfg = parse(next(p for p in CONFIGS if p.stem == "gf_vla_libero"))
    policy = cfg.policy
    assert (cfg.batch_size, cfg.steps, cfg.num_workers) == (256, 30_000, 2)
    assert str(policy.pretrained_path) == "lerobot/pi05_base" and policy.dtype == torch.bfloat16
    assert (policy.optimizer_lr, policy.scheduler_warmup_steps, policy.optimizer_grad_clip_norm) == (5e-5, 10_000, 1.0)
    assert (policy.chunk_size, policy.discrete_state_input) == (10, False)
    assert (policy.num_projections, policy.gamma, policy.temperature) == (32, 0.4, 1.0)
    assert (policy.refinement_iterations, policy.refinement_warmup_steps) == (2, 1000)
    assert (cfg.ema.type, cfg.ema.decay, cfg.ema.update_after_step) == ("constant", 0.999, 0)
    assert cfg.env.type == "libero"


def test_swol_pi0_paper_is_the_papers_setting():
    """Table 4 of the SWOL paper (pi0 on CALVIN; the dataset is the user's) and SWOL's defaults (Tables 3, 8-10)."""
    cfg = parse(next(p for p in CONFIGS if p.stem == "swol_pi0_paper"))
    policy = cfg.policy
    assert (cfg.batch_size, cfg.steps) == (64, 10_000)
    assert (policy.optimizer_lr, policy.scheduler_warmup_steps, policy.scheduler_decay_lr) == (2.5e-5, 1000, 2.5e-6)
    assert policy.scheduler_decay_steps == 30_000 and policy.chunk_size == 10
    assert (policy.swol_weight, policy.swol_layers, policy.swol_predictor) == (1e-4, (18, 9), "mlp")
    assert str(policy.pretrained_path) == "lerobot/pi0_base"


def test_mvp_paper_configs_are_table_7():
    pretrain = parse(next(p for p in CONFIGS if p.stem == "mvp_pretrain_paper"))
    finetune = parse(next(p for p in CONFIGS if p.stem == "mvp_finetune_paper"))
    # batch_size is per process: x 8 GPUs (accelerate launch --num_processes 8) = Table 7's 256 and 16
    assert (pretrain.steps, pretrain.batch_size * 8, pretrain.policy.history_length) == (18_000, 256, 8)
    assert tuple(pretrain.policy.pool_size) == (4, 4) and tuple(finetune.policy.pool_size) == (2, 2)
    assert (finetune.steps, finetune.batch_size * 8, finetune.policy.history_length) == (20_000, 16, 128)
    for cfg in (pretrain, finetune):
        policy = cfg.policy
        assert (policy.optimizer_lr, policy.optimizer_weight_decay, policy.optimizer_grad_clip_norm) == (2e-5, 0.0, 1.0)
        assert policy.get_scheduler_preset() is None  # constant, no warmup


@pytest.mark.parametrize("name", ["vla_ext_oft_paper", "swol_oft_paper"])
def test_oft_paper_configs_are_table_6(name):
    cfg = parse(next(p for p in CONFIGS if p.stem == name))
    policy = cfg.policy
    # batch_size is per process: x 4 GPUs (accelerate launch --num_processes 4) = Table 6's 32 (8 per GPU)
    assert (cfg.steps, cfg.batch_size * 4, policy.optimizer_lr, policy.lora_rank) == (50_000, 32, 5e-4, 32)
    assert (policy.chunk_size, policy.vision_image_size, policy.use_proprio) == (10, 224, False)  # CALVIN's
    assert (
        policy.get_scheduler_preset()
        .build(torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=1.0), cfg.steps)
        .lr_lambdas[0](cfg.steps - 1)
        == 1.0
    )  # no decay by 50k
    if name == "swol_oft_paper":
        assert (policy.swol_weight, policy.swol_predictor, policy.swol_predictor_hidden_dim) == (1e-4, "mlp", None)
        assert policy.swol_vlm_depth is None  # Llama-2 7B's depth is read when the model is built (no hub here)


def _paper_lr(step: int, peak: float, floor: float, warmup: int, decay: int) -> float:
    """openpi's CosineDecaySchedule (optax warmup_cosine_decay_schedule): linear warmup from peak / (warmup + 1),
    then a cosine from the end of warmup to `floor` at `decay` steps."""
    if step < warmup:
        start = peak / (warmup + 1)
        return start + (peak - start) * step / warmup
    progress = min(step - warmup, decay - warmup) / (decay - warmup)
    return floor + (peak - floor) * 0.5 * (1 + math.cos(math.pi * progress))


# config, (peak, floor, warmup, decay) of the paper, steps to compare at
PAPER_SCHEDULES = [
    ("swol_pi0_paper.json", (2.5e-5, 2.5e-6, 1_000, 30_000), (0, 500, 1_000, 5_000, 9_999)),  # SWOL Table 4
    ("gf_vla_libero.json", (5e-5, 2.5e-6, 10_000, 30_000), (0, 5_000, 10_000, 20_000, 29_999)),  # GateFlow Table 4
]


@pytest.mark.parametrize(("name", "paper", "steps"), PAPER_SCHEDULES, ids=[s[0] for s in PAPER_SCHEDULES])
def test_paper_configs_train_with_the_papers_learning_rate_schedule(name, paper, steps):
    """The schedule lerobot-train builds (the policy's preset, built for the config's --steps), step by step."""
    cfg = parse(Path(__file__).parents[1] / "configs" / name)
    optimizer = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=cfg.policy.optimizer_lr)
    scheduler = cfg.policy.get_scheduler_preset().build(optimizer, cfg.steps)
    measured = {}
    for step in range(max(steps) + 1):
        if step in steps:
            measured[step] = optimizer.param_groups[0]["lr"]
        optimizer.step()
        scheduler.step()
    for step in steps:
        assert measured[step] == pytest.approx(_paper_lr(step, *paper), rel=1e-6), (step, measured[step])
    if name == "swol_pi0_paper.json":
        assert measured[9_999] == pytest.approx(2.01e-5, rel=0.01)  # LeRobot's rescaling had reached the floor


def test_lerobot_reading_of_the_schedule_is_lerobots_own_by_default():
    """Without the two fields, the scheduler is LeRobot's pi0 one (runs that do not set them are unchanged)."""
    from lerobot.optim.schedulers import CosineDecayWithWarmupSchedulerConfig
    from lerobot_policy_vla_ext import VLAExtPI0Config

    config = VLAExtPI0Config()
    optimizer = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=config.optimizer_lr)
    ours = config.get_scheduler_preset().build(optimizer, 2_000)
    theirs = CosineDecayWithWarmupSchedulerConfig(
        num_warmup_steps=config.scheduler_warmup_steps, num_decay_steps=config.scheduler_decay_steps,
        peak_lr=config.optimizer_lr, decay_lr=config.scheduler_decay_lr,
    ).build(torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=config.optimizer_lr), 2_000)  # fmt: skip
    steps = range(0, 2_001, 50)
    assert [ours.lr_lambdas[0](s) for s in steps] == [theirs.lr_lambdas[0](s) for s in steps]


@pytest.mark.parametrize("name", ["mvp_pretrain_paper.json", "mvp_finetune_paper.json"])
def test_mvp_paper_configs_keep_a_constant_learning_rate(name):
    cfg = parse(Path(__file__).parents[1] / "configs" / name)
    assert cfg.policy.get_scheduler_preset() is None and cfg.policy.optimizer_lr == 2e-5  # Table 7
