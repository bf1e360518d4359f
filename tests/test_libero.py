"""LIBERO offline: setup (idempotent, no hub, no prompt), envs of every suite, the LIBERO-Object and -Spatial
expert, the made dataset against the env, and lerobot-eval with a perturbation on LeRobot's LIBERO env."""

from __future__ import annotations

import json
import os
import subprocess

import numpy as np
import pytest
from conftest import BIN, run_cli

from lerobot_vla_ext.checks import ConfigError
from lerobot_vla_ext.tools import libero_setup

# scripts/test.sh installs the `libero` extra and runs `lerobot-vla-libero setup`; without them these tests
# cannot run, and there they fail rather than skip (VLA_EXT_REQUIRE_LIBERO=1).
if libero_setup.hf_libero_package() is None and not os.environ.get("VLA_EXT_REQUIRE_LIBERO"):
    pytest.skip("hf-libero not installed (pip install -e '.[libero]')", allow_module_level=True)

SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90")
IMAGE = 64


def _libero_cli(home, *args):
    env = {**os.environ, "HOME": str(home), "HF_HUB_OFFLINE": "1"}
    env.pop("LIBERO_CONFIG_PATH", None)
    return subprocess.run([str(BIN / "lerobot-vla-libero"), *args], env=env, capture_output=True, text=True)


def test_setup_in_a_fresh_home_is_idempotent_and_offline(tmp_path):
    before = _libero_cli(tmp_path, "check")
    assert before.returncode == 1 and "config.yaml does not exist" in before.stdout, before.stdout

    first = _libero_cli(tmp_path, "setup")
    assert first.returncode == 0, first.stdout + first.stderr
    assert "pip install" not in first.stdout  # the extra is installed: nothing to download
    link, config = libero_setup.assets_link(libero_setup.hf_libero_package()), tmp_path / ".libero" / "config.yaml"
    assert link.resolve() == libero_setup.installed_assets().resolve() and not libero_setup.missing_subdirs(link)
    assert not (tmp_path / ".cache").exists()  # nothing per user: the link is in this environment
    written = config.stat().st_mtime_ns

    second = _libero_cli(tmp_path, "setup")
    assert second.returncode == 0 and "(already)" in second.stdout and "wrote" not in second.stdout
    assert config.stat().st_mtime_ns == written
    assert _libero_cli(tmp_path, "check").returncode == 0


def test_setup_ignores_another_environments_per_user_link_and_config(tmp_path):
    """The CI failure of stop 24: `~/.cache/libero/assets` and `~/.libero/config.yaml` made by another checkout.
    With this environment's own config (LIBERO_CONFIG_PATH, as scripts/setup.sh sets it) setup succeeds and
    leaves both alone."""
    other_assets = tmp_path / "other_env" / "assets"
    for name in libero_setup.ASSET_SUBDIRS:
        (other_assets / name).mkdir(parents=True)
    cache_link = tmp_path / ".cache" / "libero" / "assets"
    cache_link.parent.mkdir(parents=True)
    cache_link.symlink_to(other_assets, target_is_directory=True)
    (tmp_path / ".libero").mkdir()
    (tmp_path / ".libero" / "config.yaml").write_text(f"assets: {other_assets}\n")
    env = {**os.environ, "HOME": str(tmp_path), "HF_HUB_OFFLINE": "1", "LIBERO_CONFIG_PATH": str(tmp_path / "own")}
    result = subprocess.run([str(BIN / "lerobot-vla-libero"), "setup"], env=env, capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr
    assert (tmp_path / "own" / "config.yaml").is_file()
    assert cache_link.resolve() == other_assets.resolve()
    assert (tmp_path / ".libero" / "config.yaml").read_text() == f"assets: {other_assets}\n"


@pytest.fixture
def fake_package(tmp_path, monkeypatch):
    """An hf-libero package folder of our own, so that tests can break its `assets` without touching the venv."""
    package = tmp_path / "site-packages" / "libero" / "libero"
    for sub in ("bddl_files", "init_files"):
        (package / sub).mkdir(parents=True)
    monkeypatch.setattr(libero_setup, "hf_libero_package", lambda: package)
    monkeypatch.setenv("LIBERO_CONFIG_PATH", str(tmp_path / "config"))
    return package


def test_setup_links_the_assets_inside_hf_libero_and_check_is_then_clean(fake_package, capsys):
    assert any(str(fake_package / "assets") in p for p in libero_setup.check())
    libero_setup.setup()
    link = fake_package / "assets"
    assert link.is_symlink() and link.resolve() == libero_setup.installed_assets().resolve()
    assert libero_setup.check() == []
    assert "linked" in capsys.readouterr().out


def test_setup_leaves_a_foreign_assets_folder_alone(fake_package):
    (fake_package / "assets").mkdir()
    with pytest.raises(FileExistsError, match="is not a link"):
        libero_setup.setup()
    with pytest.raises(FileExistsError, match="is a folder; not deleting it"):
        libero_setup.setup(force=True)
    assert (fake_package / "assets").is_dir() and not (fake_package / "assets").is_symlink()


def test_setup_uses_a_complete_assets_folder_of_hf_liberos_own(fake_package, capsys):
    for name in libero_setup.ASSET_SUBDIRS:
        (fake_package / "assets" / name).mkdir(parents=True)
    libero_setup.setup()
    assert "complete assets folder" in capsys.readouterr().out and not (fake_package / "assets").is_symlink()


def test_setup_replaces_a_dangling_link(fake_package, tmp_path, capsys):
    link = fake_package / "assets"
    link.symlink_to(tmp_path / "gone")
    libero_setup.setup()
    assert "dangling" in capsys.readouterr().out
    assert link.resolve() == libero_setup.installed_assets().resolve()


def test_setup_cli_error_is_one_line(tmp_path):
    """A config that is not this environment's: `setup` keeps it and ends in one line, exit code 2."""
    (tmp_path / ".libero").mkdir()
    (tmp_path / ".libero" / "config.yaml").write_text("bddl_files: /elsewhere\n")
    result = _libero_cli(tmp_path, "setup")
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stdout + result.stderr
    assert "not ready" in result.stderr and "keeping the existing" in result.stdout


def test_import_creates_no_prompt_after_setup(tmp_path):
    """With the config written, `import libero.libero` neither asks nor rewrites it (stdin closed)."""
    assert _libero_cli(tmp_path, "setup").returncode == 0
    env = {**os.environ, "HOME": str(tmp_path)}
    env.pop("LIBERO_CONFIG_PATH", None)
    config = tmp_path / ".libero" / "config.yaml"
    written = config.stat().st_mtime_ns
    result = subprocess.run([str(BIN / "python"), "-c", "import libero.libero"], env=env, stdin=subprocess.DEVNULL,
                            capture_output=True, text=True, timeout=120)  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert config.stat().st_mtime_ns == written


@pytest.mark.slow
@pytest.mark.parametrize("suite", SUITES)
def test_lerobot_libero_env_builds_and_steps_offline(suite):
    from lerobot.envs.factory import make_env

    from lerobot_vla_ext.envs.libero import VlaExtLiberoEnvConfig

    config = VlaExtLiberoEnvConfig(task=suite, task_ids=[0], observation_height=IMAGE, observation_width=IMAGE)
    vector_env = make_env(config, n_envs=1, use_async_envs=False)[suite][0]
    try:
        observation, _ = vector_env.reset(seed=0)  # LeRobot 0.7: observations under LeRobot's keys
        assert observation["observation.images.image"].shape == (1, IMAGE, IMAGE, 3)
        assert observation["observation.images.image2"].shape == (1, IMAGE, IMAGE, 3)
        assert observation["observation.state"].shape == (1, 8)
        _, _, _, _, info = vector_env.step(np.zeros((1, 7), dtype=np.float32))
        assert not info["is_success"][0]
    finally:
        vector_env.close()


# The expert reads the simulator's state, never the cameras: they render at the smallest size, which leaves the
# physics (and so every outcome) as it is and saves a third of each step.
EXPERT_IMAGE = 8


@pytest.mark.slow
@pytest.mark.parametrize("task_ids", [(0, 2, 4, 6, 8), (1, 3, 5, 7, 9)], ids=["even", "odd"])
def test_expert_succeeds_on_most_libero_object_tasks(task_ids):
    """At most one failure in each half (at most 2 of the 10 tasks; the cream cheese, task 1, fails:
    docs/results/libero_expert.md)."""
    from lerobot_vla_ext.data.libero import make_env, rollout

    outcomes = {}
    for task_id in task_ids:
        env = make_env("libero_object", task_id, EXPERT_IMAGE, 400)
        outcomes[task_id] = rollout(env, init_state=49, max_steps=400)[0]
        env.close()
    assert sum(outcomes.values()) >= len(task_ids) - 1, outcomes


@pytest.mark.slow
@pytest.mark.parametrize("task_id", [0, 1, 3, 5])  # 4 (the bowl starts in a drawer) and 6 fail (libero_expert.md)
def test_expert_grasps_bowls_at_the_rim_and_succeeds_on_libero_spatial_tasks(task_id):
    from lerobot_vla_ext.data.libero import PickPlaceExpert, make_env, pick_and_place, rollout

    env = make_env("libero_spatial", task_id, EXPERT_IMAGE, 400)
    if task_id == 0:  # the black bowl (~9.4 cm wide) is wider than the open gripper: grasped at its rim
        env.init_state_id = 49
        env.reset(seed=49)
        expert = PickPlaceExpert(env._env.env, *pick_and_place(env._env.env))
        assert expert.relation == "on" and expert.target == "plate_1"
        assert abs(expert.offset @ expert._closing_axis()) == pytest.approx(0.047, abs=0.005)
    assert rollout(env, init_state=49, max_steps=400)[0]
    env.close()


@pytest.mark.slow
def test_expert_places_on_a_region_target_on_libero_goal():
    from lerobot_vla_ext.data.libero import make_env, pick_and_place, rollout

    env = make_env("libero_goal", 1, EXPERT_IMAGE, 400)  # "put the bowl on the stove": the target is a site, no body
    env.init_state_id = 49
    env.reset(seed=49)
    _, target, relation = pick_and_place(env._env.env)
    assert (target, relation) == ("flat_stove_1_cook_region", "on")
    assert target not in env._env.env.obj_body_id
    assert rollout(env, init_state=49, max_steps=400)[0]
    env.close()


def test_expert_takes_only_one_step_in_or_on_goals():
    from types import SimpleNamespace

    from lerobot_vla_ext.data.libero import LiberoMakerConfig, pick_and_place

    task = SimpleNamespace(parsed_problem={"goal_state": [["in", "ketchup_1", "basket_1_contain_region"]]},
                           obj_of_interest=["ketchup_1", "basket_1"])  # fmt: skip
    assert pick_and_place(task) == ("ketchup_1", "basket_1", "in")
    drawer = SimpleNamespace(parsed_problem={"goal_state": [["open", "wooden_cabinet_1_middle_region"]]},
                             obj_of_interest=["wooden_cabinet_1_middle_region"])  # fmt: skip
    with pytest.raises(ValueError, match=r"one pick-and-place.*\[\['open'"):
        pick_and_place(drawer)
    with pytest.raises(ValueError, match="`suite` must be one of.*libero_goal.*Got 'libero_10'"):
        LiberoMakerConfig(root="x", suite="libero_10")
    assert LiberoMakerConfig(root="x", suite="libero_spatial").repo_id == "local/libero_spatial"


def test_maker_refuses_bad_scene_and_noise_options():
    from lerobot_vla_ext.checks import ConfigError
    from lerobot_vla_ext.data.libero import LiberoMakerConfig

    with pytest.raises(ValueError, match=r"`init_states` must be one of \('fixed', 'sampled'\). Got 'random'"):
        LiberoMakerConfig(root="x", init_states="random")
    with pytest.raises(ConfigError, match="--action-noise"):
        LiberoMakerConfig(root="x", action_noise=-0.1)
    with pytest.raises(ValueError, match="exceeds LIBERO's 50 initial states per task.*--init_states sampled"):
        LiberoMakerConfig(root="x", episodes_per_task=40)  # x 2 attempts: states 49 .. -30
    assert LiberoMakerConfig(root="x", episodes_per_task=80, init_states="sampled").episodes_per_task == 80


@pytest.mark.slow
def test_sampled_scenes_are_seeded_and_noise_moves_the_arm_but_not_the_recorded_action(monkeypatch):
    """--init_states sampled: the same seed gives the same placement, another seed another one. With
    --action_noise the env steps with noisy translations (std as asked) while the recorded actions are the
    expert's, and the grasp and release phases are not noised."""
    from lerobot_vla_ext.data.libero import make_env, rollout

    env = make_env("libero_object", 0, 32, 400, sampled=True)

    def placement(seed):  # every object's position (the soup itself may keep its spot: its region is tiny)
        env.reset(seed=seed)
        states = env._env.env.object_states_dict
        return np.array([states[name].get_geom_state()["pos"] for name in sorted(states)])

    first, again, other = placement(0), placement(0), placement(1)
    np.testing.assert_array_equal(first, again)
    assert np.abs(first - other).max() > 1e-4

    executed, recorded = [], []
    step = env.step
    monkeypatch.setattr(env, "step", lambda action: executed.append(np.array(action)) or step(action))

    class Frames:
        def add_frame(self, frame):
            recorded.append(frame["action"].copy())

    success, length = rollout(env, None, 400, lambda observation: {}, Frames(), seed=0, action_noise=0.2)
    env.close()
    executed, recorded = np.array(executed), np.array(recorded)
    assert success and len(executed) == len(recorded) == length
    np.testing.assert_array_equal(executed[:, 3:], recorded[:, 3:])  # rotation and gripper untouched
    noise = executed[:, :3] - recorded[:, :3]
    moved = np.abs(noise).sum(1) > 0
    assert 0 < moved.sum() < length  # noised while moving, not while the gripper closes or opens in place
    unclipped = noise[moved][np.abs(executed[moved, :3]) < 1]
    assert 0.15 < unclipped.std() < 0.25, unclipped.std()


@pytest.fixture(scope="module")
def libero_dataset(tmp_path_factory):
    from lerobot_vla_ext.data.libero import LiberoMakerConfig, make_libero_dataset

    root = tmp_path_factory.mktemp("libero") / "object"
    return make_libero_dataset(LiberoMakerConfig(root=root, task_ids="0", episodes_per_task=1, image_size=IMAGE))


@pytest.mark.slow
def test_made_dataset_matches_what_lerobot_eval_feeds_a_policy(libero_dataset):
    """The maker records a frame as LeRobot 0.7's lerobot-eval hands it to a policy: its vector env's LIBERO
    observation mapping, then the rollout's `prepare_canonical_observation`."""
    from lerobot.envs.factory import make_env as make_vector_env
    from lerobot.envs.utils import prepare_canonical_observation

    from lerobot_vla_ext.data.libero import FrameRecorder, make_env
    from lerobot_vla_ext.envs.libero import INIT_STATES_PER_TASK, VlaExtLiberoEnvConfig

    # The keys and shapes of HuggingFaceVLA/libero, which LeRobot's LIBERO env produces.
    features = libero_dataset.meta.features
    image = (IMAGE, IMAGE, 3)
    for key, shape in [("observation.images.image", image), ("observation.images.image2", image),
                       ("observation.state", (8,)), ("action", (7,))]:  # fmt: skip
        assert tuple(features[key]["shape"]) == shape, key
    frame = libero_dataset[0]
    assert frame["task"] == "pick up the alphabet soup and place it in the basket"

    def recorded(state: int) -> dict:  # the maker's env and recorder at one of LIBERO's fixed states
        env = make_env("libero_object", 0, IMAGE, 400)
        env.init_state_id = state
        observation, _ = env.reset(seed=state)
        env.close()
        return FrameRecorder()(observation)

    # 1. What lerobot-eval feeds at state 0 (LeRobot's own env, mapping and rollout conversion) is what the
    #    maker records at state 0.
    config = VlaExtLiberoEnvConfig(
        task="libero_object", task_ids=[0], observation_height=IMAGE, observation_width=IMAGE
    )
    vector_env = make_vector_env(config, n_envs=1, use_async_envs=False)["libero_object"][0]
    try:
        evaluated = prepare_canonical_observation(vector_env.reset(seed=0)[0])
    finally:
        vector_env.close()
    ours = recorded(0)
    for camera in ("image", "image2"):
        key = f"observation.images.{camera}"
        np.testing.assert_allclose(ours[key] / 255.0, evaluated[key][0].permute(1, 2, 0).numpy(), atol=1 / 255 + 1e-6)
    np.testing.assert_allclose(ours["observation.state"], evaluated["observation.state"][0].numpy(), atol=1e-5)
    # 2. The dataset's first frame (the maker's state 49) is that recording, as written and read back.
    first = recorded(INIT_STATES_PER_TASK - 1)
    for camera in ("image", "image2"):
        key = f"observation.images.{camera}"
        np.testing.assert_allclose(frame[key].permute(1, 2, 0).numpy(), first[key] / 255.0, atol=1 / 255 + 1e-6)
    np.testing.assert_allclose(frame["observation.state"].numpy(), first["observation.state"], atol=1e-5)


def test_robustness_options_take_one_suite_and_one_task_per_lerobot_eval():
    """With a robustness option LeRobot's LIBERO runs through its gym integration, one gym suite of one task: more
    tasks are refused naming the flags, before any env is built."""
    from lerobot.envs.factory import make_env as make_vector_env

    from lerobot_vla_ext.envs.libero import VlaExtLiberoEnvConfig
    from lerobot_vla_ext.methods.perturbation import PerturbationConfig

    for options in ({"task_ids": [0, 2]}, {"task_ids": None}, {"task": "libero_object,libero_goal", "task_ids": [0]}):
        config = VlaExtLiberoEnvConfig(**{"task": "libero_object", **options}, init_state_offset=3,
                                       perturbation=PerturbationConfig(kind="cosine"))  # fmt: skip
        with pytest.raises(
            ConfigError,
            match=r"`--env.task_ids`=.*with --env.perturbation.kind, "
            r"--env.init_state_offset, `--env.type=vla_ext_libero` runs one suite and one task",
        ):
            make_vector_env(config, n_envs=1, use_async_envs=False)


@pytest.mark.slow
def test_offset_perturbation_and_rotation_wrap_lerobots_own_libero_env(libero_dataset):
    """The wrapped path is LeRobot's env: at --env.init_state_offset=48, episodes seeded 1000 and 1001 (lerobot-eval's
    first two) start from states 48 and 49, exactly as LeRobot's own sub-env 49 does, and 49 is the dataset's first
    frame; the wrapped env is described as LeRobot's; the perturbation moves both images and the state, the
    rotation moves where an action takes the arm."""
    from lerobot.envs.factory import make_env as make_vector_env
    from lerobot.sim.integrations import libero as lerobot_libero

    from lerobot_vla_ext.envs.libero import VlaExtLiberoEnvConfig
    from lerobot_vla_ext.methods.perturbation import ActionRotationConfig, PerturbationConfig

    base = dict(task="libero_object", task_ids=[0], observation_height=IMAGE, observation_width=IMAGE)

    described = []

    def first_and_moved(n_envs: int = 1, **options) -> tuple[dict, np.ndarray]:
        env = make_vector_env(VlaExtLiberoEnvConfig(**base, **options), n_envs=n_envs)["libero_object"][0]
        described.append(env.descriptor)
        try:
            first, _ = env.reset(seed=1000)
            action = np.tile(np.array([0.8, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0], np.float32), (n_envs, 1))
            for _ in range(4):
                moved, *_ = env.step(action)
        finally:
            env.close()
        return first, moved["observation.state"][:, :3] - first["observation.state"][:, :3]

    shifted, _ = first_and_moved(2, init_state_offset=48)
    lerobots_options = VlaExtLiberoEnvConfig(**base).sim_settings()["kwargs"]
    (lerobots_49,) = lerobot_libero.env_fns(task="libero_object", n_envs=50, **lerobots_options)["libero_object"][0][
        49:
    ]
    env = lerobots_49()
    try:
        reference = lerobot_libero.canonical_observation(env.reset(seed=1001)[0])
    finally:
        env.close()
    frame = libero_dataset[0]
    for key, value in reference.items():
        np.testing.assert_array_equal(shifted[key][1], value)
        if key.startswith("observation.images."):
            np.testing.assert_allclose(frame[key].permute(1, 2, 0).numpy(), value / 255.0, atol=1 / 255 + 1e-6)
            assert np.abs(shifted[key][0].astype(float) - value).max() > 25  # state 48 is another scene

    clean, clean_move = first_and_moved()
    perturbed, _ = first_and_moved(perturbation=PerturbationConfig(kind="cosine"))
    for key in clean:
        assert np.abs(perturbed[key].astype(float) - clean[key]).max() > 0.05, key
    lerobots, wrapped = described[1], described[2]  # LeRobot's integration, and ours through its gym integration
    assert (lerobots.sim_type, wrapped.sim_type) == ("libero", "gym") and not lerobots.schema_difference(wrapped)
    for field in ("fps", "max_episode_steps", "robot_type", "control_mode"):
        assert getattr(wrapped, field) == getattr(lerobots, field), field
    _, rotated_move = first_and_moved(action_rotation=ActionRotationConfig(mode="z"))
    assert clean_move[0, 0] > 0.01 and np.abs(rotated_move - clean_move).max() > 0.005, (clean_move, rotated_move)


def test_an_unknown_suite_or_task_id_is_refused_by_flag_before_any_env_is_built():
    from lerobot.envs.factory import make_env as make_vector_env

    from lerobot_vla_ext.envs.libero import VlaExtLiberoEnvConfig

    cases = [
        ({"task": "libero_obj"}, r"`--env.task`='libero_obj': unknown LIBERO suite \['libero_obj'\]; valid: "),
        ({"task": "libero_object", "task_ids": [2, 10]}, r"`--env.task_ids`=\[2, 10\]: \[10\] out of range for "
         r"libero_object \(tasks 0-9\)"),
    ]  # fmt: skip
    for options, message in cases:
        with pytest.raises(ConfigError, match=message):
            make_vector_env(VlaExtLiberoEnvConfig(**options), n_envs=1, use_async_envs=False)


def test_init_state_offset_outside_libero_s_states_is_refused():
    from lerobot_vla_ext.checks import ConfigError
    from lerobot_vla_ext.envs.libero import VlaExtLiberoEnvConfig

    assert VlaExtLiberoEnvConfig(init_state_offset=49).init_state_offset == 49
    for value in (-1, 50, 1.5):
        with pytest.raises(ConfigError, match=r"`--env.init_state_offset` must be an integer in \[0, 49\]"):
            VlaExtLiberoEnvConfig(init_state_offset=value)


@pytest.mark.slow
def test_train_on_made_data_then_lerobot_eval_on_libero(libero_dataset, tmp_path):
    output_dir = tmp_path / "train"
    run_cli([str(BIN / "lerobot-train"), "--policy.type=act", "--policy.device=cpu", "--policy.push_to_hub=false",
             "--policy.pretrained_backbone_weights=null",
             "--policy.dim_model=32", "--policy.n_encoder_layers=1", "--policy.n_decoder_layers=1",
             "--policy.chunk_size=5", "--policy.n_action_steps=5", "--dataset.repo_id=local/libero_object",
             f"--dataset.root={libero_dataset.root}", "--steps=2", "--batch_size=2", "--num_workers=0",
             "--save_freq=2", "--trackio.enable=false", f"--output_dir={output_dir}"], cwd=tmp_path)  # fmt: skip
    checkpoint = output_dir / "checkpoints" / "last" / "pretrained_model"
    output = run_cli([str(BIN / "lerobot-eval"), f"--policy.path={checkpoint}", "--env.type=vla_ext_libero",
                      "--env.task=libero_object", "--env.task_ids=[0]", f"--env.observation_height={IMAGE}",
                      f"--env.observation_width={IMAGE}", "--env.episode_length=5",
                      "--env.perturbation.kind=cosine", "--env.action_rotation.mode=z", "--env.init_state_offset=40",
                      "--eval.n_episodes=1", "--eval.batch_size=1", "--eval.use_async_envs=false",
                      f"--output_dir={tmp_path / 'eval'}"], cwd=tmp_path)  # fmt: skip
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1, output[-2000:]
    assert "'kind': 'cosine'" in output and "'mode': 'z'" in output and "'init_state_offset': 40" in output
