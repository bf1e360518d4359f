"""Exponential moving average of a model's weights (GF-VLA's "EMA decay 0.999", GateFlow Table 4).

    theta_ema <- decay * theta_ema + (1 - decay) * theta        after every optimizer step

The averages are buffers of `WeightEMA`, so they are saved and loaded with the checkpoint; the first update
starts them from the current weights (a checkpoint without them, e.g. a pi0.5 base, starts its EMA from its
own weights). `swap(model)` exchanges the model's weights with the averages in place (no copy of the model):
evaluate between two swaps.

Usage:
    ema = WeightEMA(model, decay=0.999)
    ...; optimizer.step(); ema.update(model)
    ema.swap(model); evaluate(model); ema.swap(model)
"""

from __future__ import annotations

import torch
from torch import nn


class WeightEMA(nn.Module):
    def __init__(self, model: nn.Module, decay: float):
        super().__init__()
        if not 0.0 < decay < 1.0:
            raise ValueError(f"`decay` must be in (0, 1). Got {decay}.")
        self.decay = decay
        self.names = [name for name, p in model.named_parameters() if p.requires_grad and not name.startswith("ema.")]
        for name, parameter in model.named_parameters():
            if name in self.names:  # float32 whatever the weights' dtype: bfloat16 cannot hold 0.1 % steps
                self.register_buffer(_key(name), torch.zeros_like(parameter, dtype=torch.float32))
        self.register_buffer("updates", torch.zeros((), dtype=torch.long))

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        parameters = dict(model.named_parameters())
        first = int(self.updates) == 0
        for name in self.names:
            average, weight = getattr(self, _key(name)), parameters[name].detach()
            if first:
                average.copy_(weight)
            else:
                average.lerp_(weight.float(), 1.0 - self.decay)  # decay * avg + (1 - decay) * w
        self.updates += 1

    @property
    def ready(self) -> bool:
        """Whether the averages hold anything (at least one update, here or in the loaded checkpoint)."""
        return int(self.updates) > 0

    @torch.no_grad()
    def swap(self, model: nn.Module) -> None:
        """Exchange the model's weights and the averages (twice = unchanged)."""
        parameters = dict(model.named_parameters())
        for name in self.names:
            average, parameter = getattr(self, _key(name)), parameters[name]
            saved = parameter.detach().to(torch.float32, copy=True)
            parameter.copy_(average)
            average.copy_(saved)


def _key(name: str) -> str:
    return "avg__" + name.replace(".", "__")
