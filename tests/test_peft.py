"""LeRobot's `--peft` on every type: the default targets train what each method adds to its base, the adapter
checkpoint loads and evaluates as lerobot-eval loads it, and merging the adapter gives the same actions.

What each type's defaults are, and why: lerobot_vla_ext/adapters.py.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import MVP_TINY_OPTIONS, eval_metaworld_cli, make_pi_config, observation_frame, pi_features
from safetensors.torch import load_file, save_file
from torch import nn

from lerobot_vla_ext.adapters import exact_pattern
from lerobot_vla_ext.checks import ConfigError

HELPERS = Path(__file__).parent / "helpers"
BASES = {  # each type starts from a checkpoint of its base type, as users start from pi05_base, pi0_base, ...
    "vla_ext_pi0": "vla_ext_pi0", "swol_pi0": "vla_ext_pi0",
    "vla_ext_pi05": "vla_ext_pi05", "swol_pi05": "vla_ext_pi05", "gf_vla": "vla_ext_pi05",
    "vla_ext_pi0fast": "vla_ext_pi0fast", "swol_pi0fast": "vla_ext_pi0fast",
    "vla_ext_oft": "vla_ext_oft", "swol_oft": "vla_ext_oft",
    "mvp": "mvp",
}  # fmt: skip
# What each type must train in full beside its adapters: the modules its method adds to the base's checkpoint.
METHOD_MODULES = {
    "gf_vla": [".gateflow.", ".warmup."], "swol_pi0": [".swol_predictor."], "swol_pi05": [".swol_predictor."],
    "swol_pi0fast": [".swol_predictor."], "swol_oft": [".swol_predictor."],
    "vla_ext_oft": [".action_head.", ".visual.mlp."],
    "mvp": [".action_embed.", ".cognition.", ".head.", ".visual.mlp."],
}  # fmt: skip
BUFFERS_ONLY = {".warmup."}  # GF-VLA's step count: saved with the adapter, never trained


def _peft(policy, **overrides):
    """`policy.wrap_with_peft` as lerobot-train calls it (`--peft.*` flags as LeRobot's PeftConfig)."""
    from lerobot.configs.default import PeftConfig

    return policy.wrap_with_peft(peft_cli_overrides=dataclasses.asdict(PeftConfig(r=4, **overrides)))


# --- the defaults, in one process -----------------------------------------------------------------------------------
def test_a_module_new_to_the_checkpoint_must_train(tmp_path):
    """GF-VLA from a pi0.5 checkpoint: its gate is not in it, so `--peft.full_training_modules=[]` would leave the
    gate at its initial values (GF-VLA with E at zero is PI05 with LoRA) and is refused; from a GF-VLA checkpoint
    the same list is the user's choice."""
    from lerobot_policy_vla_ext import GFVLAPolicy, VLAExtPI05Policy

    VLAExtPI05Policy(make_pi_config("vla_ext_pi05")).save_pretrained(tmp_path / "pi05")
    config = make_pi_config("gf_vla", pretrained_path=str(tmp_path / "pi05"))
    gf = GFVLAPolicy.from_pretrained(tmp_path / "pi05", config=config)
    with pytest.raises(ConfigError, match=r"full_training_modules=\[\] leaves model.gateflow, model.warmup untrained"):
        _peft(gf, full_training_modules=[])
    gf.save_pretrained(tmp_path / "gf")
    same_type = make_pi_config("gf_vla", pretrained_path=str(tmp_path / "gf"))
    again = GFVLAPolicy.from_pretrained(tmp_path / "gf", config=same_type)
    wrapped = _peft(again, full_training_modules=[])
    assert not any(".gateflow." in name for name, p in wrapped.named_parameters() if p.requires_grad)


def test_oft_refuses_a_second_lora_and_a_base_lerobot_cannot_rebuild(tmp_path):
    from lerobot_policy_vla_ext import VLAExtOFTConfig, VLAExtOFTPolicy
    from test_oft import TINY

    features = pi_features()
    own_lora = VLAExtOFTPolicy(VLAExtOFTConfig(**TINY, **features, pretrained_path="somewhere"))
    with pytest.raises(ConfigError, match=r"--peft with --policy.lora_rank=4: .*--policy.lora_rank=0 with --peft"):
        _peft(own_lora)
    openvla = VLAExtOFTPolicy(VLAExtOFTConfig(**dict(TINY, lora_rank=0), **features))
    openvla.config.openvla_path = "openvla/openvla-7b"  # as if built from it (no pretrained_path)
    with pytest.raises(ConfigError, match=r"--peft needs --policy.pretrained_path .*`lerobot-vla-convert"):
        _peft(openvla)


def test_exact_pattern_selects_only_the_named_layers():
    """Layer indices generalize to \\d+ where the whole stack is chosen; a stack with a layer left out (a tower
    read below its last block) keeps its names."""
    import re

    model = nn.Module()
    model.lm = nn.ModuleList(nn.Linear(2, 2) for _ in range(3))
    model.tower = nn.ModuleList(nn.Linear(2, 2) for _ in range(3))
    chosen = ["lm.0", "lm.1", "lm.2", "tower.0", "tower.1"]
    pattern = exact_pattern(chosen, model)
    assert r"lm\.\d+" in pattern and r"tower\.\d+" not in pattern
    assert [name for name, _ in model.named_modules() if name and re.fullmatch(pattern, name)] == chosen


# --- lerobot-train --peft from a base checkpoint, every type; the adapters load, evaluate and merge ---------------
def _train_runs(tmp_path: Path, dataset, fast_tokenizer: Path) -> dict[str, list[str]]:
    """One step of each base type, then two `--peft` steps of every type from its base's checkpoint."""
    from test_precision import _runs

    typed = _runs(tmp_path, dataset, fast_tokenizer)  # every type's tiny flags (they end in the common flags)

    def flags(name: str, steps: int, out: Path) -> list[str]:
        own = [f for f in typed[name] if not f.startswith(("--steps=", "--save_freq=", "--output_dir=",
                                                            "--accelerator.mixed_precision="))]  # fmt: skip
        if name in ("vla_ext_oft", "swol_oft"):
            own = [f for f in own if f != "--policy.lora_rank=4"] + ["--policy.lora_rank=0"]  # --peft adds LoRA
        return [*own, f"--steps={steps}", f"--save_freq={steps}", f"--output_dir={out}"]

    runs = {f"base:{base}": flags(base, 1, tmp_path / f"base_{base}") for base in sorted(set(BASES.values()))}
    for name, base in BASES.items():
        checkpoint = tmp_path / f"base_{base}" / "checkpoints" / "last" / "pretrained_model"
        extra = ["--policy.enhance_init=default", "--policy.refinement_warmup_steps=0"] if name == "gf_vla" else []
        runs[name] = [*flags(name, 2, tmp_path / name), f"--policy.pretrained_path={checkpoint}",
                      "--peft.method_type=LORA", "--peft.r=4", *extra]  # fmt: skip
    return runs


@pytest.fixture(scope="module")
def trained(metaworld_dataset, tmp_path_factory):
    from lerobot_vla_ext.tools.fast_tokenizer_cli import main as fit_fast

    tmp_path = tmp_path_factory.mktemp("peft")
    fast_tokenizer = tmp_path / "fast"
    assert fit_fast([f"--dataset.root={metaworld_dataset.root}", "--chunk_size=5", "--vocab_size=512",
                     f"--output_dir={fast_tokenizer}"]) == 0  # fmt: skip
    runs = _train_runs(tmp_path, metaworld_dataset, fast_tokenizer)
    (tmp_path / "runs.json").write_text(json.dumps(runs))
    done = subprocess.run([sys.executable, str(HELPERS / "train_each.py"), str(tmp_path / "out.json"),
                           str(tmp_path / "runs.json")], capture_output=True, text=True, timeout=1500)  # fmt: skip
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-4000:]
    return tmp_path, json.loads((tmp_path / "out.params.json").read_text())


@pytest.mark.slow
@pytest.mark.parametrize("policy_type", sorted(BASES))
def test_peft_trains_the_methods_modules_and_the_adapter_merges(policy_type, trained, metaworld_dataset):
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    root, params = trained
    trainable, changed = params[policy_type]["trainable"], params[policy_type]["changed"]
    assert any("lora_" in name for name in trainable), trainable
    assert set(changed) == set(trainable)  # every tensor the adapter trains received gradients and moved
    for module in METHOD_MODULES.get(policy_type, []):  # trained in full (`modules_to_save`)
        if module in BUFFERS_ONLY:
            continue
        assert any(f"{module[:-1]}.modules_to_save." in name for name in trainable), (module, trainable)
    checkpoint = root / policy_type / "checkpoints" / "last" / "pretrained_model"
    saved = load_file(checkpoint / "adapter_model.safetensors")
    assert not (checkpoint / "model.safetensors").exists()  # an adapter checkpoint, as LeRobot writes it
    for module in METHOD_MODULES.get(policy_type, []):
        assert any(module in name for name in saved), (module, sorted(saved)[:10])

    # as lerobot-eval loads it (use_peft: the base from the adapter's base_model_name_or_path, then the adapter)
    config = PreTrainedConfig.from_pretrained(checkpoint)
    config.pretrained_path = checkpoint
    policy = make_policy(config, ds_meta=metaworld_dataset.meta)
    assert type(policy).__name__ == "PeftModel"
    preprocessor, _ = make_pre_post_processors(config, pretrained_path=str(checkpoint))
    batch = preprocessor(observation_frame(metaworld_dataset))
    policy.eval()
    adapted = _chunk(policy, batch)
    merged = policy.merge_and_unload()
    torch.testing.assert_close(_chunk(merged, batch), adapted, rtol=1e-5, atol=1e-5)  # merged weights: rounding


def _chunk(policy, batch) -> torch.Tensor:
    policy.reset()
    torch.manual_seed(0)
    return policy.predict_action_chunk(dict(batch))


@pytest.mark.slow
def test_a_gf_vla_adapter_checkpoint_evaluates_with_lerobot_eval(trained, tmp_path):
    root, _ = trained
    info, _ = eval_metaworld_cli(root / "gf_vla" / "checkpoints" / "last" / "pretrained_model", tmp_path / "eval")
    assert info["overall"]["n_episodes"] == 2


# --- checkpoints of 0.2.0 keep loading: the two tensors moved into modules of their own ----------------------------
def test_tensors_saved_under_their_earlier_names_load(tmp_path):
    """0.2.0 saved GF-VLA's step count as `model.train_steps` and MVP's cognition token as `model.cognition`; both
    now live in modules of their own (a PEFT adapter saves modules), and the earlier names load into them."""
    from lerobot_policy_vla_ext import GFVLAPolicy, MVPConfig, MVPPolicy

    gf = GFVLAPolicy(make_pi_config("gf_vla"))
    gf.model.train_steps.fill_(37)
    mvp = MVPPolicy(MVPConfig(**MVP_TINY_OPTIONS, action_layout="xyz_gripper", **pi_features()))
    for policy, new, old in [(gf, "model.warmup.steps", "model.train_steps"),
                             (mvp, "model.cognition.embedding", "model.cognition")]:  # fmt: skip
        folder = tmp_path / policy.name
        policy.save_pretrained(folder)
        weights = load_file(folder / "model.safetensors")
        weights[old] = weights.pop(new)
        save_file(weights, folder / "model.safetensors", metadata={"format": "pt"})
        (folder / "README.md").unlink()  # its recorded sha256 is of the file before the edit
        loaded = type(policy).from_pretrained(folder)
        assert all(torch.equal(loaded.state_dict()[k], v) for k, v in policy.state_dict().items()), policy.name
