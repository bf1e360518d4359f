import math

import pytest
import torch
from scipy import stats
from scipy.spatial.transform import Rotation

from lerobot_vla_ext.methods import so3


def _random(n=64, seed=0):
    return so3.sample_rotations(n, "uniform", generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


def test_samples_are_rotations():
    for mode in so3.AXIS_MODES:
        rotation = so3.sample_rotations(32, mode, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
        eye = torch.eye(3, dtype=torch.float64).expand_as(rotation)
        torch.testing.assert_close(rotation @ rotation.transpose(-1, -2), eye, atol=1e-10, rtol=0)
        torch.testing.assert_close(torch.linalg.det(rotation), torch.ones(32, dtype=torch.float64))


def test_exp_log_identity():
    rotation = _random()
    torch.testing.assert_close(so3.rotvec_to_matrix(so3.matrix_to_rotvec(rotation)), rotation, atol=1e-10, rtol=0)


@pytest.mark.parametrize(
    "ours_from, ours_to, scipy_from, scipy_to",
    [
        (so3.rotvec_to_matrix, so3.matrix_to_rotvec, Rotation.from_rotvec, "as_rotvec"),
        (so3.rpy_to_matrix, so3.matrix_to_rpy, lambda x: Rotation.from_euler("xyz", x), "as_euler"),
        (so3.quat_to_matrix, so3.matrix_to_quat, Rotation.from_quat, "as_quat"),
    ],
)
def test_conversions_match_scipy(ours_from, ours_to, scipy_from, scipy_to):
    rotation = _random()
    reference = Rotation.from_matrix(rotation.numpy())
    ours = ours_to(rotation)
    theirs = torch.from_numpy(
        getattr(reference, scipy_to)("xyz") if scipy_to == "as_euler" else getattr(reference, scipy_to)()
    )
    if scipy_to == "as_quat":  # q and -q are the same rotation
        theirs = theirs * torch.sign((theirs * ours).sum(-1, keepdim=True))
    torch.testing.assert_close(ours, theirs, atol=1e-5, rtol=0)
    torch.testing.assert_close(
        ours_from(ours), torch.from_numpy(scipy_from(ours.numpy()).as_matrix()), atol=1e-5, rtol=0
    )


def test_rpy_is_extrinsic_xyz():
    roll, pitch, yaw = 0.1, -0.4, 0.7
    expected = Rotation.from_euler("z", yaw) * Rotation.from_euler("y", pitch) * Rotation.from_euler("x", roll)
    got = so3.rpy_to_matrix(torch.tensor([roll, pitch, yaw], dtype=torch.float64))
    torch.testing.assert_close(got, torch.from_numpy(expected.as_matrix()), atol=1e-12, rtol=0)


def test_z_mode_angles_are_uniform_over_the_range():
    rotation = so3.sample_rotations(2000, "z", 45.0, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    torch.testing.assert_close(rotation[:, 2, 2], torch.ones(2000, dtype=torch.float64))  # about z only
    angles = torch.atan2(rotation[:, 1, 0], rotation[:, 0, 0])
    limit = math.radians(45.0)
    assert angles.abs().max() <= limit + 1e-12
    result = stats.kstest(angles.numpy(), stats.uniform(loc=-limit, scale=2 * limit).cdf)
    assert result.pvalue > 0.01


def test_xyz_mode_angles_stay_in_range():
    rotation = so3.sample_rotations(500, "xyz", 30.0, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    assert so3.matrix_to_rpy(rotation).abs().max() <= math.radians(30.0) + 1e-9


def test_same_generator_seed_same_rotations():
    a = so3.sample_rotations(4, "xyz", generator=torch.Generator().manual_seed(3))
    b = so3.sample_rotations(4, "xyz", generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(a, b)
    assert not torch.allclose(a[0], a[1])


def test_bad_sampling_options():
    with pytest.raises(ValueError, match=r"`mode` must be one of \('off', 'z', 'xyz', 'uniform'\). Got 'zz'"):
        so3.sample_rotations(2, "zz")
    with pytest.raises(ValueError, match=r"`max_angle_deg` must be in \[0, 180\]. Got 200"):
        so3.sample_rotations(2, "z", 200)
