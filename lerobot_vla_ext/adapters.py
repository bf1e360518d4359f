"""Default PEFT targets for LeRobot's `--peft` (0.7's `PreTrainedPolicy.wrap_with_peft`), per type.

`lerobot-train --peft.method_type=LORA ...` freezes the whole policy, then trains only what the PEFT config
names: adapters on its `target_modules`, and its `modules_to_save` in full (saved with the adapter). A policy
gives the defaults through `_get_default_peft_targets`. What a method adds to a pretrained base (GateFlow's
P_obs, P_act and E; SWOL's P_pred; MVP's memory and DiT head) has no pretrained weights for an adapter to start
from: it trains in full, or the method would never act (GF-VLA with E at its zero init would be PI05 with
LoRA). `PeftDefaults` gives every type of ours those defaults and refuses a config that leaves modules new to
the checkpoint untrained.

Per type (the docs/usage.md table says the same):
    vla_ext_pi0 / vla_ext_pi05   LeRobot's PI0 / PI05 defaults (expert q/v + the action / time projections)
    gf_vla                       PI05's + in full: model.gateflow (P_obs, P_act, E), model.warmup (its step count)
    swol_pi0 / swol_pi05         the base's + in full: model.swol_predictor (P_pred)
    vla_ext_pi0fast              LoRA on the LM's attention and MLP (openpi's `gemma_2b_lora`); no expert
    swol_pi0fast                 pi0-FAST's + model.swol_predictor
    vla_ext_oft / swol_oft       LoRA on every linear layer of the LM and the pretrained towers (OFT's own
                                 LoRA, `add_lora`; the projector's too under `lora_targets="all_linear"`); in
                                 full: the projector otherwise, proprio projector, action head (+ P_pred)
    mvp                          LoRA as OFT's; in full: projector, action embedding, cognition token, DiT head
"""

import re
from typing import ClassVar

from torch import nn

from lerobot_vla_ext.checkpoints import checkpoint_config
from lerobot_vla_ext.checks import ConfigError


def exact_pattern(names: list[str], model: nn.Module) -> str:
    """A regular expression PEFT fullmatches against `model`'s module names that selects exactly `names`.

    Layer indices become `\\d+` where that selects nothing else (every layer of a stack); a stack with some layers
    left out (a tower read below its last block) keeps its names one by one."""
    chosen, others = set(names), {name for name, _ in model.named_modules()} - set(names)
    groups: dict[str, list[str]] = {}
    for name in sorted(chosen):
        groups.setdefault(re.sub(r"(?<=\\\.)\d+(?=\\\.|$)", r"\\d+", re.escape(name)), []).append(name)
    parts = []
    for general, members in groups.items():
        if any(re.fullmatch(general, other) for other in others):
            parts += [re.escape(name) for name in members]
        else:
            parts.append(general)
    return "|".join(f"(?:{part})" for part in parts)


def linear_layers(module: nn.Module, prefix: str, skip: set[int] = frozenset()) -> list[str]:
    """Names (under `prefix`) of `module`'s nn.Linear layers, but those whose weight is in `skip`."""
    return [f"{prefix}.{name}" for name, child in module.named_modules()
            if isinstance(child, nn.Linear) and id(child.weight) not in skip]  # fmt: skip


def saves(modules_to_save: list[str] | None, name: str) -> bool:
    """Whether PEFT's `modules_to_save` matching (the name, or a suffix of it at a dot) selects module `name`."""
    return any(name == entry or name.endswith(f".{entry}") for entry in modules_to_save or ())


class PeftDefaults:
    """Mixin before LeRobot's policy class: `--peft` defaults that train what our method adds (module docstring)."""

    # Modules a method adds to its base type, by name: trained in full under `--peft` (`modules_to_save`).
    method_modules: ClassVar[tuple[str, ...]] = ()

    def adapter_targets(self) -> str | list[str] | None:
        """The layers that get adapters, when LeRobot's base class has no default (None: keep LeRobot's)."""
        return None

    def trained_in_full(self) -> list[str]:
        """The base type's own modules that train in full under `--peft` (new heads, projectors)."""
        return []

    def _get_default_peft_targets(self) -> dict:
        lerobot = super()._get_default_peft_targets() or {}  # LeRobot's PI0 / PI05 defaults, None for the others
        targets = self.adapter_targets() or lerobot.get("target_modules")
        full = [*lerobot.get("modules_to_save", []), *self.trained_in_full(), *self.method_modules]
        return {"target_modules": targets, "modules_to_save": list(dict.fromkeys(full))}

    def _validate_peft_config(self, peft_config) -> None:
        """LeRobot's (a `--policy.pretrained_path` is required), then: modules the checkpoint did not hold (a base
        type's checkpoint under our type) must train, or they stay at their initial values."""
        super()._validate_peft_config(peft_config)
        saved = checkpoint_config(self.config.pretrained_path, self.config.pretrained_revision) or {}
        if saved.get("type") in (None, self.name):
            return
        fresh = [name for name in self.method_modules if not saves(peft_config.modules_to_save, name)]
        if fresh:
            raise ConfigError(
                f"--peft.full_training_modules={list(peft_config.modules_to_save or [])} leaves {', '.join(fresh)} "
                f"untrained, but the `{saved['type']}` checkpoint {self.config.pretrained_path} does not hold them "
                f"(they start at their initial values): keep them in the list, e.g. leave the flag out for "
                f"{self._get_default_peft_targets()['modules_to_save']}."
            )


def backbone_adapter_targets(policy: nn.Module, projector: bool = False) -> str:
    """`vla_ext_oft` / `mvp`: every nn.Linear of the LM (`model.language_model`) and of each pretrained tower
    (`model.visual.encoders.<i>.model`) that the patch tokens read (a tower's `unread_parameters` are left out),
    as OFT's own LoRA (`add_lora`) adapts them; with `projector`, the projector's (`model.visual.mlp`) too."""
    model = policy.model
    names = linear_layers(model.language_model, "model.language_model")
    if projector:
        names += linear_layers(model.visual.mlp, "model.visual.mlp")
    for index, encoder in enumerate(model.visual.encoders):
        if encoder.kind != "cnn":  # the CNN is not pretrained: it trains in full (`fully_trained_towers`)
            unread = {id(parameter) for parameter in encoder.unread_parameters()}
            names += linear_layers(encoder.model, f"model.visual.encoders.{index}.model", unread)
    return exact_pattern(names, policy)


def fully_trained_towers(policy: nn.Module) -> list[str]:
    """The towers with no pretrained weights (the CNN presets), trained in full under `--peft`."""
    return [f"model.visual.encoders.{index}" for index, encoder in enumerate(policy.model.visual.encoders)
            if encoder.kind == "cnn"]  # fmt: skip
