"""gymnasium wrappers for robustness tests: the non-stationary observation perturbation and action-frame rotation.

`NonStationaryObservation` adds the signal of `lerobot_vla_ext.methods.perturbation` (one `EpisodeSignal`
per sub-env, redrawn at every reset, autoresets included) to images (as floats in [0, 1], then clipped) and
to the proprioceptive state; `ActionFrameRotation` makes the env execute R_test^T a. ``lerobot-eval`` reaches
both through ``--env.perturbation.*`` / ``--env.action_rotation.*`` (our gym envs' entry points,
`lerobot_vla_ext.envs.common.with_robustness`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from lerobot_vla_ext.methods import so3
from lerobot_vla_ext.methods.action_layout import ActionLayout, rotate_actions
from lerobot_vla_ext.methods.perturbation import (
    ACTION_STREAM,
    ActionRotationConfig,
    EpisodeSignal,
    PerturbationConfig,
    episode_rng,
)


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
        self.config = config
        self.signal = EpisodeSignal(config, index=index, fps=fps)
        self._image_keys = tuple(image_keys) if "image" in config.modalities else ()
        self.image_keys: tuple[str, ...] = ()  # resolved at reset: a key naming a dict means each of its images
        self.state_keys = tuple(state_keys) if "state" in config.modalities else ()

    @property
    def coefficients(self) -> dict[str, np.ndarray]:
        """This episode's (4, n) coefficients per modality ("image", "state")."""
        return self.signal.coefficients

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self.image_keys = _expand_image_keys(obs, self._image_keys)
        self.signal.reset(self._sizes(obs), seed=seed)
        return self._perturb(obs), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.signal.advance()
        return self._perturb(obs), reward, terminated, truncated, info

    def _sizes(self, obs: dict) -> dict[str, int]:
        """Dims per modality: the images' channel count, the state's total dims (a quaternion counts 3)."""
        sizes = {}
        if self.image_keys:
            channels = {_leaf(obs, key).shape[-1] for key in self.image_keys}
            if len(channels) != 1:
                raise ValueError(f"Images {self.image_keys} have different channel counts {sorted(channels)}.")
            sizes["image"] = channels.pop()
        if self.state_keys:
            sizes["state"] = sum(3 if key.endswith("quat") else _leaf(obs, key).shape[-1] for key in self.state_keys)
        return sizes

    def _perturb(self, obs: dict) -> dict:
        if not self.config.active:
            return obs
        obs = _copy_dicts(obs)
        if self.image_keys:
            delta = self.signal.offset("image").astype(np.float32)
            for key in self.image_keys:
                parent, leaf = _nested(obs, key)
                parent[leaf] = perturb_image(parent[leaf], delta)
        if self.state_keys:
            delta = self.signal.offset("state")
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

    `layout` (an `ActionLayout`) says which dims are translation / rotation; the
    gripper and other dims pass through. Actions leaving the env's bounds are clipped by the env as usual.
    """

    def __init__(self, env: gym.Env, config: ActionRotationConfig, layout: ActionLayout, index: int = 0):
        super().__init__(env)
        layout.check(int(np.prod(env.action_space.shape)), key="env action")
        self.config, self.layout, self.index = config, layout, index
        self._rng = episode_rng(config.seed, None, index, ACTION_STREAM)
        self.rotation = np.eye(3)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is not None:
            self._rng = episode_rng(self.config.seed, seed, self.index, ACTION_STREAM)
        generator = torch.Generator().manual_seed(int(self._rng.integers(2**63)))
        self.rotation = so3.sample_rotations(
            1, self.config.mode, self.config.max_angle_deg, generator=generator, dtype=torch.float64
        )[0].numpy()
        return self.env.reset(seed=seed, options=options)

    def action(self, action):
        a = torch.as_tensor(np.asarray(action, dtype=np.float64))[None]  # (1, A)
        r_t = torch.as_tensor(self.rotation.T)[None]  # R_test^T, (1, 3, 3)
        return rotate_actions(a, r_t, self.layout)[0].numpy().astype(np.asarray(action).dtype)
