"""Non-stationary observation perturbations (GateFlow, paper 000 Sec. 5.4, Table 3) and action-frame rotation.

Signals, with t the control step since reset (or seconds: ``time_unit="second"``, t = step / fps):

    cosine       delta(t) = c1 cos(c2 t)
    sine         delta(t) = c3 sin(c4 t)
    cosine_sine  delta(t) = c1 cos(c2 t) + c3 sin(c4 t)

c1..c4 ~ N(mean=0.01, std=0.5), drawn once per episode. The paper writes N(0.01, 0.5) after Feng et al.
(2022), whose code draws with ``normal(loc, scale)``; we read 0.5 as the standard deviation (set
``std=0.7071`` for the variance reading). All four coefficients are always drawn, so "cosine_sine" of a seed
is the sum of "cosine" and "sine" of that seed. delta is added to images as floats in [0, 1] (then clipped)
and to the proprioceptive state.

Two deliveries share this math:
- gymnasium wrappers (`NonStationaryObservation`, `ActionFrameRotation`) around one env, so each sub-env of
  a LeRobot vector env draws its own coefficients at each reset (autoresets included); ``lerobot-eval`` uses
  them through ``--env.perturbation.*`` / ``--env.action_rotation.*`` (`wrap_env_factories`);
- a registered env processor step (`lerobot_vla_ext.transforms.NonStationaryPerturbationStep`) for
  processor pipelines without a gym env (robots, custom loops).

Seeding: a sub-env's generator is seeded with (config seed, reset seed) at every seeded reset, so the same
seeds give identical episodes; unseeded autoresets continue that generator (fresh draws per episode). A sub-env
never seeded starts from (config seed, its index in the vector env), so sub-envs stay independent.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from lerobot_vla_ext import so3

KINDS = ("none", "cosine", "sine", "cosine_sine")
MODALITIES = ("image", "state")
TIME_UNITS = ("step", "second")
_OBS_STREAM, _ACTION_STREAM = 0, 1  # separate random streams for the two wrappers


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
        if self.kind not in KINDS:
            raise ValueError(f"`perturbation.kind` must be one of {KINDS}. Got {self.kind!r}.")
        if self.std < 0:
            raise ValueError(f"`perturbation.std` must be >= 0. Got {self.std}.")
        unknown = sorted(set(self.modalities) - set(MODALITIES))
        if unknown:
            raise ValueError(f"`perturbation.modalities` items must be in {MODALITIES}. Got {self.modalities}.")
        if self.time_unit not in TIME_UNITS:
            raise ValueError(f"`perturbation.time_unit` must be one of {TIME_UNITS}. Got {self.time_unit!r}.")
        if self.seed < 0:
            raise ValueError(f"`perturbation.seed` must be >= 0. Got {self.seed}.")

    @property
    def active(self) -> bool:
        return self.kind != "none" and bool(self.modalities)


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
        if self.mode not in so3.AXIS_MODES:
            raise ValueError(f"`action_rotation.mode` must be one of {so3.AXIS_MODES}. Got {self.mode!r}.")
        if not 0.0 <= self.max_angle_deg <= 180.0:
            raise ValueError(f"`action_rotation.max_angle_deg` must be in [0, 180]. Got {self.max_angle_deg}.")
        if self.seed < 0:
            raise ValueError(f"`action_rotation.seed` must be >= 0. Got {self.seed}.")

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


def perturb_image(image: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """Add delta (1 or C values) to an (..., H, W, C) image as floats in [0, 1], clip, and keep its dtype.

    uint8 images (what envs return and LeRobot's eval expects) are rounded back to uint8: the perturbation is
    then quantized to 1/255, a 0.2 % error for the typical |delta| ~ 0.4.
    """
    if image.dtype == np.uint8:
        perturbed = np.clip(image.astype(np.float32) / 255.0 + delta, 0.0, 1.0)
        return np.rint(perturbed * 255.0).astype(np.uint8)
    return np.clip(image + delta, 0.0, 1.0).astype(image.dtype)


def _nested(obs: dict, path: str) -> tuple[dict, str]:
    """(parent dict, leaf key) of a "/"-separated path into a nested observation dict."""
    *parents, leaf = path.split("/")
    for key in parents:
        obs = obs[key]
    return obs, leaf


def _episode_rng(seed: int, reset_seed: int | None, index: int, stream: int) -> np.random.Generator:
    """Seeded by (config seed, stream, reset seed), or by the sub-env index before any seeded reset."""
    entropy = [seed, stream, 0, index] if reset_seed is None else [seed, stream, 1, reset_seed]
    return np.random.default_rng(entropy)


class NonStationaryObservation(gym.Wrapper):
    """Adds the perturbation signal to one env's observations; new coefficients at every reset.

    Args:
        env: a gym env with dict observations.
        config: the perturbation.
        image_keys: "/"-paths of the image entries (H, W, C); a path to a dict of images (LIBERO's "pixels")
            means each of them.
        state_keys: "/"-paths of state vectors, perturbed additively. A path ending in "quat" (xyzw) is
            perturbed in axis-angle: q -> quat(rotvec(q) + delta), so a state built from its axis-angle, as
            LeRobot's LIBERO processor builds it, sees rotvec + delta (up to the 2 pi wrap at angle pi); a
            sibling "mat" entry is replaced by the perturbed rotation matrix.
        fps: control frequency, needed when `config.time_unit == "second"`.
        index: the sub-env's index in its vector env (seeds a sub-env that is never reset with a seed).
    """

    def __init__(
        self,
        env: gym.Env,
        config: PerturbationConfig,
        image_keys: Sequence[str] = ("pixels",),
        state_keys: Sequence[str] = ("agent_pos",),
        fps: float | None = None,
        index: int = 0,
    ):
        super().__init__(env)
        if config.time_unit == "second" and not fps:
            raise ValueError("`perturbation.time_unit`='second' needs the env's control `fps`; got none.")
        self.config = config
        self._image_keys = tuple(image_keys) if "image" in config.modalities else ()
        self.image_keys: tuple[str, ...] = ()  # resolved at reset: a key naming a dict means each of its images
        self.state_keys = tuple(state_keys) if "state" in config.modalities else ()
        self.fps, self.index = fps, index
        self._rng = _episode_rng(config.seed, None, index, _OBS_STREAM)
        self._coefficients: dict[str, np.ndarray] = {}
        self._step = 0

    @property
    def coefficients(self) -> dict[str, np.ndarray]:
        """This episode's (4, n) coefficients per modality ("image", "state")."""
        return self._coefficients

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        if seed is not None:
            self._rng = _episode_rng(self.config.seed, seed, self.index, _OBS_STREAM)
        self.image_keys = _expand_image_keys(obs, self._image_keys)
        self._coefficients = self._draw(obs)
        self._step = 0
        return self._perturb(obs), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._step += 1
        return self._perturb(obs), reward, terminated, truncated, info

    def _draw(self, obs: dict) -> dict[str, np.ndarray]:
        coefficients = {}
        if self.image_keys:
            channels = {_leaf(obs, key).shape[-1] for key in self.image_keys}
            if len(channels) != 1:
                raise ValueError(f"Images {self.image_keys} have different channel counts {sorted(channels)}.")
            coefficients["image"] = draw_coefficients(self._rng, self.config, channels.pop())
        if self.state_keys:
            n_dims = sum(3 if key.endswith("quat") else _leaf(obs, key).shape[-1] for key in self.state_keys)
            coefficients["state"] = draw_coefficients(self._rng, self.config, n_dims)
        return coefficients

    def _perturb(self, obs: dict) -> dict:
        if not self.config.active:
            return obs
        t = self._step / self.fps if self.config.time_unit == "second" else float(self._step)
        obs = _copy_dicts(obs)
        if self.image_keys:
            delta = offset(self._coefficients["image"], t, self.config.kind).astype(np.float32)
            for key in self.image_keys:
                parent, leaf = _nested(obs, key)
                parent[leaf] = perturb_image(parent[leaf], delta)
        if self.state_keys:
            delta = offset(self._coefficients["state"], t, self.config.kind)
            start = 0
            for key in self.state_keys:
                parent, leaf = _nested(obs, key)
                value = np.asarray(parent[leaf])
                n = 3 if key.endswith("quat") else value.shape[-1]
                d = delta if not self.config.per_dim else delta[start : start + n]
                start += n
                if key.endswith("quat"):
                    parent[leaf] = _perturb_quat(value, d)
                    if "mat" in parent:
                        parent["mat"] = so3.quat_to_matrix(torch.as_tensor(parent[leaf], dtype=torch.float64)).numpy()
                else:
                    parent[leaf] = (value + d).astype(value.dtype)
        return obs


def _leaf(obs: dict, path: str) -> Any:
    parent, leaf = _nested(obs, path)
    return parent[leaf] if isinstance(parent[leaf], dict) else np.asarray(parent[leaf])


def _expand_image_keys(obs: dict, keys: Sequence[str]) -> tuple[str, ...]:
    """Paths of single images: a key naming a dict of images stands for each of them."""
    expanded = []
    for key in keys:
        value = _leaf(obs, key)
        if isinstance(value, dict):
            expanded.extend(f"{key}/{name}" for name in value)
        else:
            expanded.append(key)
    return tuple(expanded)


def _copy_dicts(obs: dict) -> dict:
    """Copy the dict structure (not the arrays) so wrapped envs' own observation dicts are not modified."""
    return {k: _copy_dicts(v) if isinstance(v, dict) else v for k, v in obs.items()}


def _perturb_quat(quat_xyzw: np.ndarray, delta: np.ndarray) -> np.ndarray:
    rotvec = so3.matrix_to_rotvec(so3.quat_to_matrix(torch.as_tensor(quat_xyzw, dtype=torch.float64)))
    perturbed = so3.matrix_to_quat(so3.rotvec_to_matrix(rotvec + torch.as_tensor(delta, dtype=torch.float64)))
    return perturbed.numpy().astype(quat_xyzw.dtype)


class ActionFrameRotation(gym.ActionWrapper):
    """The env executes R_test^T a: the policy's actions are read in a frame rotated by a per-episode R_test.

    `layout` (a `lerobot_vla_ext.transforms.ActionLayout`) says which dims are translation / rotation; the
    gripper and other dims pass through. Actions leaving the env's bounds are clipped by the env as usual.
    """

    def __init__(self, env: gym.Env, config: ActionRotationConfig, layout, index: int = 0):
        from lerobot_vla_ext.transforms import rotate_actions  # here, not at the top: transforms imports this module

        super().__init__(env)
        layout.check(int(np.prod(env.action_space.shape)), key="env action")
        self._rotate = rotate_actions  # resolved once, not on every step
        self.config, self.layout, self.index = config, layout, index
        self._rng = _episode_rng(config.seed, None, index, _ACTION_STREAM)
        self.rotation = np.eye(3)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is not None:
            self._rng = _episode_rng(self.config.seed, seed, self.index, _ACTION_STREAM)
        generator = torch.Generator().manual_seed(int(self._rng.integers(2**63)))
        self.rotation = so3.sample_rotations(
            1, self.config.mode, self.config.max_angle_deg, generator=generator, dtype=torch.float64
        )[0].numpy()
        return self.env.reset(seed=seed, options=options)

    def action(self, action):
        a = torch.as_tensor(np.asarray(action, dtype=np.float64))[None]  # (1, A)
        r_t = torch.as_tensor(self.rotation.T)[None]  # R_test^T, (1, 3, 3)
        return self._rotate(a, r_t, self.layout)[0].numpy().astype(np.asarray(action).dtype)


def wrap_env_factories(
    env_cls: Callable[..., gym.vector.VectorEnv],
    perturbation: PerturbationConfig,
    action_rotation: ActionRotationConfig,
    *,
    layout,
    image_keys: Sequence[str],
    state_keys: Sequence[str],
    fps: float | None,
) -> Callable[..., gym.vector.VectorEnv]:
    """An `env_cls` (list of env factories -> vector env) that wraps each sub-env with the active wrappers.

    This is how env configs add the wrappers without copying their env-building code: LeRobot's
    ``create_*_envs`` helpers take `env_cls` and call it with the factories they build.
    """
    if not perturbation.active and not action_rotation.active:
        return env_cls

    def wrap(factory: Callable[[], gym.Env], index: int) -> Callable[[], gym.Env]:
        def make() -> gym.Env:
            env = factory()
            if perturbation.active:
                env = NonStationaryObservation(env, perturbation, image_keys, state_keys, fps=fps, index=index)
            if action_rotation.active:
                env = ActionFrameRotation(env, action_rotation, layout, index=index)
            return env

        return make

    def wrapped_env_cls(factories: Sequence[Callable[[], gym.Env]], *args, **kwargs) -> gym.vector.VectorEnv:
        return env_cls([wrap(f, i) for i, f in enumerate(factories)], *args, **kwargs)

    return wrapped_env_cls
