import pytest
import torch
from scipy.spatial.transform import Rotation

from lerobot_vla_ext.methods import so3
from lerobot_vla_ext.methods.action_layout import ACTION_LAYOUTS, ActionLayout, rotate_actions


def _actions(layout_name, batch=4, steps=6, seed=0):
    generator = torch.Generator().manual_seed(seed)
    actions = torch.randn(batch, steps, ACTION_LAYOUTS[layout_name].dim, generator=generator, dtype=torch.float64) * 0.3
    return actions


def _rotations(batch=4, seed=1):
    return so3.sample_rotations(batch, "uniform", generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


@pytest.mark.parametrize("layout_name", sorted(ACTION_LAYOUTS))
def test_rotate_then_inverse_is_identity(layout_name):
    actions, rotation = _actions(layout_name), _rotations()
    layout = ACTION_LAYOUTS[layout_name]
    back = rotate_actions(rotate_actions(actions, rotation, layout), rotation.transpose(-1, -2), layout)
    torch.testing.assert_close(back, actions, atol=1e-9, rtol=0)


@pytest.mark.parametrize("layout_name", sorted(ACTION_LAYOUTS))
def test_gripper_untouched_translation_rotated(layout_name):
    actions, rotation = _actions(layout_name), _rotations()
    out = rotate_actions(actions, rotation, ACTION_LAYOUTS[layout_name])
    torch.testing.assert_close(out[..., -1], actions[..., -1], atol=0, rtol=0)
    expected = torch.einsum("bij,btj->bti", rotation, actions[..., :3])
    torch.testing.assert_close(out[..., :3], expected)
    torch.testing.assert_close(out[..., :3].norm(dim=-1), actions[..., :3].norm(dim=-1))


def test_rotation_parts_match_scipy():
    rotation = _rotations(batch=1)
    r = Rotation.from_matrix(rotation[0].numpy())
    for name, to_rot, from_rot in [
        ("xyz_rotvec_gripper", Rotation.from_rotvec, lambda x: x.as_rotvec()),
        ("xyz_rpy_gripper", lambda v: Rotation.from_euler("xyz", v), lambda x: x.as_euler("xyz")),
    ]:
        actions = _actions(name, batch=1)
        out = rotate_actions(actions, rotation, ACTION_LAYOUTS[name])
        for t in range(actions.shape[1]):
            expected = from_rot(r * to_rot(actions[0, t, 3:6].numpy()) * r.inv())
            torch.testing.assert_close(out[0, t, 3:6], torch.from_numpy(expected), atol=1e-6, rtol=0)


def test_one_rotation_per_sample_across_time():
    layout = ACTION_LAYOUTS["xyz_gripper"]
    step = torch.tensor([0.1, 0.2, 0.3, 1.0], dtype=torch.float64)
    actions = step.expand(2, 5, 4).clone()  # the same action at every step and in both samples
    rotation = _rotations(batch=2)
    out = rotate_actions(actions, rotation, layout)
    assert torch.allclose(out[0], out[0, :1].expand(5, 4))  # same R for every time step
    assert not torch.allclose(out[0], out[1])  # different R across samples


def test_2d_actions_and_bad_inputs():
    layout = ACTION_LAYOUTS["xyz_rotvec_gripper"]
    actions = torch.randn(3, 7, dtype=torch.float64)
    assert rotate_actions(actions, _rotations(batch=3), layout).shape == (3, 7)
    with pytest.raises(ValueError, match=r"expects `action` of dim 7, got dim 4"):
        rotate_actions(torch.zeros(3, 4), _rotations(batch=3), layout)
    with pytest.raises(ValueError, match=r"`rotation` \(B, 3, 3\). Got \(3, 7\) and \(2, 3, 3\)"):
        rotate_actions(actions, _rotations(batch=2), layout)
    with pytest.raises(ValueError, match=r"`rotation_start`=5 needs 3 dims inside an action of dim 7"):
        ActionLayout(dim=7, rotation_start=5)
    with pytest.raises(ValueError, match=r"overlap"):
        ActionLayout(dim=7, translation_start=0, rotation_start=2)
    with pytest.raises(ValueError, match=r"`rotation_repr` must be one of \('rotvec', 'rpy'\). Got 'quat'"):
        ActionLayout(dim=7, rotation_start=3, rotation_repr="quat")
