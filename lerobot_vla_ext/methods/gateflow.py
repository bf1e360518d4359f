"""GateFlow: transport-guided gating (OpenReview qOSy2PX4xS, Sec. 4.3, eqs. 6-8, Algorithms 1-2 of appendix B.1).

    X    = P_obs(H)                                     Alg. 1 line 1   observation tokens -> transport space
    Y*   = P_act(A*)                                    Alg. 1 line 2   action chunk -> transport space
    W    = 1/K sum_k W_2^2(<X, u_k>, <Y*, u_k>)         eq. 6, lines 6-13   (sliced, squared 1-D Wasserstein)
    g    = exp(-W / tau)                                eq. 7, line 14
    H^   = H + gamma * E(X * g)                         eq. 8 / line 15   (E: transport width -> model width)

The action side is either Algorithm 1's mean-pooled chunk broadcast to every observation token
(``action_pooling="mean"``), or the chunk's L action embeddings as an empirical distribution
(``"tokens"``, DiG-Flow's reading), or the authors' code's (Being-H's `MPGEnhancement`, which receives the
whole batch's tokens as one sequence): the chunk embeddings averaged over the batch, then over the chunk, one
vector broadcast to every token (``"batch_mean"``). ``transport_norm="layer_norm"`` measures W between
LayerNorm-ed (no affine) X and Y, as the authors' code does; the enhancement still reads X itself. The
enhancement's gate factor is a constant for autograd under ``stop_gradient`` (the authors' default: then W
trains nothing, and P_act nothing at all). The gate is one number per batch (``gate_scope="batch"``, the paper:
the point sets are all B x T tokens of the batch) or one per sample (``"sample"``). Padding tokens are left
out of both sets (zero weight). With equal set sizes, W_2^2 of two 1-D empirical measures is the mean squared
difference of the sorted values (line 12); `wasserstein_1d` handles any sizes and weights through their
quantile functions, which reduces to exactly that.

Under data parallelism each rank sees its own slice of the batch, so a batch-scope W is per rank unless
``gather_ranks`` is set: then the point sets of every rank are gathered (differentiably) into one pair of sets,
every rank uses rank 0's random draws, and all ranks compute the same W and g, the gate of the global batch.
"""

from __future__ import annotations

import torch
from torch import nn

from lerobot_vla_ext.methods.distributed import broadcast_from_rank0, gather_point_sets, is_distributed

GATE_MODES = ("transport", "fixed", "random", "off")  # Table 2's ablations: fixed g = 0.5, random g ~ U(0, 1)
ACTION_POOLINGS = ("mean", "tokens", "batch_mean")
GATE_SCOPES = ("batch", "sample")
ENHANCE_INPUTS = ("projected", "hidden")
TRANSPORT_NORMS = ("none", "layer_norm")
ENHANCE_INITS = ("zero", "default")


def sample_directions(
    num: int, dim: int, generator: torch.Generator | None = None, device=None, dtype=torch.float32
) -> torch.Tensor:
    """(num, dim) directions uniform on the unit sphere S^{dim-1} (normalized Gaussians)."""
    u = torch.randn(num, dim, generator=generator, device=device, dtype=dtype)
    return u / u.norm(dim=-1, keepdim=True)


def wasserstein_1d(x: torch.Tensor, y: torch.Tensor, x_weights: torch.Tensor, y_weights: torch.Tensor) -> torch.Tensor:
    """Squared 2-Wasserstein distance between 1-D weighted empirical measures, batched over leading dims.

    W_2^2 = int_0^1 (F_x^{-1}(q) - F_y^{-1}(q))^2 dq, integrated exactly over the pieces where both quantile
    functions are constant. Args: x (..., n), y (..., m) values; weights (..., n) / (..., m), each summing to 1
    (zero weight = excluded point). Returns (...).
    """
    x_sorted, x_order = x.sort(dim=-1)
    y_sorted, y_order = y.sort(dim=-1)
    x_cdf = x_weights.gather(-1, x_order).cumsum(-1)
    y_cdf = y_weights.gather(-1, y_order).cumsum(-1)
    breaks, _ = torch.cat([x_cdf, y_cdf], dim=-1).sort(dim=-1)  # (..., n + m) right ends of the pieces
    widths = torch.diff(breaks, dim=-1, prepend=torch.zeros_like(breaks[..., :1])).clamp_min(0)
    middles = (breaks - widths / 2).contiguous()
    x_index = torch.searchsorted(x_cdf.contiguous(), middles).clamp_max(x.shape[-1] - 1)
    y_index = torch.searchsorted(y_cdf.contiguous(), middles).clamp_max(y.shape[-1] - 1)
    difference = x_sorted.gather(-1, x_index) - y_sorted.gather(-1, y_index)
    return (widths * difference.square()).sum(-1)


def _uniform_weights(mask: torch.Tensor) -> torch.Tensor:
    """(..., n) bool -> weights 1/count on True entries, 0 elsewhere."""
    mask = mask.float()
    return mask / mask.sum(-1, keepdim=True).clamp_min(1.0)


def sliced_wasserstein(
    x: torch.Tensor,
    y: torch.Tensor,
    directions: torch.Tensor,
    x_mask: torch.Tensor | None = None,
    y_mask: torch.Tensor | None = None,
    scope: str = "batch",
) -> torch.Tensor:
    """W of eq. 6: mean over the K directions of the squared 1-D Wasserstein distance of the projections.

    Args:
        x: (B, T, d) observation points; y: (B, L, d) action points (L = T after broadcasting, or L tokens).
        directions: (K, d) unit vectors u_k.
        x_mask, y_mask: (B, T) / (B, L) True for real points (None: all real).
        scope: "batch" pools the points of all samples into one pair of sets (the paper; returns ()),
            "sample" gives one distance per sample (returns (B,)).
    """
    if scope not in GATE_SCOPES:
        raise ValueError(f"`scope` must be one of {GATE_SCOPES}. Got {scope!r}.")
    if x.shape[-1] != directions.shape[-1] or y.shape[-1] != directions.shape[-1]:
        raise ValueError(
            f"x {tuple(x.shape)}, y {tuple(y.shape)} and directions {tuple(directions.shape)} must share the last dim."
        )
    x_mask = torch.ones(x.shape[:2], dtype=torch.bool, device=x.device) if x_mask is None else x_mask
    y_mask = torch.ones(y.shape[:2], dtype=torch.bool, device=y.device) if y_mask is None else y_mask
    x_proj = torch.einsum("btd,kd->kbt", x, directions)  # (K, B, T) <X_bt, u_k>
    y_proj = torch.einsum("bld,kd->kbl", y, directions)  # (K, B, L)
    if scope == "batch":  # one set of B*T points per direction
        x_proj, y_proj = x_proj.flatten(1), y_proj.flatten(1)  # (K, B*T), (K, B*L)
        x_mask, y_mask = x_mask.flatten(), y_mask.flatten()
    if x_mask.shape == y_mask.shape and torch.equal(x_mask, y_mask):  # e.g. the broadcast mean-pooled chunk
        return _same_support_w2(x_proj, y_proj, x_mask).mean(0)
    x_w = _uniform_weights(x_mask).expand_as(x_proj)
    y_w = _uniform_weights(y_mask).expand_as(y_proj)
    return wasserstein_1d(x_proj, y_proj, x_w, y_w).mean(0)  # average over K -> () or (B,)


def _layer_norm(x: torch.Tensor) -> torch.Tensor:
    """LayerNorm over the last dim without affine parameters (the authors' code's scale-free W)."""
    return nn.functional.layer_norm(x, x.shape[-1:])


def _same_support_w2(x: torch.Tensor, y: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Algorithm 1 line 12 when both sets have the same real positions: equal sizes, equal weights.

    x, y (..., n) projections; mask (n,) or (..., n) real points. The n_real smallest sorted values of each
    are the real ones (pads are moved to the end as +inf); W_2^2 = mean over them of the squared difference.
    """
    x_sorted = x.masked_fill(~mask, torch.inf).sort(dim=-1).values
    y_sorted = y.masked_fill(~mask, torch.inf).sort(dim=-1).values
    count = mask.sum(-1, keepdim=True)  # (..., 1)
    real = torch.arange(x.shape[-1], device=x.device) < count
    difference = torch.where(real, x_sorted - y_sorted, torch.zeros((), dtype=x.dtype, device=x.device))
    return difference.square().sum(-1) / count.squeeze(-1).clamp_min(1).to(x.dtype)


class GateFlow(nn.Module):
    """The GateFlow block: P_obs, P_act, E and the gate (see the module docstring for the math).

    Args:
        model_dim: width D of the hidden states H.
        action_dim: width of the (normalized, padded) actions A.
        transport_dim: width of the transport space (not given by the paper; 256 by default in the config).
        num_projections: K. temperature: tau. (gamma, the enhancement strength, is an argument of each call:
            its schedule belongs to the caller, e.g. GF-VLA's warmup.)
        gate_mode, action_pooling, gate_scope, enhance_input: see the module constants and the config docs.
        resample_directions: sample u_k at every call (Algorithm 1) or once at construction (appendix B.1's
            "pre-sampled and reused"; stored as a buffer, so saved with the weights).
        gather_ranks: in training under an initialized multi-rank process group, compute a batch-scope gate
            over the points of all ranks (module docstring); per rank otherwise.
        stop_gradient: the gate enters the enhancement as a constant (no gradient through W).
        enhance_init: "zero" (E's last layer starts at zero: H^ = H, the base model, until it learns) or
            "default" (PyTorch's initialization). enhance_layers: 2 (Linear, GELU, Linear) or 1 (one Linear).
        transport_norm: "none" or "layer_norm" (W between LayerNorm-ed X and Y).
    """

    def __init__(
        self,
        model_dim: int,
        action_dim: int,
        transport_dim: int = 256,
        num_projections: int = 32,
        temperature: float = 1.0,
        gate_mode: str = "transport",
        action_pooling: str = "mean",
        gate_scope: str = "batch",
        enhance_input: str = "projected",
        resample_directions: bool = True,
        enhancement_hidden_dim: int | None = None,
        gather_ranks: bool = False,
        stop_gradient: bool = False,
        enhance_init: str = "zero",
        enhance_layers: int = 2,
        transport_norm: str = "none",
    ):
        super().__init__()
        for name, value, valid in [
            ("gate_mode", gate_mode, GATE_MODES),
            ("action_pooling", action_pooling, ACTION_POOLINGS),
            ("gate_scope", gate_scope, GATE_SCOPES),
            ("enhance_input", enhance_input, ENHANCE_INPUTS),
            ("enhance_init", enhance_init, ENHANCE_INITS),
            ("transport_norm", transport_norm, TRANSPORT_NORMS),
            ("enhance_layers", enhance_layers, (1, 2)),
        ]:
            if value not in valid:
                raise ValueError(f"`{name}` must be one of {valid}. Got {value!r}.")
        if num_projections < 1 or temperature <= 0:
            raise ValueError(
                f"Need `num_projections` >= 1 and `temperature` > 0. Got {num_projections}, {temperature}."
            )
        if gather_ranks and gate_scope != "batch":
            raise ValueError(
                f"`gather_ranks=True` gathers the batch-scope point sets; with `gate_scope={gate_scope!r}` every "
                "sample has its own gate and nothing would be gathered. Use gate_scope='batch' or gather_ranks=False."
            )
        self.gather_ranks = gather_ranks
        self.num_projections, self.temperature = num_projections, temperature
        self.gate_mode, self.action_pooling, self.gate_scope = gate_mode, action_pooling, gate_scope
        self.enhance_input, self.resample_directions = enhance_input, resample_directions
        self.stop_gradient, self.transport_norm = stop_gradient, transport_norm
        self.p_obs = nn.Linear(model_dim, transport_dim)  # P_obs
        self.p_act = nn.Linear(action_dim, transport_dim)  # P_act
        enhance_in = transport_dim if enhance_input == "projected" else model_dim
        hidden = enhancement_hidden_dim or enhance_in
        if enhance_layers == 2:
            self.enhance = nn.Sequential(nn.Linear(enhance_in, hidden), nn.GELU(), nn.Linear(hidden, model_dim))  # E
        else:
            self.enhance = nn.Sequential(nn.Linear(enhance_in, model_dim))  # E, one layer (the authors' code)
        if enhance_init == "zero":
            nn.init.zeros_(self.enhance[-1].weight)  # E starts at zero: H^ = H, the base model exactly
            nn.init.zeros_(self.enhance[-1].bias)
        self.register_buffer("directions", sample_directions(num_projections, transport_dim), persistent=True)

    def draw_directions(self, device=None, dtype=torch.float32) -> torch.Tensor:
        """The K directions u_k of one call: fresh ones (`resample_directions`) or the saved buffer."""
        if not self.resample_directions:
            return self.directions.to(device=device, dtype=dtype)
        directions = sample_directions(self.num_projections, self.directions.shape[-1], device=device, dtype=dtype)
        return broadcast_from_rank0(directions) if self._gathering else directions

    @property
    def _gathering(self) -> bool:
        return self.gather_ranks and self.training and is_distributed()

    def draw_random_gate(self, batch: int, device=None) -> torch.Tensor:
        """g ~ U(0, 1) for gate_mode="random": () per batch or (B,) per sample."""
        gate = torch.rand((batch,) if self.gate_scope == "sample" else (), device=device)
        return broadcast_from_rank0(gate) if self._gathering else gate

    def transport_distance(
        self,
        x: torch.Tensor,
        actions: torch.Tensor,
        x_mask: torch.Tensor | None,
        action_mask: torch.Tensor | None,
        directions: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """W between X (B, T, d) and the action side built from actions (B, L, A); () or (B,)."""
        y = self.p_act(actions.to(self.p_act.weight.dtype)).float()  # Y = P_act(A), (B, L, d)
        if self.action_pooling == "batch_mean":  # the authors' code: the batch's chunks averaged step by step
            steps = torch.ones(y.shape[:2], dtype=y.dtype, device=y.device) if action_mask is None else action_mask
            steps = steps.to(y.dtype)[..., None]
            y = ((y * steps).sum(0) / steps.sum(0).clamp_min(1))[None]  # (1, L, d)
            action_mask = None if action_mask is None else action_mask.any(0, keepdim=True)
        if self.transport_norm == "layer_norm":
            x, y = _layer_norm(x), _layer_norm(y)
        if self.action_pooling in ("mean", "batch_mean"):  # Alg. 1 lines 3-4: mean over the chunk, broadcast
            weights = _uniform_weights(action_mask) if action_mask is not None else None
            pooled = y.mean(1) if weights is None else torch.einsum("bl,bld->bd", weights, y)
            y, action_mask = pooled[:, None].expand(x.shape[0], x.shape[1], -1), x_mask
        if self._gathering:
            if x_mask is None:
                x_mask = torch.ones(x.shape[:2], dtype=torch.bool, device=x.device)
            if action_mask is None:
                action_mask = torch.ones(y.shape[:2], dtype=torch.bool, device=y.device)
            x, x_mask, y, action_mask = gather_point_sets(x, x_mask, y, action_mask)
        directions = self.draw_directions(x.device, x.dtype) if directions is None else directions.to(x.dtype)
        return sliced_wasserstein(x, y, directions, x_mask, action_mask, scope=self.gate_scope)

    def forward(
        self,
        hidden: torch.Tensor,
        actions: torch.Tensor,
        hidden_mask: torch.Tensor | None = None,
        action_mask: torch.Tensor | None = None,
        *,
        gamma: float,
        directions: torch.Tensor | None = None,
        random_gate: torch.Tensor | None = None,
        observed: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """H^ and telemetry from H (B, T, D) and the (pseudo-)target actions (B, L, A).

        `observed` (B, T, D) is what P_obs (and E, for enhance_input="hidden") read in place of H, e.g. H
        normalized (the config's `gate_input_norm`); the enhancement is still added to H itself.

        `gamma` is the enhancement strength of this call (the policy's warmup schedule gives it). `directions` /
        `random_gate` fix the call's random draws (see `draw_directions` / `draw_random_gate`; drawn here when
        None), so a recomputation (gradient checkpointing) repeats the same call. Telemetry: W, g
        mean/min/max and the mean norm of the enhancement gamma * E(.) per token (detached).

        Autocast is off inside (`--accelerator.mixed_precision=bf16` would otherwise run the projections and the
        sliced-W einsums in bfloat16, and sort bfloat16 values): give float32 inputs for a float32 W.
        """
        with torch.autocast(device_type=hidden.device.type, enabled=False):  # float32 under mixed precision too
            return self._forward(hidden, actions, hidden_mask, action_mask, gamma, directions, random_gate, observed)

    def _forward(self, hidden, actions, hidden_mask, action_mask, gamma, directions, random_gate, observed):
        batch = hidden.shape[0]
        observed = hidden if observed is None else observed
        # X = P_obs(H), (B, T, d); unused when off. In the weights' dtype: float32, or bfloat16 where FSDP2's mixed
        # precision gathers them so (the projections then run in bfloat16, W below in float32 all the same)
        x = None if self.gate_mode == "off" else self.p_obs(observed.to(self.p_obs.weight.dtype)).float()
        if self.gate_mode == "transport":
            w = self.transport_distance(x.float(), actions.float(), hidden_mask, action_mask, directions)
            gate = torch.exp(-w / self.temperature)  # g = exp(-W / tau), eq. 7
        elif self.gate_mode == "fixed":
            w, gate = None, torch.full((), 0.5, device=hidden.device)
        elif self.gate_mode == "random":
            w, gate = None, self.draw_random_gate(batch, hidden.device) if random_gate is None else random_gate
        else:  # off: no enhancement at all
            w, gate = None, torch.zeros((), device=hidden.device)
        if self.gate_mode == "off":
            enhancement = torch.zeros_like(hidden)
        else:
            gate_b = gate.reshape(-1, 1, 1) if gate.ndim else gate  # (B, 1, 1) or ()
            gate_b = gate_b.detach() if self.stop_gradient else gate_b
            source = x if self.enhance_input == "projected" else observed
            gated = (source * gate_b.to(source.dtype)).to(next(self.enhance.parameters()).dtype)
            enhancement = gamma * self.enhance(gated)  # gamma * E(X * g)
        if hidden_mask is not None:
            enhancement = enhancement * hidden_mask[..., None].to(enhancement.dtype)  # padding stays as it was
        telemetry = {
            "gateflow/gate_mean": gate.detach().float().mean(),
            "gateflow/gate_min": gate.detach().float().min(),
            "gateflow/gate_max": gate.detach().float().max(),
            "gateflow/enhancement_norm": enhancement.detach().float().norm(dim=-1).mean(),
        }
        if w is not None:
            telemetry["gateflow/wasserstein"] = w.detach().float().mean()
        return hidden + enhancement.to(hidden.dtype), telemetry


def warmup_gamma(gamma: float, step: int, warmup_steps: int, schedule: str) -> float:
    """Enhancement strength at training step `step` ("linear": ramp 0 -> gamma; "step": 0 then gamma)."""
    if warmup_steps <= 0 or step >= warmup_steps:
        return gamma
    if schedule == "linear":
        return gamma * step / warmup_steps
    if schedule == "step":
        return 0.0
    raise ValueError(f"`refinement_warmup_schedule` must be 'linear' or 'step'. Got {schedule!r}.")


def renoise(actions: torch.Tensor, noise: torch.Tensor, start_time: float) -> torch.Tensor:
    """x_s = s * noise + (1 - s) * actions: a prediction carried back to flow time s (pi's interpolation)."""
    return start_time * noise + (1 - start_time) * actions


def start_steps(start_time: float, num_steps: int) -> int:
    """Euler steps from flow time s to 0 at the full integration's step size 1 / num_steps (at least 1)."""
    return max(1, round(start_time * num_steps))


def from_start_time(velocity, start_time: float):
    """`velocity(x, t)` seen by an integrator that runs from 1 to 0 (LeRobot's `euler_integrate`) as the field
    of the integration from s to 0: t' in [0, 1] maps to t = s t', so dx/dt' = s v(x, s t')."""
    return lambda x_t, t: start_time * velocity(x_t, start_time * t)
