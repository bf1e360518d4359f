"""The real path: our types from LeRobot-shaped pi0 / pi0.5 base checkpoints (tests/hub_fixtures.py) through the
real lerobot-train, lerobot-vla-convert, and the hub cards.

On LeRobot 0.6.1, `lerobot-train --policy.type=swol_pi0 --policy.pretrained_path=<pi0>` ran pi0's saved
processors (no future-frame split) and SWOL's forward raised on the first step; `gf_vla` from pi0.5 kept
pi0.5's state prompt. LeRobot 0.7 asks our `make_<type>_pre_post_processors_from_pretrained` first
(lerobot_vla_ext.checkpoints): the same command now trains with our processors and the dataset's statistics.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
from pathlib import Path

import pytest
import torch
import yaml
from conftest import BIN, MW_HEIGHT, MW_TASK, MW_WIDTH, PI_TINY_FLAGS, make_pi_config, writer_running
from hub_fixtures import pi_base_checkpoint, pi_ext_checkpoint
from safetensors import safe_open

from lerobot_vla_ext.cards import METHODS, base_model_of, key_settings, render_card
from lerobot_vla_ext.checkpoints import saved_normalizer_stats


@pytest.fixture(scope="module")
def pi_bases(metaworld_dataset, tmp_path_factory):
    root = tmp_path_factory.mktemp("hub")
    bases = {kind: pi_base_checkpoint(root / f"{kind}_base", kind, metaworld_dataset) for kind in ("pi0", "pi05")}
    return bases | {"vla_ext_pi05": pi_ext_checkpoint(root / "vla_ext_pi05", "pi05", metaworld_dataset)}


def _cli(command: list[str], cwd, **env_vars) -> subprocess.CompletedProcess:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", **env_vars}
    return subprocess.run(command, cwd=cwd, env=env, capture_output=True, text=True, timeout=600)


def _dataset_flags(dataset) -> list[str]:
    return ["--dataset.repo_id=local/metaworld", f"--dataset.root={dataset.root}"]


def _train_flags(output_dir, steps: int = 1) -> list[str]:
    return ["--env.type=vla_ext_metaworld", f"--env.task={MW_TASK}", "--env_eval_freq=0", f"--steps={steps}",
            "--batch_size=2", "--num_workers=0", f"--save_freq={steps}", "--log_freq=1", "--trackio.enable=false",
            f"--output_dir={output_dir}"]  # fmt: skip


def _steps(folder) -> list[str]:
    return [step["registry_name"] for step in json.loads((folder / "policy_preprocessor.json").read_text())["steps"]]


def test_hub_shaped_base_checkpoints_are_what_lerobot_writes(pi_bases):

    for kind, folder in ((kind, pi_bases[kind]) for kind in ("pi0", "pi05")):
        assert sorted(p.name for p in folder.iterdir() if p.suffix == ".json") == [
            "config.json", "policy_postprocessor.json", "policy_preprocessor.json"
        ]  # fmt: skip
        config = json.loads((folder / "config.json").read_text())
        assert config["type"] == kind and config["paligemma_variant"] == "gemma_2b"
        tokenizer = next(s for s in json.loads((folder / "policy_preprocessor.json").read_text())["steps"]
                         if s["registry_name"] == "tokenizer_processor")  # fmt: skip
        assert tokenizer["config"]["tokenizer_name"] == "google/paligemma-3b-pt-224"
        with safe_open(str(folder / "model.safetensors"), "pt") as weights:
            keys = list(weights.keys())
        assert any(k.startswith("model.paligemma_with_expert.paligemma.model.language_model.layers.0.") for k in keys)
        assert "model.action_out_proj.weight" in keys
    assert "pi05_prepare_state_tokenizer_processor_step" in _steps(pi_bases["pi05"])


STARTS = [
    # (our type, base kind, flags, a step our processors have, a step of the base's they must not have)
    ("swol_pi0", "pi0", ["--policy.swol_target_layer=1"], "lerobot_vla_ext_swol_split_future", "tokenizer_processor"),
    ("swol_pi05", "pi05", ["--policy.swol_target_layer=1"], "lerobot_vla_ext_swol_future_prompt",
     "tokenizer_processor"),
    ("gf_vla", "pi05", ["--policy.transport_dim=16"], "lerobot_vla_ext_text_prompt",
     "pi05_prepare_state_tokenizer_processor_step"),
    ("gf_vla", "vla_ext_pi05", ["--policy.transport_dim=16", "--ema.type=constant", "--ema.decay=0.5"],
     "lerobot_vla_ext_text_prompt", "pi05_prepare_state_tokenizer_processor_step"),  # our own pi0.5 checkpoint
    # (discrete state prompt) -> GF-VLA, with Table 4's weight EMA from LeRobot's --ema
]  # fmt: skip


@pytest.mark.slow
@pytest.mark.parametrize(("policy_type", "kind", "flags", "ours", "theirs"), STARTS,
                         ids=[f"{s[0]}-from-{s[1]}" for s in STARTS])  # fmt: skip
def test_start_from_a_base_checkpoint_trains_with_our_processors(
    policy_type, kind, flags, ours, theirs, pi_bases, metaworld_dataset, tmp_path
):
    base = pi_bases[kind]
    policy = [f"--policy.type={policy_type}", f"--policy.pretrained_path={base}", *PI_TINY_FLAGS, *flags]
    trained = _cli([str(BIN / "lerobot-train"), *policy, *_dataset_flags(metaworld_dataset),
                    *_train_flags(tmp_path / "train", steps=2)], cwd=tmp_path)  # fmt: skip
    assert trained.returncode == 0, trained.stderr[-3000:]
    output = trained.stdout + trained.stderr
    assert ("gateflow/wasserstein:" if policy_type == "gf_vla" else "swol_loss:") in output  # the method ran
    new = re.search(r"Initialized (\d+) tensors new to the checkpoint: (.*)", output)
    assert new, output[-3000:]
    if policy_type == "gf_vla":
        assert "model.gateflow.directions" in new.group(2) and "model.warmup.steps" in new.group(2)
    else:
        assert "model.swol_predictor" in new.group(2)
    checkpoint = tmp_path / "train" / "checkpoints" / "last" / "pretrained_model"
    steps = _steps(checkpoint)  # the processors that ran, saved: ours, not the base's
    assert ours in steps and theirs not in steps, steps
    assert json.loads((checkpoint / "config.json").read_text())["type"] == policy_type
    assert METHODS[policy_type][0] in (checkpoint / "README.md").read_text()  # our card, at every checkpoint
    stats = saved_normalizer_stats(checkpoint, None, "policy_preprocessor.json")  # the dataset's, not the base's
    expected = metaworld_dataset.meta.stats["observation.state"]["mean"]
    assert torch.allclose(stats["observation.state"]["mean"], torch.as_tensor(expected, dtype=torch.float32))

    if "--ema.type=constant" in flags:  # LeRobot's EMA: the averaged weights beside the trained ones, ours too
        averaged = checkpoint.parent / "pretrained_model_ema"
        assert ours in _steps(averaged) and METHODS[policy_type][0] in (averaged / "README.md").read_text()
        with (
            safe_open(str(checkpoint / "model.safetensors"), "pt") as a,
            safe_open(str(averaged / "model.safetensors"), "pt") as b,
        ):
            name = "model.gateflow.p_obs.weight"  # trained both steps: 0.5 * w1 + 0.5 * w2 != w2
            assert a.keys() == b.keys() and not torch.equal(a.get_tensor(name), b.get_tensor(name))
            frozen = "model.gateflow.directions"  # a buffer, not averaged
            assert torch.equal(a.get_tensor(frozen), b.get_tensor(frozen))

    if policy_type == "gf_vla" and kind == "pi05":  # same type, another processor setting: rebuilt for it
        changed = _cli(
            [
                str(BIN / "lerobot-train"),
                f"--policy.path={checkpoint}",
                "--policy.discrete_state_input=true",
                *_dataset_flags(metaworld_dataset),
                *_train_flags(tmp_path / "changed"),
            ],
            cwd=tmp_path,
        )
        assert changed.returncode == 0, changed.stderr[-2000:]
        again = _steps(tmp_path / "changed" / "checkpoints" / "last" / "pretrained_model")
        assert "pi05_prepare_state_tokenizer_processor_step" in again and "lerobot_vla_ext_text_prompt" not in again


@pytest.mark.slow
def test_convert_writes_a_ready_checkpoint_of_our_type(pi_bases, metaworld_dataset, tmp_path):
    """lerobot-vla-convert stays for a folder of our type without training (to inspect, push or evaluate an
    untrained initialization): the base's weights, our processors with the dataset's statistics, the card."""
    policy = ["--policy.type=swol_pi0", f"--policy.pretrained_path={pi_bases['pi0']}", *PI_TINY_FLAGS,
              "--policy.swol_target_layer=1"]  # fmt: skip
    converted = tmp_path / "converted"
    made = _cli([str(BIN / "lerobot-vla-convert"), *policy, *_dataset_flags(metaworld_dataset),
                 f"--convert_to={converted}"], cwd=tmp_path)  # fmt: skip
    assert made.returncode == 0, made.stderr[-3000:]
    assert json.loads((converted / "config.json").read_text())["type"] == "swol_pi0"
    steps = _steps(converted)
    assert "lerobot_vla_ext_swol_split_future" in steps
    card = (converted / "README.md").read_text()
    assert "Not trained yet" in card and "lerobot-vla-convert" in card


@pytest.fixture
def global_cli_state(monkeypatch):
    """`main(argv)` in-process sets sys.argv and LeRobot's logging handlers (on pytest's captured stream):
    both are put back, so later tests do not log into a closed stream."""
    import logging
    import sys

    monkeypatch.setattr(sys, "argv", list(sys.argv))
    handlers, level = list(logging.root.handlers), logging.root.level
    yield
    logging.root.handlers[:] = handlers
    logging.root.setLevel(level)


def test_convert_errors_are_one_line_without_a_traceback(tmp_path, pi_bases, metaworld_dataset, capsys,
                                                         global_cli_state):  # fmt: skip
    from lerobot_vla_ext.tools.convert import main

    base = [f"--policy.pretrained_path={pi_bases['pi0']}", *PI_TINY_FLAGS, "--policy.swol_target_layer=1",
            *_dataset_flags(metaworld_dataset)]  # fmt: skip
    (tmp_path / "taken").mkdir()
    cases = [
        (["--policy.type=swol_pi0", *base, f"--convert_to={tmp_path / 'taken'}"], "never replaces a folder"),
        (["--policy.type=swol_pi0", *base], "`--convert_to` is not set"),
        (
            [
                "--policy.type=pi0",
                f"--policy.pretrained_path={pi_bases['pi0']}",
                *_dataset_flags(metaworld_dataset),
                f"--convert_to={tmp_path / 'x'}",
            ],
            "not one of lerobot_vla_ext's types",
        ),
        # pi0.5's architecture from a pi0 checkpoint: the strict loading names what does not match
        (["--policy.type=swol_pi05", *base, f"--convert_to={tmp_path / 'x'}"], "does not match `swol_pi05`"),
    ]
    with writer_running(tmp_path / "busy", "lerobot-vla-convert") as pid:  # another convert into that folder
        cases.append((["--policy.type=swol_pi0", *base, f"--convert_to={tmp_path / 'busy'}"],
                      f"Another lerobot-vla-convert (pid {pid}) is writing"))  # fmt: skip
        for argv, message in cases:
            assert main(argv) == 2
            err = capsys.readouterr().err.strip()  # LeRobot's own warnings may come before the error line
            errors = [line for line in err.splitlines() if line.startswith("lerobot-vla-convert: error:")]
            assert "Traceback" not in err and len(errors) == 1 and message in errors[0], err
    assert not (tmp_path / "x").exists() and list((tmp_path / "taken").iterdir()) == []
    assert not (tmp_path / "busy").exists() and not list(tmp_path.glob(".*.partial"))  # nothing staged is left


@pytest.mark.parametrize("policy_type", sorted(METHODS))
def test_cards_name_method_install_and_base(policy_type):
    from lerobot.configs import PreTrainedConfig

    # Hub-backbone types with their defaults (no hub needed to build the config), the pi family tiny.
    hub_defaults = policy_type in ("mvp", "vla_ext_oft", "swol_oft")
    config = PreTrainedConfig.get_choice_class(policy_type)() if hub_defaults else make_pi_config(policy_type)
    card = str(render_card(config, base_model="lerobot/pi05_base", dataset_repo_id="HuggingFaceVLA/libero",
                           command="lerobot-train --policy.type=x", repo_id="me/run"))  # fmt: skip
    front, body = card.split("---\n", 2)[1:]
    data = yaml.safe_load(front)
    assert data["base_model"] == "lerobot/pi05_base" and data["library_name"] == "lerobot"
    assert policy_type in data["tags"] and data["license"] == "apache-2.0"
    method, paper, _ = METHODS[policy_type]
    assert method in body and (not paper or paper in body)
    assert "pip install -e <a checkout of lerobot_policy_vla_ext>" in body and "import lerobot_policy_vla_ext" in body
    assert "Fine-tuned from [lerobot/pi05_base]" in body and "lerobot-train --policy.type=x" in body
    assert "on [HuggingFaceVLA/libero](https://huggingface.co/datasets/HuggingFaceVLA/libero)" in body
    assert data["datasets"] == "HuggingFaceVLA/libero"
    link = {"gf_vla": "qOSy2PX4xS", "mvp": "Yz2DnYBJXd"}.get(policy_type, "qR2TjMZ10B" if "swol" in policy_type else "")
    assert (f"](https://openreview.net/forum?id={link})" in body) == bool(link)
    for flag, value in key_settings(config):  # the method's settings, the sizes, chunk and learning rate
        assert f"| `{flag}` | `{value}` |" in body
    assert f"| `--policy.chunk_size` | `{config.chunk_size}` |" in body
    if policy_type == "gf_vla":
        assert f"| `--policy.gamma` | `{config.gamma}` |" in body and "`--policy.gate_placement`" in body


def test_a_local_dataset_is_named_on_the_card_but_not_linked(tmp_path, metaworld_dataset):
    """lerobot-train hands the policy its dataset (LeRobot 0.7's `_runtime_dataset_meta`): one read from a local
    folder is named in the card, with no hub link and no `datasets:` metadata (both would be dead)."""
    from lerobot.policies.factory import get_policy_class

    config = make_pi_config("gf_vla", pretrained_path="lerobot/pi05_base")
    config._runtime_dataset_meta = metaworld_dataset.meta
    get_policy_class("gf_vla")(config).save_pretrained(tmp_path)
    front, body = (tmp_path / "README.md").read_text().split("---\n", 2)[1:]
    assert f"on a local dataset (`{metaworld_dataset.meta.repo_id}`)" in body and "huggingface.co/datasets" not in body
    assert "datasets" not in yaml.safe_load(front)
    # the env the data was recorded in, from the maker record (lerobot-eval refuses another for our types)
    assert (
        f"--env.type=vla_ext_metaworld --env.task={MW_TASK} --env.camera_name=corner2 "
        f"--env.observation_height={MW_HEIGHT} --env.observation_width={MW_WIDTH} --env.fast_render=true"
    ) in body


def test_card_base_model_follows_a_converted_folder(tmp_path):
    config = make_pi_config("swol_pi0")
    (tmp_path / "conv").mkdir()
    (tmp_path / "conv" / "README.md").write_text(
        str(render_card(config, base_model="lerobot/pi0_base", converted=True))
    )
    assert base_model_of(tmp_path / "conv") == "lerobot/pi0_base"
    assert base_model_of(tmp_path / "nothing") is None and base_model_of("./local") is None
    assert base_model_of("lerobot/pi0_base") == "lerobot/pi0_base"


def test_every_save_writes_our_card_beside_the_model(tmp_path):
    """A local checkpoint has our card (README.md) too, not only a pushed one: method, base, command."""
    from lerobot.policies.factory import get_policy_class

    config = make_pi_config("gf_vla", pretrained_path="lerobot/pi05_base")
    get_policy_class("gf_vla")(config).save_pretrained(tmp_path)
    card = (tmp_path / "README.md").read_text()
    assert "base_model: lerobot/pi05_base" in card and "GateFlow" in card and "import lerobot_policy_vla_ext" in card
    assert (tmp_path / "config.json").is_file() and (tmp_path / "model.safetensors").is_file()


def test_lerobots_hub_card_carries_our_tags_and_leaves_a_users_own(monkeypatch):
    """On the hub the card is LeRobot's (`publish_trained_model` renders it with `generate_model_card` and
    uploads it last); our policies fill unset `--policy.tags` with the plugin, method and paper tags."""
    from huggingface_hub.repocard import RepoCard
    from lerobot.common.train_utils import generate_model_card
    from lerobot.policies.factory import get_policy_class

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")  # LeRobot asks the hub for the base's license unless offline
    monkeypatch.setattr(RepoCard, "validate", lambda self, repo_type=None: None)  # the hub's YAML check (online)
    config = make_pi_config("gf_vla")
    get_policy_class("gf_vla")(config)
    data = yaml.safe_load(str(generate_model_card(config)).split("---\n", 2)[1])
    assert {"lerobot_vla_ext", "gateflow", "arxiv:2512.01715", "gf_vla", "lerobot"} <= set(data["tags"])
    mine = make_pi_config("swol_pi0", tags=["mine"])
    get_policy_class("swol_pi0")(mine)
    assert mine.tags == ["mine"]
    assert "swol" not in yaml.safe_load(str(generate_model_card(mine)).split("---\n", 2)[1])["tags"]


# --- the papers' configs through the real CLIs, with only the hub names pointed at the fixtures and the sizes
# shrunk. Also set, as the run's surroundings rather than its recipe: the dataset (a local one), --steps=2,
# --batch_size=2, --num_workers=0, --trackio.enable=false (offline), --output_dir and --save_freq.
PI_SIZES = ["--policy.paligemma_size=gemma_tiny", "--policy.action_expert_size=gemma_tiny_expert",
            "--policy.vision_variant=siglip_tiny", "--policy.image_resolution=[32,32]",
            "--policy.text_tokenizer_name=lerobot_vla_ext/byte-tokenizer",
            "--policy.tokenizer_max_length=64"]  # fmt: skip
CONFIGS = Path(__file__).parents[1] / "configs"


def _run_flags(output_dir) -> list[str]:
    return ["--steps=2", "--batch_size=2", "--num_workers=0", "--trackio.enable=false", "--save_freq=2",
            "--log_freq=1", f"--output_dir={output_dir}"]  # fmt: skip


PI_PAPER_CONFIGS = [
    ("gf_vla_libero.json", "pi05", [], "gateflow/wasserstein:"),
    ("swol_pi0_paper.json", "pi0", ["--policy.swol_target_layer=1"], "swol_loss:"),  # layer 9 of 2: a size
]


@pytest.mark.slow
@pytest.mark.parametrize(("name", "kind", "sizes", "logged"), PI_PAPER_CONFIGS, ids=[c[0] for c in PI_PAPER_CONFIGS])
def test_pi_paper_config_trains_from_the_base(name, kind, sizes, logged, pi_bases, metaworld_dataset, tmp_path):
    config = [f"--config_path={CONFIGS / name}", f"--policy.pretrained_path={pi_bases[kind]}", *PI_SIZES, *sizes]
    data = _dataset_flags(metaworld_dataset)
    trained = _cli([str(BIN / "lerobot-train"), *config, *data, *_run_flags(tmp_path / "train")], cwd=tmp_path)
    assert trained.returncode == 0, trained.stderr[-3000:]
    assert logged in trained.stdout + trained.stderr
    saved = json.loads((tmp_path / "train" / "checkpoints" / "last" / "pretrained_model" / "config.json").read_text())
    paper = json.loads((CONFIGS / name).read_text())["policy"]
    for key in ("optimizer_lr", "scheduler_warmup_steps", "scheduler_decay_steps", "chunk_size", "dtype"):
        assert saved[key] == paper[key], key  # the recipe survived the flags


@pytest.mark.slow
def test_pi0fast_paper_config_trains_from_the_base_on_physical_intelligences_tokenizer(metaworld_dataset, tmp_path):
    """configs/swol_pi0fast_paper.json from a `lerobot/pi0fast_base`-shaped checkpoint, its FAST tokenizer named
    "physical-intelligence/fast" and served from a hub cache holding that repo's files (its remote-code file
    raises if run): the action tokens the base learned, our processors, and the tokenizer's copy in the
    checkpoint, in Physical Intelligence's layout."""
    from hub_fixtures import in_hub_cache, universal_fast_tokenizer
    from test_fast_tokenizer import smooth_chunks

    from lerobot_vla_ext.backbones.fast_tokenizer import UNIVERSAL_FAST

    fast = universal_fast_tokenizer(tmp_path / "fast", 2 * smooth_chunks(300))
    in_hub_cache(fast, tmp_path / "hub", UNIVERSAL_FAST)
    base = pi_base_checkpoint(tmp_path / "pi0fast_base", "pi0fast", metaworld_dataset, fast_tokenizer=fast)
    assert json.loads((base / "config.json").read_text())["type"] == "pi0_fast"
    assert "action_tokenizer_processor" in _steps(base)
    sizes = ["--policy.paligemma_size=gemma_tiny", "--policy.vision_variant=siglip_tiny",
             "--policy.image_resolution=[32,32]", "--policy.text_tokenizer_name=lerobot_vla_ext/byte-tokenizer-fast",
             "--policy.tokenizer_max_length=64", "--policy.swol_target_layer=1"]  # fmt: skip
    config = [f"--config_path={CONFIGS / 'swol_pi0fast_paper.json'}", f"--policy.pretrained_path={base}", *sizes]
    trained = _cli([str(BIN / "lerobot-train"), *config, *_dataset_flags(metaworld_dataset),
                    *_run_flags(tmp_path / "train")], cwd=tmp_path, HF_HUB_CACHE=str(tmp_path / "hub"))  # fmt: skip
    assert trained.returncode == 0, trained.stderr[-3000:]
    assert "swol_loss:" in trained.stdout + trained.stderr
    checkpoint = tmp_path / "train" / "checkpoints" / "last" / "pretrained_model"
    saved = json.loads((checkpoint / "config.json").read_text())
    assert saved["type"] == "swol_pi0fast" and saved["normalization_mapping"]["STATE"] == "QUANTILES"
    copy = checkpoint / "action_tokenizer"
    assert json.loads((copy / "processor_config.json").read_text())["min_token"] == json.loads(
        (fast / "processor_config.json").read_text())["min_token"]  # fmt: skip
    assert not list(copy.glob("*.py")) and "lerobot_vla_ext_fast_action_tokenizer" in _steps(checkpoint)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["vla_ext_oft_paper.json", "swol_oft_paper.json"])
def test_oft_paper_configs_train_from_an_openvla_checkpoint(name, metaworld_dataset, tmp_path):
    """The OFT paper configs start from OpenVLA-7B: here an openvla/openvla-7b-shaped folder (its remote-code
    files raise if run), read by name, with its own tokenizer."""
    from hub_fixtures import openvla_checkpoint

    folder, _ = openvla_checkpoint(tmp_path / "openvla-7b")
    swol = ["--policy.swol_target_layer=1"] if name.startswith("swol") else []  # layer 9 of 2: a size
    config = [f"--config_path={CONFIGS / name}", f"--policy.openvla_path={folder}", f"--policy.tokenizer_name={folder}",
              *swol]  # fmt: skip
    trained = _cli([str(BIN / "lerobot-train"), *config, *_dataset_flags(metaworld_dataset),
                    *_run_flags(tmp_path / "train")], cwd=tmp_path)  # fmt: skip
    assert trained.returncode == 0, trained.stderr[-3000:]
    output = trained.stdout + trained.stderr
    assert "OpenVLA weights from" in output and ("swol_loss:" in output) == bool(swol)
    saved = json.loads((tmp_path / "train" / "checkpoints" / "last" / "pretrained_model" / "config.json").read_text())
    paper = json.loads((CONFIGS / name).read_text())["policy"]
    assert saved["sequence_layout"] == "oft" and saved["clip_normalized"] is True
    for key in ("optimizer_lr", "lora_rank", "chunk_size", "vision_image_size"):
        assert saved[key] == paper[key], key


@pytest.mark.slow
def test_an_openvla_start_converts_then_trains_lerobots_lora_adapter(metaworld_dataset, tmp_path):
    """`--peft` needs a LeRobot checkpoint to rebuild the adapter's base from: lerobot-vla-convert writes one from
    OpenVLA-7B (`--policy.openvla_path`, OFT's own LoRA off), and `lerobot-train --peft` trains an adapter on it."""
    from hub_fixtures import openvla_checkpoint

    folder, _ = openvla_checkpoint(tmp_path / "openvla-7b")
    config = [f"--config_path={CONFIGS / 'vla_ext_oft_paper.json'}", f"--policy.openvla_path={folder}",
              f"--policy.tokenizer_name={folder}", "--policy.lora_rank=0"]  # fmt: skip
    converted = _cli([str(BIN / "lerobot-vla-convert"), *config, *_dataset_flags(metaworld_dataset),
                      f"--convert_to={tmp_path / 'converted'}"], cwd=tmp_path)  # fmt: skip
    assert converted.returncode == 0, converted.stderr[-3000:]
    assert f"checkpoint from {folder}" in converted.stdout
    trained = _cli([str(BIN / "lerobot-train"), f"--policy.path={tmp_path / 'converted'}", "--peft.method_type=LORA",
                    "--peft.r=4",
                    *_dataset_flags(metaworld_dataset), *_run_flags(tmp_path / "train")], cwd=tmp_path)  # fmt: skip
    assert trained.returncode == 0, trained.stderr[-3000:]
    checkpoint = tmp_path / "train" / "checkpoints" / "last" / "pretrained_model"
    adapter = json.loads((checkpoint / "adapter_config.json").read_text())
    assert adapter["base_model_name_or_path"] == str(tmp_path / "converted") and "model.action_head" in adapter[
        "modules_to_save"]  # fmt: skip


@pytest.mark.slow
def test_mvp_paper_configs_pretrain_then_finetune_on_the_paper_backbones(tmp_path):
    from conftest import make_synthetic_config
    from hub_fixtures import dinov2_with_registers, llama, siglip

    from lerobot_vla_ext.data import make_synthetic_dataset

    dataset = make_synthetic_dataset(make_synthetic_config(tmp_path / "data", action_layout="xyz_rpy_gripper",
                                                           num_episodes=2, min_length=16, max_length=18))  # fmt: skip
    hub = tmp_path / "hub"
    names = [str(dinov2_with_registers(hub / "dinov2")), str(siglip(hub / "siglip")), str(llama(hub / "llama"))]
    backbones = [f'--policy.vision_backbones=["{names[0]}","{names[1]}"]', f"--policy.language_model={names[2]}",
                 f"--policy.tokenizer_name={names[2]}"]  # fmt: skip
    sizes = ["--policy.dit_width=32", "--policy.dit_depth=1", "--policy.dit_heads=4"]
    data = ["--dataset.repo_id=local/synthetic", f"--dataset.root={dataset.root}"]
    pretrain = _cli([str(BIN / "lerobot-train"), f"--config_path={CONFIGS / 'mvp_pretrain_paper.json'}", *backbones,
                     *sizes, *data, *_run_flags(tmp_path / "pretrain")], cwd=tmp_path)  # fmt: skip
    assert pretrain.returncode == 0, pretrain.stderr[-3000:]
    checkpoint = tmp_path / "pretrain" / "checkpoints" / "last" / "pretrained_model"
    saved = json.loads((checkpoint / "config.json").read_text())
    assert sorted(saved["backbone_configs"]) == sorted(names) and saved["vision_image_size"] == 224
    assert saved["backbone_configs"][names[1]]["model_type"] == "siglip_vision_model"  # the tower, not the dual
    finetune = _cli([str(BIN / "lerobot-train"), f"--config_path={CONFIGS / 'mvp_finetune_paper.json'}",
                     f"--policy.pretrained_path={checkpoint}", *backbones, *sizes, *data,
                     *_run_flags(tmp_path / "finetune")], cwd=tmp_path)  # fmt: skip
    assert finetune.returncode == 0, finetune.stderr[-3000:]
    assert json.loads((tmp_path / "finetune" / "checkpoints" / "last" / "pretrained_model" / "config.json")
                      .read_text())["history_length"] == 128  # fmt: skip


# --- evaluation: observations against the checkpoint's input features (lerobot_vla_ext.observations) -------------
def test_inference_with_lerobots_visual_memory_passes_its_stacked_frames_and_refuses_another_size():
    """LeRobot pi0.5's MEM stacks past frames at inference, (B, frames, C, H, W): the check takes them (the memory
    task's lerobot-eval failed on it), and still refuses other image sizes."""
    import torch
    from conftest import PI_IMAGE, make_pi_batch
    from lerobot.policies.factory import get_policy_class

    from lerobot_vla_ext.checks import ConfigError

    config = make_pi_config("vla_ext_pi05", use_visual_memory=True, memory_frames=3, memory_stride=1,
                            memory_temporal_attention_every=1, n_action_steps=1)  # fmt: skip
    policy = get_policy_class("vla_ext_pi05")(config)
    policy.reset()
    batch = {k: v for k, v in make_pi_batch(2).items() if k != "action"}
    for _ in range(2):  # the second call plans from two stacked frames
        assert policy.select_action(batch).shape[0] == 2
    bigger = dict(batch, **{"observation.images.front": torch.rand(2, 3, 2 * PI_IMAGE, 2 * PI_IMAGE)})
    policy.reset()
    with pytest.raises(ConfigError, match=r"`observation.images.front` is \(3, 3, 64, 64\) from the env, "
                       r"\(3, 3, 32, 32\) in training"):  # fmt: skip
        policy.select_action(bigger)


def test_inference_refuses_observations_unlike_training():
    import torch
    from conftest import PI_IMAGE, make_pi_batch
    from lerobot.policies.factory import get_policy_class

    from lerobot_vla_ext.checks import ConfigError

    config = make_pi_config("vla_ext_pi05")
    policy = get_policy_class("vla_ext_pi05")(config)
    batch = {k: v for k, v in make_pi_batch(2).items() if k != "action"}
    assert policy.predict_action_chunk(batch).shape[0] == 2  # the training shapes pass
    bigger = dict(batch, **{"observation.images.front": torch.rand(2, 3, 2 * PI_IMAGE, 2 * PI_IMAGE)})
    with pytest.raises(ConfigError, match=r"`observation.images.front` is \(3, 64, 64\) from the env, \(3, 32, 32\)"):
        policy.select_action(bigger)
    with pytest.raises(ConfigError, match=r"`observation.state` is \(7,\) from the env, \(4,\) in training"):
        policy.predict_action_chunk(dict(batch, **{"observation.state": torch.rand(2, 7)}))
    without = {k: v for k, v in batch.items() if k != "observation.images.front"}
    with pytest.raises(ConfigError, match=r"trained on \['observation.images.front'\] too"):
        policy.predict_action_chunk(without)
    assert (
        policy.predict_action_chunk(
            dict(batch, **{"observation.images.extra": bigger["observation.images.front"]})
        ).shape[0]
        == 2
    )  # fmt: skip  (a key the checkpoint does not read is ignored)
