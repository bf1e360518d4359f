"""Batched rotation math and SO(3) sampling in torch (conversions by `roma`, a maintained rotation library).

Conventions used everywhere in this project:
- A rotation matrix R acts on column vectors, v' = R v; shape (..., 3, 3).
- rotvec (axis-angle): (..., 3), direction = axis, norm = angle in radians (in [0, pi] when produced here).
- rpy: (..., 3) = (roll, pitch, yaw) in radians, extrinsic x-y-z: R = Rz(yaw) Ry(pitch) Rx(roll)
  (scipy's ``Rotation.from_euler("xyz", ...)``; the Open-X / CogACT end-effector delta convention).
- quaternion: (..., 4) in xyzw order (scalar last), as scipy and roma; conversions return unit quaternions.

Sampling (MVP, paper 003 Sec. 3.2 and Table 5): one rotation per sample,
- ``z``: about the z axis by an angle uniform in [-max_angle, max_angle] (MVP's best: +-45 degrees);
- ``xyz``: Rz(c) Ry(b) Rx(a) with a, b, c each uniform in [-max_angle, max_angle] (MVP's "xyz +-45");
- ``uniform``: Haar-uniform on SO(3) (a normalized Gaussian quaternion), max_angle ignored;
- ``off``: the identity.
"""

from __future__ import annotations

import math

import roma
import torch

AXIS_MODES = ("off", "z", "xyz", "uniform")
_EULER = "xyz"  # roma: lower case = extrinsic, matching scipy's "xyz"


def rotvec_to_matrix(rotvec: torch.Tensor) -> torch.Tensor:
    """(..., 3) axis-angle -> (..., 3, 3)."""
    return roma.rotvec_to_rotmat(rotvec)


def matrix_to_rotvec(matrix: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 3) axis-angle with angle in [0, pi]."""
    return roma.rotmat_to_rotvec(matrix)


def rpy_to_matrix(rpy: torch.Tensor) -> torch.Tensor:
    """(..., 3) extrinsic (roll, pitch, yaw) -> (..., 3, 3) = Rz(yaw) Ry(pitch) Rx(roll)."""
    return roma.euler_to_rotmat(_EULER, rpy)


def matrix_to_rpy(matrix: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 3) extrinsic (roll, pitch, yaw); pitch in [-pi/2, pi/2]."""
    return roma.rotmat_to_euler(_EULER, matrix)


def quat_to_matrix(quat_xyzw: torch.Tensor) -> torch.Tensor:
    """(..., 4) quaternion, xyzw order (normalized here) -> (..., 3, 3)."""
    return roma.unitquat_to_rotmat(quat_xyzw / quat_xyzw.norm(dim=-1, keepdim=True))


def matrix_to_quat(matrix: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 4) unit quaternion, xyzw order."""
    return roma.rotmat_to_unitquat(matrix)


def _axis_rotation(angle: torch.Tensor, axis: int) -> torch.Tensor:
    """(B,) angles -> (B, 3, 3) rotations about coordinate axis `axis` (0 = x, 1 = y, 2 = z)."""
    rotvec = torch.zeros(*angle.shape, 3, dtype=angle.dtype, device=angle.device)
    rotvec[..., axis] = angle
    return rotvec_to_matrix(rotvec)


def sample_rotations(
    batch_size: int,
    mode: str,
    max_angle_deg: float = 45.0,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """(batch_size, 3, 3) rotations drawn per `mode` (see the module docstring), reproducible with `generator`."""
    if mode not in AXIS_MODES:
        raise ValueError(f"`mode` must be one of {AXIS_MODES}. Got {mode!r}.")
    if not 0.0 <= max_angle_deg <= 180.0:
        raise ValueError(f"`max_angle_deg` must be in [0, 180]. Got {max_angle_deg}.")
    if mode == "off":
        return torch.eye(3, dtype=dtype, device=device).expand(batch_size, 3, 3).clone()
    if mode == "uniform":
        quat = torch.randn(batch_size, 4, generator=generator, dtype=torch.float64)  # Haar measure on SO(3)
        return quat_to_matrix(quat).to(dtype=dtype, device=device)
    max_angle = math.radians(max_angle_deg)
    n_angles = 1 if mode == "z" else 3
    angles = (torch.rand(batch_size, n_angles, generator=generator, dtype=torch.float64) * 2 - 1) * max_angle
    if mode == "z":
        rotation = _axis_rotation(angles[:, 0], axis=2)
    else:  # extrinsic x then y then z: Rz(c) Ry(b) Rx(a)
        rotation = rpy_to_matrix(angles)
    return rotation.to(dtype=dtype, device=device)


def rotation_angle(matrix: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (...,) rotation angle in radians, in [0, pi]."""
    return matrix_to_rotvec(matrix).norm(dim=-1)
