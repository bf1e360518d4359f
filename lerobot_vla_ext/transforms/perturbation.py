"""The non-stationary perturbation as a registered LeRobot processor step, for pipelines without a gym env.

With ``lerobot-eval`` use ``--env.perturbation.*`` instead: its gym wrappers know each sub-env's episode
boundaries. Both draw from `lerobot_vla_ext.methods.perturbation.EpisodeSignal`, so row i of this step and
sub-env i of the wrapped vector env (never seeded at reset) see the same signal for the same config.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
import torch
from lerobot.configs import PipelineFeatureType, PolicyFeature
from lerobot.processor import ObservationProcessorStep, ProcessorStepRegistry
from lerobot.utils.constants import OBS_IMAGE, OBS_STATE

from lerobot_vla_ext.methods.perturbation import MODALITIES, EpisodeSignal, PerturbationConfig, offset

PERTURBATION_STEP_NAME = "lerobot_vla_ext_nonstationary_perturbation"


@ProcessorStepRegistry.register(PERTURBATION_STEP_NAME)
@dataclass
class NonStationaryPerturbationStep(ObservationProcessorStep):
    """Adds delta(t) to float images (B, C, H, W) in [0, 1] (keys starting with `image_prefix`, then clipped)
    and to the state (B, D) under `state_key`. Each batch row is one env with its own `EpisodeSignal`; call
    the pipeline's `reset()` at each episode start (t then counts calls since it)."""

    kind: str = "cosine"
    mean: float = 0.01
    std: float = 0.5
    per_dim: bool = False
    modalities: list[str] = field(default_factory=lambda: list(MODALITIES))
    time_unit: str = "step"
    fps: float | None = None
    seed: int = 0
    image_prefix: str = OBS_IMAGE
    state_key: str = OBS_STATE

    def __post_init__(self) -> None:
        self.config = PerturbationConfig(
            kind=self.kind,
            mean=self.mean,
            std=self.std,
            per_dim=self.per_dim,
            modalities=list(self.modalities),
            time_unit=self.time_unit,
            seed=self.seed,
        )
        if self.time_unit == "second" and not self.fps:
            raise ValueError("`time_unit`='second' needs `fps` (the control frequency). Got none.")
        self._signals: list[EpisodeSignal] = []  # one per batch row, created at the first call
        self._coefficients: dict[str, torch.Tensor] = {}  # this episode's: modality -> (4, B, n)

    def reset(self) -> None:
        self._coefficients = {}

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        if not self.config.active:
            return observation
        image_keys = [k for k in observation if k.startswith(self.image_prefix)] if "image" in self.modalities else []
        state_keys = [self.state_key] if "state" in self.modalities and self.state_key in observation else []
        if not self._coefficients:
            self._coefficients = self._draw(observation, image_keys, state_keys)
        else:
            for signal in self._signals:
                signal.advance()
        batch = next(iter(self._coefficients.values())).shape[1]
        for key in image_keys + state_keys:
            if observation[key].shape[0] != batch:
                raise ValueError(
                    f"`{key}` has batch size {observation[key].shape[0]} but this episode's coefficients were "
                    f"drawn for {batch} envs. Call the pipeline's reset() at each episode start."
                )
        t = self._signals[0].time
        observation = dict(observation)
        for key in image_keys:
            image = observation[key]
            delta = offset(self._coefficients["image"].to(image), t, self.kind)  # (B, C)
            observation[key] = (image + delta[:, :, None, None]).clamp(0.0, 1.0)
        for key in state_keys:
            state = observation[key]
            observation[key] = state + offset(self._coefficients["state"].to(state), t, self.kind)
        return observation

    def _draw(self, observation: dict[str, Any], image_keys: list[str], state_keys: list[str]) -> dict:
        """A new episode for every row: (4, B, n) coefficients per modality."""
        sizes = {}
        if image_keys:
            sizes["image"] = observation[image_keys[0]].shape[1]  # channels
        if state_keys:
            sizes["state"] = observation[state_keys[0]].shape[-1]
        batch = next(iter(observation[k] for k in image_keys + state_keys)).shape[0]
        while len(self._signals) < batch:
            self._signals.append(EpisodeSignal(self.config, index=len(self._signals), fps=self.fps))
        for signal in self._signals[:batch]:
            signal.reset(sizes)
        return {
            modality: torch.as_tensor(np.stack([s.coefficients[modality] for s in self._signals[:batch]]),
                                      dtype=torch.float32).transpose(0, 1)  # (4, B, n)
            for modality in sizes
        }  # fmt: skip

    def get_config(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features
