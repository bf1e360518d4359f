"""pi0 / pi0.5's joint layer i (VLM layer i + action expert layer i) as one module: an FSDP2 wrap unit.

LeRobot's joint prefix + suffix pass runs each layer pair through the module-level `compute_layer_complete`,
which reads both layers' weights (`input_layernorm`, `self_attn.q_proj`, ..., `mlp`) without calling either
layer's forward. FSDP2 gathers a unit's parameters in the unit's forward hooks, so neither layer can be a unit
of its own: the joint step has to be the forward of a module that holds both. `JointLayer` is that module.

Names stay LeRobot's. A `JointLayer` holds its two layers without registering them, and the model's two layer
lists keep them registered (`PairedLayers`): `named_modules()`, `named_parameters()`, `state_dict()`,
`named_children()` (torch's distributed state-dict API, accelerate's wrap search) and so PEFT targets,
checkpoints, DCP shards and `lerobot/pi05_base` keys are exactly LeRobot's. Only the traversals by `children()`
(FSDP2's choice of what each unit manages, `.to()`, `.train()`, `.apply()`) reach the layers through their
`JointLayer` instead, so that each layer is managed by its pair's unit and not by the root.

The other passes, LeRobot's prefix-only pass (inference, with a KV cache) and suffix-only denoising steps, call
the layers' own forward through transformers' layer loop. Sharded, each such call gathers its pair for the
call (`JointLayer.gathered`); those passes run without gradients (LeRobot's `sample_actions`, SWOL's target
pass), and one with gradients is refused, since FSDP2 would not reduce its gradients.

Usage (what `ConfigurableSizesMixin` does)::

    model.joint_layers = pair_layers(model.paligemma.model.language_model, model.gemma_expert.model,
                                     compute_layer_complete)
    hidden = model.joint_layers[i](hidden, mask_4d, position_ids, adarms_cond, rotary_emb=rotary_emb)
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager

import torch
from torch import Tensor, nn
from torch.distributed.fsdp import FSDPModule

PrefixTransform = Callable[[Tensor], Tensor]  # the prefix stream entering the layer (B, T, D) -> its replacement


class PairedLayers(nn.ModuleList):
    """A model's decoder layers when each belongs to a `JointLayer`: registered here (names, state dict, PEFT,
    `named_children`), reached by `children()` through the pairs (module docstring)."""

    def children(self) -> Iterator[nn.Module]:
        return iter(())


class JointLayer(nn.Module):
    """Layer i of the VLM and of the action expert; its forward is LeRobot's joint step for that layer.

    `compute` is LeRobot's `compute_layer_complete` of the base (pi0's or pi0.5's, whose signatures differ in
    the options pi0.5 adds); the layers are LeRobot's own modules.
    """

    def __init__(self, vlm_layer: nn.Module, expert_layer: nn.Module, compute: Callable) -> None:
        super().__init__()
        object.__setattr__(self, "layers", (vlm_layer, expert_layer))  # held, not registered (module docstring)
        self.compute = compute
        self._set_gathered(None)
        for layer in self.layers:
            layer.register_forward_pre_hook(self._gather_for_call)
            layer.register_forward_hook(self._release_after_call)

    # --- what FSDP2, .to() and .train() traverse (named_children() stays empty: the names are the lists') --------
    def children(self) -> Iterator[nn.Module]:
        yield from self.layers

    def named_modules(self, memo=None, prefix: str = "", remove_duplicate: bool = True):
        """`nn.Module.named_modules` with the two layers (as `vlm`, `expert`): FSDP2 finds the pair's parameters
        this way. From the model's root the layers come first under LeRobot's names, so these entries are
        duplicates there (dropped unless `remove_duplicate=False`)."""
        memo = set() if memo is None else memo
        if self in memo:
            return
        if remove_duplicate:
            memo.add(self)
        yield prefix, self
        for name, module in zip(("vlm", "expert"), self.layers, strict=True):
            yield from module.named_modules(memo, f"{prefix}.{name}" if prefix else name, remove_duplicate)

    # --- the joint step --------------------------------------------------------------------------------------------
    def forward(self, inputs_embeds: list[Tensor], attention_mask: Tensor, position_ids: Tensor,
                adarms_cond: list[Tensor | None], *, rotary_emb: nn.Module,
                prefix_transform: PrefixTransform | None = None, checkpoint: bool = False,
                **options) -> list[Tensor]:  # fmt: skip
        """[prefix (B, T, D_vlm), suffix (B, S, D_expert)] entering this layer -> leaving it.

        `prefix_transform` replaces the prefix stream before the layer (GF-VLA's gate at `gate_layer`), inside
        this forward so that what it reads of the layer (its input norm) is gathered; `checkpoint` recomputes
        the layer in backward (LeRobot's gradient checkpointing, per layer as its own loop does); `options` are
        the base's `compute_layer_complete` options (pi0.5: fp32_attention, knowledge_insulation, ...).
        """
        outer = self._gathered_for
        self._set_gathered(self)  # FSDP2's hooks gathered the pair for this forward
        try:
            if prefix_transform is not None:
                inputs_embeds = [prefix_transform(inputs_embeds[0]), inputs_embeds[1]]
            kwargs = {"layers": self.layers, "rotary_emb": rotary_emb, **options}
            args = (inputs_embeds, attention_mask, position_ids, adarms_cond)
            if checkpoint:
                return torch.utils.checkpoint.checkpoint(
                    self.compute, *args, use_reentrant=False, preserve_rng_state=False, **kwargs
                )
            return self.compute(*args, **kwargs)
        finally:
            self._set_gathered(outer)

    # --- a member layer's own forward, or a read of its weights, outside the joint step ----------------------------
    def _set_gathered(self, owner: nn.Module | None) -> None:
        """Who gathered the pair now: itself (its forward, `gathered`), a member layer (its own forward), or None.
        A plain reference (`nn.Module.__setattr__` would register a module value as a child)."""
        object.__setattr__(self, "_gathered_for", owner)

    def is_sharded(self) -> bool:
        return isinstance(self, FSDPModule)  # fully_shard swaps the module's class

    @contextmanager
    def gathered(self) -> Iterator[None]:
        """The pair's full parameters inside the block (a no-op unless sharded and not already gathered)."""
        if not self.is_sharded() or self._gathered_for is not None:
            yield
            return
        self._set_gathered(self)
        self.unshard()
        try:
            yield
        finally:
            self.reshard()
            self._set_gathered(None)

    def _gather_for_call(self, layer: nn.Module, args) -> None:
        if not self.is_sharded() or self._gathered_for is not None:
            return
        if torch.is_grad_enabled() and any(p.requires_grad for p in layer.parameters()):
            raise RuntimeError(
                "A pass with gradients through a pi layer's own forward (not the joint prefix + suffix step) on an "
                "FSDP2-sharded model: its gradients would not be reduced across ranks. Run it under torch.no_grad()."
            )
        self._set_gathered(layer)
        self.unshard()

    def _release_after_call(self, layer: nn.Module, args, output) -> None:
        if self._gathered_for is layer:
            self.reshard()
            self._set_gathered(None)


def pair_layers(language_model: nn.Module, expert_model: nn.Module, compute: Callable) -> nn.ModuleList:
    """The `JointLayer`s of a VLM and an action expert of equal depth; both models' `layers` become
    `PairedLayers` holding the same layer modules (same names)."""
    vlm, expert = list(language_model.layers), list(expert_model.layers)
    if len(vlm) != len(expert):
        raise ValueError(f"The VLM and the action expert must have the same depth. Got {len(vlm)} and {len(expert)}.")
    language_model.layers, expert_model.layers = PairedLayers(vlm), PairedLayers(expert)
    return nn.ModuleList(JointLayer(a, b, compute) for a, b in zip(vlm, expert, strict=True))
