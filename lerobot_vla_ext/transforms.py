"""SO(3) trajectory augmentation (MVP, paper 003 Sec. 3.2, eq. 5): the functional API.

Rotating the action frame by R maps each action's translation d to R d and its rotation to R dR R^T
(for a rotation vector w: w -> R w); gripper and any other dims are untouched. One R per sample, the same
for every time step of that sample (history and future chunk alike: eq. 5 is time-invariant).

Layouts name which dims are what (`ACTION_LAYOUTS`, or an `ActionLayout` of your own):
    xyz_gripper         [dx, dy, dz, gripper]                       MetaWorld
    xyz_rotvec_gripper  [dx, dy, dz, rx, ry, rz, gripper]           LIBERO (axis-angle)
    xyz_rpy_gripper     [dx, dy, dz, droll, dpitch, dyaw, gripper]  CogACT / MVP (extrinsic xyz, see so3)
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from lerobot_vla_ext import so3

ROTATION_REPRS = ("rotvec", "rpy")


@dataclass(frozen=True)
class ActionLayout:
    """Where the 3-D translation and rotation parts sit in an action vector of `dim` entries.

    `translation_start` / `rotation_start` index the first of three consecutive dims (None: absent);
    `rotation_repr` is "rotvec" (axis-angle, radians) or "rpy" (extrinsic roll-pitch-yaw, radians).
    """

    dim: int
    translation_start: int | None = 0
    rotation_start: int | None = None
    rotation_repr: str = "rotvec"

    def __post_init__(self) -> None:
        if self.rotation_repr not in ROTATION_REPRS:
            raise ValueError(f"`rotation_repr` must be one of {ROTATION_REPRS}. Got {self.rotation_repr!r}.")
        parts = {"translation_start": self.translation_start, "rotation_start": self.rotation_start}
        for name, start in parts.items():
            if start is not None and not 0 <= start <= self.dim - 3:
                raise ValueError(f"`{name}`={start} needs 3 dims inside an action of dim {self.dim}.")
        starts = [s for s in parts.values() if s is not None]
        if len(starts) == 2 and abs(starts[0] - starts[1]) < 3:
            raise ValueError(f"Translation and rotation dims overlap: {parts}.")

    def check(self, action_dim: int, key: str = "action") -> None:
        if action_dim != self.dim:
            raise ValueError(
                f"Action layout {self} expects `{key}` of dim {self.dim}, got dim {action_dim}. "
                f"Choose a layout matching the dataset's actions (presets: {sorted(ACTION_LAYOUTS)})."
            )


ACTION_LAYOUTS: dict[str, ActionLayout] = {
    "xyz_gripper": ActionLayout(dim=4, translation_start=0),
    "xyz_rotvec_gripper": ActionLayout(dim=7, translation_start=0, rotation_start=3, rotation_repr="rotvec"),
    "xyz_rpy_gripper": ActionLayout(dim=7, translation_start=0, rotation_start=3, rotation_repr="rpy"),
}


def rotate_actions(actions: torch.Tensor, rotation: torch.Tensor, layout: ActionLayout) -> torch.Tensor:
    """Express actions in a frame rotated by R (eq. 5).

    Args:
        actions: (B, T, A) or (B, A) actions laid out by `layout` (A == layout.dim).
        rotation: (B, 3, 3) one rotation per sample, applied to all T steps of that sample.
    Returns:
        A new tensor shaped like `actions`: d -> R d; rotvec w -> R w; rpy: dR -> R dR R^T.
    """
    layout.check(actions.shape[-1])
    squeeze = actions.ndim == 2
    x = actions.unsqueeze(1) if squeeze else actions  # (B, T, A)
    if x.ndim != 3 or rotation.shape != (x.shape[0], 3, 3):
        raise ValueError(
            f"`actions` must be (B, T, A) or (B, A) and `rotation` (B, 3, 3). Got {tuple(actions.shape)} and "
            f"{tuple(rotation.shape)}."
        )
    rotation = rotation.to(x.dtype)
    out = x.clone()
    if layout.translation_start is not None:
        t = slice(layout.translation_start, layout.translation_start + 3)
        out[..., t] = torch.einsum("bij,btj->bti", rotation, x[..., t])  # d -> R d
    if layout.rotation_start is not None:
        r = slice(layout.rotation_start, layout.rotation_start + 3)
        if layout.rotation_repr == "rotvec":
            out[..., r] = torch.einsum("bij,btj->bti", rotation, x[..., r])  # w -> R w
        else:
            delta = so3.rpy_to_matrix(x[..., r])  # (B, T, 3, 3)
            conjugated = rotation[:, None] @ delta @ rotation[:, None].transpose(-1, -2)  # R dR R^T
            out[..., r] = so3.matrix_to_rpy(conjugated)
    return out.squeeze(1) if squeeze else out
