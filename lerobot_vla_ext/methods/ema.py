"""Exponential moving average of a model's weights (GF-VLA's "EMA decay 0.999", GateFlow Table 4).

    theta_ema <- decay * theta_ema + (1 - decay) * theta        after every optimizer step

The averages are buffers of `WeightEMA`, so they are saved and loaded with the checkpoint; the first update
starts them from the current weights (a checkpoint without them, e.g. a pi0.5 base, starts its EMA from its
own weights). `swap(model)` puts the averages into the model and keeps the trained weights aside (a copy in
their own dtype); the next `swap(model)` puts them back. Evaluate between two swaps. The float32 averages are
never written back through the weights' dtype (a bfloat16 model would round them).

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
        self._trained: dict[str, torch.Tensor] | None = None  # the trained weights while the averages are in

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

    @property
    def swapped_in(self) -> bool:
        """Whether the model holds the averages (between two `swap` calls)."""
        return self._trained is not None

    @torch.no_grad()
    def swap(self, model: nn.Module) -> None:
        """Averages into the model (the trained weights kept aside), or the trained weights back (twice =
        unchanged, bit for bit, in any dtype; the averages are not touched)."""
        parameters = dict(model.named_parameters())
        if self._trained is None:
            self._trained = {name: parameters[name].detach().clone() for name in self.names}
            for name in self.names:
                parameters[name].copy_(getattr(self, _key(name)))
        else:
            for name in self.names:
                parameters[name].copy_(self._trained[name])
            self._trained = None


def _key(name: str) -> str:
    return "avg__" + name.replace(".", "__")
