"""The non-stationary perturbation signal (GateFlow, paper 000 Sec. 5.4, Table 3), one per env and episode.

With t the control step since reset (or seconds: ``time_unit="second"``, t = step / fps):

    cosine       delta(t) = c1 cos(c2 t)
    sine         delta(t) = c3 sin(c4 t)
    cosine_sine  delta(t) = c1 cos(c2 t) + c3 sin(c4 t)

c1..c4 ~ N(mean=0.01, std=0.5), drawn once per episode. The paper writes N(0.01, 0.5) after Feng et al.
(2022), whose code draws with ``normal(loc, scale)``; we read 0.5 as the standard deviation (set
``std=0.7071`` for the variance reading). All four coefficients are always drawn, so "cosine_sine" of a seed
is the sum of "cosine" and "sine" of that seed.

`EpisodeSignal` is the one source of coefficients and time for both deliveries: the gym wrapper
(`lerobot_vla_ext.envs.wrappers.NonStationaryObservation`, one per sub-env) and the processor step
(`lerobot_vla_ext.transforms.NonStationaryPerturbationStep`, one per batch row). Seeding (`episode_rng`): an
env seeded at reset draws from (config seed, reset seed), so the same seeds give identical episodes; unseeded
resets continue the generator (fresh draws per episode); an env never seeded starts from (config seed, its
index), so sub-envs and batch rows stay independent, and sub-env i of a wrapper draws what row i of the step
draws.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from lerobot_vla_ext.checks import ConfigError, check_choice, check_number
from lerobot_vla_ext.methods import so3

KINDS = ("none", "cosine", "sine", "cosine_sine")


MODALITIES = ("image", "state")


TIME_UNITS = ("step", "second")


@dataclass
class PerturbationConfig:
    """Non-stationary perturbation of observations (``--env.perturbation.<field>``)."""

    # "none" | "cosine" (c1 cos(c2 t)) | "sine" (c3 sin(c4 t)) | "cosine_sine" (their sum).
    kind: str = "none"
    # c_i ~ N(mean, std); the paper's N(0.01, 0.5) read as std 0.5 (see the module docstring).
    mean: float = 0.01
    std: float = 0.5
    # False: one (c1..c4) per modality and episode, shared by all its dims (every pixel and channel of every
    # camera; every state dim). True: one per state dim and one per image channel (cameras share them).
    per_dim: bool = False
    # Which observations are perturbed: any of "image", "state".
    modalities: list[str] = field(default_factory=lambda: list(MODALITIES))
    # t counts control steps since reset ("step", the paper's reading) or seconds ("second": step / fps).
    time_unit: str = "step"
    seed: int = 0

    def __post_init__(self) -> None:
        check_choice("--env.perturbation.kind", self.kind, KINDS)
        check_number("--env.perturbation.mean", self.mean)
        check_number("--env.perturbation.std", self.std, 0)
        for modality in self.modalities:
            check_choice("--env.perturbation.modalities items", modality, MODALITIES)
        check_choice("--env.perturbation.time_unit", self.time_unit, TIME_UNITS)
        check_number("--env.perturbation.seed", self.seed, 0, integer=True)
        if self.kind == "none":
            refuse_settings_without_switch(self, "--env.perturbation", "kind", KINDS[1:])

    @property
    def active(self) -> bool:
        return self.kind != "none" and bool(self.modalities)


def refuse_settings_without_switch(config, prefix: str, switch: str, choices) -> None:
    """A field set away from its default while `switch` leaves the feature off would change nothing: refused,
    naming the fields and the switch (e.g. --env.perturbation.std=2.0 without --env.perturbation.kind)."""
    from dataclasses import MISSING, fields

    changed = []
    for item in fields(config):
        default = item.default if item.default is not MISSING else item.default_factory()
        if item.name != switch and getattr(config, item.name) != default:
            changed.append(f"{prefix}.{item.name}={getattr(config, item.name)}")
    if changed:
        raise ConfigError(
            f"{', '.join(changed)} set with {prefix}.{switch}={getattr(config, switch)}: nothing would be applied; add "
            f"{prefix}.{switch}=<one of {', '.join(choices)}>, or leave these at their defaults."
        )


@dataclass
class ActionRotationConfig:
    """The env executes R_test^T a for a per-episode rotation R_test (``--env.action_rotation.<field>``).

    A policy trained with SO(3) feedback learning can infer R_test from its history; a Markovian one cannot.
    `mode` and `max_angle_deg` sample R_test as `so3.sample_rotations` does (off | z | xyz | uniform).
    """

    mode: str = "off"
    max_angle_deg: float = 45.0
    seed: int = 0

    def __post_init__(self) -> None:
        check_choice("--env.action_rotation.mode", self.mode, so3.AXIS_MODES)
        check_number("--env.action_rotation.max_angle_deg", self.max_angle_deg, 0, 180)
        check_number("--env.action_rotation.seed", self.seed, 0, integer=True)
        if self.mode == "off":
            rotating = [mode for mode in so3.AXIS_MODES if mode != "off"]
            refuse_settings_without_switch(self, "--env.action_rotation", "mode", rotating)

    @property
    def active(self) -> bool:
        return self.mode != "off"


def draw_coefficients(rng: np.random.Generator, config: PerturbationConfig, n_dims: int) -> np.ndarray:
    """(4, n) coefficients c1..c4 ~ N(mean, std), n = n_dims when `per_dim` else 1."""
    n = n_dims if config.per_dim else 1
    return rng.normal(config.mean, config.std, size=(4, n))


def offset(coefficients: np.ndarray | torch.Tensor, t: float, kind: str) -> np.ndarray | torch.Tensor:
    """delta(t) from (4, n) coefficients -> (n,), per the module docstring (numpy or torch in, same out)."""
    c1, c2, c3, c4 = coefficients
    lib = torch if isinstance(coefficients, torch.Tensor) else np
    cosine, sine = c1 * lib.cos(c2 * t), c3 * lib.sin(c4 * t)
    return {"none": 0 * c1, "cosine": cosine, "sine": sine, "cosine_sine": cosine + sine}[kind]


OBSERVATION_STREAM, ACTION_STREAM = 0, 1  # separate random streams for the perturbation and the rotation


def episode_rng(seed: int, reset_seed: int | None, index: int, stream: int) -> np.random.Generator:
    """Seeded by (config seed, stream, reset seed), or by the env's index before any seeded reset."""
    entropy = [seed, stream, 0, index] if reset_seed is None else [seed, stream, 1, reset_seed]
    return np.random.default_rng(entropy)


class EpisodeSignal:
    """delta(t) of one env: its coefficients per modality, redrawn at each `reset`, and its time counter.

    Usage:
        signal = EpisodeSignal(config, index=0)
        signal.reset({"image": 3, "state": 4})      # one (4, n) draw per modality (n = 1 unless per_dim)
        delta = signal.offset("state")              # (n,) at the current t
        signal.advance()                            # the env took a step
    """

    def __init__(self, config: PerturbationConfig, index: int = 0, fps: float | None = None):
        if config.time_unit == "second" and not fps:
            raise ValueError("`perturbation.time_unit`='second' needs the env's control `fps`; got none.")
        self.config, self.index, self.fps = config, index, fps
        self._rng = episode_rng(config.seed, None, index, OBSERVATION_STREAM)
        self.coefficients: dict[str, np.ndarray] = {}  # modality -> (4, n)
        self.step = 0

    def reset(self, sizes: dict[str, int], seed: int | None = None) -> None:
        """A new episode: draw (4, n) coefficients for each modality of `sizes` (modality -> dims)."""
        if seed is not None:
            self._rng = episode_rng(self.config.seed, seed, self.index, OBSERVATION_STREAM)
        self.coefficients = {modality: draw_coefficients(self._rng, self.config, n) for modality, n in sizes.items()}
        self.step = 0

    @property
    def time(self) -> float:
        return self.step / self.fps if self.config.time_unit == "second" else float(self.step)

    def offset(self, modality: str) -> np.ndarray:
        """delta(t) of `modality` at the current time, (n,)."""
        return offset(self.coefficients[modality], self.time, self.config.kind)

    def advance(self) -> None:
        self.step += 1
