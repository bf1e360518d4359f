"""`gf_vla`: GateFlow (paper: OpenReview qOSy2PX4xS, Sec. 4.3, Algorithms 1-2) on LeRobot's pi0.5.

Defaults are the paper's Table 4 (LIBERO): K = 32 projections, gamma = 0.4, tau = 1.0, 2 refinement
iterations, 1,000 refinement warmup steps, action horizon 10, peak lr 5e-5 with cosine decay and 10k warmup,
grad clip 1.0, bfloat16, no discrete state input. Batch 256 and 30k steps are `lerobot-train` flags
(`--batch_size`, `--steps`); configs/gf_vla_libero.json sets them.

The GateFlow authors' own implementation of the gate ("MPG", in their Being-H0.5 code base, github
BeingBeyond/Being-H, `BeingH/model/layers.py` and `beingvla.py`) differs from the paper's text in places a
reproduction has to choose between; each is a field here, the paper's text the default (the paper silent:
said per field): `gate_placement`, `gate_action_target`, `gate_stop_gradient`, `enhance_init`,
`enhance_layers`, `transport_norm`, `action_pooling="batch_mean"`, and the values gamma 0.1, tau 2.0, one
refinement. configs/gf_vla_authors_reading.json (GPU) and gf_vla_authors_tiny_cpu.json set the code's values.
"""

import logging
from dataclasses import dataclass

import torch
from lerobot.configs import PreTrainedConfig

from lerobot_vla_ext.checks import ConfigError, check_choice, check_number
from lerobot_vla_ext.methods.gateflow import (
    ACTION_POOLINGS,
    ENHANCE_INITS,
    ENHANCE_INPUTS,
    GATE_MODES,
    GATE_SCOPES,
    TRANSPORT_NORMS,
)

from ..pi.configuration_vla_ext_pi05 import VLAExtPI05Config

logger = logging.getLogger(__name__)

REFINEMENT_NOISE = ("same", "fresh")
GATE_PLACEMENTS = ("prefix", "suffix")
GATE_ACTION_TARGETS = ("actions", "action_encoder")
GATE_INPUT_NORMS = ("none", "input_norm", "rms")
WARMUP_SCHEDULES = ("linear", "step")
REFINEMENT_DIRECTIONS = ("per_refinement", "per_step")
INFERENCE_GATE_SCOPES = ("batch", "sample")
PSEUDO_TARGET_PADDINGS = ("zero", "raw")
GATE_WIDTHS = ("expert", "vlm")


@PreTrainedConfig.register_subclass("gf_vla")
@dataclass
class GFVLAConfig(VLAExtPI05Config):
    # --- Table 4 values that are also pi0.5 fields -------------------------------------------------------
    chunk_size: int = 10  # "Action horizon 10"
    n_action_steps: int = 10
    dtype: torch.dtype | None = torch.bfloat16  # "Training precision bfloat16"
    discrete_state_input: bool = False  # "Discrete state input False"
    optimizer_lr: float = 5e-5  # peak; cosine decay to `scheduler_decay_lr` (not in the paper: pi0.5's 2.5e-6)
    scheduler_warmup_steps: int = 10_000
    scheduler_decay_steps: int = 30_000
    optimizer_grad_clip_norm: float = 1.0
    # "EMA decay 0.999" is LeRobot's weight EMA, a training flag: `--ema.type=constant --ema.decay=0.999`
    # (set by configs/gf_vla_libero.json). lerobot-train then writes `pretrained_model_ema/` beside each
    # `pretrained_model/`, evaluates with the averages during training and pushes them to the hub's `main`.
    # Retired field of 0.1.0 (LeRobot 0.6.1 had no EMA): only null is accepted, so that 0.1.0 configs
    # saved with null still load; a value is refused with the flags that replace it.
    ema_decay: float | None = None

    # --- GateFlow ------------------------------------------------------------------------------------------
    # Which tokens are H: "prefix" (the paper: the observation features "between the VLM backbone and the
    # action head", the prefix stream entering layer `gate_layer` below) or "suffix" (the authors' code: the
    # tokens the action expert reads, in its width; in pi0.5 these are the chunk's action tokens
    # `action_in_proj(x_t)`, its state being in the prompt or absent, where the authors' model also gates a
    # state token). Under "suffix", `gate_layer` and `gate_input_norm` do not apply (the code reads the tokens
    # as they are), and each denoising step of a refinement is gated.
    gate_placement: str = "prefix"
    # Under `gate_placement="suffix"`, the width the gate runs in: "expert" (the suffix tokens' own width) or
    # "vlm" (the authors' code, Being-H `BeingH/model/beingvla.py`: the tokens are projected up to the VLM width
    # by `gate_up` (their `action_to_vlm_proj`: Xavier weights, zero bias), gated there, the transport space
    # being of that width, and projected back down by `gate_down` (`vlm_to_action_proj`). The round trip runs in
    # every gated pass, training and refinement, and not for a_0, which is never gated.
    gate_width: str = "expert"
    # The action side A: "actions" (the paper's Algorithm 1: the normalized ground-truth chunk A*, padded to
    # max_action_dim) or "action_encoder" (the authors' code: the model's own action encoder of the clean
    # chunk at t = 0; pi0.5's is `action_in_proj`, which takes no time: its time enters through adaRMS, so
    # "at t = 0" is the clean chunk itself). In refinement the pseudo-target a_{n-1} goes through the same.
    gate_action_target: str = "actions"
    # True: the gate enters the enhancement as a constant (no gradient through W; the authors' code's default,
    # "prevents gate collapse"; P_act then trains on nothing). False: the paper's eq. 7-8 as written, W and
    # the gate are differentiated.
    gate_stop_gradient: bool = False
    # E's initialization: "zero" (its last layer; the paper is silent, zero makes a fresh GF-VLA exactly the
    # pi0.5 it starts from, and that exactness is tested) or "default" (PyTorch's, the authors' code).
    enhance_init: str = "zero"
    # E's depth: 2 (Linear, GELU, Linear: the paper's "E" read as a small MLP, silent on its shape) or 1 (one
    # Linear, the authors' code).
    enhance_layers: int = 2
    # W between "none" (the projections themselves: Algorithm 1) or "layer_norm" (X and Y LayerNorm-ed without
    # affine parameters first: the authors' code, "scale-invariant", W ~ 1 for which tau = 2 is calibrated).
    transport_norm: str = "none"
    # Where H is taken: the prefix residual stream entering VLM decoder layer `gate_layer` (0 = the token
    # embeddings entering the first layer; negative counts from the end, -1 = entering the last layer). H^
    # replaces it, so layers gate_layer.. (and the action expert, which attends to their keys/values) see
    # the enhanced stream. Default -1: the paper puts GateFlow "between the VLM backbone and the action head";
    # in pi0.5 the expert reads every layer's prefix keys/values and never the VLM's final output, so the
    # last layer's input is the latest point that still reaches the expert.
    gate_layer: int = -1
    # What P_obs reads of H: "none" = the raw residual stream (Algorithm 1 read literally), "input_norm" = H
    # through the gated layer's own input RMSNorm (what that layer's attention reads), "rms" = H / rms(H). The
    # paper's bound on W holds "for normalized representations"; the default follows the measurement in
    # docs/results/gate_scale.md. The enhancement is always added to the raw stream.
    gate_input_norm: str = "input_norm"
    transport_dim: int = 256  # width of the transport space of P_obs / P_act (not given by the paper)
    num_projections: int = 32  # K
    gamma: float = 0.4  # enhancement strength
    temperature: float = 1.0  # tau in g = exp(-W / tau)
    gate_mode: str = "transport"  # transport | fixed (g = 0.5) | random (g ~ U(0, 1)) | off (Table 2)
    # mean: Alg. 1 lines 3-4 | tokens: the chunk as a distribution (DiG-Flow) | batch_mean: the authors' code,
    # the chunks averaged over the batch, then over the chunk, one vector broadcast to every token
    action_pooling: str = "mean"
    gate_scope: str = "batch"  # batch: one W over all B x T tokens (paper) | sample: one W per sample
    # E's input: "projected" = X * g (Alg. 1 line 15, E maps the transport width back to the model width) |
    # "hidden" = H * g (eq. 8 read literally).
    enhance_input: str = "projected"
    # True: new u_k ~ U(S^{d-1}) at every call (Alg. 1 line 7); False: sampled once and saved with the
    # weights (appendix B.1: "the random directions can be pre-sampled and reused").
    resample_directions: bool = True
    # Data parallelism (accelerate launch): False = each rank's gate is computed over its own slice of the batch
    # (per-rank statistics, no communication); True = the batch-scope point sets of all ranks are gathered
    # (differentiably), all ranks use rank 0's directions / random gate, so every rank computes the gate of the
    # global batch, as a single process with the effective batch would. Needs gate_scope="batch".
    gate_across_ranks: bool = False

    # --- Refinement (Algorithm 2) --------------------------------------------------------------------------
    refinement_iterations: int = 2  # N: a_0 without enhancement, then N gated re-predictions
    # "same": every refinement integrates from the noise of a_0, so a_n differs from a_{n-1} only through the
    # gate (and a zero enhancement reproduces a_0 exactly); "fresh": new noise per refinement.
    refinement_noise: str = "same"
    # The sliced-W directions u_k of a refinement under `gate_placement="suffix"`, whose gate acts at every
    # denoising step: "per_refinement" (drawn once per refinement n: its Euler steps all compare with a_{n-1}
    # along the same directions) or "per_step" (new u_k at every denoising step: the authors' MPG draws them at
    # every call, Being-H `BeingH/model/layers.py` `SlicedWassersteinDistance`). The prefix placement gates once
    # per refinement, where the two are the same; "per_step" is refused there.
    refinement_directions: str = "per_refinement"
    # The gate's point sets at inference: "batch" (those of the whole inference batch, as in training;
    # lerobot-eval steps several envs in one batch) or "sample" (each observation gated alone: Algorithm 2 is
    # written for one observation, and the authors' code runs one at a time, so with `action_pooling=
    # "batch_mean"` a sample's chunk never depends on its batch-mates).
    inference_gate_scope: str = "batch"
    # The pseudo-target a_{n-1} on the action side: "zero" (its padded action dimensions zeroed, as A* has them
    # in training: the paper reading) or "raw" (the raw prediction over all `max_action_dim` dimensions, as the
    # authors' code encodes it: Being-H `BeingH/model/beingvla.py`).
    pseudo_target_padding: str = "zero"
    # True: layers below `gate_layer` run once per observation and their key/value cache is reused; only the
    # layers from the gate up are recomputed per refinement. False: the whole prefix is recomputed (reference
    # for the benchmark; both give the same actions).
    refinement_kv_reuse: bool = True
    # Where each refinement starts in flow time: 1.0 = from noise, the whole denoising again (Algorithm 2, the
    # paper); s < 1 = the previous prediction re-noised to t = s (x_s = s * noise + (1 - s) * a_{n-1}, the
    # noise per `refinement_noise`) and integrated from s with round(s * num_inference_steps) Euler steps of the
    # same size, so a refinement costs a fraction s of a_0's denoising. Not the paper's computation.
    refinement_start_time: float = 1.0
    # "Refinement warmup steps 1,000", read as: the enhancement that refinement relies on is warmed up over the
    # first 1,000 optimizer steps: gamma_t = gamma * t / 1000 ("linear"), or 0 before step 1000 and gamma
    # after ("step"). At inference gamma is always the full `gamma`. Steps are counted by `update()` (called
    # by lerobot-train after each optimizer step) in a saved buffer, so `--resume` continues the schedule.
    refinement_warmup_steps: int = 1_000
    refinement_warmup_schedule: str = "linear"
    # Which reading of "refinement warmup" (Table 4): "gamma" (default: the ramp of gamma above; training gates
    # with A* throughout, as Algorithm 1 does) or "refinement", the literal one: gamma is full from the start,
    # the first `refinement_warmup_steps` steps gate with A* (Algorithm 1), and after them every training step
    # gates with the model's own a_0 (sampled without gradient, as Algorithm 2's first refinement sees it), so
    # training refines as inference does. The paper defines neither; "gamma" keeps Algorithm 1 exact.
    refinement_warmup_mode: str = "gamma"

    def __post_init__(self):
        super().__post_init__()
        for name, valid in [
            ("gate_mode", GATE_MODES),
            ("action_pooling", ACTION_POOLINGS),
            ("gate_scope", GATE_SCOPES),
            ("enhance_input", ENHANCE_INPUTS),
            ("refinement_noise", REFINEMENT_NOISE),
            ("refinement_directions", REFINEMENT_DIRECTIONS),
            ("inference_gate_scope", INFERENCE_GATE_SCOPES),
            ("pseudo_target_padding", PSEUDO_TARGET_PADDINGS),
            ("gate_width", GATE_WIDTHS),
            ("refinement_warmup_schedule", WARMUP_SCHEDULES),
            ("gate_input_norm", GATE_INPUT_NORMS),
            ("refinement_warmup_mode", ("gamma", "refinement")),
            ("gate_placement", GATE_PLACEMENTS),
            ("gate_action_target", GATE_ACTION_TARGETS),
            ("enhance_init", ENHANCE_INITS),
            ("enhance_layers", (1, 2)),
            ("transport_norm", TRANSPORT_NORMS),
        ]:
            check_choice(f"--policy.{name}", getattr(self, name), valid)
        if self.gate_width == "vlm" and self.gate_placement != "suffix":
            raise ConfigError(
                "`--policy.gate_width=vlm` projects the suffix tokens up to the VLM width; with "
                f"`--policy.gate_placement={self.gate_placement}` the gated stream is the VLM's already: use expert."
            )
        if self.refinement_directions == "per_step" and self.gate_placement != "suffix":
            raise ConfigError(
                "`--policy.refinement_directions=per_step` redraws u_k at every denoising step, where only "
                f"`--policy.gate_placement=suffix` gates; with {self.gate_placement!r} the gate acts once per "
                "refinement: use per_refinement."
            )
        if self.gate_across_ranks and self.gate_scope != "batch":
            raise ConfigError(
                f"`--policy.gate_across_ranks=true` needs `--policy.gate_scope=batch` (one gate over the global "
                f"batch); got {self.gate_scope!r}, where every sample has its own gate and nothing is gathered."
            )
        for name in ("transport_dim", "num_projections"):
            check_number(f"--policy.{name}", getattr(self, name), 1, integer=True)
        check_number("--policy.temperature", self.temperature, 0, low_open=True)  # tau
        check_number("--policy.gamma", self.gamma, 0)  # the enhancement strength; 0 = no enhancement
        if self.gamma > 1.0:  # can be meant (an ablation), but far outside what either source uses
            logger.warning("--policy.gamma=%s is above 1: the paper uses 0.4 and its authors' code 0.1; the "
                           "enhancement then outweighs the stream it is added to.", self.gamma)  # fmt: skip
        if self.ema_decay is not None:
            raise ConfigError(
                f"--policy.ema_decay={self.ema_decay} is retired (lerobot_policy_vla_ext 0.2.0): LeRobot 0.7 "
                f"averages the weights, pass --ema.type=constant --ema.decay={self.ema_decay} instead (a 0.1.0 "
                f'checkpoint: set "ema_decay": null in its config.json; its EMA tensors model.ema.* are not read).'
            )
        check_number("--policy.refinement_start_time (1 = from noise)", self.refinement_start_time, 0, 1,
                     low_open=True)  # fmt: skip
        for name in ("refinement_iterations", "refinement_warmup_steps"):
            check_number(f"--policy.{name}", getattr(self, name), 0, integer=True)
        depth = self.vlm_gemma.depth
        check_number(f"--policy.gate_layer (for {self.vlm_size!r}, {depth} layers)", self.gate_layer, -depth,
                     depth - 1, integer=True)  # fmt: skip

    @property
    def resolved_gate_layer(self) -> int:
        """`gate_layer` as a non-negative index of the VLM decoder layer whose input is gated."""
        return self.gate_layer % self.vlm_gemma.depth
