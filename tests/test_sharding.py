"""Sharded (FSDP2) training: every preset's wrap units, and one sharded step over two gloo ranks against one process.

LeRobot 0.7's `--parallelism.dp_shard` resolves the policy's `_fsdp_wrap_modules` onto accelerate's FSDP2
plugin and shards one unit per matching module. On a CPU `Accelerator(...)` refuses a ParallelismConfig, so the
two-rank test drives the rest of that path itself (tests/helpers/sharded_step.py says which parts).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import subprocess
from pathlib import Path
from unittest import mock

import pytest
import torch
from conftest import BIN, make_synthetic_config, pi_features
from safetensors.torch import load_file
from test_configs import CONFIGS, parse
from torch import nn

HELPERS = Path(__file__).parent / "helpers"


# --- every packaged preset: its wrap units resolve to modules of its built model, every block inside one ----------
def _built(path: Path, tmp_path: Path) -> nn.Module:
    """The preset's policy as lerobot-train builds it. Paper sizes are built on the meta device (structure only);
    hub artifacts they name are hub-shaped fixtures of the same classes (tests/hub_fixtures.py)."""
    from hub_fixtures import dinov2_with_registers, llama, openvla_checkpoint, siglip
    from lerobot.policies.factory import get_policy_class

    config = parse(path).policy
    if config.type in ("vla_ext_pi0fast", "swol_pi0fast"):  # FAST is fitted per dataset: one for this chunk
        from test_fast_tokenizer import smooth_chunks

        from lerobot_vla_ext.backbones.fast_tokenizer import FASTActionTokenizer

        fitted = FASTActionTokenizer.fit(smooth_chunks(50, config.chunk_size), normalization="QUANTILES")
        config.action_tokenizer_name = str(fitted.save_pretrained(tmp_path / "fast"))
        if "/" in config.text_tokenizer_name and not config.text_tokenizer_name.startswith("lerobot_vla_ext/"):
            config.text_tokenizer_name = "lerobot_vla_ext/byte-tokenizer-fast"  # PaliGemma's is on the hub: the
            # vocabulary (embedding rows) differs, the blocks do not
    if config.type in ("vla_ext_oft", "swol_oft") and getattr(config, "openvla_path", None):
        folder, _ = openvla_checkpoint(tmp_path / "openvla-7b")  # 2 LM layers: SWOL's layer 9 becomes 1
        swol = {"swol_target_layer": 1} if config.type == "swol_oft" else {}
        config = dataclasses.replace(config, openvla_path=str(folder), tokenizer_name=str(folder), **swol)
    if config.type == "mvp" and "/" in config.language_model:  # the paper's towers and LM, as fixtures
        hub = tmp_path / "hub"
        towers = (str(dinov2_with_registers(hub / "dinov2")), str(siglip(hub / "siglip")))
        config = dataclasses.replace(config, vision_backbones=towers, language_model=str(llama(hub / "llama")),
                                     tokenizer_name=str(hub / "llama"))  # fmt: skip
    if hasattr(config, "pretrained_backbone_weights"):
        config.pretrained_backbone_weights = None
    features = pi_features()
    if config.type == "mvp" and config.action_layout != "xyz_gripper":
        from lerobot.configs import FeatureType, PolicyFeature

        features["output_features"] = {"action": PolicyFeature(FeatureType.ACTION, (7,))}
    config.input_features, config.output_features = features["input_features"], features["output_features"]
    paper = getattr(config, "paligemma_size", "") is None  # LeRobot's own sizes (about 3 B parameters)
    with torch.device("meta") if paper else contextlib.nullcontext(), \
            mock.patch.object(nn.Module, "to", lambda self, *a, **k: self) if paper else contextlib.nullcontext():
        return get_policy_class(config.type)(config)


def _blocks(policy: nn.Module) -> list[nn.Module]:
    """The modules every sharded run must shard: each transformer block (an item of a layer list whose class its
    transformers model declares unsplittable, the pi VLM's and expert's layers, pi0-FAST's PiGemma layers, the DiT's
    layers)."""
    from lerobot_vla_ext.backbones.joint_layers import PairedLayers

    declared = {name for module in policy.modules() for name in getattr(module, "_no_split_modules", None) or ()}
    declared.add("_PiGemmaDecoderLayerBase")  # LeRobot's PiGemma decoder layer (transformers declares Gemma's)
    blocks = []
    for module in policy.modules():
        if isinstance(module, PairedLayers) or (isinstance(module, nn.TransformerEncoder)):
            blocks += list(module.layers if isinstance(module, nn.TransformerEncoder) else module)
        elif isinstance(module, nn.ModuleList):
            blocks += [item for item in module if type(item).__name__ in declared]
    return blocks


PRESETS = [p for p in CONFIGS if not p.stem.startswith("act_")]  # LeRobot's own ACT (a baseline config)


@pytest.mark.parametrize("path", PRESETS, ids=[p.stem for p in PRESETS])
def test_every_preset_shards_each_of_its_blocks(path, tmp_path):
    from accelerate.utils import get_module_children_bottom_up
    from accelerate.utils.fsdp_utils import fsdp2_prepare_auto_wrap_policy
    from lerobot.configs.accelerator import FSDPConfig
    from lerobot.distributed import set_fsdp_wrap_modules

    from lerobot_vla_ext.backbones.joint_layers import JointLayer

    policy = _built(path, tmp_path)
    plugin = FSDPConfig().build_plugin()  # LeRobot's, as `--parallelism.dp_shard` builds it
    set_fsdp_wrap_modules(type("Accelerator", (), {"state": type("State", (), {"fsdp_plugin": plugin})})(), policy)
    wraps = fsdp2_prepare_auto_wrap_policy(plugin, policy)  # accelerate's: raises for a name the model lacks
    units = [module for module in get_module_children_bottom_up(policy)[:-1] if wraps(module)]
    in_units = {id(p) for unit in units for p in unit.parameters()}
    blocks = _blocks(policy)
    assert blocks, "no transformer blocks found"
    for block in blocks:
        assert all(id(p) in in_units for p in block.parameters()), f"{type(block).__name__} is in no unit"
    pairs = [unit for unit in units if isinstance(unit, JointLayer)]
    if hasattr(policy.model, "paligemma_with_expert") and hasattr(policy.model.paligemma_with_expert, "joint_layers"):
        pwe = policy.model.paligemma_with_expert
        vlm, expert = pwe.paligemma.model.language_model.layers, pwe.gemma_expert.model.layers
        assert [pair.layers for pair in pairs] == list(zip(vlm, expert, strict=True))  # the expert's layers too
    # LeRobot's parameter names (checkpoints, PEFT targets) are unchanged by the pairs
    names = [name for name, _ in policy.named_parameters()]
    assert not any(".joint_layers." in name for name in names) and len(names) == len(set(names))


# --- one sharded step over two gloo ranks equals one process --------------------------------------------------------
@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from lerobot_vla_ext.data import make_synthetic_dataset

    root = tmp_path_factory.mktemp("data") / "synthetic"
    return make_synthetic_dataset(make_synthetic_config(root, image_height=32, image_width=32, min_length=12,
                                                        max_length=14, action_layout="xyz_gripper"))  # fmt: skip


STEP_RUNS = {  # each type from its CPU preset, as users start; GF-VLA's gate on from step 0 with E random, so it acts
    "gf_vla": ["gf_vla_tiny_cpu.json", "--policy.enhance_init=default", "--policy.refinement_warmup_steps=0"],
    "vla_ext_pi05": ["vla_ext_pi05_tiny_cpu.json"],
    "swol_pi05": ["swol_pi05_tiny_cpu.json"],
    "vla_ext_pi0": ["vla_ext_pi0_tiny_cpu.json"],
    "swol_pi0": ["swol_pi0_tiny_cpu.json"],
    "vla_ext_pi0fast": ["vla_ext_pi0fast_tiny_cpu.json"],
    "swol_pi0fast": ["swol_pi0fast_tiny_cpu.json"],
    "vla_ext_oft": ["vla_ext_oft_tiny_cpu.json"],
    "swol_oft": ["swol_oft_tiny_cpu.json"],
    "mvp": ["mvp_memory_cue_cpu.json"],
}


@pytest.fixture(scope="module")
def fast_tokenizer(dataset, tmp_path_factory) -> Path:
    """FAST fitted on the dataset at the pi0-FAST presets' chunk (10), as users fit theirs."""
    from lerobot_vla_ext.tools.fast_tokenizer_cli import main

    folder = tmp_path_factory.mktemp("fast") / "tokenizer"
    assert main([f"--dataset.root={dataset.root}", "--chunk_size=10", "--vocab_size=256",
                 f"--output_dir={folder}"]) == 0  # fmt: skip
    return folder


def _sharded_step(flags: list[str], dataset, tmp_path: Path, repo_id: str = "local/synthetic") -> Path:
    out = tmp_path / "out"
    command = [str(BIN / "torchrun"), "--nproc_per_node=2", str(HELPERS / "sharded_step.py"), str(out), *flags,
               f"--dataset.repo_id={repo_id}", f"--dataset.root={dataset.root}", "--batch_size=2",
               f"--output_dir={tmp_path / 'train'}"]  # fmt: skip
    done = subprocess.run(command, capture_output=True, text=True, cwd=tmp_path, timeout=600)
    assert done.returncode == 0, done.stderr[-4000:]
    return out


@pytest.mark.slow
@pytest.mark.parametrize("policy_type", sorted(STEP_RUNS))
def test_sharded_step_equals_one_process(policy_type, dataset, tmp_path, request):
    preset, *flags = STEP_RUNS[policy_type]
    if "pi0fast" in policy_type:
        flags.append(f"--policy.action_tokenizer_name={request.getfixturevalue('fast_tokenizer')}")
    out = _sharded_step([f"--config_path={CONFIGS[0].parent / preset}", *flags], dataset, tmp_path)
    units = json.loads((out / "units.json").read_text())
    sharded, reference = load_file(out / "sharded.safetensors"), load_file(out / "reference.safetensors")
    assert sharded.keys() == reference.keys()
    assert len(units["units"]) >= 2, units  # blocks were sharded, not only the root
    grads = [name for name in reference if name.startswith("grad.")]
    assert grads and all(reference[name].abs().sum() > 0 for name in ("loss", "actions"))
    assert len(grads) == len(units["trainable"]), units["trainable"]  # every trainable tensor got a gradient
    for name, expected in reference.items():  # loss, every gradient (all-reduced), every updated weight, a chunk
        torch.testing.assert_close(sharded[name], expected, rtol=0, atol=1e-5, msg=f"{policy_type}: {name}")
    if policy_type == "gf_vla":  # the gate acted: GateFlow's E received gradients
        assert any(reference[name].abs().sum() > 0 for name in grads if ".gateflow." in name)
    # the sharded run's checkpoints: pretrained_model/ (gathered) in one process, and the DCP model and optimizer
    # shards read into a policy built afresh and sharded, hold the sharded weights (and AdamW's moments) bit for bit;
    # the loaded one plans the same chunk
    loaded, resumed = load_file(out / "loaded.safetensors"), load_file(out / "resumed.safetensors")
    moments = load_file(out / "moments.safetensors")
    weights = {name for name in sharded if name.startswith("weight.")}
    assert weights == {name for name in loaded if name.startswith("weight.")}
    assert set(resumed) == weights | set(moments) and len(moments) == len(grads)  # a moment for every gradient
    for name in sorted(weights):
        torch.testing.assert_close(loaded[name], sharded[name], rtol=0, atol=0, msg=f"{policy_type}: saved {name}")
        torch.testing.assert_close(resumed[name], sharded[name], rtol=0, atol=0, msg=f"{policy_type}: DCP {name}")
    for name, moment in moments.items():
        torch.testing.assert_close(resumed[name], moment, rtol=0, atol=0, msg=f"{policy_type}: DCP {name}")
    torch.testing.assert_close(loaded["actions"], sharded["actions"], rtol=0, atol=0)
    assert (out / "pretrained_model" / "README.md").is_file()  # our card, by the main process


@pytest.mark.slow
def test_a_sharded_checkpoint_evaluates_with_lerobot_eval(metaworld_dataset, tmp_path):
    """The gathered pretrained_model/ of a sharded run is an ordinary checkpoint: lerobot-eval runs it."""
    from conftest import PI_TINY_FLAGS, eval_metaworld_cli

    out = _sharded_step(["--policy.type=vla_ext_pi0", *PI_TINY_FLAGS], metaworld_dataset, tmp_path,
                        repo_id="local/metaworld")  # fmt: skip
    info, _ = eval_metaworld_cli(out / "pretrained_model", tmp_path / "eval")
    assert info["overall"]["n_episodes"] == 2


def test_a_pass_with_gradients_through_a_layers_own_forward_is_refused_when_sharded():
    """Outside the joint step a layer's forward gathers its pair for the call, without gradients only."""
    from lerobot_vla_ext.backbones.joint_layers import JointLayer

    vlm, expert = nn.Linear(4, 4), nn.Linear(4, 4)
    pair = JointLayer(vlm, expert, compute=lambda *a, **k: None)  # hooks itself onto both layers
    calls = []
    with mock.patch.object(JointLayer, "is_sharded", lambda self: True), \
            mock.patch.object(JointLayer, "unshard", lambda self: calls.append("unshard"), create=True), \
            mock.patch.object(JointLayer, "reshard", lambda self: calls.append("reshard"), create=True):  # fmt: skip
        with torch.no_grad():
            vlm(torch.ones(1, 4))
        assert calls == ["unshard", "reshard"]
        with pytest.raises(RuntimeError, match="Run it under torch.no_grad"):
            expert(torch.ones(1, 4))
    assert not pair._modules and not list(pair.named_children())  # gathering never registers a layer under it
