"""`gf_vla`: GateFlow inside LeRobot's pi0.5 (paper: OpenReview qOSy2PX4xS, Algorithms 1 and 2).

H is the prefix (image + language) residual stream entering VLM layer `gate_layer` (config docs), or, with
`gate_placement="suffix"` (the authors' code), the action expert's input tokens `action_in_proj(x_t)`;
GateFlow (lerobot_vla_ext/methods/gateflow.py) replaces it by H^ = H + gamma * E(X * g).

Training (Algorithm 1): the joint prefix + suffix pass (`ConfigurablePaliGemmaWithExpert.joint_forward`, LeRobot's
joint layer loop over the layer pairs) with one addition, the transform of the prefix stream before layer
`gate_layer`; each layer is still LeRobot's `compute_layer_complete`. A* is the normalized,
padded ground-truth chunk; padded chunk steps (`action_is_pad`) are left out of the action side.

Inference (Algorithm 2): a_0 is sampled from the unenhanced prefix; then for n = 1..N, H^(n) gates with
a_{n-1} as pseudo-target, only the VLM layers from `gate_layer` up are recomputed on H^(n) (the key/value
cache of the layers below is computed once per observation), and a_n is integrated again with LeRobot's
`denoise_step` over the new cache. Under the suffix placement the prefix cache is the base's throughout and
every denoising step of refinement n gates its suffix tokens with a_{n-1}. Flow time is LeRobot's: t = 1 is
noise, t = 0 the actions (the paper writes the other direction); nothing here depends on it.
"""


from collections.abc import Callable, Iterator
from contextlib import contextmanager

import torch
from lerobot.policies.common.flow_matching import euler_integrate
from lerobot.policies.pi05.modeling_pi05 import PI05Pytorch
from lerobot.policies.pi_gemma import layernorm_forward
from lerobot.policies.pretrained import RTCActionSelectKwargs
from lerobot.utils.constants import ACTION, OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS
from torch import Tensor, nn
from transformers import DynamicCache

from lerobot_vla_ext.backbones.pi_sizes import ConfigurablePaliGemmaWithExpert
from lerobot_vla_ext.backbones.vlm_layers import prefix_attention, run_vlm_layers
from lerobot_vla_ext.methods.gateflow import GateFlow, from_start_time, renoise, start_steps, warmup_gamma

from ..pi.modeling_vla_ext_pi05 import VLAExtPI05Policy, VLAExtPI05Pytorch
from .configuration_gf_vla import GFVLAConfig

PrefixTransform = Callable[[Tensor, Tensor], Tensor]  # (H (B, T, D), real-token mask (B, T)) -> H^


class StepCounter(nn.Module):
    """The optimizer steps trained so far (`steps`, saved), which the warmups read. A module of its own, so that a
    PEFT adapter saves it with the gate (`modules_to_save`) and a resumed adapter run continues the warmup."""

    def __init__(self):
        super().__init__()
        self.register_buffer("steps", torch.zeros((), dtype=torch.long))

    def advance(self) -> None:
        self.steps.add_(1)


class GateFlowPaliGemmaWithExpert(ConfigurablePaliGemmaWithExpert):
    """PaliGemma + expert whose joint pass transforms the prefix stream before layer `gate_layer`.

    `prefix_transform` is installed only inside `installed_transform` (GF-VLA's `gate_context`); outside it,
    and in prefix-only or suffix-only passes, this is LeRobot's forward unchanged. The transform runs inside the
    gate layer's `JointLayer` (its FSDP2 unit), where it reads that layer's input norm (`gate_input_norm`).
    """

    gate_layer: int = 0
    prefix_transform: PrefixTransform | None = None

    def forward(self, attention_mask=None, position_ids=None, past_key_values=None, inputs_embeds=None,
                use_cache=None, adarms_cond=None, *, suppress_prefix_grads: bool = False, attention_fn=None,
                norm_backend=None):  # fmt: skip
        joint = inputs_embeds is not None and inputs_embeds[0] is not None and inputs_embeds[1] is not None
        if self.prefix_transform is None or not joint:
            return super().forward(attention_mask, position_ids, past_key_values, inputs_embeds, use_cache, adarms_cond,
                                   suppress_prefix_grads=suppress_prefix_grads, attention_fn=attention_fn,
                                   norm_backend=norm_backend)  # fmt: skip
        # A prefix token is real iff it may attend to itself (make_att_2d_masks = causal blocks & pad x pad).
        prefix_len = inputs_embeds[0].shape[1]
        prefix_mask = attention_mask[:, 0].diagonal(dim1=-2, dim2=-1)[:, :prefix_len] == 0  # (B, T)
        transform = self.prefix_transform
        options = self.joint_options(suppress_prefix_grads=suppress_prefix_grads, attention_fn=attention_fn,
                                     norm_backend=norm_backend)  # fmt: skip
        return self.joint_forward(inputs_embeds, attention_mask, position_ids, adarms_cond, options,
                                  {self.gate_layer: lambda hidden: transform(hidden, prefix_mask)})  # H -> H^


@contextmanager
def installed_transform(pwe: GateFlowPaliGemmaWithExpert, transform: PrefixTransform | None) -> Iterator[None]:
    """`transform` as the joint pass's prefix transform inside the block; the previous one is restored on exit."""
    previous, pwe.prefix_transform = pwe.prefix_transform, transform
    try:
        yield
    finally:
        pwe.prefix_transform = previous


def _merge_caches(lower: DynamicCache, upper: DynamicCache, split: int) -> DynamicCache:
    """Layers [0, split) from `lower`, [split, depth) from `upper` (references, no copies)."""
    entries = [(layer.keys, layer.values) for layer in lower.layers[:split]]
    entries += [(layer.keys, layer.values) for layer in upper.layers[split:]]
    return DynamicCache(entries)


class GFVLAPytorch(VLAExtPI05Pytorch):
    """PI05's model plus the GateFlow block (`gateflow`) and the training-step counter of the warmup."""

    paligemma_with_expert_class = GateFlowPaliGemmaWithExpert

    def __init__(self, config: GFVLAConfig, rtc_processor=None, **kwargs):
        super().__init__(config, rtc_processor=rtc_processor, **kwargs)
        self.paligemma_with_expert.gate_layer = config.resolved_gate_layer
        expert_width = config.expert_gemma.width  # the suffix tokens' and the action encoder's width
        up = config.gate_placement == "suffix" and config.gate_width == "vlm"
        if up:  # the authors' round trip through the VLM width (config docs)
            self.gate_up = nn.Linear(expert_width, config.vlm_gemma.width)
            self.gate_down = nn.Linear(config.vlm_gemma.width, expert_width)
            for projection in (self.gate_up, self.gate_down):
                nn.init.xavier_uniform_(projection.weight)
                nn.init.zeros_(projection.bias)
        self.gateflow = GateFlow(
            model_dim=config.vlm_gemma.width if config.gate_placement == "prefix" or up else expert_width,
            action_dim=config.max_action_dim if config.gate_action_target == "actions" else expert_width,
            transport_dim=config.transport_dim,
            num_projections=config.num_projections,
            temperature=config.temperature,
            gate_mode=config.gate_mode,
            action_pooling=config.action_pooling,
            gate_scope=config.gate_scope,
            enhance_input=config.enhance_input,
            resample_directions=config.resample_directions,
            gather_ranks=config.gate_across_ranks,
            stop_gradient=config.gate_stop_gradient,
            enhance_init=config.enhance_init,
            enhance_layers=config.enhance_layers,
            transport_norm=config.transport_norm,
        )
        self.suffix_transform: PrefixTransform | None = None  # installed by `installed(...)` (suffix placement)
        self.warmup = StepCounter()  # optimizer steps, for the warmups
        self.refinement_telemetry: list[dict[str, Tensor]] = []  # of the last sample_actions, one per refinement

    @property
    def train_steps(self) -> Tensor:
        """The optimizer steps trained so far (a 0-d long tensor, `warmup.steps`)."""
        return self.warmup.steps

    @property
    def gamma(self) -> float:
        """Enhancement strength, the one source of gamma: warmed up in training (config docs), the full
        `config.gamma` otherwise."""
        if not self.training or self.config.refinement_warmup_mode == "refinement":
            return self.config.gamma
        steps = int(self.train_steps)
        return warmup_gamma(
            self.config.gamma, steps, self.config.refinement_warmup_steps, self.config.refinement_warmup_schedule
        )

    def _gate(self, hidden: Tensor, actions: Tensor, hidden_mask: Tensor, action_mask: Tensor | None,
              gamma: float, draws: dict) -> tuple[Tensor, dict]:  # fmt: skip
        """GateFlow in float32 on H of any dtype; H^ in H's dtype (bfloat16 models keep bfloat16 streams)."""
        prefix, up = self.config.gate_placement == "prefix", hasattr(self, "gate_up")
        stream = self.gate_up(hidden.to(self.gate_up.weight.dtype)) if up else hidden  # expert -> VLM width
        observed = (self._gate_input(stream) if prefix else stream).float()
        enhanced, telemetry = self.gateflow(
            stream.float(), self._action_side(actions).float(), hidden_mask, action_mask, gamma=gamma,
            observed=observed, **draws,
        )  # fmt: skip
        if up:  # VLM -> expert width
            enhanced = self.gate_down(enhanced.to(self.gate_down.weight.dtype))
        telemetry["gateflow/hidden_norm"] = observed.detach().norm(dim=-1).mean()  # what W sees, in norm
        return enhanced.to(hidden.dtype), telemetry

    def _inference_gate(self, hidden: Tensor, actions: Tensor, hidden_mask: Tensor, gamma: float,
                        draws: dict) -> tuple[Tensor, dict]:  # fmt: skip
        """`_gate` at inference, over the batch or each sample alone (`inference_gate_scope`); telemetry averaged
        over the samples."""
        if self.config.inference_gate_scope == "batch" or hidden.shape[0] == 1:
            return self._gate(hidden, actions, hidden_mask, None, gamma, draws)
        def own(draws: dict, i: int) -> dict:  # a per-sample random gate (B,) is sample i's alone
            gate = draws.get("random_gate")
            return {**draws, "random_gate": gate[i : i + 1]} if gate is not None and gate.ndim else draws

        alone = [self._gate(hidden[i : i + 1], actions[i : i + 1], hidden_mask[i : i + 1], None, gamma, own(draws, i))
                 for i in range(hidden.shape[0])]  # fmt: skip
        telemetry = {name: torch.stack([values[name] for _, values in alone]).mean() for name in alone[0][1]}
        return torch.cat([enhanced for enhanced, _ in alone]), telemetry

    def _action_side(self, actions: Tensor) -> Tensor:
        """What P_act reads (`gate_action_target`): the chunk itself, or the model's own action encoder of it."""
        if self.config.gate_action_target == "actions":
            return actions
        return self.action_in_proj(actions.to(self.action_in_proj.weight.dtype))

    def embed_suffix(self, noisy_actions, timestep):
        """PI05's suffix embedding; its action tokens gated inside an installed suffix transform."""
        embs, pad_masks, att_masks, adarms_cond = super().embed_suffix(noisy_actions, timestep)
        if self.suffix_transform is not None:
            embs = self.suffix_transform(embs, pad_masks)
        return embs, pad_masks, att_masks, adarms_cond

    @contextmanager
    def installed(self, transform: PrefixTransform | None) -> Iterator[None]:
        """`transform` where `gate_placement` puts the gate (the prefix at `gate_layer`, or the suffix tokens)."""
        if self.config.gate_placement == "prefix":
            with installed_transform(self.paligemma_with_expert, transform):
                yield
            return
        previous, self.suffix_transform = self.suffix_transform, transform
        try:
            yield
        finally:
            self.suffix_transform = previous

    def _gate_input(self, hidden: Tensor) -> Tensor:
        """H as GateFlow observes it (`gate_input_norm`): raw, the gated layer's own input RMSNorm, or RMS-scaled."""
        mode = self.config.gate_input_norm
        if mode == "input_norm":
            gate = self.config.resolved_gate_layer
            pair = self.paligemma_with_expert.joint_layers[gate]  # gathered here when sharded (in training: already)
            with pair.gathered():
                return layernorm_forward(pair.layers[0].input_layernorm, hidden)[0]  # (normed, gate): no adaRMS
        if mode == "rms":
            return hidden * torch.rsqrt(hidden.float().square().mean(-1, keepdim=True) + 1e-6).to(hidden.dtype)
        return hidden

    def _draws(self, batch: int, device) -> dict:
        """The random draws of one GateFlow call (only those its gate mode uses)."""
        mode = self.config.gate_mode
        return {
            "directions": self.gateflow.draw_directions(device) if mode == "transport" else None,
            "random_gate": self.gateflow.draw_random_gate(batch, device) if mode == "random" else None,
        }

    @contextmanager
    def gate_context(self, actions: Tensor, action_mask: Tensor | None) -> Iterator[dict[str, Tensor]]:
        """Gate the stream `gate_placement` names in every joint training pass inside the block by A* (Algorithm 1).

        actions: (B, L, max_action_dim) the normalized, padded ground-truth chunk A*; action_mask: (B, L) True
        for real chunk steps (None: all). Yields the telemetry dict, filled by the pass (W, g, enhancement norm,
        gamma). gamma is fixed at entry and the random draws at the first gated pass (after LeRobot has drawn
        the flow noise and time), so a checkpointed recompute repeats the same call.
        """
        gamma = self.gamma
        draws: dict = {}
        telemetry: dict[str, Tensor] = {"gateflow/gamma": torch.tensor(gamma)}

        def transform(hidden: Tensor, hidden_mask: Tensor) -> Tensor:
            if not draws:
                draws.update(self._draws(actions.shape[0], actions.device))
            enhanced, values = self._gate(hidden, actions, hidden_mask, action_mask, gamma, draws)
            telemetry.update(values)
            return enhanced

        with self.installed(transform):
            yield telemetry

    def _apply_checkpoint(self, func, *args, **kwargs):
        """LeRobot's checkpointing, with the prefix transform of this call re-installed when backward recomputes
        `func` (the gate context has exited by then)."""
        transform = self.paligemma_with_expert.prefix_transform

        def scoped(*inner_args, **inner_kwargs):
            with installed_transform(self.paligemma_with_expert, transform):
                return func(*inner_args, **inner_kwargs)

        return super()._apply_checkpoint(scoped, *args, **kwargs)

    def _pseudo_target(self, actions: Tensor) -> Tensor:
        """a_{n-1} as the action side reads it (`pseudo_target_padding`): as the training targets look, whose
        padded action dims are zero in A* ("zero"), or the raw prediction ("raw")."""
        if self.config.pseudo_target_padding == "raw":
            return actions
        action_dim = self.config.output_features[ACTION].shape[0]
        target = actions.clone()
        target[..., action_dim:] = 0
        return target

    @torch.no_grad()
    def sample_actions(self, images, img_masks, tokens, masks, states=None, state_masks=None, noise=None,
                       num_steps=None, **kwargs) -> Tensor:  # fmt: skip
        """Algorithm 2: a_0 without enhancement, then `refinement_iterations` gated re-predictions.

        The signature is PI05Pytorch.sample_actions' (LeRobot 0.7): `states` / `state_masks` are pi0.5's
        proprioceptive memory, embedded into the prefix as LeRobot does; `kwargs` are real-time chunking's.
        """
        unknown = set(kwargs) - set(RTCActionSelectKwargs.__annotations__)
        if unknown:  # a newer LeRobot passing inputs this re-stated sampler would silently drop
            raise NotImplementedError(
                f"GF-VLA's sampler does not handle {sorted(unknown)}; it knows LeRobot 0.7's "
                f"{sorted(RTCActionSelectKwargs.__annotations__)} (see tests/test_lerobot_surface.py)."
            )
        if self._rtc_enabled() and self.rtc_processor is not None and self.rtc_processor.rtc_config.mode == "trained":
            raise NotImplementedError(
                "`--policy.rtc_config.mode=trained` (training-time RTC's hard action prefix) is not supported by "
                "GF-VLA's refinement sampler; use RTC's guided mode or turn RTC off."
            )
        config, pwe = self.config, self.paligemma_with_expert
        num_steps = config.num_inference_steps if num_steps is None else num_steps
        batch, device = tokens.shape[0], tokens.device
        if noise is None:
            noise = self.sample_noise((batch, config.chunk_size, config.max_action_dim), device)
        else:
            noise = noise.to(device=device, dtype=torch.float32)  # as LeRobot's sampler
        # 1. prefix embeddings, masks and positions, as PI05Pytorch.sample_actions builds them
        prefix_embs, prefix_pad_masks, prefix_att_masks = self.embed_prefix(
            images, img_masks, tokens, masks, states, state_masks
        )
        mask_4d, position_ids = prefix_attention(prefix_pad_masks, prefix_att_masks)
        pwe.gemma_expert.model.config._attn_implementation = "eager"  # noqa: SLF001  (as LeRobot)
        language_model = pwe.paligemma.model.language_model
        gate, depth = pwe.gate_layer, len(language_model.layers)
        # 2. layers below the gate, once per observation: H and their key/value cache
        lower = DynamicCache()
        hidden = run_vlm_layers(language_model, prefix_embs, 0, gate, mask_4d, position_ids, lower)

        def integrate(cache: DynamicCache, x_1: Tensor, start_time: float = 1.0) -> Tensor:
            velocity = lambda x_t, t: self.denoise_step(prefix_pad_masks, cache, x_t, t)  # noqa: E731
            if start_time < 1.0:
                if self._rtc_enabled():
                    raise ValueError("`--policy.refinement_start_time` < 1 does not combine with real-time chunking "
                                     "(RTC guides the integration from t = 1).")  # fmt: skip
                velocity = from_start_time(velocity, start_time)
            return euler_integrate(
                velocity,
                x_1,
                num_steps if start_time == 1.0 else start_steps(start_time, num_steps),
                rtc_processor=self.rtc_processor,
                rtc_enabled=self._rtc_enabled(),
                inference_delay=kwargs.get("inference_delay"),
                prev_chunk_left_over=kwargs.get("prev_chunk_left_over"),
                execution_horizon=kwargs.get("execution_horizon"),
            )

        def cache_for(stream: Tensor) -> DynamicCache:  # layers gate.. on H or H^(n)
            if config.refinement_kv_reuse:
                upper = DynamicCache()
                run_vlm_layers(language_model, stream, gate, depth, mask_4d, position_ids, upper)
                return _merge_caches(lower, upper, gate)
            full = DynamicCache()  # reference path: recompute the layers below the gate as well (same values)
            run_vlm_layers(language_model, prefix_embs, 0, gate, mask_4d, position_ids, full)
            run_vlm_layers(language_model, stream, gate, depth, mask_4d, position_ids, full)
            return full

        # 3. a_0 from the unenhanced prefix, then N refinements (none when the gate is off: H^ = H)
        base_cache = cache_for(hidden)
        actions = integrate(base_cache, noise)
        self.refinement_telemetry = []
        iterations = 0 if config.gate_mode == "off" else config.refinement_iterations
        if config.gate_placement == "suffix":  # the prefix stays the base's; each step's suffix is gated
            per_step = config.refinement_directions == "per_step"  # new u_k at every denoising step
            for _ in range(iterations):
                target, telemetry = self._pseudo_target(actions), {}
                draws = {} if per_step else self._draws(batch, device)

                def transform(tokens: Tensor, mask: Tensor, target=target, draws=draws, telemetry=telemetry):
                    step_draws = self._draws(batch, device) if per_step else draws
                    enhanced, values = self._inference_gate(tokens, target, mask, config.gamma, step_draws)
                    telemetry.update(values)  # the last denoising step's
                    return enhanced

                x_1 = noise if config.refinement_noise == "same" else self.sample_noise(noise.shape, device)
                start = config.refinement_start_time
                with self.installed(transform):
                    actions = integrate(base_cache, x_1 if start == 1.0 else renoise(actions, x_1, start), start)
                self.refinement_telemetry.append(telemetry)
            return actions
        for _ in range(iterations):
            enhanced, telemetry = self._inference_gate(
                hidden, self._pseudo_target(actions), prefix_pad_masks, config.gamma, self._draws(batch, device)
            )
            self.refinement_telemetry.append(telemetry)
            x_1 = noise if config.refinement_noise == "same" else self.sample_noise(noise.shape, device)
            start = config.refinement_start_time  # 1: from noise (Algorithm 2); s < 1: a_{n-1} re-noised to s
            actions = integrate(cache_for(enhanced), x_1 if start == 1.0 else renoise(actions, x_1, start), start)
        return actions


class GFVLAPolicy(VLAExtPI05Policy):
    """LeRobot policy `gf_vla`: PI05Policy with `GFVLAPytorch`, warmup counting and GateFlow telemetry. Table
    4's weight EMA is LeRobot's (`--ema.type=constant --ema.decay=0.999`, see `GFVLAConfig.ema_decay`)."""

    config_class = GFVLAConfig
    name = "gf_vla"
    model_class = GFVLAPytorch
    new_parameter_prefixes = ("model.gateflow.", "model.warmup.", "model.gate_up.", "model.gate_down.")
    renamed_keys = {"model.train_steps": "model.warmup.steps"}  # 0.2.0's name of the step count
    retired_prefixes = ("model.ema.",)  # 0.1.0's own weight EMA
    retired_note = "0.1.0's weight EMA; LeRobot's --ema.type=constant --ema.decay=0.999 replaces it"

    def __init__(self, config: GFVLAConfig, **kwargs):  # the annotation LeRobot's factory reads
        super().__init__(config, **kwargs)

    @property
    def method_modules(self) -> tuple[str, ...]:
        """What GateFlow adds (trained in full under `--peft`): P_obs, P_act, E, the warmup's step count, and
        under `gate_width="vlm"` the two projections of the round trip."""
        round_trip = ("model.gate_up", "model.gate_down") if hasattr(self.model, "gate_up") else ()
        return ("model.gateflow", "model.warmup", *round_trip)

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        """PI05's loss with the prefix gated by A*; the output dict adds W, g mean/min/max, the enhancement
        norm and gamma."""
        pad = batch.get(f"{ACTION}_is_pad")  # (B, L) padded chunk steps leave the action side
        actions = self.prepare_action(batch)  # A*, padded to max_action_dim as PI05Policy.forward pads it
        refining = self.config.refinement_warmup_mode == "refinement"
        if refining and int(self.model.train_steps) >= self.config.refinement_warmup_steps:
            actions = self._own_prediction(batch)  # the training-time refinement pass (config docs)
        with self.model.gate_context(actions, None if pad is None else ~pad.bool()) as telemetry:
            loss, loss_dict = super().forward(batch, reduction=reduction)
        loss_dict.update({name: float(value) for name, value in telemetry.items()})
        return loss, loss_dict

    @torch.no_grad()
    def _own_prediction(self, batch: dict[str, Tensor]) -> Tensor:
        """a_0 of this batch (PI05's sampling, no enhancement) as a pseudo-target, (B, L, max_action_dim)."""
        images, img_masks = self._preprocess_images(batch)
        states, state_masks = self._prepare_memory_states(batch)
        tokens, masks = batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK]
        actions = PI05Pytorch.sample_actions(self.model, images, img_masks, tokens, masks, states, state_masks)
        return self.model._pseudo_target(actions)

    def update(self) -> None:
        """Called by lerobot-train after each optimizer step: advances the refinement warmup."""
        self.model.warmup.advance()
