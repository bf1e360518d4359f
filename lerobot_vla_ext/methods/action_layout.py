"""Action-vector geometry: which dims are translation / rotation, and rotating an action frame by R.

Rotating the action frame by R maps each action's translation d to R d and its rotation to R dR R^T
(for a rotation vector w: w -> R w); gripper and any other dims are untouched (MVP eq. 5).

    xyz_gripper         [dx, dy, dz, gripper]                       MetaWorld
    xyz_rotvec_gripper  [dx, dy, dz, rx, ry, rz, gripper]           LIBERO (axis-angle)
    xyz_rpy_gripper     [dx, dy, dz, droll, dpitch, dyaw, gripper]  CogACT / MVP (extrinsic xyz, see so3)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # torch is imported where it is used: the dataset makers' --help reads the layouts only
    import torch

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
    import torch

    from lerobot_vla_ext.methods import so3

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


def resolve_layout(action_layout: str | dict | ActionLayout, field_name: str = "action_layout") -> ActionLayout:
    """An `ActionLayout` from a preset name (`ACTION_LAYOUTS`), a dict of its fields, or a layout."""
    if isinstance(action_layout, ActionLayout):
        return action_layout
    if isinstance(action_layout, dict):
        return ActionLayout(**action_layout)
    if action_layout not in ACTION_LAYOUTS:
        raise ValueError(
            f"`{field_name}` must be a preset in {sorted(ACTION_LAYOUTS)} or a dict of ActionLayout fields. "
            f"Got {action_layout!r}."
        )
    return ACTION_LAYOUTS[action_layout]


def rotation_covering_stats(stats: dict, layout: ActionLayout | str, mode: str) -> dict:
    """Action stats whose per-dim ranges survive the rotations of `mode` (for normalizing after SO(3) aug.).

    Per-dim quantiles of unrotated data do not bound rotated data: a dim that is nearly constant (q01 = q99)
    becomes a mix of dims after R and normalizes to huge values. Each rotated block (translation; rotation
    vector) therefore gets one symmetric range +-r on all the dims R mixes (x, y for "z"; x, y, z otherwise),
    r = the norm of the block's per-dim bounds max(|low|, |high|), for q01/q99 and min/max. R preserves the
    norm, so every rotation of a training action inside the per-dim bounds stays inside +-r. Other dims
    (gripper, z under "z") keep their stats. rpy blocks are treated like rotation vectors (exact for small
    angles). Returns a new dict; `stats` is not modified.
    """
    import torch

    if mode == "off":
        return stats
    layout = ACTION_LAYOUTS[layout] if isinstance(layout, str) else layout
    action = {key: torch.as_tensor(value, dtype=torch.float32).clone() for key, value in stats.items()}
    mixed = 2 if mode == "z" else 3
    for start in (layout.translation_start, layout.rotation_start):
        if start is None:
            continue
        dims = slice(start, start + mixed)
        for low_key, high_key in (("q01", "q99"), ("min", "max")):
            if low_key in action and high_key in action:
                bound = torch.maximum(action[low_key][dims].abs(), action[high_key][dims].abs())
                radius = bound.norm()
                action[low_key][dims], action[high_key][dims] = -radius, radius
    return action


COVERED_RANGES = {"QUANTILES": ("q01", "q99"), "MIN_MAX": ("min", "max")}  # what rotation_covering_stats widens


def covering_affine(stats: dict, layout: ActionLayout | str, mode: str, norm_mode: str,
                    eps: float = 1e-8) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
    """(scale, shift) with covering = scale * normalized + shift: from actions normalized with the dataset's own
    stats (LeRobot's normalizer, `norm_mode` "QUANTILES" or "MIN_MAX", its eps for an empty range) to actions
    normalized with `rotation_covering_stats`. Identity for other modes and for `mode` "off"."""
    import torch

    keys = COVERED_RANGES.get(str(norm_mode).split(".")[-1].upper())
    # a per-dim stat for the identity's shape (LeRobot's stats also hold a 1-element "count")
    reference = torch.as_tensor(next(v for k, v in stats.items() if k != "count"), dtype=torch.float32)
    if mode == "off" or keys is None:
        return torch.ones_like(reference), torch.zeros_like(reference)
    covered = rotation_covering_stats(stats, layout, mode)
    low, high = (torch.as_tensor(stats[key], dtype=torch.float32) for key in keys)
    low_c, high_c = covered[keys[0]], covered[keys[1]]
    width, width_c = high - low, high_c - low_c
    width = torch.where(width == 0, torch.full_like(width, eps), width)
    width_c = torch.where(width_c == 0, torch.full_like(width_c, eps), width_c)
    # x in [-1, 1] over [low, high] -> a = (x + 1) * width / 2 + low -> 2 (a - low_c) / width_c - 1
    return width / width_c, (width + 2 * (low - low_c)) / width_c - 1


def layout_of_names(names: list[str]) -> str | None:
    """The rotation representation that action dim names spell (rpy: roll / pitch / yaw; rotvec: rx or drx,
    ...), None where the names say neither (a layout cannot be checked against them)."""
    lowered = [str(name).lower() for name in names]
    if any(word in name for name in lowered for word in ("roll", "pitch", "yaw")):
        return "rpy"
    if any(name.lstrip("d") in ("rx", "ry", "rz", "ax", "ay", "az") for name in lowered):
        return "rotvec"
    return None


def check_layout_names(layout: ActionLayout, names, flag: str = "action_layout") -> None:
    """Raise when a dataset's action names contradict `layout`: another size, a rotation representation other
    than the layout's, or a gripper inside a rotated block. Names that say nothing are accepted."""
    from lerobot_vla_ext.checks import ConfigError

    names = list(names.values())[0] if isinstance(names, dict) else list(names)
    if len(names) != layout.dim:
        raise ConfigError(f"`{flag}` is {layout.dim}-D but the dataset's actions are {len(names)}-D ({names}).")
    spelled = layout_of_names(names)
    if layout.rotation_start is None and spelled is not None:
        raise ConfigError(f"`{flag}` has no rotation part but the dataset's actions {names} hold one ({spelled}).")
    if layout.rotation_start is not None and spelled not in (None, layout.rotation_repr):
        raise ConfigError(
            f"`{flag}` reads dims {layout.rotation_start}..{layout.rotation_start + 2} as {layout.rotation_repr}, but "
            f"the dataset's action names {names} are {spelled}: choose the layout of that representation."
        )
    for start in (layout.translation_start, layout.rotation_start):
        if start is not None and any("grip" in str(n).lower() for n in names[start : start + 3]):
            raise ConfigError(f"`{flag}` rotates dims {start}..{start + 2}, which hold the gripper in {names}.")
