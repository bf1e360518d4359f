"""Non-stationary perturbations and action-frame rotation: signals, gym wrappers, env processor step, env flags."""

from dataclasses import dataclass

import draccus
import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from lerobot.envs.configs import EnvConfig
from lerobot.processor import ProcessorStepRegistry, create_transition
from lerobot.processor.pipeline import TransitionKey
from lerobot.utils.constants import OBS_IMAGE, OBS_STATE

from lerobot_vla_ext.checks import ConfigError
from lerobot_vla_ext.envs import VlaExtLiberoEnvConfig, VlaExtMetaworldEnvConfig
from lerobot_vla_ext.envs.wrappers import ActionFrameRotation, NonStationaryObservation
from lerobot_vla_ext.methods import so3
from lerobot_vla_ext.methods.action_layout import ACTION_LAYOUTS
from lerobot_vla_ext.methods.perturbation import (
    ActionRotationConfig,
    EpisodeSignal,
    PerturbationConfig,
    draw_coefficients,
    offset,
)
from lerobot_vla_ext.transforms.perturbation import PERTURBATION_STEP_NAME, NonStationaryPerturbationStep

H, W = 6, 8
KINDS = ["cosine", "sine", "cosine_sine"]


class FakeEnv(gym.Env):
    """Constant observations, so every change is the wrappers'; records the executed actions."""

    metadata = {"render_fps": 10}

    def __init__(self, length=5, pixel=100, float_image=False):
        image_space = (
            spaces.Box(0, 1, (H, W, 3), np.float32) if float_image else spaces.Box(0, 255, (H, W, 3), np.uint8)
        )
        self.observation_space = spaces.Dict(
            {"pixels": image_space, "agent_pos": spaces.Box(-10, 10, (4,), np.float64)}
        )
        self.action_space = spaces.Box(-1, 1, (4,), np.float32)
        self.length, self.float_image = length, float_image
        self.image = np.full((H, W, 3), pixel / 255 if float_image else pixel, np.float32 if float_image else np.uint8)
        self.executed: list[np.ndarray] = []

    def _obs(self):
        return {"pixels": self.image.copy(), "agent_pos": np.arange(4, dtype=np.float64)}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        self.executed.append(np.asarray(action))
        self.t += 1
        return self._obs(), 0.0, False, self.t >= self.length, {}


def _rollout(env, steps=4, seed=0):
    obs, _ = env.reset(seed=seed)
    observations = [obs]
    for _ in range(steps):
        obs, *_ = env.step(np.zeros(4, np.float32))
        observations.append(obs)
    return observations


@pytest.mark.parametrize("kind", KINDS)
def test_signal_formulas(kind):
    c = np.array([[0.3], [0.7], [-0.4], [1.1]])
    t = 3.0
    expected = {
        "cosine": 0.3 * np.cos(0.7 * t),
        "sine": -0.4 * np.sin(1.1 * t),
        "cosine_sine": 0.3 * np.cos(0.7 * t) - 0.4 * np.sin(1.1 * t),
    }[kind]
    np.testing.assert_allclose(offset(c, t, kind), [expected])
    torch.testing.assert_close(offset(torch.as_tensor(c), t, kind), torch.tensor([expected], dtype=torch.float64))


def test_coefficients_follow_the_configured_normal():
    config = PerturbationConfig(kind="cosine", per_dim=True)
    c = draw_coefficients(np.random.default_rng(0), config, n_dims=20000)
    assert c.shape == (4, 20000)
    assert abs(c.mean() - 0.01) < 0.01 and abs(c.std() - 0.5) < 0.01
    assert draw_coefficients(np.random.default_rng(0), PerturbationConfig(kind="cosine"), 20000).shape == (4, 1)


@pytest.mark.parametrize("kind", KINDS)
def test_wrapper_adds_the_signal_to_state_and_image(kind):
    env = NonStationaryObservation(FakeEnv(), PerturbationConfig(kind=kind, seed=1), fps=10)
    observations = _rollout(env)
    c_state, c_image = env.coefficients["state"], env.coefficients["image"]
    for t, obs in enumerate(observations):
        np.testing.assert_allclose(obs["agent_pos"], np.arange(4) + offset(c_state, float(t), kind))
        expected = np.rint(np.clip(100 / 255 + offset(c_image, float(t), kind), 0, 1) * 255)
        np.testing.assert_array_equal(obs["pixels"], np.broadcast_to(expected, (H, W, 3)).astype(np.uint8))
    assert obs["pixels"].dtype == np.uint8


def test_time_in_seconds_uses_the_control_rate():
    env = NonStationaryObservation(FakeEnv(), PerturbationConfig(kind="sine", time_unit="second"), fps=10)
    obs = _rollout(env, steps=3)[-1]
    np.testing.assert_allclose(obs["agent_pos"], np.arange(4) + offset(env.coefficients["state"], 0.3, "sine"))


def test_same_seed_same_episodes_other_seed_other_episodes():
    config = PerturbationConfig(kind="cosine_sine", per_dim=True)

    def run(seed):
        return _rollout(NonStationaryObservation(FakeEnv(), config), seed=seed)

    first, again, other = run(0), run(0), run(1)
    for a, b in zip(first, again, strict=True):
        np.testing.assert_array_equal(a["agent_pos"], b["agent_pos"])
        np.testing.assert_array_equal(a["pixels"], b["pixels"])
    assert not np.allclose(first[0]["agent_pos"], other[0]["agent_pos"])


def test_zero_amplitude_is_the_identity():
    env = NonStationaryObservation(FakeEnv(), PerturbationConfig(kind="cosine_sine", mean=0.0, std=0.0))
    for obs in _rollout(env):
        np.testing.assert_array_equal(obs["agent_pos"], np.arange(4))
        np.testing.assert_array_equal(obs["pixels"], FakeEnv().image)


@pytest.mark.parametrize("float_image", [False, True])
def test_images_are_clipped_to_the_valid_range(float_image):
    config = PerturbationConfig(kind="cosine", mean=0.0, std=3.0, per_dim=True, modalities=["image"])
    saturated = 0
    for seed in range(10):
        for obs in _rollout(NonStationaryObservation(FakeEnv(float_image=float_image), config), seed=seed):
            image = obs["pixels"].astype(np.float64) / (1 if float_image else 255)
            assert image.min() >= 0.0 and image.max() <= 1.0
            saturated += int(np.any(image == 0.0) or np.any(image == 1.0))
            np.testing.assert_array_equal(obs["agent_pos"], np.arange(4))  # "state" not in modalities
    assert saturated > 0  # the clip was exercised


def test_sub_envs_of_a_vector_env_draw_independent_coefficients_and_redraw_at_autoreset():
    config = PerturbationConfig(kind="cosine", per_dim=True)
    vec = gym.vector.SyncVectorEnv(
        [lambda i=i: NonStationaryObservation(FakeEnv(length=2), config, index=i) for i in range(3)],
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
    )
    obs, _ = vec.reset(seed=0)
    first = [env.coefficients["state"].copy() for env in vec.envs]
    assert not np.allclose(first[0], first[1]) and not np.allclose(first[1], first[2])
    np.testing.assert_allclose(obs["agent_pos"][1], np.arange(4) + offset(first[1], 0.0, "cosine"))
    vec.step(np.zeros((3, 4), np.float32))
    vec.step(np.zeros((3, 4), np.float32))  # episode ends: same-step autoreset draws new coefficients
    assert not np.allclose(vec.envs[0].coefficients["state"], first[0])
    # Never-seeded sub-envs are still independent (seeded by their index).
    unseeded = gym.vector.SyncVectorEnv(
        [lambda i=i: NonStationaryObservation(FakeEnv(), config, index=i) for i in range(2)]
    )
    unseeded.reset()
    assert not np.allclose(unseeded.envs[0].coefficients["state"], unseeded.envs[1].coefficients["state"])


@pytest.mark.parametrize("mode", ["z", "xyz", "uniform"])
def test_action_frame_rotation_executes_rotated_actions(mode):
    fake = FakeEnv()
    env = ActionFrameRotation(fake, ActionRotationConfig(mode=mode, max_angle_deg=45.0), ACTION_LAYOUTS["xyz_gripper"])
    env.reset(seed=0)
    rotation = env.rotation
    np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-12)
    action = np.array([0.3, -0.2, 0.5, 0.7], np.float32)
    env.step(action)
    np.testing.assert_allclose(fake.executed[-1][:3], rotation.T @ action[:3], rtol=1e-6)
    assert fake.executed[-1][3] == action[3]
    if mode == "z":
        np.testing.assert_allclose(rotation[2], [0, 0, 1], atol=1e-12)
        assert np.degrees(so3.rotation_angle(torch.as_tensor(rotation))) <= 45.0 + 1e-9
    env.reset()  # a new episode draws a new frame
    assert not np.allclose(env.rotation, rotation)
    env.reset(seed=0)  # and the same seed gives the same frame
    np.testing.assert_array_equal(env.rotation, rotation)


def test_action_rotation_checks_the_layout():
    with pytest.raises(ValueError, match="expects `env action` of dim 7, got dim 4"):
        ActionFrameRotation(FakeEnv(), ActionRotationConfig(mode="z"), ACTION_LAYOUTS["xyz_rotvec_gripper"])


@pytest.mark.parametrize(
    "config, match",
    [
        (lambda: PerturbationConfig(kind="square"), "`--env.perturbation.kind` must be one of"),
        (lambda: PerturbationConfig(modalities=["audio"]), "`--env.perturbation.modalities items` must be one of"),
        (lambda: PerturbationConfig(time_unit="hour"), "`--env.perturbation.time_unit` must be one of"),
        (lambda: PerturbationConfig(std=-1.0), "`--env.perturbation.std` must be a finite number >= 0"),
        (lambda: ActionRotationConfig(mode="yaw"), "`--env.action_rotation.mode` must be one of"),
        (lambda: ActionRotationConfig(max_angle_deg=270), r"`--env.action_rotation.max_angle_deg` .* \[0, 180\]"),
        (
            lambda: NonStationaryObservation(FakeEnv(), PerturbationConfig(kind="sine", time_unit="second")),
            "needs the env's",
        ),
        (lambda: NonStationaryPerturbationStep(time_unit="second"), "needs `fps`"),
    ],
)
def test_bad_options_are_rejected(config, match):
    with pytest.raises((ConfigError, ValueError), match=match):
        config()


# --- the env processor step -------------------------------------------------------------------------------


def _lerobot_obs(batch=3):
    return {OBS_IMAGE: torch.full((batch, 3, H, W), 0.4), OBS_STATE: torch.zeros(batch, 4)}


def _run_step(step, steps=4, batch=3):
    step.reset()
    return [step(create_transition(observation=_lerobot_obs(batch)))[TransitionKey.OBSERVATION] for _ in range(steps)]


def test_processor_step_is_registered_and_matches_the_signal():
    assert ProcessorStepRegistry.get(PERTURBATION_STEP_NAME) is NonStationaryPerturbationStep
    step = NonStationaryPerturbationStep(kind="cosine_sine", per_dim=True, seed=2)
    outputs = _run_step(step)
    c_state, c_image = step._coefficients["state"], step._coefficients["image"]  # (4, B, n)
    for t, obs in enumerate(outputs):
        torch.testing.assert_close(obs[OBS_STATE], offset(c_state, float(t), "cosine_sine"))
        expected = (0.4 + offset(c_image, float(t), "cosine_sine")).clamp(0, 1)[:, :, None, None].expand(3, 3, H, W)
        torch.testing.assert_close(obs[OBS_IMAGE], expected)
    assert not torch.allclose(outputs[0][OBS_STATE][0], outputs[0][OBS_STATE][1])  # rows are independent envs


def test_processor_step_seeding_identity_clipping_and_reset():
    def states(step):
        return torch.stack([o[OBS_STATE] for o in _run_step(step)])

    torch.testing.assert_close(
        states(NonStationaryPerturbationStep(seed=5)), states(NonStationaryPerturbationStep(seed=5))
    )
    step = NonStationaryPerturbationStep(seed=5)
    assert not torch.allclose(states(step), states(step))  # each reset() starts a new episode
    zero = NonStationaryPerturbationStep(mean=0.0, std=0.0)
    for obs in _run_step(zero):
        torch.testing.assert_close(obs[OBS_IMAGE], _lerobot_obs()[OBS_IMAGE])
        torch.testing.assert_close(obs[OBS_STATE], _lerobot_obs()[OBS_STATE])
    loud = NonStationaryPerturbationStep(mean=0.0, std=5.0, per_dim=True)
    images = torch.stack([o[OBS_IMAGE] for o in _run_step(loud, steps=8)])
    assert images.min() >= 0 and images.max() <= 1 and ((images == 0) | (images == 1)).any()
    step = NonStationaryPerturbationStep()
    _run_step(step, batch=3)
    with pytest.raises(ValueError, match="Call the pipeline's reset"):
        step(create_transition(observation=_lerobot_obs(batch=2)))


# --- env configs: flags, MetaWorld and LIBERO ---------------------------------------------------------------


@dataclass
class _EnvOnly:
    env: EnvConfig


def test_flags_parse_for_both_env_types():
    args = ["--env.perturbation.kind=sine", "--env.perturbation.modalities=[image]", "--env.action_rotation.mode=z"]
    for env_type, cls in [("vla_ext_metaworld", VlaExtMetaworldEnvConfig), ("vla_ext_libero", VlaExtLiberoEnvConfig)]:
        parsed = draccus.parse(_EnvOnly, args=[f"--env.type={env_type}", *args]).env
        assert isinstance(parsed, cls)
        assert parsed.perturbation == PerturbationConfig(kind="sine", modalities=["image"])
        assert parsed.action_rotation.mode == "z"
    with pytest.raises(Exception) as error:  # draccus wraps our ValueError; its message is the cause
        draccus.parse(_EnvOnly, args=["--env.type=vla_ext_metaworld", "--env.perturbation.kind=square"])
    causes = []
    exception = error.value
    while exception is not None:
        causes.append(str(exception))
        exception = exception.__cause__ or exception.__context__
    assert any("`--env.perturbation.kind` must be one of" in message for message in causes), causes


def _metaworld_env(**options):
    from lerobot.envs.factory import make_env

    config = VlaExtMetaworldEnvConfig(task="reach-v3", observation_height=16, observation_width=16, episode_length=10,
                                      **options)  # fmt: skip
    return make_env(config, n_envs=2)["reach-v3"][0]  # LeRobot 0.7's vector env of our gym env


def test_metaworld_vector_env_is_perturbed_per_sub_env():
    perturbation = PerturbationConfig(kind="cosine", per_dim=True)
    clean, noisy = _metaworld_env(), _metaworld_env(perturbation=perturbation)
    try:
        obs_clean, _ = clean.reset(seed=[3, 4])
        obs_noisy, _ = noisy.reset(seed=[3, 4])
    finally:
        clean.close()
        noisy.close()
    for i, seed in enumerate((3, 4)):  # each sub-env's signal, drawn from its own reset seed
        signal = EpisodeSignal(perturbation)
        signal.reset({"image": 3, "state": 4}, seed=seed)
        expected = obs_clean[OBS_STATE][i] + offset(signal.coefficients["state"], 0.0, "cosine")
        np.testing.assert_allclose(obs_noisy[OBS_STATE][i], expected, rtol=1e-6)
    assert not np.array_equal(obs_noisy[OBS_IMAGE], obs_clean[OBS_IMAGE])


def test_metaworld_vector_env_rotates_each_sub_envs_actions_its_own_way():
    clean, rotated = _metaworld_env(), _metaworld_env(action_rotation=ActionRotationConfig(mode="z"))
    push = np.tile(np.array([1.0, 0.0, 0.0, 0.0], dtype=np.float32), (2, 1))
    try:
        moves = []
        for env in (clean, rotated):
            start = env.reset(seed=[3, 4])[0][OBS_STATE][:, :2]
            moves.append(env.step(push)[0][OBS_STATE][:, :2] - start)  # the hand's xy displacement
    finally:
        clean.close()
        rotated.close()
    headings = np.arctan2(moves[1][:, 1], moves[1][:, 0])
    assert not np.allclose(moves[0], moves[1], atol=1e-4)  # the env executed R^T a, not a
    assert abs(headings[0] - headings[1]) > 1e-3  # one rotation per sub-env


def _libero_like_obs(rotvec):
    quat = so3.matrix_to_quat(so3.rotvec_to_matrix(torch.tensor(rotvec, dtype=torch.float64))).numpy()
    image = np.full((H, W, 3), 90, np.uint8)
    return {
        "pixels": {"image": image, "image2": image.copy()},
        "robot_state": {
            "eef": {"pos": np.array([0.1, 0.2, 0.3]), "quat": quat, "mat": np.eye(3)},
            "gripper": {"qpos": np.array([0.02, -0.02]), "qvel": np.zeros(2)},
            "joints": {"pos": np.zeros(7), "vel": np.zeros(7)},
        },
    }


def _space_of(value):
    if isinstance(value, dict):
        return spaces.Dict({key: _space_of(v) for key, v in value.items()})
    return spaces.Box(0, 255, value.shape, np.uint8) if value.dtype == np.uint8 else spaces.Box(-9, 9, value.shape)


class FakeLiberoEnv(FakeEnv):
    def __init__(self):
        super().__init__()
        self.observation_space = _space_of(self._obs())
        self.action_space = spaces.Box(-1, 1, (7,), np.float32)

    def _obs(self):
        return _libero_like_obs([0.3, -0.5, 1.2])


def test_libero_state_the_policy_sees_is_state_plus_offset():
    """The wrapper's quaternion reading: the 8-D state LeRobot 0.7's LIBERO integration builds from the perturbed
    observation (`canonical_observation`: eef pos, axis-angle of the quaternion, gripper qpos) is state + delta."""
    from lerobot.envs.utils import prepare_canonical_observation
    from lerobot.sim.integrations.libero import canonical_observation

    config = PerturbationConfig(kind="cosine_sine", per_dim=True, std=0.2)
    state_keys = ("robot_state/eef/pos", "robot_state/eef/quat", "robot_state/gripper/qpos")
    envs = [NonStationaryObservation(FakeLiberoEnv(), config, ("pixels",), state_keys, index=i) for i in range(2)]
    raw = [env.reset(seed=i)[0] for i, env in enumerate(envs)]
    clean = [FakeLiberoEnv().reset(seed=i)[0] for i in range(2)]

    def policy_view(observation):
        return prepare_canonical_observation({k: v[None] for k, v in canonical_observation(observation).items()})

    for env, noisy, plain in zip(envs, raw, clean, strict=True):
        noisy_obs, clean_obs = policy_view(noisy), policy_view(plain)
        delta = torch.as_tensor(offset(env.coefficients["state"], 0.0, "cosine_sine"), dtype=torch.float32)
        assert delta.shape == (8,)
        torch.testing.assert_close(noisy_obs[OBS_STATE][0], clean_obs[OBS_STATE][0] + delta, atol=1e-5, rtol=0)
        for camera in ("observation.images.image", "observation.images.image2"):
            assert not torch.equal(noisy_obs[camera], clean_obs[camera])
    # The rotation matrix stays consistent with the perturbed quaternion.
    eef = raw[0]["robot_state"]["eef"]
    np.testing.assert_allclose(eef["mat"], so3.quat_to_matrix(torch.as_tensor(eef["quat"])).numpy(), atol=1e-6)


def test_perturbation_settings_without_a_kind_are_refused_not_ignored():
    """--env.perturbation.std=2.0 --env.perturbation.per_dim=true without a kind used to apply nothing silently."""
    from lerobot_vla_ext.checks import ConfigError
    from lerobot_vla_ext.methods.perturbation import ActionRotationConfig, PerturbationConfig

    with pytest.raises(ConfigError, match=r"--env.perturbation.std=2.0, --env.perturbation.per_dim=True set with "
                                          r"--env.perturbation.kind=none: nothing would be applied"):  # fmt: skip
        PerturbationConfig(std=2.0, per_dim=True)
    with pytest.raises(ConfigError, match=r"--env.action_rotation.max_angle_deg=90.0 set with "
                                          r"--env.action_rotation.mode=off"):  # fmt: skip
        ActionRotationConfig(max_angle_deg=90.0)
    assert not PerturbationConfig().active and PerturbationConfig(kind="sine", std=2.0).active
    assert not ActionRotationConfig().active
