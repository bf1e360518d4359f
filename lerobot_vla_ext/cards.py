"""Hub model cards for our policy types: method and paper, `base_model`, the install line, the command.

LeRobot's card says "This is a gf_vla policy" and names no base model for types it does not know. Ours
(`render_card`, written as README.md by every policy of ours at each save (`CardMixin`) and by
`lerobot-vla-convert`) says what a reader needs to load the checkpoint: that the
`lerobot_policy_vla_ext` package must be installed and imported, which method and paper, what it was
fine-tuned from. `base_model` is a hub repo id only: a local folder is followed to the base it records in its
own card (what `lerobot-vla-convert` writes), so a run trained from a converted checkpoint still names
`lerobot/pi0_base`.
"""

from __future__ import annotations

import shlex
import sys
from pathlib import Path

from huggingface_hub import ModelCard, ModelCardData

from lerobot_vla_ext.checks import is_path_like
from lerobot_vla_ext.io import sha256_file, write_text_atomic

DISTRIBUTION = "lerobot_policy_vla_ext"
MODEL_SHA256 = "model_sha256"  # the card's metadata key for its model.safetensors' sha256
# Not on PyPI yet: the card says how to install from a source checkout or a built wheel.
INSTALL = (
    f"# {DISTRIBUTION} is not on PyPI yet: install a checkout, or its wheel\n"
    f"# ({DISTRIBUTION}-<version>-py3-none-any.whl)\npip install -e <a checkout of {DISTRIBUTION}>"
)

GATEFLOW = ("GateFlow (GF-VLA)", "GateFlow: Mitigating Shortcut Learning in VLA Models via Gated Flow Matching")
SWOL = ("SWOL (hidden-space world modeling)", "On the Representation Degradation in Vision-Language-Action Models")
MVP = ("MVP (memory-based VLA, SO(3) feedback learning)",
       "MVP: Memory-Enhanced Vision-Language-Action Policy with Feedback Learning")  # fmt: skip
METHODS: dict[str, tuple[str, str, str]] = {
    # type: (method, paper title, what the policy is)
    "gf_vla": (*GATEFLOW, "LeRobot's pi0.5 with GateFlow's transport-guided gate on the prefix features"),
    "swol_pi0": (*SWOL, "LeRobot's pi0 trained with SWOL's world-modeling auxiliary loss"),
    "swol_pi05": (*SWOL, "LeRobot's pi0.5 trained with SWOL's world-modeling auxiliary loss"),
    "swol_pi0fast": (*SWOL, "LeRobot's pi0-FAST trained with SWOL's world-modeling auxiliary loss"),
    "swol_oft": (*SWOL, "an OpenVLA-OFT-style VLA trained with SWOL's world-modeling auxiliary loss"),
    "mvp": (*MVP, "a DINOv2 + SigLIP + Llama VLA with episodic memory and a DiT diffusion action head"),
    "vla_ext_pi0": ("pi0 baseline", "", "LeRobot's pi0 with configurable backbone sizes (the SWOL baseline)"),
    "vla_ext_pi05": ("pi0.5 baseline", "", "LeRobot's pi0.5 with configurable backbone sizes (the GF-VLA baseline)"),
    "vla_ext_pi0fast": (
        "pi0-FAST baseline",
        "",
        "LeRobot's pi0-FAST with configurable backbone sizes and an offline FAST action tokenizer (a SWOL base)",
    ),
    "vla_ext_oft": (
        "OpenVLA-OFT baseline",
        "",
        "an OpenVLA-OFT-style VLA (DINOv2 + SigLIP into a Llama LM, parallel "
        "decoding, L1 action head, LoRA; a SWOL base)",
    ),
}

# The papers' public pages (GateFlow's later version: DiG-Flow, arXiv 2512.01715)
PAPER_LINKS = {
    GATEFLOW[1]: "https://openreview.net/forum?id=qOSy2PX4xS",
    SWOL[1]: "https://openreview.net/forum?id=qR2TjMZ10B",
    MVP[1]: "https://openreview.net/forum?id=Yz2DnYBJXd",
}
# The settings a reader of the card needs first, per method (each shown when the config has it)
COMMON_FIELDS = ("chunk_size", "n_action_steps", "optimizer_lr")
METHOD_FIELDS = {
    "gf_vla": ("gamma", "temperature", "num_projections", "transport_dim", "gate_placement", "gate_action_target",
               "gate_layer", "gate_input_norm", "gate_stop_gradient", "enhance_init", "refinement_iterations"),
    "swol": ("swol_mode", "swol_weight", "swol_input_layer", "swol_target_layer", "swol_predictor",
             "swol_future_offset"),
    "mvp": ("history_length", "pool_size", "dit_width", "dit_depth", "num_inference_steps", "cfg_scale",
            "repeated_diffusion_steps"),
    "oft": ("lora_rank", "use_proprio", "attention_mode"),
    "pi": ("paligemma_size", "action_expert_size", "vision_variant"),
}  # fmt: skip


def key_settings(config) -> list[tuple[str, str]]:
    """(flag, value) of the settings the card lists for `config`'s type: the method's, the backbone sizes, the
    chunk and the learning rate."""
    kind = config.type
    groups = [METHOD_FIELDS[k] for k in ("gf_vla", "swol", "mvp", "oft") if k in kind]
    groups += [METHOD_FIELDS["pi"], COMMON_FIELDS]
    names = dict.fromkeys(name for group in groups for name in group if hasattr(config, name))
    return [(f"--policy.{name}", _as_flag(getattr(config, name))) for name in names]


def _as_flag(value) -> str:
    """A value as lerobot-train's command line spells it: true / false / null, lists as [a,b]."""
    if value is None or isinstance(value, bool):
        return "null" if value is None else str(value).lower()
    if isinstance(value, list | tuple):
        return "[" + ",".join(_as_flag(item) for item in value) + "]"
    return str(value)


def dataset_on_the_hub(config) -> tuple[str | None, bool]:
    """(repo id, whether it can be linked) of the dataset lerobot-train passes the policy (LeRobot 0.7's
    `_runtime_dataset_meta`): a dataset read from outside LeRobot's hub cache ($HF_LEROBOT_HOME) is local, and
    gets no hub link."""
    meta = getattr(config, "_runtime_dataset_meta", None)
    if meta is None:
        return None, False
    from lerobot.utils.constants import HF_LEROBOT_HOME

    root = Path(meta.root).resolve()
    return meta.repo_id, root.is_relative_to(Path(HF_LEROBOT_HOME).resolve()) and not is_path_like(meta.repo_id)


def eval_flags_of_the_data(config) -> str | None:
    """The lerobot-eval env flags that render as the training data was recorded, from the maker record of the
    dataset lerobot-train passed the policy (MetaWorld data of `lerobot-vla-data`: camera, size, fast render);
    None for other data. lerobot-eval refuses other ones for our types (`lerobot_vla_ext.envs.render`); the card
    gives them to every reader, LeRobot's own policy types trained on our data included."""
    from lerobot_vla_ext.envs.render import ENV_FLAGS, metaworld_maker_options, render_options_of_the_data

    render = render_options_of_the_data(config)
    if "camera_name" not in render:
        return None
    tasks = str(metaworld_maker_options(config).get("tasks", ""))
    task = tasks if tasks and "," not in tasks and tasks.endswith("-v3") else "<one task of the data>"
    render.setdefault("fast_render", True)
    flags = " ".join(f"{ENV_FLAGS[name]}={str(value).lower() if isinstance(value, bool) else value}"
                     for name, value in render.items())  # fmt: skip
    return f"--env.type=vla_ext_metaworld --env.task={task} {flags}"


TEMPLATE = """---
{{ card_data }}
---

# {{ policy_type }}: {{ method }}

{{ summary }}{% if paper %}, from the paper [*{{ paper }}*]({{ paper_link }}){% endif %}, implemented by the
`{{ distribution }}` package as a LeRobot plugin policy.
{% if converted %}
Not trained yet: written by `lerobot-vla-convert` from {{ base_model or converted_from }} (its weights, the
tensors new to it freshly initialized) with this type's processors, to be trained with
`lerobot-train --policy.path=<this folder>`{% if dataset %} on {{ dataset }}{% endif %}.
{% elif base_model %}
Fine-tuned from [{{ base_model }}](https://huggingface.co/{{ base_model }}){{ on_dataset }}.
{% elif dataset %}
Trained on {{ dataset_text }}.
{% endif %}{% if eval_flags %}
Its data was recorded in this env; evaluate in the same one (the same camera, size and rendering):
`lerobot-eval --policy.path=<this folder> {{ eval_flags }}`.
{% endif %}{% if settings %}
## Key settings

| flag | value |
|---|---|
{% for flag, value in settings %}| `{{ flag }}` | `{{ value }}` |
{% endfor %}
Every other setting is in `config.json` (and the training run's `train_config.json`). Evaluation results are
not part of the card: `lerobot-eval` writes them to its own `eval_info.json`.
{% endif %}
## Load it

The type `{{ policy_type }}` is registered by the `{{ distribution }}` package; without it LeRobot reports
`Policy type '{{ policy_type }}' is not registered`.

```bash
{{ install }}
lerobot-eval --policy.path={{ repo_or_folder }} --env.type=<your env> ...   # LeRobot's CLIs find the plugin
```

In a Python script, import the plugin before LeRobot reads the config:

```python
import lerobot_policy_vla_ext  # registers {{ policy_type }} and the other lerobot_vla_ext types
from lerobot.policies.factory import get_policy_class

policy = get_policy_class("{{ policy_type }}").from_pretrained("{{ repo_or_folder }}")
```
{% if command %}
## How it was made

```bash
{{ command }}
```
{% endif %}"""


def base_model_of(pretrained_path) -> str | None:
    """The hub repo id a checkpoint descends from: a local folder's own card's `base_model`, else the path
    itself when it reads as a hub repo id (owner/name), else None."""
    if not pretrained_path:
        return None
    local = Path(str(pretrained_path)).expanduser()
    if local.is_dir():
        card = local / "README.md"
        if card.is_file():
            base = ModelCard.load(card).data.to_dict().get("base_model")
            return base if isinstance(base, str) else None
        return None
    text = str(pretrained_path)
    return text if text.count("/") == 1 and not is_path_like(text) else None


def render_card(config, *, base_model: str | None = None, dataset_repo_id: str | None = None,
                command: str | None = None, license: str | None = None, tags: list[str] | None = None,
                repo_id: str | None = None, converted: bool = False, model_sha256: str | None = None,
                dataset_linked: bool = True, eval_flags: str | None = None) -> ModelCard:  # fmt: skip
    """Our card for `config.type` (its `base_model` resolved by `base_model_of`); `converted`: written by
    lerobot-vla-convert, not trained yet; `model_sha256`: the sha256 of the model.safetensors beside it
    (`recorded_model_sha256` reads it back, and loading checks it); `dataset_linked`: the dataset is on the hub
    (a local one is named, not linked)."""
    if config.type not in METHODS:
        raise ValueError(f"No card for policy type {config.type!r}; known: {sorted(METHODS)}.")
    method, paper, summary = METHODS[config.type]
    base = base_model_of(base_model)
    data = ModelCardData(
        license=license or "apache-2.0",
        library_name="lerobot",
        pipeline_tag="robotics",
        tags=sorted(set(tags or []) | set(config.tags or hub_tags(config.type)) | {"robotics", "lerobot", config.type}),
        model_name=config.type,
        datasets=dataset_repo_id if dataset_linked else None,
        base_model=base,
        **({MODEL_SHA256: model_sha256} if model_sha256 else {}),
    )
    folder = repo_id or getattr(config, "repo_id", None) or "<this repo or folder>"
    dataset_text = (f"[{dataset_repo_id}](https://huggingface.co/datasets/{dataset_repo_id})" if dataset_linked
                    else f"a local dataset (`{dataset_repo_id}`)")  # fmt: skip
    return ModelCard.from_template(
        data,
        template_str=TEMPLATE,
        policy_type=config.type,
        method=method,
        paper=paper,
        summary=summary,
        distribution=DISTRIBUTION,
        install=INSTALL,
        base_model=base,
        dataset=dataset_repo_id,
        dataset_text=dataset_text,
        on_dataset=f" on {dataset_text}" if dataset_repo_id else "",
        paper_link=PAPER_LINKS.get(paper, ""),
        settings=[] if converted else key_settings(config),
        eval_flags=eval_flags,
        command=command,
        converted=converted,
        converted_from=base_model,
        repo_or_folder=folder,
    )  # not `card.validate()`: it asks the hub; tests/test_real_path.py parses the card


def write_card(folder: str | Path, config, **kwargs) -> Path:
    """`render_card(config, **kwargs)` as `folder/README.md`, written atomically, with the sha256 of the
    folder's model.safetensors when it has one."""
    weights = Path(folder) / "model.safetensors"
    if weights.is_file():
        kwargs.setdefault("model_sha256", sha256_file(weights))
    return write_text_atomic(Path(folder) / "README.md", str(render_card(config, **kwargs)))


def recorded_model_sha256(folder: str | Path) -> str | None:
    """The `model_sha256` our card in `folder` recorded for its model.safetensors (None: no card of ours, or
    one written before 0.2.0)."""
    card = Path(folder) / "README.md"
    if not card.is_file():
        return None
    try:
        value = ModelCard.load(card).data.to_dict().get(MODEL_SHA256)
    except Exception:  # not a card with front matter: nothing recorded
        return None
    return value if isinstance(value, str) else None


def run_command() -> str:
    """This process's command line (the lerobot-train call that trained the policy, when it pushes)."""
    return shlex.join([Path(sys.argv[0]).name, *sys.argv[1:]])


METHOD_TAGS = {"gf_vla": ["gateflow", "arxiv:2512.01715"], "swol_pi0": ["swol"], "swol_pi05": ["swol"],
               "swol_pi0fast": ["swol"], "swol_oft": ["swol"], "mvp": ["mvp", "memory"]}  # fmt: skip


def hub_tags(policy_type: str) -> list[str]:
    """The tags our types carry on the hub: the plugin, the method, and the arXiv page where one exists (the
    hub links `arxiv:` tags to the paper; GateFlow's later version is DiG-Flow, arXiv 2512.01715)."""
    return ["lerobot_vla_ext", *METHOD_TAGS.get(policy_type, ["baseline"])]


class CardMixin:
    """Our card as `README.md` beside every save of the policy (lerobot-train's `pretrained_model/` at each
    checkpoint, `save_pretrained`, the folder `push_to_hub` uploads); placed before LeRobot's policy class in
    the bases. LeRobot 0.7 no longer calls a policy's `generate_model_card`: `publish_trained_model` renders
    its own card with the free `generate_model_card(model_cfg, ...)` and uploads it after the model, so on the
    hub LeRobot's card replaces this one (docs/lerobot_0_7.md). What reaches that card from us is the config:
    `--policy.tags` (left unset, our `hub_tags`: plugin, method, paper), `--policy.license` and the base model
    (`pretrained_path` when it is a hub repo)."""

    @staticmethod
    def tag_for_the_hub(config) -> None:
        """Called by our policies' `__init__`: unset `--policy.tags` become `hub_tags` (given ones stay)."""
        if config.tags is None:
            config.tags = hub_tags(config.type)

    def _save_pretrained(self, save_directory) -> None:
        """LeRobot's save (`lerobot_vla_ext.sharding.save_weights`: its own, safe for sharded gathers), then our
        card."""
        from lerobot.distributed import is_main_process

        from lerobot_vla_ext.sharding import save_weights

        save_weights(self, save_directory)
        if is_main_process():  # the rank that wrote the files (LeRobot gates its own writes the same way)
            dataset, linked = dataset_on_the_hub(self.config)
            base = self.config.pretrained_path or getattr(self.config, "openvla_path", None)  # OFT from OpenVLA
            write_card(save_directory, self.config, base_model=base, command=run_command(),
                       repo_id=getattr(self.config, "repo_id", None), dataset_repo_id=dataset,
                       dataset_linked=linked, eval_flags=eval_flags_of_the_data(self.config))  # fmt: skip
