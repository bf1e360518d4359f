"""The pi family's learning-rate schedule, with LeRobot's reading (default) or openpi's, which the papers used.

LeRobot's `CosineDecayWithWarmupSchedulerConfig` (pi0 / pi0.5) differs from openpi's `CosineDecaySchedule`
(optax `warmup_cosine_decay_schedule`, the schedule of the papers' Table 4s) in two ways:
- when `--steps` is below `scheduler_decay_steps` it shrinks warmup and decay to fit the run (a 10k-step run
  with openpi's 1k / 30k warms up for 333 steps and reaches the floor at 10k; openpi's lr is still about
  2e-5 there); `scheduler_fit_to_steps=false` keeps the configured steps;
- its cosine runs from step 0 (`cos(pi * t / decay_steps)`, already below peak when warmup ends); openpi's
  runs from the end of warmup over `decay_steps - warmup_steps` steps (`scheduler_cosine_origin`).
Both start warmup at peak / (warmup + 1). With the defaults (fit, "start") the schedule is LeRobot's own
object, so runs that do not set these fields train exactly as under `--policy.type=pi0`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from lerobot.optim.schedulers import CosineDecayWithWarmupSchedulerConfig, LRSchedulerConfig
from torch.optim import Optimizer
from torch.optim.lr_scheduler import LambdaLR, LRScheduler

from lerobot_vla_ext.checks import check_choice

COSINE_ORIGINS = ("start", "warmup_end")


@LRSchedulerConfig.register_subclass("vla_ext_cosine_decay_with_warmup")
@dataclass
class WarmupCosineSchedulerConfig(LRSchedulerConfig):
    num_warmup_steps: int
    num_decay_steps: int
    peak_lr: float
    decay_lr: float
    fit_to_steps: bool = True  # LeRobot's rescaling to a shorter run
    cosine_origin: str = "start"  # "start": LeRobot's | "warmup_end": openpi's (optax)

    def __post_init__(self):
        check_choice("--policy.scheduler_cosine_origin", self.cosine_origin, COSINE_ORIGINS)

    def build(self, optimizer: Optimizer, num_training_steps: int) -> LRScheduler:
        if self.fit_to_steps and self.cosine_origin == "start":
            return CosineDecayWithWarmupSchedulerConfig(
                num_warmup_steps=self.num_warmup_steps, num_decay_steps=self.num_decay_steps,
                peak_lr=self.peak_lr, decay_lr=self.decay_lr,
            ).build(optimizer, num_training_steps)  # fmt: skip
        warmup, decay = self.num_warmup_steps, self.num_decay_steps
        if self.fit_to_steps and num_training_steps < decay:
            warmup, decay = int(warmup * num_training_steps / decay), num_training_steps
        return LambdaLR(optimizer, lambda step: self.factor(step, warmup, decay), -1)

    def factor(self, step: int, warmup: int, decay: int) -> float:
        """lr / peak at `step` for this warmup and decay (the non-LeRobot branch of `build`)."""
        start = 1 / (warmup + 1)
        if step < warmup:
            return start + (1 - start) * step / warmup
        floor = self.decay_lr / self.peak_lr
        if self.cosine_origin == "warmup_end":
            progress = min(step - warmup, decay - warmup) / max(decay - warmup, 1)
        else:
            progress = min(step, decay) / decay
        return floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * progress))


@dataclass
class ScheduleFields:
    """The pi configs' schedule fields beyond LeRobot's (`scheduler_warmup_steps`, `scheduler_decay_steps`,
    `scheduler_decay_lr`); see the module docstring."""

    # true: LeRobot's reading, which shrinks warmup and decay to `--steps` when that is shorter (its pi0 /
    # pi0.5 default); false: the configured steps, as openpi (and so the papers) train.
    scheduler_fit_to_steps: bool = True
    # Where the cosine starts: "start" = step 0 (LeRobot's), "warmup_end" = the end of warmup (openpi / optax).
    scheduler_cosine_origin: str = "start"

    def check_schedule(self) -> None:
        check_choice("--policy.scheduler_cosine_origin", self.scheduler_cosine_origin, COSINE_ORIGINS)

    def get_scheduler_preset(self) -> WarmupCosineSchedulerConfig:
        return WarmupCosineSchedulerConfig(
            num_warmup_steps=self.scheduler_warmup_steps, num_decay_steps=self.scheduler_decay_steps,
            peak_lr=self.optimizer_lr, decay_lr=self.scheduler_decay_lr, fit_to_steps=self.scheduler_fit_to_steps,
            cosine_origin=self.scheduler_cosine_origin,
        )  # fmt: skip


@LRSchedulerConfig.register_subclass("vla_ext_step_decay")
@dataclass
class StepDecaySchedulerConfig(LRSchedulerConfig):
    """OpenVLA-OFT's schedule (torch MultiStepLR with one milestone): lr x `factor` from step `decay_after` on."""

    decay_after: int = 100_000
    factor: float = 0.1

    def build(self, optimizer: Optimizer, num_training_steps: int) -> LRScheduler:
        return LambdaLR(optimizer, lambda step: self.factor if step >= self.decay_after else 1.0, -1)
