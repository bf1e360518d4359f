"""The registered SO(3) augmentation step: when it acts, what the model sees, save/load, errors."""

import pytest
import torch
from lerobot.configs import FeatureType, NormalizationMode, PolicyFeature
from lerobot.processor import (
    DataProcessorPipeline,
    NormalizerProcessorStep,
    ProcessorStepRegistry,
    TransitionKey,
    create_transition,
)
from lerobot.utils.constants import ACTION, OBS_STATE

from lerobot_vla_ext.methods import so3
from lerobot_vla_ext.methods.action_layout import ACTION_LAYOUTS, rotate_actions
from lerobot_vla_ext.transforms import so3_augmentation as transforms
from lerobot_vla_ext.transforms.so3_augmentation import (
    SO3_STEP_NAME,
    SO3AugmentationStep,
    insert_so3_augmentation,
    set_so3_training,
)

B, T, A = 5, 6, 7
LAYOUT = ACTION_LAYOUTS["xyz_rotvec_gripper"]


def _transition(with_action=True, seed=0):
    generator = torch.Generator().manual_seed(seed)
    observation = {
        OBS_STATE: torch.randn(B, 4, generator=generator),
        "observation.past_actions": torch.randn(B, 3, A, generator=generator),
    }
    action = torch.randn(B, T, A, generator=generator) if with_action else None
    return create_transition(observation=observation, action=action)


def test_registered_under_the_package_prefix():
    assert SO3_STEP_NAME.startswith("lerobot_vla_ext_")
    assert ProcessorStepRegistry.get(SO3_STEP_NAME) is SO3AugmentationStep


def test_training_batch_is_rotated_once_per_sample_including_past_actions():
    step = SO3AugmentationStep(mode="uniform", observation_action_keys=["observation.past_actions"])
    transition = _transition()
    out = step(transition)
    rotation = step.last_rotation
    assert rotation.shape == (B, 3, 3)
    expected = rotate_actions(transition[TransitionKey.ACTION], rotation, LAYOUT)
    torch.testing.assert_close(out[TransitionKey.ACTION], expected)
    past = transition[TransitionKey.OBSERVATION]["observation.past_actions"]
    torch.testing.assert_close(
        out[TransitionKey.OBSERVATION]["observation.past_actions"], rotate_actions(past, rotation, LAYOUT)
    )
    # Different samples get different rotations; the gripper and the state are untouched.
    assert not torch.allclose(rotation[0], rotation[1])
    torch.testing.assert_close(out[TransitionKey.ACTION][..., -1], transition[TransitionKey.ACTION][..., -1])
    assert out[TransitionKey.OBSERVATION][OBS_STATE] is transition[TransitionKey.OBSERVATION][OBS_STATE]


def test_data_parallel_ranks_take_their_block_of_one_shared_stream(monkeypatch):
    """Rank r of W draws W batches of rotations and keeps block r: generators stay in step across ranks and
    the ranks' samples get the rotations one process would draw for the global batch."""
    single = SO3AugmentationStep(mode="uniform", seed=3)
    single(create_transition(observation={}, action=torch.zeros(2 * B, T, A)))
    ranks = []
    for rank in range(2):
        monkeypatch.setattr(transforms, "data_parallel_rank", lambda rank=rank: (rank, 2))
        step = SO3AugmentationStep(mode="uniform", seed=3)
        step(_transition())
        ranks.append(step)
    torch.testing.assert_close(torch.cat([r.last_rotation for r in ranks]), single.last_rotation)
    assert torch.equal(ranks[0].generator.get_state(), ranks[1].generator.get_state())


def test_z_mode_rotates_about_z_within_the_range():
    step = SO3AugmentationStep(mode="z", max_angle_deg=30.0)
    step(_transition())
    rotation = step.last_rotation
    torch.testing.assert_close(rotation[:, 2], torch.tensor([0.0, 0.0, 1.0]).expand(B, 3))
    assert torch.all(torch.rad2deg(so3.rotation_angle(rotation)) <= 30.0 + 1e-4)


@pytest.mark.parametrize(
    "case",
    ["inference_has_no_action", "no_grad", "inference_mode", "training_false", "disabled", "mode_off"],
)
def test_off_outside_training(case):
    step = SO3AugmentationStep(mode="uniform")
    transition = _transition(with_action=case != "inference_has_no_action")
    if case == "training_false":
        step.training = False
    if case == "disabled":
        step.enabled = False
    if case == "mode_off":
        step = SO3AugmentationStep(mode="off")
    if case == "no_grad":
        with torch.no_grad():
            out = step(transition)
    elif case == "inference_mode":
        with torch.inference_mode():
            out = step(transition)
    else:
        out = step(transition)
    assert out is transition
    assert step.last_rotation is None


def _normalizer(stats):
    features = {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(A,))}
    return NormalizerProcessorStep(
        features=features, norm_map={FeatureType.ACTION: NormalizationMode.MEAN_STD}, stats=stats
    )


def test_rotation_happens_before_normalization_and_the_model_sees_normalized_rotated_actions():
    mean = torch.tensor([0.1, -0.2, 0.3, 0.0, 0.0, 0.0, 0.5])
    std = torch.tensor([0.5, 2.0, 1.0, 0.3, 0.3, 0.3, 0.5])  # anisotropic: rotation and scaling do not commute
    pipeline = DataProcessorPipeline(
        steps=[_normalizer({ACTION: {"mean": mean, "std": std}})], to_transition=lambda x: x, to_output=lambda x: x
    )
    step = SO3AugmentationStep(mode="uniform")
    assert insert_so3_augmentation(pipeline, step) == 0
    transition = _transition()
    raw = transition[TransitionKey.ACTION]
    out = pipeline(transition)[TransitionKey.ACTION]
    rotated = rotate_actions(raw, step.last_rotation, LAYOUT)
    torch.testing.assert_close(out, (rotated - mean) / (std + 1e-8))
    wrong_order = rotate_actions((raw - mean) / (std + 1e-8), step.last_rotation, LAYOUT)
    assert (out - wrong_order).abs().max() > 0.1


def test_set_so3_training_switches_the_step_in_a_pipeline():
    step = SO3AugmentationStep(mode="uniform")
    pipeline = DataProcessorPipeline(steps=[step], to_transition=lambda x: x, to_output=lambda x: x)
    set_so3_training(pipeline, False)
    transition = _transition()
    assert pipeline(transition)[TransitionKey.ACTION] is transition[TransitionKey.ACTION]
    set_so3_training(pipeline, True)
    assert not torch.equal(pipeline(transition)[TransitionKey.ACTION], transition[TransitionKey.ACTION])


def test_saved_and_loaded_with_the_processor(tmp_path):
    custom_layout = {"dim": 7, "translation_start": 0, "rotation_start": 3, "rotation_repr": "rpy"}
    step = SO3AugmentationStep(mode="xyz", max_angle_deg=20.0, action_layout=custom_layout, seed=3)
    pipeline = DataProcessorPipeline(steps=[step], name="policy_preprocessor")
    step(_transition())  # advance the generator: the saved state is mid-sequence
    pipeline.save_pretrained(tmp_path)
    saved = (tmp_path / "policy_preprocessor.json").read_text()
    assert SO3_STEP_NAME in saved and '"max_angle_deg": 20.0' in saved

    loaded = DataProcessorPipeline.from_pretrained(tmp_path, config_filename="policy_preprocessor.json")
    (loaded_step,) = loaded.steps
    assert isinstance(loaded_step, SO3AugmentationStep)
    assert loaded_step.get_config() == step.get_config()
    # The generator state travelled too: both continue with the same rotations.
    step(_transition(seed=1))
    loaded_step(_transition(seed=1))
    torch.testing.assert_close(loaded_step.last_rotation, step.last_rotation)


def test_with_a_real_policy_preprocessor_and_dataset_batch(synthetic_dataset):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.utils.feature_utils import dataset_to_policy_features

    meta = synthetic_dataset.meta
    features = dataset_to_policy_features(meta.features)
    config = ACTConfig(
        device="cpu",
        chunk_size=4,
        n_action_steps=4,
        input_features={k: f for k, f in features.items() if f.type is not FeatureType.ACTION},
        output_features={ACTION: features[ACTION]},
        pretrained_backbone_weights=None,
    )
    preprocessor, _ = make_pre_post_processors(config, dataset_stats=meta.stats)
    step = SO3AugmentationStep(mode="z", action_layout="xyz_rotvec_gripper")
    index = insert_so3_augmentation(preprocessor, step)
    assert isinstance(preprocessor.steps[index + 1], NormalizerProcessorStep)

    dataset = LeRobotDataset(meta.repo_id, root=meta.root, delta_timestamps={ACTION: [i / meta.fps for i in range(4)]})
    batch = next(iter(torch.utils.data.DataLoader(dataset, batch_size=3)))
    out = preprocessor(dict(batch))
    stats = meta.stats[ACTION]
    mean, std = torch.as_tensor(stats["mean"]).float(), torch.as_tensor(stats["std"]).float()
    expected = (rotate_actions(batch[ACTION], step.last_rotation, LAYOUT) - mean) / (std + 1e-8)
    torch.testing.assert_close(out[ACTION], expected)


def test_layout_that_does_not_fit_the_action_dim_is_a_clear_error():
    step = SO3AugmentationStep(mode="z", action_layout="xyz_gripper")
    with pytest.raises(ValueError, match="expects `action` of dim 4, got dim 7"):
        step(_transition())
    step = SO3AugmentationStep(mode="z", observation_action_keys=["observation.missing"])
    with pytest.raises(KeyError, match="observation.missing"):
        step(_transition())


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"mode": "zz"}, "`mode` must be one of"),
        ({"max_angle_deg": 200.0}, r"`max_angle_deg` must be in \[0, 180\]"),
        ({"action_layout": "xyz"}, "`action_layout` must be a preset"),
        ({"action_layout": {"dim": 4, "rotation_start": 2}}, "needs 3 dims"),
    ],
)
def test_bad_config_is_rejected(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SO3AugmentationStep(**kwargs)


@pytest.mark.parametrize(
    "mode, layout", [("z", "xyz_gripper"), ("xyz", "xyz_rotvec_gripper"), ("uniform", "xyz_rpy_gripper")]
)
def test_rotation_covering_stats_bound_every_rotated_action(mode, layout):
    """Per-dim quantiles of unrotated data do not bound rotated data; the covering ranges do."""
    from lerobot_vla_ext.methods.action_layout import ACTION_LAYOUTS, rotate_actions, rotation_covering_stats
    from lerobot_vla_ext.methods.so3 import sample_rotations

    dim = ACTION_LAYOUTS[layout].dim
    generator = torch.Generator().manual_seed(0)
    actions = torch.rand(256, 1, dim, generator=generator) * 0.2 + 0.1  # one-sided, narrow: rotation leaves it
    actions[:, :, 1] = 1.0  # a constant dim: q01 = q99
    stats = {"q01": actions.amin((0, 1)), "q99": actions.amax((0, 1)), "min": actions.amin((0, 1)),
             "max": actions.amax((0, 1))}  # fmt: skip
    covering = rotation_covering_stats(stats, layout, mode)
    rotations = sample_rotations(256, mode, 45.0, generator=generator)
    rotated = rotate_actions(actions, rotations, ACTION_LAYOUTS[layout])
    assert ((rotated < stats["q01"] - 1e-6) | (rotated > stats["q99"] + 1e-6)).any()  # the raw stats fail
    assert ((rotated >= covering["q01"] - 1e-5) & (rotated <= covering["q99"] + 1e-5)).all()
    assert torch.equal(covering["q99"][-1], stats["q99"][-1])  # the gripper keeps its stats
    assert rotation_covering_stats(stats, layout, "off") is stats
