"""DiT action head of CogACT / MVP (paper: OpenReview Yz2DnYBJXd, eqs. 10-11), with diffusers' schedulers.

    training (eq. 11):  L = E || eps - eps_theta(a~^tau, tau, f_t) ||^2
                        with a~^tau = sqrt(alpha^tau) a^0 + sqrt(1 - alpha^tau) eps
    sampling (eq. 10):  DDIM from a~^T ~ N(0, I) over `num_inference_steps`, eta = 0 (deterministic for a seed)

CogACT's defaults: 100 training timesteps, squaredcos_cap_v2 betas, epsilon prediction, DDIM 10 steps,
classifier-free guidance 1.5 with a learned unconditional condition (the condition f_t is replaced by it with
probability 0.1 in training), each sample's loss repeated over 8 diffusion timesteps. The transformer is
in-context conditioned through pre-norm encoder blocks (DiT-B: depth 12, width 768, 12 heads), the action
tokens read out as the predicted noise. The condition is one token, the timestep embedding plus f_t
(`condition="sum"`, CogACT's), or two tokens [timestep embedding, f_t] (`"tokens"`).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from lerobot_vla_ext.checks import require_extra

require_extra("diffusers", "mvp", "MVP's DiT head (lerobot_vla_ext.methods.dit)")
from diffusers import DDIMScheduler, DDPMScheduler  # noqa: E402
from diffusers.models.embeddings import TimestepEmbedding, Timesteps  # noqa: E402

CONDITIONS = ("sum", "tokens")


class DiTActionHead(nn.Module):
    """eps_theta(a~^tau, tau, f_t) and its training loss / DDIM sampler (module docstring)."""

    def __init__(
        self,
        action_dim: int,
        chunk_size: int,
        cond_dim: int,
        width: int = 768,
        depth: int = 12,
        num_heads: int = 12,
        mlp_ratio: float = 4.0,
        num_train_timesteps: int = 100,
        beta_schedule: str = "squaredcos_cap_v2",
        num_inference_steps: int = 10,
        cfg_scale: float = 1.5,
        cond_dropout: float = 0.1,
        repeated_diffusion_steps: int = 8,
        condition: str = "sum",
    ):
        super().__init__()
        if condition not in CONDITIONS:
            raise ValueError(f"`condition` must be one of {CONDITIONS}. Got {condition!r}.")
        self.condition = condition
        if not 0 <= cond_dropout < 1:
            raise ValueError(f"`cond_dropout` must be in [0, 1). Got {cond_dropout}.")
        if repeated_diffusion_steps < 1 or num_inference_steps < 1:
            raise ValueError(
                "`repeated_diffusion_steps` and `num_inference_steps` must be >= 1. "
                f"Got {repeated_diffusion_steps} and {num_inference_steps}."
            )
        self.chunk_size, self.action_dim = chunk_size, action_dim
        self.num_inference_steps, self.cfg_scale = num_inference_steps, cfg_scale
        self.cond_dropout, self.repeated_diffusion_steps = cond_dropout, repeated_diffusion_steps
        self.action_in = nn.Linear(action_dim, width)
        self.cond_in = nn.Linear(cond_dim, width)
        self.time_proj = Timesteps(width, flip_sin_to_cos=True, downscale_freq_shift=0)
        self.time_embed = TimestepEmbedding(width, width)
        self.position = nn.Parameter(torch.zeros(1, chunk_size + (1 if condition == "sum" else 2), width))
        nn.init.normal_(self.position, std=0.02)
        block = nn.TransformerEncoderLayer(
            width, num_heads, int(mlp_ratio * width), dropout=0.0, activation="gelu", batch_first=True, norm_first=True
        )
        self.blocks = nn.TransformerEncoder(block, depth, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(width)
        self.out = nn.Linear(width, action_dim)
        self.uncond = nn.Parameter(torch.randn(cond_dim) * 0.02)  # learned "no condition" f_t for CFG
        schedule = dict(num_train_timesteps=num_train_timesteps, beta_schedule=beta_schedule,
                        prediction_type="epsilon", clip_sample=False)  # fmt: skip
        self.train_scheduler = DDPMScheduler(**schedule)
        self.sample_scheduler = DDIMScheduler(**schedule)

    def predict_noise(self, noisy: Tensor, timesteps: Tensor, cond: Tensor) -> Tensor:
        """eps_theta: noisy (B, N, A), timesteps (B,), cond (B, C) -> (B, N, A)."""
        time = self.time_embed(self.time_proj(timesteps).to(noisy.dtype))[:, None]  # (B, 1, W)
        condition = self.cond_in(cond)[:, None]  # (B, 1, W)
        prefix = [time + condition] if self.condition == "sum" else [time, condition]
        tokens = torch.cat([*prefix, self.action_in(noisy)], dim=1) + self.position  # (B, len(prefix) + N, W)
        return self.out(self.norm(self.blocks(tokens)[:, len(prefix) :]))

    def loss(self, actions: Tensor, cond: Tensor, action_mask: Tensor | None = None) -> Tensor:
        """Eq. 11 per sample (B,), averaged over `repeated_diffusion_steps` draws of (tau, eps) and the real
        chunk steps (`action_mask` (B, N), False past the episode end)."""
        repeats = self.repeated_diffusion_steps
        batch = actions.shape[0]
        actions, cond = actions.repeat(repeats, 1, 1), cond.repeat(repeats, 1)  # (R*B, N, A), (R*B, C)
        if self.training and self.cond_dropout > 0:  # CFG: learn the unconditional prediction too
            drop = torch.rand(cond.shape[0], 1, device=cond.device) < self.cond_dropout
            cond = torch.where(drop, self.uncond.to(cond.dtype).expand_as(cond), cond)
        noise = torch.randn_like(actions)
        timesteps = torch.randint(0, self.train_scheduler.config.num_train_timesteps, (actions.shape[0],),
                                  device=actions.device)  # fmt: skip
        noisy = self.train_scheduler.add_noise(actions, noise, timesteps)
        error = (self.predict_noise(noisy, timesteps, cond) - noise).square().mean(-1)  # (R*B, N)
        mask = torch.ones_like(error) if action_mask is None else action_mask.repeat(repeats, 1).to(error.dtype)
        per_draw = (error * mask).sum(-1) / mask.sum(-1).clamp_min(1)
        return per_draw.view(repeats, batch).mean(0)

    @torch.no_grad()
    def sample(self, cond: Tensor, noise: Tensor | None = None, generator: torch.Generator | None = None,
               cfg_scale: float | None = None) -> Tensor:  # fmt: skip
        """DDIM (eq. 10) from `noise` (B, N, A) or a draw from `generator`; guidance `cfg_scale` (1 = none)."""
        scale = self.cfg_scale if cfg_scale is None else cfg_scale
        batch = cond.shape[0]
        x = noise
        if x is None:
            x = torch.randn(batch, self.chunk_size, self.action_dim, generator=generator, device=cond.device,
                            dtype=cond.dtype)  # fmt: skip
        scheduler = self.sample_scheduler
        scheduler.set_timesteps(self.num_inference_steps, device=cond.device)
        guided = scale != 1.0
        conditions = torch.cat([cond, self.uncond.to(cond.dtype).expand_as(cond)]) if guided else cond
        for timestep in scheduler.timesteps:
            steps = timestep.expand(conditions.shape[0]).to(cond.device)
            eps = self.predict_noise(torch.cat([x, x]) if guided else x, steps, conditions)
            if guided:  # eps_u + s (eps_c - eps_u)
                eps_c, eps_u = eps.chunk(2)
                eps = eps_u + scale * (eps_c - eps_u)
            x = scheduler.step(eps, timestep, x, eta=0.0).prev_sample
        return x
