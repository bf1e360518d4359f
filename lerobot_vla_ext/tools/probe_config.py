"""The probes' settings (`ProbeConfig`), apart from the probes themselves (`lerobot_vla_ext.tools.probes`) so that
`lerobot-vla-probe --help` reads their defaults without importing torch."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class ProbeConfig:
    """Appendix C.1 / C.2 values as defaults (epochs: 500 semantic, 200 dynamics)."""

    embed_dim: int = 256
    num_heads: int = 4
    ffn_dim: int = 256
    dropout: float = 0.1
    num_layers: int = 1  # "one or more transformer decoder layers"
    lr: float = 1e-4
    semantic_epochs: int = 500
    dynamics_epochs: int = 200
    batch_size: int = 64
    test_fraction: float = 0.2
    seed: int = 0
    # Not the paper's (it probes every frame): 1 probes every frame; k > 1 the frames t = 0, k, 2k, ... of each
    # episode (semantic) and their pairs (t, t + 1) (dynamics), so a k-times larger dataset is probed on as many
    # samples, at the cost of one k-th (issue 20: 20 episodes per task at k = 4 against 5 at k = 1).
    frame_stride: int = 1

    def __post_init__(self):
        if self.frame_stride < 1:
            raise ValueError(f"`frame_stride` must be >= 1 (1 = every frame). Got {self.frame_stride}.")
        if not 0 < self.test_fraction < 1:
            raise ValueError(f"`test_fraction` must be in (0, 1). Got {self.test_fraction}.")
        if self.embed_dim % self.num_heads:
            raise ValueError(f"`embed_dim` ({self.embed_dim}) must be divisible by `num_heads` ({self.num_heads}).")
